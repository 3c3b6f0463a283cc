"""The 3D viewer's panel: one viser server per browser session (:mod:`deep6dpose.app.viewers`), linked and
embedded in the page."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import streamlit as st

from deep6dpose.errors import Deep6DPoseError
from deep6dpose.structures import Detection, GTInstance
from deep6dpose.app.text import md_escape, neutralize
from deep6dpose.app.widgets import persistent, show_error


VIEWER_ENV = "DEEP6DPOSE_VIEWER"  # "0" switches the 3D viewer off by default


class _SessionToken:
    """Lives in the session state, so it is collected with the session; its finalizer stops the viewer."""


def viewer_enabled() -> bool:
    """Sidebar toggle for the 3D viewer (default on unless ``$DEEP6DPOSE_VIEWER`` is 0 / false / off), kept
    across pages."""
    default = os.environ.get(VIEWER_ENV, "1").strip() not in ("0", "false", "no", "off")
    return st.sidebar.toggle("3D viewer", **persistent("viewer_on", default),
                             help="An interactive viser scene of one image (own port, private to this session)")


def _viewer_session() -> tuple[str, _SessionToken]:
    """This session's id and the token whose collection stops its viewer."""
    from streamlit.runtime.scriptrunner import get_script_run_ctx

    ctx = get_script_run_ctx()
    sid = ctx.session_id if ctx is not None else "no-session"
    token = st.session_state.get("_viewer_token")
    if token is None:
        token = st.session_state["_viewer_token"] = _SessionToken()
    return sid, token


def viewer_panel(image: np.ndarray, K: np.ndarray, detections: Sequence[Detection],
                 gts: Sequence[GTInstance] | None, models_info: Any, names: dict[int, str] | None,
                 title: str, models_dir: Path | None, gt_models_dir: Path | None = None,
                 gt_models_info: Any = None, height: int = 520) -> None:
    """Show one image's scene in this session's viewer, with a link and an embedded view.

    Args:
        models_dir / models_info: the checkpoint's object models (meshes folder, or None for 3D boxes) for the
            detections. gt_models_dir / gt_models_info: the ground truth's (its dataset's), default the
            checkpoint's. names: obj_id -> name for the ground-truth labels.
    """
    from deep6dpose.viz.viewer3d import ViewerStopped
    from deep6dpose.app.viewers import registry

    try:
        sid, token = _viewer_session()
        viewer = registry().show(
            sid, token, image, K, detections, gts=gts, meshes=models_dir, models_info=models_info, names=names,
            title=title, gt_meshes=gt_models_dir if gt_models_dir is not None else models_dir,
            gt_models_info=gt_models_info if gt_models_info is not None else models_info)
    except ViewerStopped as e:  # the server shut down under this session three times: say so, keep serving
        st.warning(neutralize(f"3D viewer unavailable: {e}"))
        return
    except Deep6DPoseError as e:
        show_error(e, "3D viewer")
        return
    except OSError as e:  # no free port, interface not available
        st.warning(neutralize(f"3D viewer unavailable: {e}"))
        return
    st.markdown(f"**3D view** of *{md_escape(title)}*: [open in a new tab]({viewer.url}) "
                f"(predicted in colour{', ground truth green' if gts else ''}; drag to orbit)")
    st.iframe(viewer.url, height=height)
