"""Evaluate page: the paper's metrics over a BOP dataset folder, per object, with a downloadable report."""

import streamlit as st

from deep6dpose.app.sidebar import page_model, sidebar_refine
from deep6dpose.app.panels.evaluate import evaluate_panel

st.title("Evaluate on a BOP dataset")
predictor, checkpoint_path, threshold, objects = page_model()
refine = sidebar_refine(predictor, objects)
evaluate_panel(predictor, threshold, checkpoint_path, objects, refine)
