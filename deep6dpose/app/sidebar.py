"""The shared sidebar: checkpoint, score threshold, object models, refinement, overlay layers, camera K.

The pages (``pages/*.py``) start with these; their values persist across pages
(:func:`deep6dpose.app.widgets.persistent`). The logic behind them (parsing K and camera files, finding object
models) lives in :mod:`deep6dpose.app.uploads` and :mod:`deep6dpose.app.support`, tested without Streamlit.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import streamlit as st

from deep6dpose.app.text import neutralize

from deep6dpose.app import support as sup
from deep6dpose.app import evaluation, uploads
from deep6dpose.errors import Deep6DPoseError, InputError
from deep6dpose.geometry import Camera
from deep6dpose.app.widgets import kept, named, persistent, set_kept


CHECKPOINTS_ENV = "DEEP6DPOSE_CHECKPOINTS"  # folder of bundled checkpoints (default assets/checkpoints)
_UPLOADED = "Upload a checkpoint ..."
DEFAULT_CHECKPOINT = "objects.safetensors"  # the bundled objects' model, matching assets/samples


def checkpoints_dir() -> Path:
    """Folder of the bundled checkpoints: ``$DEEP6DPOSE_CHECKPOINTS`` or ``assets/checkpoints``."""
    return Path(os.environ.get(CHECKPOINTS_ENV) or sup.CHECKPOINTS_DIR)


# ------------------------------------------------------------------------------------------------------------
# Checkpoint, threshold, object models
# ------------------------------------------------------------------------------------------------------------


@st.cache_resource(show_spinner=False, max_entries=4)  # its spinner is the sidebar's (_load), under the picker
def load_predictor(path: str, mtime_ns: int, pose_source: str | None = None) -> Any:
    """One :class:`deep6dpose.inference.predictor.Predictor` per checkpoint file version and pose source, shared by all
    sessions (it is thread-safe and read-only). ``pose_source`` None: the checkpoint's own."""
    from deep6dpose.inference.predictor import Predictor

    return Predictor.from_checkpoint(path, pose_source=pose_source)


def _load(path: Path, label: str, pose_source: str | None = None) -> Any:
    """:func:`load_predictor` with its spinner in the sidebar, under the checkpoint picker (not over the page's
    uploader)."""
    with st.sidebar, st.spinner(f"Loading the checkpoint {neutralize(label)} ..."):
        return load_predictor(str(path), path.stat().st_mtime_ns, *(() if pose_source is None else (pose_source,)))


def _ckpt_upload_changed() -> None:
    """The checkpoint uploader was cleared or given another file: forget the file uploaded before."""
    if st.session_state.get("ckpt_upload") is None:
        st.session_state.pop("_ckpt_uploaded", None)
        st.session_state.pop("_ckpt_lease", None)  # the stored file goes with it
        st.session_state.pop("_ckpt_refused", None)


def _discard_refused(path: Path, message: str) -> None:
    """A refused upload is deleted at once (a bundled checkpoint is left alone); its message is kept, so the
    other pages say it again while the uploader holds that file."""
    ss = st.session_state
    if ss.get("_ckpt_uploaded") and Path(ss["_ckpt_uploaded"][0]) == Path(path):
        ss.pop("_ckpt_uploaded", None)
        ss.pop("_ckpt_lease", None)
        ss["_ckpt_refused"] = message
        sup.discard_upload(path)


def possessive(name: str) -> str:
    """``"lmo's"``, ``"objects'"`` (a name ending in s takes the apostrophe alone)."""
    return f"{name}'" if name.endswith(("s", "S")) else f"{name}'s"


