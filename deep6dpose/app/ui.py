"""Streamlit widgets shared by the app's pages: checkpoint picker, intrinsics, overlay options, the 3D viewer.

The pages (``pages/*.py``) stay a few lines each by calling these; the logic behind them (decoding, parsing,
tables) lives in :mod:`deep6dpose.app.support` and is tested without Streamlit. Errors a user can cause are
shown with ``st.error`` naming the file and the problem, never as a traceback.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import streamlit as st

from . import support as sup
from ..errors import Deep6DPoseError, InputError
from ..structures import Detection, GTInstance

CHECKPOINTS_ENV = "DEEP6DPOSE_CHECKPOINTS"  # folder of bundled checkpoints (default assets/checkpoints)
VIEWER_ENV = "DEEP6DPOSE_VIEWER"  # "0" switches the 3D viewer off by default
_UPLOADED = "Upload a checkpoint ..."
DEFAULT_CHECKPOINT = "objects.safetensors"  # the bundled objects' model, matching assets/samples
KEEP = "_keep_"  # prefix of the session-state copies of widget values that outlive a page switch


def checkpoints_dir() -> Path:
    """Folder of the bundled checkpoints: ``$DEEP6DPOSE_CHECKPOINTS`` or ``assets/checkpoints``."""
    return Path(os.environ.get(CHECKPOINTS_ENV) or sup.CHECKPOINTS_DIR)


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


# ------------------------------------------------------------------------------------------------------------
# Checkpoint, threshold, object models
# ------------------------------------------------------------------------------------------------------------


@st.cache_resource(show_spinner="Loading the checkpoint ...", max_entries=4)
def load_predictor(path: str, mtime_ns: int, pose_source: str | None = None) -> Any:
    """One :class:`deep6dpose.inference.Predictor` per checkpoint file version and pose source, shared by all
    sessions (it is thread-safe and read-only). ``pose_source`` None: the checkpoint's own."""
    from ..inference import Predictor

    return Predictor.from_checkpoint(path, pose_source=pose_source)


def show_error(e: BaseException, what: str = "") -> None:
    """Show a user-caused error as one clear message (the library's messages already name the file)."""
    msg = str(e) if isinstance(e, Deep6DPoseError) else f"{type(e).__name__}: {e}"
    st.error(f"{what}: {msg}" if what and what not in msg else msg)


def unexpected_error(e: BaseException, what: str) -> str:
    """Log an error the user did not cause, with its traceback and a short reference, and return the one line
    the page shows: what failed, the exception's type and the reference, no message (it may hold server paths)."""
    import logging
    import uuid

    ref = uuid.uuid4().hex[:8]
    logging.getLogger(__name__).error("%s failed (reference %s)", what, ref, exc_info=e)
    return f"{what}: failed unexpectedly ({type(e).__name__}); reference {ref} in the server log"


def _named(msg: str, path: Path, label: str) -> str:
    """A message about ``path`` with the file named as the user knows it (an upload's temporary path hidden)."""
    msg = msg.replace(str(path), label)
    return msg if msg.startswith(label) else f"{label}: {msg}"


def _ckpt_upload_changed() -> None:
    """The checkpoint uploader was cleared or given another file: forget the file uploaded before."""
    if st.session_state.get("ckpt_upload") is None:
        st.session_state.pop("_ckpt_uploaded", None)


def sidebar_checkpoint() -> tuple[Any | None, Path | None]:
    """The sidebar's checkpoint picker (bundled files or an upload), kept across pages.

    Returns:
        (predictor or None, its path). The checkpoint's name is :func:`checkpoint_label`.
    """
    ss = st.session_state
    bundled = sup.bundled_checkpoints(checkpoints_dir())
    options = [p.name for p in bundled] + [_UPLOADED]
    default = DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT in options else options[0]
    choice = st.sidebar.selectbox("Checkpoint", options, **persistent("ckpt_choice", default, lambda v: v in options),
                                  help="Bundled checkpoints from assets/checkpoints, or your own .safetensors file")
    path: Path | None = None
    if choice == _UPLOADED:
        up = st.sidebar.file_uploader("Checkpoint file (.safetensors)", type=["safetensors"], key="ckpt_upload",
                                      on_change=_ckpt_upload_changed)
        earlier = ss.get("_ckpt_uploaded")
        if up is not None:
            try:
                path, label = sup.store_upload(up.getvalue(), up.name), up.name
            except InputError as e:
                st.sidebar.error(str(e))
                ss["_ckpt_active"] = None
                return None, None
            ss["_ckpt_uploaded"] = (str(path), label)
        elif earlier is not None and Path(earlier[0]).is_file():  # uploaded on another page
            path, label = Path(earlier[0]), earlier[1]
            st.sidebar.caption(f"Using {label}, uploaded earlier (drop another file to replace it)")
        else:
            ss["_ckpt_active"] = None
            return None, None
    else:
        path = bundled[options.index(choice)]
        label = path.name
    ss["_ckpt_active"] = (str(path), label)
    try:
        predictor = load_predictor(str(path), path.stat().st_mtime_ns)
        if getattr(getattr(predictor, "config", None), "coords_head", False):
            sources = {"regress": "regressed (the pose head)", "pnp": "PnP on the predicted coordinates"}
            own = predictor.pose_source
            pick = st.sidebar.radio(
                "Pose from", list(sources), format_func=lambda k: sources[k] + (" (default)" if k == own else ""),
                **persistent("pose_source", own, lambda v: v in sources),
                help="this checkpoint has an object-coordinate head: its poses can come from the regression or "
                     "from PnP-RANSAC on the coordinate maps (which the Predict page then shows)")
            if pick != own:
                predictor = load_predictor(str(path), path.stat().st_mtime_ns, pick)
    except Deep6DPoseError as e:
        st.sidebar.error(_named(str(e), path, label))
        return None, path
    except Exception as e:  # noqa: BLE001 - a foreign file can fail deep inside safetensors; one message
        st.sidebar.error(_named(f"cannot load checkpoint ({type(e).__name__}: {e})", path, label))
        return None, path
    st.sidebar.caption(f"{len(predictor.classes)} objects, trained at {predictor.image_size[1]}x"
                       f"{predictor.image_size[0]} px")
    return predictor, path


def page_model() -> tuple[Any, Path | None, float, sup.ObjectModels]:
    """The sidebar of a page that runs the model: checkpoint, threshold, object models. Stops the page with a
    note when no checkpoint is chosen. Returns (predictor, its path, the score threshold, its object models)."""
    predictor, checkpoint_path = sidebar_checkpoint()
    if predictor is None:
        st.info("Choose or upload a checkpoint in the sidebar to run the model.")
        st.stop()
    return predictor, checkpoint_path, sidebar_threshold(predictor), sidebar_object_models(predictor)


def checkpoint_label() -> str | None:
    """The chosen checkpoint's file name as the user knows it (an upload's own name), or None."""
    active = st.session_state.get("_ckpt_active")
    return active[1] if active else None


def calibrated_threshold(predictor: Any) -> float:
    """The checkpoint's own score threshold (``Predictor.score_threshold``: its config's ``box_score_thresh``,
    which ``deep6dpose.calibrate`` sets), as the slider shows it."""
    return round(float(np.clip(predictor.score_threshold, 0.05, 1.0)), 2)


