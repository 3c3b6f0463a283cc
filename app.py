"""deep6dpose Streamlit app: 6D object poses from one RGB image (run ``streamlit run app.py``).

The pages under ``pages/`` are thin; each starts with the shared sidebar (:mod:`deep6dpose.app.sidebar`): checkpoint,
score threshold, object models, camera K. Their values are kept in the session state outside the widgets'
own keys, so they persist while the user moves between pages (:func:`deep6dpose.app.widgets.persistent`).
"""

import streamlit as st

from deep6dpose.app import PAGE_ICON
from deep6dpose.threads import ensure_configured

ensure_configured()  # the thread policy of the library and CLIs (docs/performance.md), before a page runs the model

st.set_page_config(page_title="deep6dpose", page_icon=str(PAGE_ICON), layout="wide")  # served from the package

page = st.navigation([
    st.Page("pages/predict.py", title="Predict", icon=":material/image_search:", default=True),
    st.Page("pages/ground_truth.py", title="Ground truth", icon=":material/compare:"),
    st.Page("pages/evaluate.py", title="Evaluate", icon=":material/leaderboard:"),
    st.Page("pages/model.py", title="Model / About", icon=":material/info:"),
])
page.run()
