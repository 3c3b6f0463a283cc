"""Predict page: drop images (or pick bundled samples) or a short video, get masks, boxes and 6D poses, download
the results."""

import streamlit as st

from deep6dpose.app import support as sup
from deep6dpose.app.text import neutralize

from deep6dpose.app.uploads import image_size_of
from deep6dpose.app.sidebar import (overlay_meshes, possessive, sidebar_checkpoint, sidebar_intrinsics,
                                    sidebar_object_models, sidebar_one_per_object, sidebar_overlay_options,
                                    sidebar_refine, sidebar_threshold, sidebar_upload_scene_id)
from deep6dpose.app.viewer_panel import viewer_enabled, viewer_panel
from deep6dpose.app.panels.predict import predict_files, predict_video
from deep6dpose.images import MAX_PIXELS
from deep6dpose.video import MAX_FRAMES, VIDEO_SUFFIXES

st.title("Predict 6D poses")
predictor, checkpoint_path = sidebar_checkpoint()
uploads = st.file_uploader(f"Drop one or more images (PNG or JPEG, any size up to {MAX_PIXELS / 1e6:.0f} megapixels)",
                           type=["png", "jpg", "jpeg"], accept_multiple_files=True, key="images")
samples = sup.sample_images()
picked = st.multiselect("... or pick bundled sample images", list(samples), key="sample_images") if samples else []
photo = None
if st.toggle("Take a photo with the webcam", key="use_camera",
             help="The browser asks for the camera; each photo taken is predicted like an uploaded image"):
    photo = st.camera_input("Webcam photo", key="camera")
video = st.file_uploader(f"... or a short video (at most {MAX_FRAMES} frames), run frame by frame",
                         type=[s.lstrip(".") for s in VIDEO_SUFFIXES], key="video")

if predictor is None:
    st.info("Choose or upload a checkpoint in the sidebar to run the model.")
    st.stop()
files = ([(u.name, u.getvalue()) for u in uploads or []] + [(n, samples[n].read_bytes()) for n in picked]
         + ([("webcam photo.jpg", photo.getvalue())] if photo is not None else []))
for n in picked:  # a bundled sample of other objects: its detections are guesses, say so (as Ground truth does)
    problems = sup.sample_object_problems(n, predictor.names, predictor.models_info)
    if problems:
        st.warning(neutralize(f"{n}: this bundled sample's ground truth names other objects than "  # names: text
                              f"{possessive(checkpoint_path.stem)}, "
                              "so the detections below cannot be right: " + "; ".join(problems)))
threshold = sidebar_threshold(predictor)
objects = sidebar_object_models(predictor)
refine = sidebar_refine(predictor, objects)
sidebar_one_per_object()
options = sidebar_overlay_options()
choice = sidebar_intrinsics(predictor, image_size_of(files[0][1]) if files else None)
scene_id = sidebar_upload_scene_id()
viewer_on = viewer_enabled()
if not files and video is None:
    st.caption(f"Images of any size up to {MAX_PIXELS / 1e6:.0f} megapixels work: the checkpoint's camera is scaled "
               "to each image unless you set K.")
    st.stop()
meshes = overlay_meshes(options.show_models, objects.folder, sorted(predictor.names))
results = predict_files(predictor, files, choice, threshold, options, scene_id, refine, meshes) if files else []
ok = [r for r in results if r.error is None]
clip = None
if video is not None:
    with st.container(border=True):
        clip = predict_video(predictor, video.name, video.getvalue(), choice, threshold, options, scene_id,
                             refine, meshes)
if viewer_on and ok:
    st.divider()
    names = [r.name for r in ok]
    pick = st.selectbox("Image in the 3D viewer", names, key="viewer_image") if len(ok) > 1 else names[0]
    r = ok[names.index(pick)]
    viewer_panel(r.image, r.K, r.detections, None, predictor.models_info, predictor.names, r.name, objects.folder)
elif viewer_on and clip is not None:
    st.divider()
    k = st.slider("Frame in the 3D viewer", 0, len(clip.frames) - 1, 0, key="viewer_frame") if len(clip.frames) > 1 else 0
    viewer_panel(clip.frames[k], clip.K, clip.detections[k], None, predictor.models_info, predictor.names,
                 f"{clip.name} frame {k}", objects.folder)