def _threshold_set_by_user() -> None:
    st.session_state["_thr_explicit"] = True


def _use_calibrated(value: float) -> None:
    set_kept("score_threshold", value)
    st.session_state["_thr_explicit"] = False


def sidebar_threshold(predictor: Any) -> float:
    """Sidebar slider for the minimum detection score, kept across pages.

    It starts at the checkpoint's calibrated threshold; choosing another checkpoint moves it to that one's
    calibrated threshold (and says so), unless the user has moved the slider, in which case their value stays and
    the caption names the calibrated one with a button to go back to it.
    """
    ss = st.session_state
    calibrated = calibrated_threshold(predictor)
    active = ss.get("_ckpt_active")
    name = Path(active[1]).stem if active else "the checkpoint"
    switched = "_thr_for" in ss and ss["_thr_for"] != active
    if ss.get("_thr_for") != active:
        if not ss.get("_thr_explicit") or kept("score_threshold") is None:
            set_kept("score_threshold", calibrated)
        ss["_thr_for"] = active
    value = st.sidebar.slider("Score threshold", 0.05, 1.0, step=0.05,
                              **persistent("score_threshold", calibrated, on_change=_threshold_set_by_user))
    if abs(value - calibrated) < 1e-9:
        st.sidebar.caption(f"{'Set to ' if switched else ''}{name}'s calibrated threshold ({calibrated:.2f})")
    else:
        st.sidebar.caption(f"Your threshold; {name}'s calibrated one is {calibrated:.2f}")
        st.sidebar.button(f"Use {calibrated:.2f}", key="thr_calibrated", on_click=_use_calibrated,
                          args=(calibrated,))
    return float(value)


def sidebar_object_models(predictor: Any) -> sup.ObjectModels:
    """Where the checkpoint's object models come from (for the 3D viewer, the overlays and the metrics), shown
    in the sidebar: found automatically (``assets/objects`` for the bundled objects, ``../shared/data/<name>/models``
    next to the repository), or a folder the user types (kept per checkpoint); otherwise 3D boxes from the
    checkpoint's ``models_info``. A folder is only used when its objects are the checkpoint's (ids, names,
    diameters), so another set's meshes are never drawn by id."""
    active = st.session_state.get("_ckpt_active")
    stem = Path(active[1]).stem if active else ""
    key = f"models_dir_{hashlib.sha1(str(active).encode()).hexdigest()[:10]}"
    with st.sidebar.expander("Object models", expanded=False):
        typed = st.text_input("BOP models folder (blank: found automatically)", **persistent(key, ""),
                              help="A folder with models_info.json and obj_000001.ply ... of this checkpoint's "
                                   "objects (e.g. $DATA/lmo/models)")
        found = sup.resolve_object_models(stem, predictor.names, predictor.models_info, typed or None)
        for line in found.problems[:8]:
            st.caption(line)
    (st.sidebar.warning if found.problems or (typed.strip() and found.folder is None) else st.sidebar.caption)(
        found.note)
    return found


@st.cache_resource(show_spinner="Reading the object models ...", max_entries=8)
def _model_vertices(folder: str, obj_ids: tuple[int, ...]) -> dict[int, np.ndarray]:
    """Model vertices (mm) of a models folder, read once per folder for every session."""
    return sup.evaluation_points(folder, obj_ids)[0]


def sidebar_refine(predictor: Any, objects: sup.ObjectModels) -> dict[int, np.ndarray] | None:
    """The sidebar switch of the silhouette refinement (:mod:`deep6dpose.refine`), kept across pages.

    Returns:
        the object models' vertices the refinement fits when it is on, else None. It needs the meshes, so it is
        off (and says why) when the checkpoint's object models were not found.
    """
    available = objects.folder is not None
    on = st.sidebar.checkbox(
        "Refine poses on the masks", **persistent("refine", False), disabled=not available,
        help="a few gradient steps that fit each object's projected model to its predicted mask (depth and tilt "
             "above all); a fit that stays poor keeps the network's pose. It needs the object models"
             + ("" if available else ": none were found for this checkpoint (see Object models)"))
    if not (on and available):
        return None
    return _model_vertices(str(objects.folder), tuple(sorted(predictor.names)))


@dataclass
class OverlayOptions:
    """Which layers :func:`deep6dpose.viz.overlay.draw_detections` draws (its keyword arguments)."""

    show_masks: bool = True
    show_boxes: bool = True
    show_box3d: bool = True
    show_axes: bool = True
    show_coords: bool = True  # a second image: the predicted object-coordinate maps (a coordinate head only)
    show_models: bool = False  # the meshes rendered at their poses, outlined (needs the object models)

    def layers(self) -> dict[str, bool]:
        """The keyword arguments of :func:`deep6dpose.viz.overlay.draw_detections`."""
        return {"show_masks": self.show_masks, "show_boxes": self.show_boxes, "show_box3d": self.show_box3d,
                "show_axes": self.show_axes}


def sidebar_overlay_options() -> OverlayOptions:
    """Sidebar checkboxes for the overlay layers (kept across pages)."""
    with st.sidebar.expander("Overlay", expanded=False):
        return OverlayOptions(
            show_masks=st.checkbox("Masks", **persistent("ov_masks", True)),
            show_boxes=st.checkbox("2D boxes", **persistent("ov_boxes", True)),
            show_box3d=st.checkbox("3D boxes", **persistent("ov_box3d", True)),
            show_axes=st.checkbox("Object axes (x y z = R G B)", **persistent("ov_axes", True)),
            show_coords=st.checkbox("Coordinate maps (checkpoints with a coordinate head)",
                                    **persistent("ov_coords", True),
                                    help="each detection's predicted model coordinates x, y, z as red, green, "
                                         "blue: the 2D-3D correspondences its PnP pose is solved from"),
            show_models=model_outlines_checkbox(),
        )


def model_outlines_checkbox() -> bool:
    """The switch of the model-outline layer (kept across pages)."""
    return st.checkbox("Model outlines (meshes rendered at the poses)", **persistent("ov_models", False),
                       help="each object's mesh rendered at its pose with the OpenGL renderer, its silhouette "
                            "outlined in the detection's colour (on the Ground-truth page: ground truth green, "
                            "prediction red); needs the object models, about 0.4 s per image")


def overlay_meshes(on: bool, folder: Path | None, obj_ids: Sequence[int]) -> dict[int, Any] | None:
    """The meshes the model-outline layer draws, or None when that layer is off or cannot be drawn (no models
    folder, no OpenGL: said in the sidebar)."""
    if not on:
        return None
    from ..viz.mesh_overlay import renderer_available
    from ..viz.viewer3d import load_meshes

    if folder is None:
        st.sidebar.caption("Model outlines need the object models (see Object models).")
        return None
    if not renderer_available():
        st.sidebar.caption("Model outlines need OpenGL (moderngl with Mesa EGL), which is not available here.")
        return None
    return load_meshes(folder, obj_ids) or None


