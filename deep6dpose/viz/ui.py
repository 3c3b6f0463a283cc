"""Streamlit widgets shared by the app's pages: checkpoint picker, intrinsics, overlay options, the 3D viewer.

The pages (``pages/*.py``) stay a few lines each by calling these; the logic behind them (decoding, parsing,
tables) lives in :mod:`deep6dpose.app_support` and is tested without Streamlit. Errors a user can cause are
shown with ``st.error`` naming the file and the problem, never as a traceback.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import streamlit as st

from .. import app_support as sup
from ..errors import Deep6DPoseError, InputError
from ..structures import Detection, GTInstance

CHECKPOINTS_ENV = "DEEP6DPOSE_CHECKPOINTS"  # folder of bundled checkpoints (default assets/checkpoints)
VIEWER_ENV = "DEEP6DPOSE_VIEWER"  # "0" switches the 3D viewer off by default
_UPLOADED = "Upload a checkpoint ..."
DEFAULT_CHECKPOINT = "objects.safetensors"  # the bundled objects' model, matching assets/samples


def checkpoints_dir() -> Path:
    """Folder of the bundled checkpoints: ``$DEEP6DPOSE_CHECKPOINTS`` or ``assets/checkpoints``."""
    return Path(os.environ.get(CHECKPOINTS_ENV) or sup.CHECKPOINTS_DIR)


@st.cache_resource(show_spinner="Loading the checkpoint ...", max_entries=4)
def load_predictor(path: str, mtime_ns: int) -> Any:
    """One :class:`deep6dpose.inference.Predictor` per checkpoint file version, shared by all sessions (it is
    thread-safe and read-only)."""
    from ..inference import Predictor

    return Predictor.from_checkpoint(path)


def show_error(e: BaseException, what: str = "") -> None:
    """Show a user-caused error as one clear message (the library's messages already name the file)."""
    msg = str(e) if isinstance(e, Deep6DPoseError) else f"{type(e).__name__}: {e}"
    st.error(f"{what}: {msg}" if what and what not in msg else msg)


def sidebar_checkpoint() -> tuple[Any | None, Path | None]:
    """The sidebar's checkpoint picker (bundled files or an upload). Returns (predictor or None, its path)."""
    bundled = sup.bundled_checkpoints(checkpoints_dir())
    options = [p.name for p in bundled] + [_UPLOADED]
    default = options.index(DEFAULT_CHECKPOINT) if DEFAULT_CHECKPOINT in options else 0
    choice = st.sidebar.selectbox("Checkpoint", options, index=default, key="ckpt_choice",
                                  help="Bundled checkpoints from assets/checkpoints, or your own .safetensors file")
    path: Path | None = None
    if choice == _UPLOADED:
        up = st.sidebar.file_uploader("Checkpoint file (.safetensors)", type=["safetensors"], key="ckpt_upload")
        if up is None:
            return None, None
        path = sup.store_upload(up.getvalue(), up.name)
        label = up.name
    else:
        path = bundled[options.index(choice)]
        label = path.name
    try:
        predictor = load_predictor(str(path), path.stat().st_mtime_ns)
    except Deep6DPoseError as e:
        st.sidebar.error(f"{label}: {e}" if label not in str(e) else str(e))
        return None, path
    except Exception as e:  # noqa: BLE001 - a foreign file can fail deep inside safetensors; one message
        st.sidebar.error(f"{label}: cannot load checkpoint ({type(e).__name__}: {e})")
        return None, path
    st.sidebar.caption(f"{len(predictor.classes)} objects, trained at {predictor.image_size[1]}x"
                       f"{predictor.image_size[0]} px")
    return predictor, path


def sidebar_threshold(predictor: Any) -> float:
    """Sidebar slider for the minimum detection score, starting at the checkpoint's own threshold."""
    return st.sidebar.slider("Score threshold", 0.05, 1.0, float(np.clip(predictor.score_threshold, 0.05, 1.0)),
                             0.05, key="score_threshold")


@dataclass
class OverlayOptions:
    """Which layers :func:`deep6dpose.viz.overlay.draw_detections` draws (its keyword arguments)."""

    show_masks: bool = True
    show_boxes: bool = True
    show_box3d: bool = True
    show_axes: bool = True


def sidebar_overlay_options() -> OverlayOptions:
    """Sidebar checkboxes for the overlay layers."""
    with st.sidebar.expander("Overlay", expanded=False):
        return OverlayOptions(
            show_masks=st.checkbox("Masks", True, key="ov_masks"),
            show_boxes=st.checkbox("2D boxes", True, key="ov_boxes"),
            show_box3d=st.checkbox("3D boxes", True, key="ov_box3d"),
            show_axes=st.checkbox("Object axes (x y z = R G B)", True, key="ov_axes"),
        )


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


def sidebar_intrinsics(predictor: Any, example_size: tuple[int, int] | None) -> IntrinsicsChoice:
    """Sidebar widgets for K. ``example_size`` (h, w): the first image's size, to prefill the edited values."""
    with st.sidebar.expander("Camera intrinsics", expanded=False):
        mode = st.radio("K from", ["checkpoint default", "edit fx fy cx cy", "camera file"], key="k_mode",
                        help="The default is the training camera scaled to each image's size.")
        if mode == "edit fx fy cx cy":
            K0 = sup.default_intrinsics(predictor.default_K, predictor.image_size, example_size or predictor.image_size)
            c1, c2 = st.columns(2)
            fx = c1.number_input("fx (px)", value=float(K0[0, 0]), format="%.2f", key="k_fx")
            fy = c2.number_input("fy (px)", value=float(K0[1, 1]), format="%.2f", key="k_fy")
            cx = c1.number_input("cx (px)", value=float(K0[0, 2]), format="%.2f", key="k_cx")
            cy = c2.number_input("cy (px)", value=float(K0[1, 2]), format="%.2f", key="k_cy")
            return IntrinsicsChoice("edit", values=(fx, fy, cx, cy))
        if mode == "camera file":
            up = st.file_uploader("scene_camera.json or camera.json", type=["json"], key="k_file")
            if up is not None:
                return IntrinsicsChoice("file", camera_file=(up.name, up.getvalue()))
            st.caption("No file yet: using the checkpoint default.")
        return IntrinsicsChoice("default")


# ------------------------------------------------------------------------------------------------------------
# 3D viewer
# ------------------------------------------------------------------------------------------------------------


class _SessionToken:
    """Lives in the session state, so it is collected with the session; its finalizer stops the viewer."""


def viewer_enabled() -> bool:
    """Sidebar toggle for the 3D viewer (default on unless ``$DEEP6DPOSE_VIEWER`` is 0 / false / off)."""
    default = os.environ.get(VIEWER_ENV, "1").strip() not in ("0", "false", "no", "off")
    return st.sidebar.toggle("3D viewer", default, key="viewer_on",
                             help="An interactive viser scene of one image (own port, private to this session)")


def session_viewer() -> Any:
    """This session's :class:`~deep6dpose.viz.viewer3d.ViewerServer` (started on first use)."""
    from streamlit.runtime.scriptrunner import get_script_run_ctx

    from .viewer3d import registry

    ctx = get_script_run_ctx()
    sid = ctx.session_id if ctx is not None else "no-session"
    token = st.session_state.get("_viewer_token")
    if token is None:
        token = st.session_state["_viewer_token"] = _SessionToken()
    return registry().get(sid, owner=token)


def meshes_folder(default: Path | None = None) -> Path | None:
    """The BOP models folder the viewer takes meshes from (sidebar text field, default the bundled objects)."""
    dflt = default if default is not None else (sup.OBJECTS_DIR if sup.OBJECTS_DIR.is_dir() else None)
    with st.sidebar.expander("3D viewer meshes", expanded=False):
        txt = st.text_input("BOP models folder", value=str(dflt or ""), key=f"viewer_models_{dflt}",
                            help="Folder with obj_000001.ply ...; objects without a mesh are shown as 3D boxes")
    if not txt.strip():
        return None
    p = Path(txt.strip()).expanduser()
    if not p.is_dir():
        st.sidebar.warning(f"{p}: not a folder; the viewer shows 3D boxes instead of meshes")
        return None
    return p


def viewer_panel(image: np.ndarray, K: np.ndarray, detections: Sequence[Detection],
                 gts: Sequence[GTInstance] | None, models_info: Any, names: dict[int, str] | None,
                 title: str, models_dir: Path | None, height: int = 520) -> None:
    """Show one image's scene in this session's viewer, with a link and an embedded view."""
    try:
        viewer = session_viewer()
        viewer.show(image, K, detections, gts=gts, meshes=models_dir, models_info=models_info, names=names,
                    title=title)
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


def run_predictor(predictor: Any, image: np.ndarray, K: np.ndarray, threshold: float, key: Any) -> tuple[list[Detection], float]:
    """Predict with a per-session cache, so changing an overlay toggle does not run the network again."""
    cache: dict = st.session_state.setdefault("_prediction_cache", {})
    if key in cache:
        return cache[key]
    dets, dt = timed(predictor, image, K=K, score_threshold=threshold)
    if len(cache) >= 32:
        cache.pop(next(iter(cache)))
    cache[key] = (dets, dt)
    return dets, dt


def predict_files(predictor: Any, files: Sequence[tuple[str, bytes]], choice: IntrinsicsChoice, threshold: float,
                  options: OverlayOptions) -> list[ImageRun]:
    """Decode, predict and show each (name, bytes) file: overlay, detections table, downloads, timing."""
    import hashlib
    import logging

    from .overlay import draw_detections

    bar = st.progress(0.0, text=f"0 / {len(files)} images") if len(files) > 1 else None
    runs = []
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
                dets, dt = run_predictor(predictor, image, K, threshold, key)
                overlay = draw_detections(image, dets, K, predictor.models_info, **options.__dict__)
            except Deep6DPoseError as e:
                run.error = str(e)
                show_error(e, name)
            except Exception as e:  # a model failure must not take the page down; the log keeps the traceback
                logging.getLogger(__name__).exception("prediction failed on %s", name)
                run.error = f"{type(e).__name__}: {e}"
                st.error(f"{name}: prediction failed ({run.error})")
            else:
                run.image, run.K, run.detections, run.time_s = image, K, dets, dt
                h, w = image.shape[:2]
                c1, c2 = st.columns([3, 2])
                c1.image(overlay, caption=f"{name}: {w}x{h} px", width="stretch")
                c2.markdown(f"**{len(dets)} detection{'s' if len(dets) != 1 else ''}** in {dt * 1000:.0f} ms "
                            f"(score >= {threshold:.2f})  \nK: {k_note} (fx {K[0, 0]:.1f}, fy {K[1, 1]:.1f}, "
                            f"cx {K[0, 2]:.1f}, cy {K[1, 2]:.1f})")
                if dets:
                    c2.dataframe(sup.detection_rows(dets), hide_index=True, key=f"table_{i}")
                else:
                    c2.info("No object found above the score threshold.")
                stem = Path(name).stem
                im_id = sup.im_id_from_name(name) or 0
                c2.download_button("Overlay PNG", sup.encode_png(overlay), f"{stem}_overlay.png", "image/png",
                                   key=f"dl_png_{i}", on_click="ignore")
                c2.download_button("Detections JSON", sup.detections_json(dets, K, name, (h, w), dt),
                                   f"{stem}_detections.json", "application/json", key=f"dl_json_{i}",
                                   on_click="ignore")
                c2.download_button("BOP results CSV", sup.bop_results_csv(dets, 0, im_id, dt),
                                   f"{stem}_bop_results.csv", "text/csv", key=f"dl_csv_{i}", on_click="ignore")
        if bar is not None:
            bar.progress((i + 1) / len(files), text=f"{i + 1} / {len(files)} images")
    return runs


# ------------------------------------------------------------------------------------------------------------
# Ground truth
# ------------------------------------------------------------------------------------------------------------


@dataclass
class GTCase:
    """One image with its ground truth, from whichever source the user picked."""

    title: str
    image: np.ndarray
    K: np.ndarray
    gts: list[GTInstance]
    models_info: dict
    names: dict[int, str]
    models_dir: Path | None = None
    model_points: dict[int, np.ndarray] | None = None
    scene_id: int = 0
    im_id: int = 0


@st.cache_resource(show_spinner="Reading the BOP dataset ...", max_entries=4, ttl=3600)
def load_dataset(path: str, split: str | None, models: str | None, _stamp: float) -> Any:
    """A :class:`deep6dpose.data.bop.BOPDataset` (read-only), cached per folder and modification time."""
    from ..data.bop import BOPDataset

    return BOPDataset(path, split=split or None, models=models or None)


def _dataset(path: str, split: str | None = None) -> Any:
    """Open a BOP folder; without a models folder of its own the bundled objects supply ``models_info``."""
    p = Path(path).expanduser()
    if not p.is_dir():
        raise InputError(f"{p}: folder not found (expected a BOP dataset root or split folder)")
    has_models = (p / "models" / "models_info.json").is_file() or (p.parent / "models" / "models_info.json").is_file()
    models = None if has_models or not (sup.OBJECTS_DIR / "models_info.json").is_file() else str(sup.OBJECTS_DIR)
    return load_dataset(str(p.resolve()), split, models, p.stat().st_mtime)


def _browse(ds: Any, predictor: Any, key: str) -> GTCase | None:
    if not ds.images:
        st.warning(f"{ds.split_dir}: no images with ground truth")
        return None
    c1, c2 = st.columns(2)
    scene_id = c1.selectbox("Scene", ds.scene_ids, key=f"{key}_scene")
    im_ids = [im for s, im in ds.images if s == scene_id]
    im_id = c2.selectbox("Image", im_ids, key=f"{key}_im")
    i = ds.images.index((scene_id, im_id))
    names = {**predictor.names, **ds.names}  # GT rows are named as the dataset names them
    return GTCase(title=f"{ds.split_dir.name}/{scene_id:06d}/{im_id:06d}", image=ds.rgb(i), K=ds.K(i), gts=ds.gt(i),
                  models_info={**predictor.models_info, **ds.models_info}, names=names, models_dir=ds.models_dir,
                  model_points=None, scene_id=scene_id, im_id=im_id)


def gt_source_picker(predictor: Any) -> GTCase | None:
    """Source radio + the widgets of the chosen source; returns the image with its GT, or None (nothing yet /
    an error already shown)."""
    samples = sup.sample_datasets()
    opts = (["Bundled sample"] if samples else []) + ["Upload image + BOP files", "Local BOP folder"]
    src = st.radio("Source", opts, horizontal=True, key="gt_source")
    try:
        if src == "Bundled sample":
            path = samples[0] if len(samples) == 1 else st.selectbox("Sample", samples, format_func=lambda p: p.name)
            return _browse(_dataset(str(path)), predictor, "sample")
        if src == "Local BOP folder":
            c1, c2 = st.columns([3, 1])
            path = c1.text_input("BOP dataset folder (root or split folder, e.g. /data/lmo)", key="gt_path")
            split = c2.text_input("Split (optional)", key="gt_split")
            if not path.strip():
                st.caption("A folder with 6-digit scene folders holding scene_gt.json, scene_camera.json and rgb/.")
                return None
            return _browse(_dataset(path.strip(), split.strip() or None), predictor, "local")
        return _uploaded_case(predictor)
    except Deep6DPoseError as e:
        show_error(e)
        return None


def _uploaded_case(predictor: Any) -> GTCase | None:
    c1, c2, c3 = st.columns(3)
    up_img = c1.file_uploader("Image", type=["png", "jpg", "jpeg"], key="gt_image")
    up_gt = c2.file_uploader("scene_gt.json", type=["json"], key="gt_scene_gt")
    up_cam = c3.file_uploader("scene_camera.json or camera.json", type=["json"], key="gt_scene_camera")
    if up_img is None or up_gt is None or up_cam is None:
        st.caption("Upload the image and its scene's scene_gt.json and scene_camera.json (BOP format). The image's "
                   "im_id is read from its file name (000003.png -> 3) or set below.")
        return None
    image, notes = sup.decode_image(up_img.getvalue(), up_img.name)
    for note in notes:
        st.warning(note)
    im_id = sup.im_id_from_name(up_img.name)
    im_id = int(st.number_input("im_id", min_value=0, value=im_id or 0, step=1, key="gt_im_id"))
    K, _ = sup.parse_camera_file(up_cam.getvalue(), up_cam.name, im_id=im_id, image_size=image.shape[:2])
    gts, im_id = sup.parse_scene_gt_file(up_gt.getvalue(), up_gt.name, predictor.models_info, K, image.shape[:2],
                                         im_id=im_id)
    models_dir = sup.OBJECTS_DIR if sup.OBJECTS_DIR.is_dir() else None
    return GTCase(title=f"{up_img.name} (im_id {im_id})", image=image, K=K, gts=gts,
                  models_info=dict(predictor.models_info), names=predictor.names, models_dir=models_dir,
                  scene_id=0, im_id=im_id)


def _points_for(case: GTCase, obj_ids: Sequence[int]) -> dict[int, np.ndarray]:
    """Model points (mm) for the ADD metrics: the case's meshes, else the 3D-box corners (a coarse stand-in)."""
    from ..geometry import box3d_corners
    from .viewer3d import load_meshes

    pts: dict[int, np.ndarray] = dict(case.model_points or {})
    missing = [o for o in obj_ids if o not in pts]
    if missing and case.models_dir is not None:
        pts.update(sup.model_points(load_meshes(case.models_dir, missing), [o for o in missing
                                                                             if (case.models_dir / f"obj_{o:06d}.ply").is_file()]))
    still = [o for o in obj_ids if o not in pts]
    for o in still:
        pts[o] = box3d_corners(case.models_info[o])
    if still:
        st.caption(f"No mesh for objects {still}: ADD(-S) uses their 3D-box corners.")
    return pts


def gt_compare(predictor: Any, case: GTCase, threshold: float) -> list[Detection] | None:
    """Predict on the case's image, then show prediction | GT-vs-prediction and the per-object metrics table."""
    import hashlib

    from ..metrics import evaluate_image
    from .overlay import draw_detections, draw_gt_vs_pred

    unknown = sorted({g.obj_id for g in case.gts} - set(predictor.names))
    if unknown:
        st.warning(f"Ground-truth objects {unknown} are not among the checkpoint's objects: they cannot be found.")
    missing_info = sorted({g.obj_id for g in case.gts} - set(case.models_info))
    if missing_info:
        st.error(f"{case.title}: no models_info (diameter) for objects {missing_info}")
        return None
    key = (hashlib.sha256(case.image.tobytes()).hexdigest(), case.K.tobytes(), float(threshold), id(predictor))
    try:
        dets, dt = run_predictor(predictor, case.image, case.K, threshold, key)
        points = _points_for(case, sorted({g.obj_id for g in case.gts}))
        res = evaluate_image(dets, case.gts, case.K, case.models_info, points, scene_id=case.scene_id,
                             im_id=case.im_id)
    except Deep6DPoseError as e:
        show_error(e, case.title)
        return None
    c1, c2 = st.columns(2)
    c1.image(draw_detections(case.image, dets, case.K, predictor.models_info), caption="Prediction", width="stretch")
    c2.image(draw_gt_vs_pred(case.image, dets, case.gts, case.K, case.models_info, names=case.names),
             caption="Ground truth (green) vs. prediction (red)", width="stretch")
    n_match = sum(r.matched for r in res.rows)
    n_add = sum(r.add_pass for r in res.rows)
    st.markdown(f"**{case.title}**: {len(dets)} detections in {dt * 1000:.0f} ms; {n_match} / {len(res.rows)} "
                f"ground-truth instances matched, {n_add} pass ADD(-S), {len(res.false_positives)} false positives.")
    st.dataframe(sup.metrics_rows(res, case.names), hide_index=True, key="gt_metrics")
    return dets


# ------------------------------------------------------------------------------------------------------------
# Evaluate
# ------------------------------------------------------------------------------------------------------------


def evaluate_panel(predictor: Any, threshold: float, checkpoint_path: Path | None) -> None:
    """Dataset folder + options, a Run button with a progress bar, then the paper-style table, chart, downloads."""
    import pandas as pd

    from ..evaluate import evaluate_dataset

    samples = sup.sample_datasets()
    c1, c2, c3 = st.columns([3, 1, 1])
    path = c1.text_input("BOP dataset folder", value=str(samples[0]) if samples else "", key="eval_path")
    split = c2.text_input("Split (optional)", key="eval_split")
    max_images = int(c3.number_input("Max images", min_value=1, value=20, step=1, key="eval_max"))
    best = st.checkbox("Keep only the best detection per object (single-instance datasets such as LINEMOD)",
                       key="eval_best")
    if st.button("Run evaluation", type="primary", key="eval_run"):
        try:
            ds = _dataset(path.strip(), split.strip() or None)
            n = min(max_images, len(ds.images))
            bar = st.progress(0.0, text=f"0 / {n} images")
            wrapped = sup.ProgressDataset(ds, lambda i, total: bar.progress(i / total, text=f"{i} / {total} images"),
                                          total=n)
            report, dt = timed(evaluate_dataset, predictor, wrapped, score_threshold=threshold, max_images=n,
                               best_per_object=best, progress=False)
            bar.progress(1.0, text=f"{n} / {n} images in {dt:.1f} s")
            st.session_state["eval_report"] = (report, str(path), n, dt)
        except Deep6DPoseError as e:
            show_error(e)
    if "eval_report" not in st.session_state:
        return
    report, rpath, n, dt = st.session_state["eval_report"]
    st.subheader(f"{Path(rpath).name}: {n} images, {dt:.1f} s")
    st.markdown(report.to_markdown())
    rows = report.object_rows()
    if rows:
        df = pd.DataFrame({"ADD(-S) %": [r["add_s"] for r in rows], "5cm5deg %": [r["cm5deg5"] for r in rows],
                           "2D-pose %": [r["pose2d"] for r in rows]}, index=[r["name"] for r in rows])
        st.bar_chart(df, stack=False)
    c1, c2, c3 = st.columns(3)
    c1.download_button("Report (Markdown)", report.to_markdown(), "report.md", "text/markdown", on_click="ignore",
                       key="eval_dl_md")
    c2.download_button("Report (JSON)", report.to_json(), "report.json", "application/json", on_click="ignore",
                       key="eval_dl_json")
    c3.download_button("BOP results CSV", sup.report_csv(report), "results.csv", "text/csv", on_click="ignore",
                       key="eval_dl_csv")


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
    try:
        meta = read_metadata(checkpoint_path)
    except Deep6DPoseError as e:
        show_error(e)
        return
    st.subheader(Path(checkpoint_path).name)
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
