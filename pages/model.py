"""Model / About page: what the selected checkpoint contains and the method in a few lines."""

import streamlit as st

from deep6dpose.viz import ui

st.title("Model / About")
ui.model_panel(st.session_state.get("checkpoint_path"))
ui.method_notes()