def _with_outlines(image: np.ndarray, poses: Sequence[tuple[int, np.ndarray, np.ndarray]], K: np.ndarray,
                   meshes: Mapping[int, Any] | None, colors: Sequence[tuple[int, int, int]]) -> np.ndarray:
    if not meshes:
        return image
    from ..viz.mesh_overlay import draw_model_outlines

    return draw_model_outlines(image, poses, K, meshes, colors)


@dataclass
class IntrinsicsChoice:
    """What the sidebar says about K: the checkpoint default, four edited values, or an uploaded camera file."""

    mode: str
    values: tuple[float, float, float, float] | None = None
    camera_file: tuple[str, bytes] | None = None

    def resolve(self, predictor: Any, image_size: tuple[int, int], im_id: int | None = None) -> tuple[np.ndarray, str]:
        """K (3, 3) for an image of (h, w) and a note saying where it came from. Raises InputError / BOPFormatError."""
        if self.mode == "edit" and self.values is not None:
            return sup.K_from_values(*self.values, image_size=image_size), "edited in the sidebar"
        if self.mode == "file" and self.camera_file is not None:
            name, data = self.camera_file
            return sup.parse_camera_file(data, name, im_id=im_id, image_size=image_size)
        K = sup.default_intrinsics(predictor.default_K, predictor.image_size, image_size)
        return K, f"checkpoint default scaled to {image_size[1]}x{image_size[0]}"


_K_MODES = ["checkpoint default", "edit fx fy cx cy", "camera file"]


def _k_file_changed() -> None:
    """The camera-file uploader was cleared or given another file: forget the file uploaded before."""
    if st.session_state.get("k_file") is None:
        st.session_state.pop("_k_file", None)


def sidebar_intrinsics(predictor: Any, example_size: tuple[int, int] | None) -> IntrinsicsChoice:
    """Sidebar widgets for K, kept across pages. ``example_size`` (h, w): the first image's size, to prefill the
    edited values the first time they are shown."""
    ss = st.session_state
    with st.sidebar.expander("Camera intrinsics", expanded=False):
        mode = st.radio("K from", _K_MODES, **persistent("k_mode", _K_MODES[0], lambda v: v in _K_MODES),
                        help="The default is the training camera scaled to each image's size.")
        if mode == "edit fx fy cx cy":
            K0 = sup.default_intrinsics(predictor.default_K, predictor.image_size, example_size or predictor.image_size)
            c1, c2 = st.columns(2)
            fx = c1.number_input("fx (px)", format="%.2f", **persistent("k_fx", float(K0[0, 0])))
            fy = c2.number_input("fy (px)", format="%.2f", **persistent("k_fy", float(K0[1, 1])))
            cx = c1.number_input("cx (px)", format="%.2f", **persistent("k_cx", float(K0[0, 2])))
            cy = c2.number_input("cy (px)", format="%.2f", **persistent("k_cy", float(K0[1, 2])))
            return IntrinsicsChoice("edit", values=(fx, fy, cx, cy))
        if mode == "camera file":
            up = st.file_uploader("scene_camera.json or camera.json", type=["json"], key="k_file",
                                  on_change=_k_file_changed)
            if up is not None:
                ss["_k_file"] = (up.name, up.getvalue())
            elif ss.get("_k_file") is not None:  # uploaded on another page
                st.caption(f"Using {ss['_k_file'][0]}, uploaded earlier (drop another file to replace it).")
            else:
                st.caption("No file yet: using the checkpoint default.")
            if ss.get("_k_file") is not None:
                return IntrinsicsChoice("file", camera_file=ss["_k_file"])
        return IntrinsicsChoice("default")


def sidebar_upload_scene_id() -> int:
    """The BOP ``scene_id`` written in the results CSV of uploaded images (a bundled sample's name holds its own)."""
    with st.sidebar.expander("Downloads", expanded=False):
        return int(st.number_input("scene_id of uploaded images (BOP CSV)", min_value=0, step=1,
                                   **persistent("upload_scene_id", 0),
                                   help="The im_id is read from a BOP file name (000003.png), else the image's "
                                        "place in the batch."))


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
    "#": st.column_config.NumberColumn("#", width=36),
    "object": st.column_config.TextColumn("object", width=105),
    "score": st.column_config.NumberColumn("score", width=58, format="%.3f"),
    "t_x (mm)": st.column_config.NumberColumn("t_x (mm)", width=74, format="%.1f"),
    "t_y (mm)": st.column_config.NumberColumn("t_y (mm)", width=74, format="%.1f"),
    "t_z (mm)": st.column_config.NumberColumn("t_z (mm)", width=74, format="%.1f"),
    "rotation angle (deg)": st.column_config.NumberColumn("angle (deg)", width=82, format="%.1f",
                                                          help="rotation angle of the axis-angle rotation"),
    "rotation axis": st.column_config.TextColumn("axis", width=132, help="rotation axis (unit vector, camera frame)"),
    "distance (mm)": st.column_config.NumberColumn("distance (mm)", width=96, format="%.1f"),
    "obj_id": st.column_config.NumberColumn("obj_id", width=50),
    "pose": st.column_config.TextColumn("pose", width=62, help="regress: the pose branch; pnp: PnP on coordinates"),
    "inliers": st.column_config.NumberColumn("inliers", width=56, help="PnP inliers (PnP poses only)"),
    "refined": st.column_config.TextColumn("refined", width=58,
                                           help="yes: the pose was refined on the mask; no: its fit stayed poor"),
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


# ------------------------------------------------------------------------------------------------------------
# 3D viewer
# ------------------------------------------------------------------------------------------------------------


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
    from ..viz.viewer3d import ViewerStopped
    from .viewers import registry

    try:
        sid, token = _viewer_session()
        viewer = registry().show(
            sid, token, image, K, detections, gts=gts, meshes=models_dir, models_info=models_info, names=names,
            title=title, gt_meshes=gt_models_dir if gt_models_dir is not None else models_dir,
            gt_models_info=gt_models_info if gt_models_info is not None else models_info)
    except ViewerStopped as e:  # the server shut down under this session three times: say so, keep serving
        st.warning(f"3D viewer unavailable: {e}")
        return
    except Deep6DPoseError as e:
        show_error(e, "3D viewer")
        return
    except OSError as e:  # no free port, interface not available
        st.warning(f"3D viewer unavailable: {e}")
        return
    st.markdown(f"**3D view** of *{title}*: [open in a new tab]({viewer.url}) "
                f"(predicted in colour{', ground truth green' if gts else ''}; drag to orbit)")
    st.iframe(viewer.url, height=height)


