"""The app's building blocks shared by every page: settings kept across pages, error messages, tables,
model outlines, timing.

Errors a user can cause are shown with ``st.error`` naming the file and the problem, never as a traceback.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import streamlit as st

from deep6dpose.errors import Deep6DPoseError


KEEP = "_keep_"  # prefix of the session-state copies of widget values that outlive a page switch


# ------------------------------------------------------------------------------------------------------------
# Settings that persist across pages
# ------------------------------------------------------------------------------------------------------------
# Streamlit drops a widget's key from the session state when a run does not draw that widget, and a widget drawn
# by another page is another widget: the sidebar's settings would reset on every page change. Each persistent
# widget's value is therefore also kept under a plain (non-widget) key, ``KEEP + key``, updated by the widget's
# on_change callback, and written back under the widget key before the widget is drawn.


def _keep(key: str) -> None:
    """on_change callback: copy a widget's new value to its persistent key."""
    st.session_state[KEEP + key] = st.session_state[key]


def kept(key: str, default: Any = None) -> Any:
    """The persistent value of widget ``key`` (``default`` when it was never set)."""
    return st.session_state.get(KEEP + key, default)


def set_kept(key: str, value: Any) -> None:
    """Change a persistent widget value from code (takes effect when the widget is next drawn)."""
    st.session_state[KEEP + key] = value


def persistent(key: str, default: Any, valid: Any = None, on_change: Any = None) -> dict[str, Any]:
    """Restore widget ``key`` from its persistent copy (``default`` the first time, or when ``valid(value)`` is
    false) and return the keyword arguments the widget is drawn with (``key``, ``on_change``).

    Call it just before drawing the widget, and give the widget no default value of its own.
    """
    ss = st.session_state
    value = ss.get(KEEP + key, default)
    if valid is not None and not valid(value):
        value = default
    ss[KEEP + key] = value
    ss[key] = value

    def changed() -> None:
        _keep(key)
        if on_change is not None:
            on_change()

    return {"key": key, "on_change": changed}


def show_error(e: BaseException, what: str = "") -> None:
    """Show a user-caused error as one clear message (the library's messages already name the file)."""
    from deep6dpose.app.text import neutralize

    msg = str(e) if isinstance(e, Deep6DPoseError) else f"{type(e).__name__}: {e}"
    st.error(neutralize(f"{what}: {msg}" if what and what not in msg else msg))  # names and paths as text


def unexpected_error(e: BaseException, what: str) -> str:
    """Log an error the user did not cause, with its traceback and a short reference, and return the one line
    the page shows: what failed, the exception's type and the reference, no message (it may hold server paths)."""
    import logging
    import uuid

    ref = uuid.uuid4().hex[:8]
    logging.getLogger(__name__).error("%s failed (reference %s)", what, ref, exc_info=e)
    return f"{what}: failed unexpectedly ({type(e).__name__}); reference {ref} in the server log"


def named(msg: str, path: Path, label: str) -> str:
    """A message about ``path`` with the file named as the user knows it (an upload's temporary path hidden)."""
    msg = msg.replace(str(path), label)
    return msg if msg.startswith(label) else f"{label}: {msg}"


# ------------------------------------------------------------------------------------------------------------
# Tables
# ------------------------------------------------------------------------------------------------------------


def table_data(rows: Sequence[dict[str, Any]]) -> Any:
    """Rows as a DataFrame for ``st.dataframe`` (numbers stay numbers; unknown values are None / NaN, which
    :func:`show_table` shows as blank cells)."""
    import pandas as pd

    return pd.DataFrame(list(rows))


def show_table(rows: Sequence[dict[str, Any]], key: str, column_config: dict[str, Any] | None = None,
               container: Any = None, **kwargs: Any) -> None:
    """``st.dataframe`` of ``rows`` without the index, unknown values as blank cells (not ``None``)."""
    (container or st).dataframe(table_data(rows), hide_index=True, key=key, column_config=column_config,
                                placeholder="", **kwargs)


def selected_row(key: str, n: int) -> int | None:
    """The row selected in the table drawn under ``key`` (by the previous run), when it is one of ``n``."""
    state = st.session_state.get(key)
    try:
        rows = list(state["selection"]["rows"])
    except (KeyError, TypeError):
        return None
    return int(rows[0]) if rows and 0 <= int(rows[0]) < n else None


