"""deep6dpose Streamlit app: 6D object poses from one RGB image (run ``streamlit run app.py``).

The pages under ``pages/`` are thin; each starts with the shared sidebar checkpoint picker
(:func:`deep6dpose.viz.ui.sidebar_checkpoint`, same widget key on every page, so the choice persists while the user
moves between pages).
"""

import streamlit as st

from deep6dpose.threads import ensure_configured

ensure_configured()  # the thread policy of the library and CLIs (docs/performance.md), before a page runs the model

st.set_page_config(page_title="deep6dpose", page_icon=":material/view_in_ar:", layout="wide")

page = st.navigation([
    st.Page("pages/predict.py", title="Predict", icon=":material/image_search:", default=True),
    st.Page("pages/ground_truth.py", title="Ground truth", icon=":material/compare:"),
    st.Page("pages/evaluate.py", title="Evaluate", icon=":material/leaderboard:"),
    st.Page("pages/model.py", title="Model / About", icon=":material/info:"),
])
page.run()