def timed(fn: Any, *args: Any, **kwargs: Any) -> tuple[Any, float]:
    """``(fn(*args, **kwargs), seconds it took)``."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


# ------------------------------------------------------------------------------------------------------------
# Prediction of uploaded files
# ------------------------------------------------------------------------------------------------------------


@dataclass
class ImageRun:
    """One image of a Predict batch: what was decoded and predicted, or the error that stopped it."""

    name: str
    image: np.ndarray | None = None
    K: np.ndarray | None = None
    detections: list[Detection] | None = None
    time_s: float | None = None
    error: str | None = None


def sidebar_one_per_object() -> bool:
    """The sidebar switch of the single-instance protocol (LM-O / LINEMOD: at most one detection per object and
    image, the highest-scoring), kept across pages."""
    return st.sidebar.checkbox("One detection per object", **persistent("one_per_object", False),
                               help="keep only each object's highest-scoring detection, the LM-O / LINEMOD "
                                    "protocol (deep6dpose-evaluate --best-per-object)")


def run_predictor(predictor: Any, image: np.ndarray, K: np.ndarray, threshold: float, key: Any,
                  refine_points: Mapping[int, np.ndarray] | None = None) -> tuple[list[Detection], float]:
    """Predict with a per-session cache, so changing an overlay toggle does not run the network again.
    ``refine_points``: the object models' vertices when the poses are refined on the masks (:func:`sidebar_refine`).
    With the "One detection per object" switch on, only each object's best detection is returned."""
    from ..evaluate import keep_best_per_object

    dets, dt = _predict_cached(predictor, image, K, threshold, (key, refine_points is not None), refine_points)
    if st.session_state.get("one_per_object"):
        dets = keep_best_per_object(list(dets))
    return dets, dt


def predict_once(predictor: Any, image: np.ndarray, K: np.ndarray, threshold: float,
                 refine_points: Mapping[int, np.ndarray] | None = None) -> tuple[list[Detection], float]:
    """One call of the predictor (refined on the masks when ``refine_points`` are given) and its time, s."""
    if refine_points is None:
        return timed(predictor, image, K=K, score_threshold=threshold)
    return timed(predictor, image, K=K, score_threshold=threshold, refine=True, object_points=refine_points)


def _predict_cached(predictor: Any, image: np.ndarray, K: np.ndarray, threshold: float, key: Any,
                    refine_points: Mapping[int, np.ndarray] | None) -> tuple[list[Detection], float]:
    cache: dict = st.session_state.setdefault("_prediction_cache", {})
    if key in cache:
        return cache[key]
    dets, dt = predict_once(predictor, image, K, threshold, refine_points)
    if len(cache) >= 32:
        cache.pop(next(iter(cache)))
    cache[key] = (dets, dt)
    return dets, dt


def predict_files(predictor: Any, files: Sequence[tuple[str, bytes]], choice: IntrinsicsChoice, threshold: float,
                  options: OverlayOptions, upload_scene_id: int = 0,
                  refine_points: Mapping[int, np.ndarray] | None = None,
                  meshes: Mapping[int, Any] | None = None) -> list[ImageRun]:
    """Decode, predict and show each (name, bytes) file: overlay, detections table, downloads, timing.
    ``refine_points``: see :func:`run_predictor`; ``meshes``: the model-outline layer's (:func:`overlay_meshes`).

    ``upload_scene_id``: the BOP ``scene_id`` the CSV gives an uploaded image (a bundled sample's name holds its
    own); the ``im_id`` is read from a BOP file name (``000003.png``), else the image's place in the batch."""
    import hashlib

    from ..viz.overlay import draw_detections, instance_color

    bar = st.progress(0.0, text=f"0 / {len(files)} images") if len(files) > 1 else None
    runs = []
    batch: list[sup.BatchImage] = []
    for i, (name, data) in enumerate(files):
        run = ImageRun(name)
        runs.append(run)
        with st.container(border=True):
            st.subheader(name)
            try:
                image, notes = sup.decode_image(data, name)
                for note in notes:
                    st.warning(note)
                K, k_note = choice.resolve(predictor, image.shape[:2], im_id=sup.im_id_from_name(name))
                key = (hashlib.sha256(data).hexdigest(), K.tobytes(), float(threshold), id(predictor))
                dets, dt = run_predictor(predictor, image, K, threshold, key, refine_points)
                picked = selected_row(f"table_{i}", len(dets))
                overlay = draw_detections(image, dets, K, predictor.models_info, highlight=picked,
                                          **options.layers())
                overlay = _with_outlines(overlay, [(d.obj_id, d.R, d.t) for d in dets], K, meshes,
                                         [instance_color(i) for i in range(len(dets))])
            except Deep6DPoseError as e:
                run.error = str(e)
                show_error(e, name)
            except Exception as e:  # a model failure must not take the page down; the log keeps the traceback
                run.error = unexpected_error(e, f"{name}: prediction")
                st.error(run.error)
            else:
                run.image, run.K, run.detections, run.time_s = image, K, dets, dt
                h, w = image.shape[:2]
                c1, c2 = st.columns([3, 2])
                c1.image(overlay, width="stretch", caption=f"{name}: {w}x{h} px" + (
                    "" if picked is None else f"; detection #{picked} highlighted (select its row again to clear)"))
                if options.show_coords and any(d.coords is not None for d in dets):
                    from ..viz.overlay import draw_coords

                    c1.image(draw_coords((image * 0.35).astype(np.uint8), dets, predictor.models_info),
                             caption="Predicted object coordinates (x, y, z of the model = R, G, B)",
                             width="stretch")
                c2.markdown(f"**{len(dets)} detection{'s' if len(dets) != 1 else ''}** in {dt * 1000:.0f} ms "
                            f"(score >= {threshold:.2f})  \nK: {k_note} (fx {K[0, 0]:.1f}, fy {K[1, 1]:.1f}, "
                            f"cx {K[0, 2]:.1f}, cy {K[1, 2]:.1f})")
                if not dets:
                    c2.info("No object found above the score threshold.")
                stem = Path(name).stem
                scene_id = sup.scene_id_from_name(name)
                scene_id = upload_scene_id if scene_id is None else scene_id
                im_id = sup.im_id_from_name(name)
                im_id = i if im_id is None else im_id  # a photo's place in the batch
                c2.download_button("Overlay PNG", sup.encode_png(overlay), f"{stem}_overlay.png", "image/png",
                                   key=f"dl_png_{i}", on_click="ignore")
                c2.download_button("Detections JSON", sup.detections_json(dets, K, name, (h, w), dt),
                                   f"{stem}_detections.json", "application/json", key=f"dl_json_{i}",
                                   on_click="ignore")
                batch.append(sup.BatchImage(name, overlay, dets, K, dt, scene_id, im_id))
                c2.download_button("BOP results CSV", sup.bop_results_csv(dets, scene_id, im_id, dt),
                                   f"{stem}_bop_results.csv", "text/csv", key=f"dl_csv_{i}", on_click="ignore",
                                   help=f"scene_id {scene_id}, im_id {im_id}")
                if dets:  # the whole width, so the pose columns show without scrolling sideways
                    show_table(sup.detection_rows(dets), key=f"table_{i}", column_config=DETECTION_COLUMNS,
                               on_select="rerun", selection_mode="single-row")
        if bar is not None:
            bar.progress((i + 1) / len(files), text=f"{i + 1} / {len(files)} images")
    if len(batch) > 1:
        st.download_button(f"All {len(batch)} images: overlays, detections and one BOP CSV (zip)",
                           sup.results_zip(batch), "deep6dpose_results.zip", "application/zip", key="dl_zip",
                           on_click="ignore", help="MANIFEST.txt in the zip lists every file")
    return runs


