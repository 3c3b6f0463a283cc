"""Evaluate page: the paper's metrics over a BOP dataset folder, per object, with a downloadable report."""

import streamlit as st

from deep6dpose.app import ui

st.title("Evaluate on a BOP dataset")
predictor, checkpoint_path, threshold, objects = ui.page_model()
ui.evaluate_panel(predictor, threshold, checkpoint_path, objects)