# The detection table: narrow columns so that the pose (t in mm, rotation) shows without scrolling sideways.
DETECTION_COLUMNS: dict[str, Any] = {
    "#": st.column_config.NumberColumn("#", width=36, pinned=True),
    "object": st.column_config.TextColumn("object", width=105, pinned=True),
    "score": st.column_config.NumberColumn("score", width=58, format="%.3f"),
    "t_x (mm)": st.column_config.NumberColumn("t_x (mm)", width=74, format="%.1f"),
    "t_y (mm)": st.column_config.NumberColumn("t_y (mm)", width=74, format="%.1f"),
    "t_z (mm)": st.column_config.NumberColumn("t_z (mm)", width=74, format="%.1f"),
    "rotation angle (deg)": st.column_config.NumberColumn("angle (deg)", width=82, format="%.1f",
                                                          help="rotation angle of the axis-angle rotation"),
    "rotation axis": st.column_config.TextColumn("axis", width=132, help="rotation axis (unit vector, camera frame)"),
    "distance (mm)": st.column_config.NumberColumn("distance (mm)", width=96, format="%.1f"),
    "obj_id": st.column_config.NumberColumn("obj_id", width=50),
    "pose": st.column_config.TextColumn("pose", width=72, help="regress: the pose branch; pnp: PnP on coordinates; "
                                        "regress (PnP failed): PnP was asked for, and the PnP column says why it "
                                        "fell back"),
    "inliers": st.column_config.NumberColumn("inliers", width=56, help="PnP's RANSAC inliers"),
    "PnP": st.column_config.TextColumn("PnP", width=150, help="why PnP gave no pose: the checkpoint's bars are at "
                                       "least pnp_min_inliers inliers and pnp_min_inlier_ratio of the mask's cells"),
    "refined": st.column_config.TextColumn("refined", width=58,
                                           help="yes: the pose was refined; no: the network's pose stayed (its "
                                                "fit stayed poor, or the image agreed with it better)"),
    "hypothesis": st.column_config.TextColumn("hypothesis", width=90,
                                              help="the region refiner's winning hypothesis: regress / pnp (the "
                                                   "network's pose) or class (another class of the box, which "
                                                   "changed the label)"),
    "verification": st.column_config.NumberColumn("verification", width=80, format="%.3f",
                                                  help="the winner's verification score: the colour agreement "
                                                       "along its outline plus half its outline's IoU with the "
                                                       "mask (higher is better)"),
    "silhouette px": st.column_config.NumberColumn("silhouette px", width=80, format="%.2f",
                                                   help="the refined fit's silhouette cost (pixels; accepted <= 0.5)"),
}


# The ground-truth metrics table: what decides a pose first (match, errors, the three criteria), then the rest.
METRICS_ORDER = ["gt", "object", "matched", "re (deg)", "te (mm)", "dz (mm)", "ADD(-S) (mm)", "threshold (mm)",
                 "ADD(-S) pass", "5cm5deg pass", "2D-pose pass", "score", "box IoU", "mask IoU", "2D-pose IoU",
                 "metric", "visib_fract", "obj_id", "pose", "inliers"]
METRICS_COLUMNS: dict[str, Any] = {
    "gt": st.column_config.NumberColumn("gt", width=36),
    "object": st.column_config.TextColumn("object", width=105),
    "matched": st.column_config.CheckboxColumn("matched", width=66),
    "re (deg)": st.column_config.NumberColumn("re (deg)", width=66, help="rotation error"),
    "te (mm)": st.column_config.NumberColumn("te (mm)", width=66, help="translation error"),
    "dz (mm)": st.column_config.NumberColumn("dz (mm)", width=66, help="the depth part of te, |t_z error|"),
    "ADD(-S) (mm)": st.column_config.NumberColumn("ADD(-S) (mm)", width=95),
    "threshold (mm)": st.column_config.NumberColumn("threshold (mm)", width=100,
                                                    help="ADD(-S) threshold: 10 % of the diameter"),
    "ADD(-S) pass": st.column_config.CheckboxColumn("ADD(-S) pass", width=92),
    "5cm5deg pass": st.column_config.CheckboxColumn("5cm5deg pass", width=95),
    "2D-pose pass": st.column_config.CheckboxColumn("2D-pose pass", width=95),
}


def timed(fn: Any, *args: Any, **kwargs: Any) -> tuple[Any, float]:
    """``(fn(*args, **kwargs), seconds it took)``."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def with_outlines(image: np.ndarray, poses: Sequence[tuple[int, np.ndarray, np.ndarray]], K: np.ndarray,
                   meshes: Mapping[int, Any] | None, colors: Sequence[tuple[int, int, int]]) -> np.ndarray:
    """``image`` with the objects' model outlines drawn at ``poses`` ((obj_id, R, t) each) in ``colors``
    (:func:`deep6dpose.viz.mesh_overlay.draw_model_outlines`), or ``image`` itself without ``meshes``.

    Rendering the meshes takes seconds on a CPU: it shows a spinner, and the result is kept in the session
    (the last 16, keyed by the image, the poses, K, the meshes and the colours), so toggling a layer off and on
    again, or a rerun, draws it at once."""
    if not meshes:
        return image
    import hashlib

    from deep6dpose.viz.mesh_overlay import draw_model_outlines

    h = hashlib.sha1(np.ascontiguousarray(image).tobytes())
    for oid, R, t in poses:
        h.update(np.asarray([oid], np.float64).tobytes() + np.asarray(R, np.float64).tobytes()
                 + np.asarray(t, np.float64).tobytes())
    h.update(np.asarray(K, np.float64).tobytes() + repr(list(colors)).encode() + repr(sorted(meshes)).encode())
    key = (h.hexdigest(), id(meshes))
    cache: dict = st.session_state.setdefault("_outline_cache", {})
    if key not in cache:
        with st.spinner(f"Drawing the model outlines of {len(poses)} object{'s' if len(poses) != 1 else ''} ..."):
            out = draw_model_outlines(image, poses, K, meshes, colors)
        while len(cache) >= 16:
            cache.pop(next(iter(cache)))
        cache[key] = out
    return cache[key]
