"""Ground-truth page: prediction and ground truth side by side with per-object metrics, for a bundled sample,
an uploaded image with its BOP files, or a local BOP folder browsed scene by scene."""

import streamlit as st

from deep6dpose.app.sidebar import (model_outlines_checkbox, overlay_meshes, page_model, sidebar_one_per_object,
                                    sidebar_refine)
from deep6dpose.app.viewer_panel import viewer_enabled, viewer_panel
from deep6dpose.app.panels.ground_truth import gt_compare, gt_source_picker

st.title("Prediction vs. ground truth")
predictor, checkpoint_path, threshold, objects = page_model()
refine = sidebar_refine(predictor, objects)
sidebar_one_per_object()
case = gt_source_picker(predictor, objects)
if case is None:
    st.stop()
viewer_on = viewer_enabled()
with st.sidebar:
    outlines = model_outlines_checkbox()
meshes = overlay_meshes(outlines, objects.folder, sorted(predictor.names))
gt_meshes = overlay_meshes(outlines and meshes is not None, case.models_dir or objects.folder,
                           sorted({g.obj_id for g in case.gts}))
result = gt_compare(predictor, case, threshold, refine, meshes, gt_meshes)
if viewer_on and result is not None:
    st.divider()
    viewer_panel(case.image, case.K, result, case.gts, predictor.models_info, case.names, case.title,
                 objects.folder, gt_models_dir=case.models_dir, gt_models_info=case.models_info)