@dataclass
class VideoRun:
    """A predicted video: its frames, the detections and times per frame, the K used, the per-frame BOP CSV and
    the annotated WebM of the overlay layers last drawn (``webm``: {layers: bytes})."""

    name: str
    frames: list[np.ndarray]
    fps: float
    K: np.ndarray
    detections: list[list[Detection]]
    times: list[float]
    webm: dict
    csv: str


def predict_video(predictor: Any, name: str, data: bytes, choice: IntrinsicsChoice, threshold: float,
                  options: OverlayOptions, upload_scene_id: int = 0,
                  refine_points: Mapping[int, np.ndarray] | None = None,
                  meshes: Mapping[int, Any] | None = None) -> VideoRun | None:
    """Run the model on every frame of a short video (with a progress bar), then show the annotated video,
    each object's pose over time, and the downloads (the annotated WebM, one BOP CSV with ``im_id`` = frame).
    The result is kept for the session (one video), so moving the frame slider or a toggle does not run the
    network again. Returns it, or None after an error message."""
    import hashlib

    from ..video import read_video, write_webm
    from ..viz.overlay import draw_detections, instance_color

    from ..evaluate import keep_best_per_object

    cache = st.session_state.setdefault("_video_cache", {})
    one_per_object = bool(st.session_state.get("one_per_object"))
    camera = None if choice.camera_file is None else hashlib.sha256(choice.camera_file[1]).hexdigest()
    key = (hashlib.sha256(data).hexdigest(), float(threshold), id(predictor), refine_points is not None,
           choice.mode, choice.values, camera, upload_scene_id, one_per_object)
    run = cache.get(key)
    try:
        if run is None:
            sup.check_upload_size(data, name, "video")
            frames, fps = read_video(data, name)
            K, _ = choice.resolve(predictor, frames[0].shape[:2])
            bar = st.progress(0.0, text=f"0 / {len(frames)} frames")
            t0 = time.perf_counter()
            dets_all, times = [], []
            for k, frame in enumerate(frames):
                dets, dt = predict_once(predictor, frame, K, threshold, refine_points)
                dets_all.append(keep_best_per_object(list(dets)) if one_per_object else list(dets))
                times.append(dt)
                text = sup.eta_text(k + 1, len(frames), time.perf_counter() - t0).replace("images", "frames")
                bar.progress((k + 1) / len(frames), text=text)
            csv = sup.bop_results_csv_many([(d, upload_scene_id, k, t) for k, (d, t) in enumerate(zip(dets_all,
                                                                                                       times))])
            run = VideoRun(name, frames, fps, K, dets_all, times, {}, csv)
            cache.clear()  # one video per session: its frames take ~1 MB each
            cache[key] = run
        layers = (repr(options), meshes is not None)
        if layers not in run.webm:  # the annotated video of these overlay layers (no network call)
            annotated = []
            for frame, dets in zip(run.frames, run.detections):
                over = draw_detections(frame, dets, run.K, predictor.models_info, **options.layers())
                annotated.append(_with_outlines(over, [(d.obj_id, d.R, d.t) for d in dets], run.K, meshes,
                                                [instance_color(i) for i in range(len(dets))]))
            run.webm.clear()
            run.webm[layers] = write_webm(annotated, run.fps)
        webm = run.webm[layers]
    except Deep6DPoseError as e:
        show_error(e, name)
        return None
    except Exception as e:  # a model failure must not take the page down; the log keeps the traceback
        st.error(unexpected_error(e, f"{name}: prediction"))
        return None
    n = len(run.frames)
    st.markdown(f"**{name}**: {n} frames"
                + (f" at {run.fps:.1f} fps" if run.fps else "")
                + f", {sum(len(d) for d in run.detections)} detections, {1000 * float(np.median(run.times)):.0f} ms "
                  f"per frame (median)")
    c1, c2 = st.columns([3, 2])
    c1.video(webm, format="video/webm")
    tracks = sup.pose_tracks(run.detections, predictor.names)
    if tracks:
        import pandas as pd

        df = pd.DataFrame(tracks).pivot_table(index="frame", columns="object", values="t_z (mm)")
        c2.markdown("**Depth t_z (mm) of each object over the frames**")
        c2.line_chart(df)
    stem = Path(name).stem
    c2.download_button("Annotated video (WebM)", webm, f"{stem}_annotated.webm", "video/webm",
                       key="dl_video", on_click="ignore")
    c2.download_button("BOP results CSV (im_id = frame)", run.csv, f"{stem}_bop_results.csv", "text/csv",
                       key="dl_video_csv", on_click="ignore")
    if tracks:
        with st.expander("Poses per frame"):
            show_table(tracks, key="video_tracks")
    return run


# ------------------------------------------------------------------------------------------------------------
# Ground truth
# ------------------------------------------------------------------------------------------------------------


@dataclass
class GTCase:
    """One image with its ground truth, from whichever source the user picked.

    Attributes:
        models_info, names: the ground truth's objects (its dataset's; the checkpoint's for uploaded files).
        models_dir: meshes of those objects, or None (3D boxes).
        points_source: what the ADD(-S) model points are read from (:func:`deep6dpose.app.support.evaluation_points`:
            a dataset or a models folder), or None (3D-box corners).
    """

    title: str
    image: np.ndarray
    K: np.ndarray
    gts: list[GTInstance]
    models_info: dict
    names: dict[int, str]
    models_dir: Path | None = None
    points_source: Any = None
    scene_id: int = 0
    im_id: int = 0


@st.cache_resource(show_spinner="Reading the BOP dataset ...", max_entries=4, ttl=3600)
def load_dataset(path: str, split: str | None, models: str | None, stamp: float, objects_key: str = "",
                 _models_info: dict | None = None) -> Any:
    """A :class:`deep6dpose.data.bop.BOPDataset` (read-only), cached per folder, modification time and the
    objects it was given (``models``: a models folder; else ``_models_info``, named by ``objects_key``)."""
    from ..data.bop import BOPDataset

    return BOPDataset(path, split=split or None, models=models or _models_info or None)


def open_dataset(path: str, predictor: Any, objects: sup.ObjectModels, split: str | None = None) -> Any:
    """Open a BOP folder. Without a models folder of its own it is read with the checkpoint's objects: their
    meshes folder when known (:func:`sidebar_object_models`), else the checkpoint's ``models_info``."""
    p = Path(path).expanduser()
    if not p.is_dir():
        raise InputError(f"{p}: folder not found (expected a BOP dataset root or split folder)")
    has_models = (p / "models" / "models_info.json").is_file() or (p.parent / "models" / "models_info.json").is_file()
    models, info, key = None, None, ""
    if not has_models:
        if objects.folder is not None:
            models = str(objects.folder)
        else:
            info = {int(k): dict(v) for k, v in predictor.models_info.items()}
            key = str(st.session_state.get("_ckpt_active"))
    return load_dataset(str(p.resolve()), split, models, p.stat().st_mtime, key, info)


def _names(predictor: Any, ds: Any) -> dict[int, str]:
    """The dataset's object names, where they are placeholders (``obj_000001``) the checkpoint's."""
    names = {int(o): str(n) for o, n in predictor.names.items()}
    names.update({int(o): str(n) for o, n in ds.names.items() if not str(n).startswith("obj_") or int(o) not in names})
    return names