def pnp_note(predictor: Any) -> None:
    """Under the "Pose from" switch: how many of this session's poses PnP gave (the Predict page records them),
    and when it is under half, that the checkpoint's coordinate head as trained rarely passes PnP's bars."""
    counts = st.session_state.get("_pnp_counts", {}).get(id(predictor), {})
    k, n = sum(c[0] for c in counts.values()), sum(c[1] for c in counts.values())
    if not n:
        return
    text = f"PnP gave {k} of {n} poses in this session; the others are the regressed ones."
    if k < n / 2:
        text += (" This checkpoint's coordinate head, as trained, rarely passes PnP's bars (inliers, inlier ratio): "
                 "the table's PnP column says why for each detection.")
    st.sidebar.caption(text)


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
                st.sidebar.error(neutralize(e))
                ss["_ckpt_active"] = None
                return None, None
            ss["_ckpt_uploaded"] = (str(path), label)
            ss.pop("_ckpt_refused", None)
            lease = ss.get("_ckpt_lease")
            if lease is None or lease.path != path:
                ss["_ckpt_lease"] = sup.UploadLease(path)  # the file goes when the session does
        elif earlier is not None and Path(earlier[0]).is_file():  # uploaded on another page
            path, label = Path(earlier[0]), earlier[1]
            st.sidebar.caption(f"Using {neutralize(label)}, uploaded earlier (drop another file to replace it)")
        elif ss.get("_ckpt_refused"):  # refused (and deleted) on another page
            st.sidebar.error(neutralize(ss["_ckpt_refused"]))
            ss["_ckpt_active"] = None
            return None, None
        else:
            ss["_ckpt_active"] = None
            return None, None
    else:
        path = bundled[options.index(choice)]
        label = path.name
    ss["_ckpt_active"] = (str(path), label)
    try:
        predictor = _load(path, label)
        if getattr(getattr(predictor, "config", None), "coords_head", False):
            sources = {"regress": "regressed (the pose head)", "pnp": "PnP on the predicted coordinates"}
            own = predictor.pose_source
            pick = st.sidebar.radio(
                "Pose from", list(sources), format_func=lambda k: sources[k] + (" (default)" if k == own else ""),
                **persistent("pose_source", own, lambda v: v in sources),
                help="this checkpoint has an object-coordinate head: its poses can come from the regression or "
                     "from PnP-RANSAC on the coordinate maps (which the Predict page then shows)")
            if pick != own:
                predictor = _load(path, label, pick)
            if pick == "pnp":
                pnp_note(predictor)
    except Deep6DPoseError as e:
        message = named(str(e), path, label)
        st.sidebar.error(neutralize(message))  # the file's own name and what it holds: text
        _discard_refused(path, message)
        return None, path
    except Exception as e:  # noqa: BLE001 - a foreign file can fail deep inside safetensors; one message
        message = named(f"cannot load checkpoint ({type(e).__name__}: {e})", path, label)
        st.sidebar.error(neutralize(message))  # the file's own name and what it holds: text
        _discard_refused(path, message)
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
    which ``deep6dpose.training.calibrate`` sets), as the slider shows it."""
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
        st.sidebar.caption(f"{'Set to ' if switched else ''}{neutralize(possessive(name))} calibrated threshold "
                           f"({calibrated:.2f})")
    else:
        st.sidebar.caption(f"Your threshold; {neutralize(possessive(name))} calibrated one is {calibrated:.2f}")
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
        try:
            if typed.strip():
                from deep6dpose.app.roots import confine, confine_models

                confine_models(confine(typed), predictor.names)  # inside the data roots, and the files in it
            found = sup.resolve_object_models(stem, predictor.names, predictor.models_info, typed or None)
        except InputError as e:
            st.error(neutralize(str(e)))
            found = sup.resolve_object_models(stem, predictor.names, predictor.models_info, None)
        for line in found.problems[:8]:  # names from the folder's models_info, its path: text
            st.caption(neutralize(line))
    (st.sidebar.warning if found.problems or (typed.strip() and found.folder is None) else st.sidebar.caption)(
        neutralize(found.note))
    return found


@st.cache_resource(show_spinner=False, max_entries=8)
def _region_models(_predictor: Any, predictor_id: int, folder: str) -> list[int]:
    """Give the (shared) predictor the viewpoint models of a models folder, once per predictor and folder for
    every session (:meth:`deep6dpose.inference.predictor.Predictor.set_models`; read from the cache, built the
    first time). Returns the obj_ids that have one."""
    return _predictor.set_models(folder)


def can_refine(predictor: Any) -> bool:
    """Whether ``predictor`` is a Predictor that can refine on the image (loads models, takes ``refine=``)."""
    return callable(getattr(predictor, "set_models", None))


def sidebar_refine(predictor: Any, objects: sup.ObjectModels) -> str | None:
    """The sidebar switch of the region refiner (``refine=True``: hypotheses refined on the image's colours and
    verified against it, :mod:`deep6dpose.inference.verify`), kept across pages; on by default when the
    checkpoint's object models were found.

    Returns:
        ``"region"`` (the predictor's ``refine`` argument) when it is on and the predictor has the models' viewpoint
        models (loaded here once per folder), else None: off, or no models found (it then says why).
    """
    label = "Refine poses on the image"
    what = ("each detection's pose hypotheses refined on the image's own colours along the model's outline, and "
            "the one the image agrees with best kept (it may change a detection's class); off: the network's "
            "poses. It needs the object models")
    if objects.folder is None or not can_refine(predictor):
        # shown off (the user's choice is kept for a checkpoint whose models are found)
        st.sidebar.checkbox(label, value=False, disabled=True, key="refine_unavailable",
                            help=what + ": none were found for this checkpoint (see Object models)")
        return None
    if not st.sidebar.checkbox(label, **persistent("refine", True), help=what):
        return None
    try:
        with st.sidebar, st.spinner("Preparing the object models' outlines (built once per model, about 20 s "
                                    "each) ..."):
            _region_models(predictor, id(predictor), str(objects.folder))
    except Deep6DPoseError as e:
        st.sidebar.error(neutralize(f"Refinement off: {e}"))
        return None
    return "region"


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
    from deep6dpose.viz.mesh_overlay import renderer_available
    from deep6dpose.viz.viewer3d import load_meshes

    if folder is None:
        st.sidebar.caption("Model outlines need the object models (see Object models).")
        return None
    if not renderer_available():
        st.sidebar.caption("Model outlines need OpenGL (moderngl with Mesa EGL), which is not available here.")
        return None
    return load_meshes(folder, obj_ids) or None


@dataclass
class IntrinsicsChoice:
    """What the sidebar says about K: the checkpoint default, four edited values, or an uploaded camera file."""

    mode: str
    values: tuple[float, float, float, float] | None = None
    camera_file: tuple[str, bytes] | None = None

    def resolve(self, predictor: Any, image_size: tuple[int, int], im_id: int | None = None) -> tuple[np.ndarray, str]:
        """K (3, 3) for an image of (h, w) and a note saying where it came from. Raises InputError / BOPFormatError."""
        if self.mode == "edit" and self.values is not None:
            return uploads.K_from_values(*self.values, image_size=image_size), "edited in the sidebar"
        if self.mode == "file" and self.camera_file is not None:
            name, data = self.camera_file
            return uploads.parse_camera_file(data, name, im_id=im_id, image_size=image_size)
        K = np.array(Camera(predictor.default_K, predictor.image_size).scaled_to(image_size).K)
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
            K0 = Camera(predictor.default_K, predictor.image_size).scaled_to(example_size or predictor.image_size).K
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
                st.caption(f"Using {neutralize(ss['_k_file'][0])}, uploaded earlier (drop another file to replace it).")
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


def sidebar_one_per_object() -> bool:
    """The sidebar switch of the single-instance protocol (LM-O / LINEMOD: at most one detection per object and
    image, the highest-scoring), kept across pages."""
    return st.sidebar.checkbox("One detection per object", **persistent("one_per_object", False),
                               help="keep only each object's highest-scoring detection, the LM-O / LINEMOD "
                                    "protocol (deep6dpose-evaluate --best-per-object)")
