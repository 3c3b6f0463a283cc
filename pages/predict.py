"""Predict page: drop images (or pick bundled samples), get masks, boxes and 6D poses, download the results."""

import streamlit as st

from deep6dpose import app_support as sup
from deep6dpose.images import MAX_PIXELS
from deep6dpose.viz import ui

st.title("Predict 6D poses")
predictor, checkpoint_path = ui.sidebar_checkpoint()
uploads = st.file_uploader(f"Drop one or more images (PNG or JPEG, any size up to {MAX_PIXELS / 1e6:.0f} megapixels)",
                           type=["png", "jpg", "jpeg"], accept_multiple_files=True, key="images")
samples = sup.sample_images()
picked = st.multiselect("... or pick bundled sample images", list(samples), key="sample_images") if samples else []

if predictor is None:
    st.info("Choose or upload a checkpoint in the sidebar to run the model.")
    st.stop()
files = [(u.name, u.getvalue()) for u in uploads or []] + [(n, samples[n].read_bytes()) for n in picked]
threshold = ui.sidebar_threshold(predictor)
objects = ui.sidebar_object_models(predictor)
refine_points = ui.sidebar_refine(predictor, objects)
ui.sidebar_one_per_object()
options = ui.sidebar_overlay_options()
choice = ui.sidebar_intrinsics(predictor, sup.image_size_of(files[0][1]) if files else None)
scene_id = ui.sidebar_upload_scene_id()
viewer_on = ui.viewer_enabled()
if not files:
    st.caption(f"Images of any size up to {MAX_PIXELS / 1e6:.0f} megapixels work: the checkpoint's camera is scaled "
               "to each image unless you set K.")
    st.stop()
meshes = ui.overlay_meshes(options.show_models, objects.folder, sorted(predictor.names))
results = ui.predict_files(predictor, files, choice, threshold, options, scene_id, refine_points, meshes)
ok = [r for r in results if r.error is None]
if viewer_on and ok:
    st.divider()
    names = [r.name for r in ok]
    pick = st.selectbox("Image in the 3D viewer", names, key="viewer_image") if len(ok) > 1 else names[0]
    r = ok[names.index(pick)]
    ui.viewer_panel(r.image, r.K, r.detections, None, predictor.models_info, predictor.names, r.name, objects.folder)
