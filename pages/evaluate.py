"""Evaluate page: the paper's metrics over a BOP dataset folder, per object, with a downloadable report."""

import streamlit as st

from deep6dpose.app import ui

st.title("Evaluate on a BOP dataset")
predictor, checkpoint_path = ui.sidebar_checkpoint()
if predictor is None:
    st.info("Choose or upload a checkpoint in the sidebar to run the model.")
    st.stop()
threshold = ui.sidebar_threshold(predictor)
objects = ui.sidebar_object_models(predictor)
ui.evaluate_panel(predictor, threshold, checkpoint_path, objects)
