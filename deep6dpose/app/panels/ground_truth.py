"""The Ground-truth page's panels: the ground-truth source (bundled sample, upload, local BOP folder with its
browser) and the side-by-side comparison with per-object metrics."""

from __future__ import annotations

import bisect
import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import streamlit as st

from deep6dpose.app.text import neutralize, os_error_line

from deep6dpose.app import support as sup
from deep6dpose.app import evaluation, tables, uploads
from deep6dpose.errors import Deep6DPoseError, InputError
from deep6dpose.fileio import user_path
from deep6dpose.structures import Detection, GTInstance
from deep6dpose.app.panels.predict import run_predictor
from deep6dpose.app.widgets import METRICS_COLUMNS, METRICS_ORDER, persistent, set_kept, show_error, show_table, with_outlines


@dataclass
class GTCase:
    """One image with its ground truth, from whichever source the user picked.

    Attributes:
        models_info, names: the ground truth's objects (its dataset's; the checkpoint's for uploaded files).
        models_dir: meshes of those objects, or None (3D boxes).
        points_source: what the ADD(-S) model points are read from (:func:`deep6dpose.app.evaluation.evaluation_points`:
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
                 _models_info: dict | None = None, lazy: bool = False) -> Any:
    """A :class:`deep6dpose.data.bop.BOPDataset` (read-only), cached per folder, modification time and the
    objects it was given (``models``: a models folder; else ``_models_info``, named by ``objects_key``), and
    ``lazy`` (the browser's: each scene read when shown, :class:`~deep6dpose.data.bop.BOPDataset`). Every file
    it reads is checked by :func:`deep6dpose.app.roots.confine_file`: a link out of the data roots is refused."""
    from deep6dpose.app.roots import confine_file, confine_models
    from deep6dpose.data.bop import BOPDataset

    ds = BOPDataset(path, split=split or None, models=models or _models_info or None, confine=confine_file,
                    lazy=lazy)
    confine_models(ds.models_dir, ds.obj_ids)  # read by the overlays, the viewer and the metrics, not by ds
    if (ds.root / "models_eval").is_dir():
        confine_models(ds.root / "models_eval", ds.obj_ids)
    return ds


def open_dataset(path: str, predictor: Any, objects: sup.ObjectModels, split: str | None = None,
                 lazy: bool = False) -> Any:
    """Open a BOP folder. Without a models folder of its own it is read with the checkpoint's objects: their
    meshes folder when known (:func:`sidebar_object_models`), else the checkpoint's ``models_info``. ``lazy``: for
    browsing (see :func:`load_dataset`); Evaluate reads and checks the whole dataset up front."""
    from deep6dpose.app.roots import confine

    p = confine(path)  # inside the data roots, symbolic links resolved; else one message for every path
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
    return load_dataset(str(p.resolve()), split, models, p.stat().st_mtime, key, info, lazy)


def object_names(predictor: Any, ds: Any) -> dict[int, str]:
    """The dataset's object names, where they are placeholders (``obj_000001``) the checkpoint's."""
    names = {int(o): str(n) for o, n in predictor.names.items()}
    names.update({int(o): str(n) for o, n in ds.names.items() if not str(n).startswith("obj_") or int(o) not in names})
    return names


@st.cache_data(max_entries=512, show_spinner=False)
def _thumbnail(folder: str, stamp: float, image: tuple[int, int], _ds: Any) -> np.ndarray:
    """Image ``(scene_id, im_id)`` of the dataset at ``folder`` (modification time ``stamp``), scaled to 160 px."""
    return sup.thumbnail(_ds.rgb(image))


def _go_to(key: str, scene_id: int, im_id: int | None) -> None:
    set_kept(f"{key}_scene", int(scene_id))
    set_kept(f"{key}_im", None if im_id is None else int(im_id))  # None: the scene's first image


def _neighbour(ds: Any, scenes: list[int], s: int, im_ids: list[int], k: int, step: int) -> tuple[int, int | None] | None:
    """The image before (``step`` -1) or after (+1) image ``k`` of scene ``scenes[s]``: in the same scene, else
    the last / first image of the adjacent scene (that scene is read), else None (the dataset's end)."""
    if 0 <= k + step < len(im_ids):
        return scenes[s], im_ids[k + step]
    if not 0 <= s + step < len(scenes):
        return None
    other = ds.image_ids(scenes[s + step])
    return scenes[s + step], (other[-1] if step < 0 else other[0]) if other else None


def _browse(ds: Any, predictor: Any, key: str, gallery: int = 8) -> GTCase | None:
    """Scene and image pickers, previous / next, and a strip of thumbnails around the current image. Reads what
    it shows: the chosen scene's files (an adjacent one's at a scene's first or last image) and the images on
    the page, never the whole dataset (``ds`` is opened lazily, :func:`open_dataset`)."""
    scenes = ds.scene_ids
    if not scenes:
        st.warning(neutralize(f"{ds.split_dir}: no images with ground truth"))
        return None
    c1, c2, c3, c4 = st.columns([2, 2, 1, 1], vertical_alignment="bottom")
    scene_id = c1.selectbox("Scene", scenes, **persistent(f"{key}_scene", scenes[0], lambda v: v in scenes))
    im_ids = ds.image_ids(scene_id)
    if not im_ids:
        st.warning(neutralize(f"{ds.split_dir}: no images with ground truth" if len(scenes) == 1 else
                              f"{ds.split_dir}: scene {scene_id:06d} has no images with ground truth"))
        return None
    im_id = c2.selectbox("Image", im_ids, **persistent(f"{key}_im", im_ids[0], lambda v: v in im_ids))
    s, k = scenes.index(scene_id), bisect.bisect_left(im_ids, im_id)
    before, after = _neighbour(ds, scenes, s, im_ids, k, -1), _neighbour(ds, scenes, s, im_ids, k, 1)
    c3.button("Previous", key=f"{key}_prev", disabled=before is None, on_click=_go_to,
              args=(key, *(before or (scene_id, im_id))), width="stretch")
    c4.button("Next", key=f"{key}_next", disabled=after is None, on_click=_go_to,
              args=(key, *(after or (scene_id, im_id))), width="stretch")
    if gallery and len(im_ids) > 1:
        window = sup.gallery_window(len(im_ids), k, gallery)
        cols = st.columns(len(window))
        stamp = ds.split_dir.stat().st_mtime
        for col, j in zip(cols, window):
            col.image(_thumbnail(str(ds.split_dir), stamp, (scene_id, im_ids[j]), ds), width="stretch",
                      caption=f"{'> ' if j == k else ''}{scene_id:06d}/{im_ids[j]:06d}")
            col.button("Open", key=f"{key}_thumb_{j}", disabled=j == k, on_click=_go_to,
                       args=(key, scene_id, im_ids[j]), width="stretch")
    here = (scene_id, im_id)
    return GTCase(title=f"{ds.split_dir.name}/{scene_id:06d}/{im_id:06d}", image=ds.rgb(here), K=ds.K(here),
                  gts=ds.gt(here), models_info={**predictor.models_info, **ds.models_info},
                  names=object_names(predictor, ds), models_dir=ds.models_dir, points_source=ds, scene_id=scene_id,
                  im_id=im_id)


def gt_source_picker(predictor: Any, objects: sup.ObjectModels) -> GTCase | None:
    """Source radio + the widgets of the chosen source; returns the image with its GT, or None (nothing yet /
    an error already shown). ``objects``: the checkpoint's object models (:func:`sidebar_object_models`)."""
    samples = sup.sample_datasets()
    opts = (["Bundled sample"] if samples else []) + ["Upload image + BOP files", "Local BOP folder"]
    src = st.radio("Source", opts, horizontal=True, **persistent("gt_source", opts[0], lambda v: v in opts))
    try:
        if src == "Bundled sample":
            path = samples[0] if len(samples) == 1 else st.selectbox("Sample", samples, format_func=lambda p: p.name)
            return _browse(open_dataset(str(path), predictor, objects, lazy=True), predictor, "sample")
        if src == "Local BOP folder":
            c1, c2 = st.columns([3, 1])
            path = c1.text_input("BOP dataset folder (root or split folder, e.g. $DATA/lmo)",
                                 **persistent("gt_path", ""))
            split = c2.text_input("Split (optional)", **persistent("gt_split", ""))
            if not path.strip():
                st.caption("A folder with 6-digit scene folders holding scene_gt.json, scene_camera.json and rgb/.")
                return None
            return _browse(open_dataset(path.strip(), predictor, objects, split.strip() or None, lazy=True),
                           predictor, "local")
        return _uploaded_case(predictor, objects)
    except Deep6DPoseError as e:
        show_error(e)
        return None
    except OSError as e:  # PermissionError, an unreadable file or folder: one line naming it
        st.error(os_error_line(e, st.session_state.get("gt_path", "")))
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
    image, notes = uploads.decode_image(up_img.getvalue(), up_img.name)
    for note in notes:
        st.warning(neutralize(note))
    im_id = uploads.im_id_from_name(up_img.name)
    im_id = int(st.number_input("im_id", min_value=0, value=im_id or 0, step=1, key="gt_im_id"))
    K, _ = uploads.parse_camera_file(up_cam.getvalue(), up_cam.name, im_id=im_id, image_size=image.shape[:2])
    gts, im_id = uploads.parse_scene_gt_file(up_gt.getvalue(), up_gt.name, predictor.models_info, K, image.shape[:2],
                                         im_id=im_id, info_data=None if up_info is None else up_info.getvalue(),
                                         info_name="scene_gt_info.json" if up_info is None else up_info.name)
    return GTCase(title=f"{up_img.name} (im_id {im_id})", image=image, K=K, gts=gts,
                  models_info=dict(predictor.models_info), names=predictor.names, models_dir=objects.folder,
                  points_source=objects.folder, scene_id=uploads.scene_id_from_name(up_img.name) or 0, im_id=im_id)


def _points_for(case: GTCase, obj_ids: Sequence[int]) -> dict[int, np.ndarray]:
    """Model points (mm) for the ADD metrics, those :mod:`deep6dpose.evaluation.evaluate` uses (the dataset's
    ``models_eval``, else its models); the 3D-box corners (a coarse stand-in, said so) where there is no model."""
    from deep6dpose.geometry import box3d_corners

    pts: dict[int, np.ndarray] = {}
    missing = list(obj_ids)
    if case.points_source is not None:
        pts, missing = evaluation.evaluation_points(case.points_source, obj_ids)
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
               refine: str | None = None,
               meshes: Mapping[int, Any] | None = None, gt_meshes: Mapping[int, Any] | None = None,
               ) -> list[Detection] | None:
    """Predict on the case's image, then show prediction | GT-vs-prediction and the per-object metrics table.
    ``refine``: see :func:`run_predictor`; ``meshes``, ``gt_meshes``: the model-outline layer's meshes of
    the checkpoint's and of the ground truth's objects (:func:`overlay_meshes`), or None."""
    from deep6dpose.metrics import evaluate_image
    from deep6dpose.viz.overlay import draw_detections

    problems = object_mismatch(predictor, case)
    if problems:
        st.warning("The ground truth's objects are not all this checkpoint's, so these cannot be found: "
                   + "; ".join(neutralize(p) for p in problems))  # names from the dataset: text, not Markdown
    missing_info = sorted({g.obj_id for g in case.gts} - set(case.models_info))
    if missing_info:
        st.error(neutralize(f"{case.title}: no models_info (diameter) for objects {missing_info}"))
        return None
    key = (hashlib.sha256(case.image.tobytes()).hexdigest(), case.K.tobytes(), float(threshold), id(predictor))
    try:
        dets, dt = run_predictor(predictor, case.image, case.K, threshold, key, refine)
        points = _points_for(case, sorted({g.obj_id for g in case.gts}))
        res = evaluate_image(dets, case.gts, case.K, case.models_info, points, scene_id=case.scene_id,
                             im_id=case.im_id)
        # The drawing layers inside the same guard: a models folder with a bad mesh is one message too.
        both = tables.gt_vs_pred_image(case.image, dets, case.gts, case.K, case.models_info, predictor.models_info,
                                       case.names)
        if meshes or gt_meshes:
            from deep6dpose.viz.overlay import GT_COLOR, PRED_COLOR

            both = with_outlines(both, [(g.obj_id, g.R, g.t) for g in case.gts], case.K, gt_meshes,
                                 [GT_COLOR] * len(case.gts))
            both = with_outlines(both, [(d.obj_id, d.R, d.t) for d in dets], case.K, meshes,
                                 [PRED_COLOR] * len(dets))
        pred_image = draw_detections(case.image, dets, case.K, predictor.models_info)
    except Deep6DPoseError as e:
        show_error(e, case.title)
        return None
    except OSError as e:
        st.error(os_error_line(e, case.title))
        return None
    c1, c2 = st.columns(2)
    c1.image(pred_image, caption="Prediction", width="stretch")
    c2.image(both, caption="Ground truth (green) vs. prediction (red)", width="stretch")
    n_match = sum(r.matched for r in res.rows)
    n_add = sum(r.add_pass for r in res.rows)
    st.markdown(f"**{neutralize(case.title)}**: {len(dets)} detections in {dt * 1000:.0f} ms; {n_match} / {len(res.rows)} "
                f"ground-truth instances matched, {n_add} pass ADD(-S), {len(res.false_positives)} false positives.")
    rows = tables.metrics_rows(res, case.names, dets)
    present = set(rows[0]) if rows else set()
    show_table(rows, key="gt_metrics", column_config=METRICS_COLUMNS,
               column_order=[c for c in METRICS_ORDER if c in present] + sorted(present - set(METRICS_ORDER)))
    return dets
