"""Evaluate page: the paper's metrics over a BOP dataset folder, per object, with a downloadable report."""

import streamlit as st

from deep6dpose.viz import ui

st.title("Evaluate on a BOP dataset")
predictor = st.session_state.get("predictor")
if predictor is None:
    st.info("Choose or upload a checkpoint in the sidebar to run the model.")
    st.stop()
threshold = ui.sidebar_threshold(predictor)
ui.evaluate_panel(predictor, threshold, st.session_state.get("checkpoint_path"))
