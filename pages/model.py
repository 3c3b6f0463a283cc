"""Model / About page: what the selected checkpoint contains and the method in a few lines."""

import streamlit as st

from deep6dpose.app.sidebar import sidebar_checkpoint
from deep6dpose.app.panels.model import method_notes, model_panel

st.title("Model / About")
_, checkpoint_path = sidebar_checkpoint()
model_panel(checkpoint_path)
method_notes()
