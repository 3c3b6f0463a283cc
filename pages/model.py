"""Model / About page: what the selected checkpoint contains and the method in a few lines."""

import streamlit as st

from deep6dpose.app import ui

st.title("Model / About")
_, checkpoint_path = ui.sidebar_checkpoint()
ui.model_panel(checkpoint_path)
ui.method_notes()
