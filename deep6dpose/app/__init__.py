"""The Streamlit app's code: widgets and page panels (:mod:`.ui`), the per-session viewer registry
(:mod:`.viewers`) and the app's testable helpers without Streamlit (:mod:`.support`: uploads, limits, tables,
downloads, object models, evaluation rows).

This package is the only one that imports Streamlit; the rest of :mod:`deep6dpose` imports without it (tested in
``tests/test_packaging.py``). The pages in ``pages/`` are thin: they call :mod:`.ui` only.
"""