@st.cache_data(max_entries=512, show_spinner=False)
def _thumbnail(folder: str, stamp: float, i: int, _ds: Any) -> np.ndarray:
    """Image ``i`` of the dataset at ``folder`` (modification time ``stamp``), scaled to 160 px."""
    return sup.thumbnail(_ds.rgb(i))


def _go_to(key: str, scene_id: int, im_id: int) -> None:
    set_kept(f"{key}_scene", int(scene_id))
    set_kept(f"{key}_im", int(im_id))


def _browse(ds: Any, predictor: Any, key: str, gallery: int = 8) -> GTCase | None:
    """Scene and image pickers, previous / next, and a strip of thumbnails around the current image."""
    if not ds.images:
        st.warning(f"{ds.split_dir}: no images with ground truth")
        return None
    c1, c2, c3, c4 = st.columns([2, 2, 1, 1], vertical_alignment="bottom")
    scene_id = c1.selectbox("Scene", ds.scene_ids, **persistent(f"{key}_scene", ds.scene_ids[0],
                                                                lambda v: v in ds.scene_ids))
    im_ids = [im for s, im in ds.images if s == scene_id]
    im_id = c2.selectbox("Image", im_ids, **persistent(f"{key}_im", im_ids[0], lambda v: v in im_ids))
    i = ds.images.index((scene_id, im_id))
    n = len(ds.images)
    c3.button("Previous", key=f"{key}_prev", disabled=i == 0, on_click=_go_to, args=(key, *ds.images[max(0, i - 1)]),
              width="stretch")
    c4.button("Next", key=f"{key}_next", disabled=i >= n - 1, on_click=_go_to,
              args=(key, *ds.images[min(n - 1, i + 1)]), width="stretch")
    if gallery and n > 1:
        window = sup.gallery_window(n, i, gallery)
        cols = st.columns(len(window))
        stamp = ds.split_dir.stat().st_mtime
        for col, j in zip(cols, window):
            s_j, im_j = ds.images[j]
            col.image(_thumbnail(str(ds.split_dir), stamp, j, ds), width="stretch",
                      caption=f"{'> ' if j == i else ''}{s_j:06d}/{im_j:06d}")
            col.button("Open", key=f"{key}_thumb_{j}", disabled=j == i, on_click=_go_to, args=(key, s_j, im_j),
                       width="stretch")
    return GTCase(title=f"{ds.split_dir.name}/{scene_id:06d}/{im_id:06d}", image=ds.rgb(i), K=ds.K(i), gts=ds.gt(i),
                  models_info={**predictor.models_info, **ds.models_info}, names=_names(predictor, ds),
                  models_dir=ds.models_dir, points_source=ds, scene_id=scene_id, im_id=im_id)


def gt_source_picker(predictor: Any, objects: sup.ObjectModels) -> GTCase | None:
    """Source radio + the widgets of the chosen source; returns the image with its GT, or None (nothing yet /
    an error already shown). ``objects``: the checkpoint's object models (:func:`sidebar_object_models`)."""
    samples = sup.sample_datasets()
    opts = (["Bundled sample"] if samples else []) + ["Upload image + BOP files", "Local BOP folder"]
    src = st.radio("Source", opts, horizontal=True, **persistent("gt_source", opts[0], lambda v: v in opts))
    try:
        if src == "Bundled sample":
            path = samples[0] if len(samples) == 1 else st.selectbox("Sample", samples, format_func=lambda p: p.name)
            return _browse(open_dataset(str(path), predictor, objects), predictor, "sample")
        if src == "Local BOP folder":
            c1, c2 = st.columns([3, 1])
            path = c1.text_input("BOP dataset folder (root or split folder, e.g. $DATA/lmo)",
                                 **persistent("gt_path", ""))
            split = c2.text_input("Split (optional)", **persistent("gt_split", ""))
            if not path.strip():
                st.caption("A folder with 6-digit scene folders holding scene_gt.json, scene_camera.json and rgb/.")
                return None
            return _browse(open_dataset(path.strip(), predictor, objects, split.strip() or None), predictor, "local")
        return _uploaded_case(predictor, objects)
    except Deep6DPoseError as e:
        show_error(e)
        return None


def _uploaded_case(predictor: Any, objects: sup.ObjectModels) -> GTCase | None:
    c1, c2, c3, c4 = st.columns(4)
    up_img = c1.file_uploader("Image", type=["png", "jpg", "jpeg"], key="gt_image")
    up_gt = c2.file_uploader("scene_gt.json", type=["json"], key="gt_scene_gt")
    up_cam = c3.file_uploader("scene_camera.json or camera.json", type=["json"], key="gt_scene_camera")
    up_info = c4.file_uploader("scene_gt_info.json (optional)", type=["json"], key="gt_scene_gt_info",
                               help="the visible boxes and fractions; without it the boxes are the projected 3D "
                                    "boxes and every instance counts as fully visible, as for a dataset folder "
                                    "without the file")
    if up_img is None or up_gt is None or up_cam is None:
        st.caption("Upload the image and its scene's scene_gt.json and scene_camera.json (BOP format), and "
                   "scene_gt_info.json to score it as its dataset folder would be. The image's im_id is read from "
                   "its file name (000003.png -> 3) or set below. Its objects are taken to be the checkpoint's.")
        return None
    image, notes = sup.decode_image(up_img.getvalue(), up_img.name)
    for note in notes:
        st.warning(note)
    im_id = sup.im_id_from_name(up_img.name)
    im_id = int(st.number_input("im_id", min_value=0, value=im_id or 0, step=1, key="gt_im_id"))
    K, _ = sup.parse_camera_file(up_cam.getvalue(), up_cam.name, im_id=im_id, image_size=image.shape[:2])
    gts, im_id = sup.parse_scene_gt_file(up_gt.getvalue(), up_gt.name, predictor.models_info, K, image.shape[:2],
                                         im_id=im_id, info_data=None if up_info is None else up_info.getvalue(),
                                         info_name="scene_gt_info.json" if up_info is None else up_info.name)
    return GTCase(title=f"{up_img.name} (im_id {im_id})", image=image, K=K, gts=gts,
                  models_info=dict(predictor.models_info), names=predictor.names, models_dir=objects.folder,
                  points_source=objects.folder, scene_id=0, im_id=im_id)


def _points_for(case: GTCase, obj_ids: Sequence[int]) -> dict[int, np.ndarray]:
    """Model points (mm) for the ADD metrics, those :mod:`deep6dpose.evaluate` uses (the dataset's
    ``models_eval``, else its models); the 3D-box corners (a coarse stand-in, said so) where there is no model."""
    from ..geometry import box3d_corners

    pts: dict[int, np.ndarray] = {}
    missing = list(obj_ids)
    if case.points_source is not None:
        pts, missing = sup.evaluation_points(case.points_source, obj_ids)
    for o in missing:
        pts[o] = box3d_corners(case.models_info[o])
    if missing:
        st.caption(f"No model of objects {missing}: ADD(-S) uses their 3D-box corners.")
    return pts


def object_mismatch(predictor: Any, case: GTCase) -> list[str]:
    """How the ground truth's objects differ from the checkpoint's (ids, names, diameters), one line each."""
    ids = sorted({g.obj_id for g in case.gts})
    return sup.object_set_problems(predictor.names, predictor.models_info, case.models_info, case.names, obj_ids=ids,
                                   where="the ground truth")


