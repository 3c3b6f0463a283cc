"""Ground-truth page: prediction and ground truth side by side with per-object metrics, for a bundled sample,
an uploaded image with its BOP files, or a local BOP folder browsed scene by scene."""

import streamlit as st

from deep6dpose.app import ui

st.title("Prediction vs. ground truth")
predictor, checkpoint_path, threshold, objects = ui.page_model()
refine_points = ui.sidebar_refine(predictor, objects)
ui.sidebar_one_per_object()
case = ui.gt_source_picker(predictor, objects)
if case is None:
    st.stop()
viewer_on = ui.viewer_enabled()
with st.sidebar:
    outlines = ui.model_outlines_checkbox()
meshes = ui.overlay_meshes(outlines, objects.folder, sorted(predictor.names))
gt_meshes = ui.overlay_meshes(outlines and meshes is not None, case.models_dir or objects.folder,
                              sorted({g.obj_id for g in case.gts}))
result = ui.gt_compare(predictor, case, threshold, refine_points, meshes, gt_meshes)
if viewer_on and result is not None:
    st.divider()
    ui.viewer_panel(case.image, case.K, result, case.gts, predictor.models_info, case.names, case.title,
                    objects.folder, gt_models_dir=case.models_dir, gt_models_info=case.models_info)
