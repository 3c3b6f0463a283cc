"""The Streamlit app's code: the widgets (:mod:`.widgets`, :mod:`.sidebar`, :mod:`.viewer_panel`), one panels
module per page (:mod:`.panels`), the per-session viewer registry (:mod:`.viewers`), and the app's helpers that run
without Streamlit and are tested so: :mod:`.uploads` (user files to checked values, the byte limits),
:mod:`.tables` (rows, downloads, the ground-truth figure), :mod:`.evaluation` (an evaluation run in the app) and
:mod:`.support` (the files the app offers, each checkpoint's object models).

This package is the only one that imports Streamlit; the rest of :mod:`deep6dpose` imports without it (tested in
``tests/test_packaging.py``). The pages in ``pages/`` are thin: they call the sidebar and their panels module.
"""

from pathlib import Path

# The browser tab's icon: a file of this package, served by the app itself (an emoji or ``:material/...:`` icon
# makes every page load fetch the glyph from a web-font host).
PAGE_ICON = Path(__file__).resolve().parent / "icon.png"