def gt_compare(predictor: Any, case: GTCase, threshold: float,
               refine_points: Mapping[int, np.ndarray] | None = None,
               meshes: Mapping[int, Any] | None = None, gt_meshes: Mapping[int, Any] | None = None,
               ) -> list[Detection] | None:
    """Predict on the case's image, then show prediction | GT-vs-prediction and the per-object metrics table.
    ``refine_points``: see :func:`run_predictor`; ``meshes``, ``gt_meshes``: the model-outline layer's meshes of
    the checkpoint's and of the ground truth's objects (:func:`overlay_meshes`), or None."""
    from ..metrics import evaluate_image
    from ..viz.overlay import draw_detections

    problems = object_mismatch(predictor, case)
    if problems:
        st.warning("The ground truth's objects are not all this checkpoint's, so these cannot be found: "
                   + "; ".join(problems))
    missing_info = sorted({g.obj_id for g in case.gts} - set(case.models_info))
    if missing_info:
        st.error(f"{case.title}: no models_info (diameter) for objects {missing_info}")
        return None
    key = (hashlib.sha256(case.image.tobytes()).hexdigest(), case.K.tobytes(), float(threshold), id(predictor))
    try:
        dets, dt = run_predictor(predictor, case.image, case.K, threshold, key, refine_points)
        points = _points_for(case, sorted({g.obj_id for g in case.gts}))
        res = evaluate_image(dets, case.gts, case.K, case.models_info, points, scene_id=case.scene_id,
                             im_id=case.im_id)
    except Deep6DPoseError as e:
        show_error(e, case.title)
        return None
    both = sup.gt_vs_pred_image(case.image, dets, case.gts, case.K, case.models_info, predictor.models_info,
                                case.names)
    if meshes or gt_meshes:
        from ..viz.overlay import GT_COLOR, PRED_COLOR

        both = _with_outlines(both, [(g.obj_id, g.R, g.t) for g in case.gts], case.K, gt_meshes,
                              [GT_COLOR] * len(case.gts))
        both = _with_outlines(both, [(d.obj_id, d.R, d.t) for d in dets], case.K, meshes, [PRED_COLOR] * len(dets))
    c1, c2 = st.columns(2)
    c1.image(draw_detections(case.image, dets, case.K, predictor.models_info), caption="Prediction", width="stretch")
    c2.image(both, caption="Ground truth (green) vs. prediction (red)", width="stretch")
    n_match = sum(r.matched for r in res.rows)
    n_add = sum(r.add_pass for r in res.rows)
    st.markdown(f"**{case.title}**: {len(dets)} detections in {dt * 1000:.0f} ms; {n_match} / {len(res.rows)} "
                f"ground-truth instances matched, {n_add} pass ADD(-S), {len(res.false_positives)} false positives.")
    rows = sup.metrics_rows(res, case.names, dets)
    present = set(rows[0]) if rows else set()
    show_table(rows, key="gt_metrics", column_config=METRICS_COLUMNS,
               column_order=[c for c in METRICS_ORDER if c in present] + sorted(present - set(METRICS_ORDER)))
    return dets


# ------------------------------------------------------------------------------------------------------------
# Evaluate
# ------------------------------------------------------------------------------------------------------------


@st.cache_resource
def evaluation_store() -> sup.EvaluationStore:
    """The process's last evaluations (a reloaded page finds its last result again)."""
    return sup.EvaluationStore()


def evaluate_panel(predictor: Any, threshold: float, checkpoint_path: Path | None,
                   objects: sup.ObjectModels | None = None) -> None:
    """Dataset folder + options, a Run button with a progress bar, an ETA and a Cancel button, then the
    paper-style table, chart, the worst images (each opens in the Ground-truth page) and downloads. The last
    result of the same inputs is shown again after a rerun or a reload of the page.

    ``objects``: the checkpoint's object models (:func:`sidebar_object_models`), for a folder without models."""
    from ..evaluate import evaluate_dataset

    objects = objects or sup.ObjectModels(None, "boxes", "")
    samples = sup.sample_datasets()
    c1, c2, c3 = st.columns([3, 1, 1])
    path = c1.text_input("BOP dataset folder", **persistent("eval_path", str(samples[0]) if samples else ""))
    split = c2.text_input("Split (optional)", **persistent("eval_split", ""))
    max_images = int(c3.number_input("Max images", min_value=1, step=1, **persistent("eval_max", 20)))
    best = st.checkbox("Keep only the best detection per object (single-instance datasets such as LINEMOD)",
                       **persistent("eval_best", False))
    store = evaluation_store()
    key = store.key(checkpoint_path, path, split, max_images, best, threshold)
    ss = st.session_state
    b1, b2 = st.columns([1, 5])
    run = b1.button("Run evaluation", type="primary", key="eval_run")
    if not run and ss.get("_eval_running") is not None:
        # Any click during a run (the Cancel button, or another widget) stops Streamlit's script at its next
        # call; the run is then over, with the images it had done.
        done, n = ss.pop("_eval_running")
        st.warning(f"Evaluation cancelled after {done} of {n} images; the last complete result is shown below.")
    if run:
        try:
            ds = open_dataset(path.strip(), predictor, objects, split.strip() or None)
            problems = sup.object_set_problems(predictor.names, predictor.models_info, ds.models_info,
                                               _names(predictor, ds), obj_ids=ds.obj_ids, where="the dataset")
            if problems:
                st.warning("The dataset's objects are not all this checkpoint's, so these cannot be found: "
                           + "; ".join(problems))
            n = min(max_images, len(ds.images))
            b2.button("Cancel", key="eval_cancel", help="Stops the evaluation after the image in progress")
            bar = st.progress(0.0, text=sup.eta_text(0, n, 0.0))
            t0 = time.perf_counter()

            def tick(i: int, total: int) -> None:
                ss["_eval_running"] = (i, total)
                bar.progress(i / total, text=sup.eta_text(i, total, time.perf_counter() - t0))

            ss["_eval_running"] = (0, n)
            wrapped = sup.ProgressDataset(ds, tick, total=n)
            report, dt = timed(evaluate_dataset, predictor, wrapped, score_threshold=threshold, max_images=n,
                               best_per_object=best, progress=False)
            ss.pop("_eval_running", None)
            bar.progress(1.0, text=f"{n} / {n} images in {dt:.1f} s")
            result = (report, str(path), n, dt, str(split).strip() or None)
            ss["eval_report"] = result
            store.put(key, result)
        except Deep6DPoseError as e:
            ss.pop("_eval_running", None)
            show_error(e)
    result = ss.get("eval_report")
    stored = store.get(key)
    if stored is not None and (result is None or result is not stored):
        if result is None:
            st.caption("The last evaluation of these inputs in this app, kept across page reloads:")
        result = stored if result is None else result
    if result is None:
        return
    _evaluation_result(*result)


def _evaluation_result(report: Any, rpath: str, n: int, dt: float, split: str | None) -> None:
    """The report of one evaluation: tables, chart, worst images, downloads."""
    import pandas as pd

    st.subheader(f"{Path(rpath).name}: {n} images, {dt:.1f} s")
    st.markdown(report.to_markdown())
    rows = report.object_rows()
    if rows:  # the bars in the table's order (by obj_id), labelled as its rows are
        df = pd.DataFrame({"ADD(-S) %": [r["add_s"] for r in rows], "5cm5deg %": [r["cm5deg5"] for r in rows],
                           "2D-pose %": [r["pose2d"] for r in rows]},
                          index=pd.Index([f"{r['name']} ({r['obj_id']})" for r in rows], name="object"))
        st.bar_chart(df, stack=False, sort=False)
    worst = sup.image_rows(report)
    if worst:
        st.markdown("**Images, worst first** (missed + false positives, then ADD(-S) passes): pick one to see "
                    "it beside its ground truth")
        show_table(worst[:200], key="eval_worst")
        labels = [f"{r['scene_id']:06d}/{r['im_id']:06d}: {r['missed']} missed, {r['false pos.']} false pos., "
                  f"{r['ADD(-S) pass']}/{r['gt']} ADD(-S)" for r in worst]
        c1, c2 = st.columns([3, 1])
        pick = c1.selectbox("Image", range(len(worst)), format_func=lambda i: labels[i], key="eval_worst_pick")
        if c2.button("Open in Ground truth", key="eval_open"):
            r = worst[int(pick or 0)]
            open_in_ground_truth(rpath, split, r["scene_id"], r["im_id"])
    c1, c2, c3 = st.columns(3)
    c1.download_button("Report (Markdown)", report.to_markdown(), "report.md", "text/markdown", on_click="ignore",
                       key="eval_dl_md")
    c2.download_button("Report (JSON)", report.to_json(), "report.json", "application/json", on_click="ignore",
                       key="eval_dl_json")
    c3.download_button("BOP results CSV", sup.report_csv(report), "results.csv", "text/csv", on_click="ignore",
                       key="eval_dl_csv")


def open_in_ground_truth(folder: str, split: str | None, scene_id: int, im_id: int) -> None:
    """Switch to the Ground-truth page showing one image of a BOP folder (its "Local BOP folder" source)."""
    set_kept("gt_source", "Local BOP folder")
    set_kept("gt_path", str(folder))
    set_kept("gt_split", split or "")
    set_kept("local_scene", int(scene_id))
    set_kept("local_im", int(im_id))
    st.switch_page("pages/ground_truth.py")


# ------------------------------------------------------------------------------------------------------------
# Model / About
# ------------------------------------------------------------------------------------------------------------


def model_panel(checkpoint_path: Path | None) -> None:
    """What a checkpoint holds, read from its metadata only (no weights): objects, training summary, loss curves,
    configuration, default camera."""
    import pandas as pd

    from ..checkpoint import read_metadata

    if checkpoint_path is None:
        st.info("Choose or upload a checkpoint in the sidebar.")
        return
    label = checkpoint_label() or Path(checkpoint_path).name
    try:
        meta = read_metadata(checkpoint_path)
    except Deep6DPoseError as e:
        st.error(_named(str(e), Path(checkpoint_path), label))
        return
    st.subheader(label)
    classes = meta.get("classes", [])
    info = meta.get("models_info", {})
    summary = dict(meta.get("summary") or {})
    c1, c2, c3 = st.columns(3)
    c1.metric("Objects", len(classes))
    h, w = meta.get("image_size", [0, 0])
    c2.metric("Training image size", f"{w}x{h}")
    c3.metric("File size", f"{Path(checkpoint_path).stat().st_size / 1e6:.1f} MB")
    st.dataframe([{"obj_id": c["obj_id"], "name": c["name"],
                   "diameter (mm)": round(float(info.get(str(c["obj_id"]), {}).get("diameter", float("nan"))), 1),
                   "symmetric": bool(info.get(str(c["obj_id"]), {}).get("symmetries_discrete")
                                     or info.get(str(c["obj_id"]), {}).get("symmetries_continuous"))}
                  for c in classes], hide_index=True, key="model_classes")
    hist = summary.pop("loss_history", None)
    if isinstance(hist, dict) and hist.get("iteration"):
        it = hist["iteration"]
        curves = {k: v for k, v in hist.items() if k != "iteration" and isinstance(v, list) and len(v) == len(it)}
        if curves:
            st.markdown("**Training losses**")
            st.line_chart(pd.DataFrame(curves, index=pd.Index(it, name="iteration")))
    recipe = summary.pop("recipe", None)
    if isinstance(recipe, dict) and recipe.get("name"):
        st.markdown(f"**Recipe**: made by `deep6dpose-recipe {recipe['name']}` (docs/training.md), "
                    f"{len(recipe.get('commands') or [])} steps")
        with st.expander("The recipe's commands", expanded=False):
            st.code("\n".join(str(c) for c in recipe.get("commands") or []), language="bash")
    rounds = sup.training_rounds(summary)
    if rounds:
        hours = sum(r["hours"] or 0.0 for r in rounds)
        st.markdown(f"**Training history**, oldest first ({hours:.1f} h of recorded training)")
        cells = [{k: "" if v is None else str(v) for k, v in r.items()} for r in rounds]  # a blank, not "None"
        st.dataframe(pd.DataFrame(cells), hide_index=True, key="model_rounds",
                     height=35 * (len(rounds) + 1) + 3)  # every row without scrolling (35 px per row)
    if summary:
        with st.expander("Training summary", expanded=False):
            st.json(summary)
    cfg = meta.get("config", {}) or {}
    pose = {k: cfg[k] for k in ("rotation", "rotation_frame", "centre", "backbone") if k in cfg}
    if pose:
        st.markdown("**Pose branch**: " + ", ".join(f"{k} = `{v}`" for k, v in pose.items()))
    with st.expander("Configuration"):
        st.json(cfg)
    with st.expander("Default camera K (px)"):
        st.write(np.asarray(meta.get("K", np.eye(3))).round(2))


def method_notes() -> None:
    """The method in a few lines, for the About page."""
    st.markdown(
        """
### The method
**Deep-6DPose** (Do, Cai, Pham, Reid, 2018) extends **Mask R-CNN** with a pose branch: for every region of
interest the network predicts the class, a 2D box, an instance mask and the object's **6D pose** in one pass,
from one RGB image, without refinement. In the paper the branch regresses the rotation as a Lie-algebra vector
**r in so(3)** (axis-angle, R = exp(r)) and only the depth **t_z**; with the box centre (u, v) and the intrinsics K,
**t_x = (u - c_x) t_z / f_x** and **t_y = (v - c_y) t_z / f_y**, so the pose follows the camera.
This implementation keeps that "paper" configuration and adds options (6D rotation, allocentric rotation,
a regressed offset of the projected centre, see the configuration above). It trains on synthetic renders of the
bundled objects, reads and writes the **BOP** format (`cam_R_m2c`, `cam_t_m2c` in mm, `cam_K`), and reports the
paper's metrics: detection and segmentation F1, 2D-pose (IoU of the projected boxes > 0.5), 5cm5deg and
ADD(-S) (< 10 % of the object diameter; ADD-S for symmetric objects).
"""
    )
