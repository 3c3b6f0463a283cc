"""Evaluation metrics of 6D object pose estimation, per-image matching and per-dataset reports.

The pose errors imitate bop_toolkit's ``pose_error.py``: one pure numpy function per metric, BOP units
(rotations ``R`` model-to-camera, translations ``t`` and model points in millimetres, ``K`` in pixels).
On top of them:

* :func:`match_detections` assigns detections to ground-truth instances (greedy by score, per ``obj_id``);
* :func:`evaluate_image` turns one image's detections and GT into an :class:`ImageResult` (one row per GT);
* :class:`DatasetReport` accumulates image results into the per-object tables of the paper
  (detection / segmentation F1 at IoU 0.5 and 0.9, 2D-pose, 5cm5deg, ADD(-S)) as Markdown and JSON;
* :func:`write_bop_csv` / :func:`read_bop_csv` speak the BOP results format (``scene_id,im_id,obj_id,score,R,t,time``).

Recall convention (BOP's and the paper's): pose metrics are computed over **all** ground-truth instances that are
evaluated; an instance without a matched detection counts as a failure of every pose metric.
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .errors import BOPFormatError, InputError
from .fileio import atomic_write_text, json_value
from .geometry import project_points
from .structures import Detection, GTInstance

# Thresholds of the paper's metrics (Deep-6DPose, Sec. 4.2), in the units of each metric.
POSE2D_IOU_THRESHOLD = 0.5  # IoU of the projected-model boxes, 2D-pose metric
PROJ_THRESHOLD_PX = 5.0  # mean 2D projection error, "2D projection" metric (Brachmann et al. 2016)
ADD_FRACTION = 0.1  # ADD(-S) correct below this fraction of the object diameter
CM_THRESHOLD = 5.0  # 5cm5deg: translation error in cm ...
DEG_THRESHOLD = 5.0  # ... and rotation error in degrees
F1_IOU_THRESHOLDS = (0.5, 0.9)  # detection and segmentation F1 as in the paper's tables
VISIB_BINS = (0.1, 0.3, 0.5, 0.7, 0.9, 1.0)  # edges of the visible-fraction bins of DatasetReport.visibility_rows


# --------------------------------------------------------------------------------------------------------------
# Pose errors (bop_toolkit pose_error.py vocabulary)
# --------------------------------------------------------------------------------------------------------------


def transform_pts(pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Model points to the camera frame: ``R @ X + t``.

    Args:
        pts: (N, 3) model points, mm. R: (3, 3). t: (3,) or (3, 1) mm.
    Returns:
        (N, 3) float64 points in the camera frame, mm.
    """
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    return pts @ np.asarray(R, dtype=np.float64).reshape(3, 3).T + np.asarray(t, dtype=np.float64).reshape(1, 3)


def add(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray) -> float:
    """Average Distance of model points (ADD; Hinterstoisser et al. 2012), mm.

    Mean Euclidean distance between each model point transformed by the estimated pose and the *same* point
    transformed by the ground-truth pose.

    Args:
        R_est, R_gt: (3, 3) rotations, model to camera. t_est, t_gt: (3,) translations, mm. pts: (N, 3) model
            points, mm.
    Returns:
        The error in mm.
    """
    d = transform_pts(pts, R_est, t_est) - transform_pts(pts, R_gt, t_gt)
    return float(np.linalg.norm(d, axis=1).mean())


def adi(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray) -> float:
    """Average Distance of model points for objects with Indistinguishable views (ADI, "ADD-S"), mm.

    Mean distance from each model point under the estimated pose to the *closest* model point under the
    ground-truth pose, so a pose that differs by a symmetry of the shape has (nearly) zero error.

    Args:
        R_est, R_gt: (3, 3). t_est, t_gt: (3,) mm. pts: (N, 3) model points, mm.
    Returns:
        The error in mm.
    """
    pts_est = transform_pts(pts, R_est, t_est)
    pts_gt = transform_pts(pts, R_gt, t_gt)
    nn_dists, _ = cKDTree(pts_gt).query(pts_est, k=1)
    return float(nn_dists.mean())


def add_or_adi(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray, symmetric: bool
) -> float:
    """ADD(-S), mm: :func:`adi` for a symmetric object, :func:`add` otherwise."""
    return (adi if symmetric else add)(R_est, t_est, R_gt, t_gt, pts)


def re(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Rotational error, degrees: the angle of ``R_est @ R_gt^T``, in [0, 180].

    Args:
        R_est, R_gt: (3, 3) rotation matrices.
    """
    R_est = np.asarray(R_est, dtype=np.float64).reshape(3, 3)
    R_gt = np.asarray(R_gt, dtype=np.float64).reshape(3, 3)
    # bop_toolkit takes arccos((trace - 1) / 2), which loses half the digits near 0 (a rotation stored with 8
    # digits reads as ~1e-6 deg from itself). atan2 of sin (from the skew part) and cos is accurate everywhere.
    R_rel = R_est @ R_gt.T
    cos = 0.5 * (np.trace(R_rel) - 1.0)
    sin = 0.5 * np.linalg.norm([R_rel[2, 1] - R_rel[1, 2], R_rel[0, 2] - R_rel[2, 0], R_rel[1, 0] - R_rel[0, 1]])
    return float(np.degrees(np.arctan2(sin, cos)))


def te(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Translational error, mm: Euclidean distance of the two translations (3,) given in mm."""
    d = np.asarray(t_est, dtype=np.float64).reshape(3) - np.asarray(t_gt, dtype=np.float64).reshape(3)
    return float(np.linalg.norm(d))


def proj_error(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, K: np.ndarray, pts: np.ndarray
) -> float:
    """Mean 2D projection error, pixels (the "2D projection" metric; a pose is correct below 5 px).

    Args:
        R_est, R_gt: (3, 3). t_est, t_gt: (3,) mm. K: (3, 3) intrinsics, px. pts: (N, 3) model points, mm.
    Returns:
        Mean distance in pixels between the model points projected with the two poses.
    """
    uv_est, uv_gt = _project(pts, R_est, t_est, K), _project(pts, R_gt, t_gt, K)
    return float(np.linalg.norm(uv_est - uv_gt, axis=1).mean())


def _project(pts: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) mm -> (N, 2) px through :func:`deep6dpose.geometry.project_points` (numpy in, numpy out)."""
    return project_points(
        np.asarray(pts, dtype=np.float64).reshape(-1, 3),
        np.asarray(R, dtype=np.float64).reshape(3, 3),
        np.asarray(t, dtype=np.float64).reshape(3),
        np.asarray(K, dtype=np.float64).reshape(3, 3),
    )


def projected_box(R: np.ndarray, t: np.ndarray, K: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Tight 2D box of the model projected with a pose.

    Args:
        R: (3, 3). t: (3,) mm. K: (3, 3) px. pts: (N, 3) model points, mm.
    Returns:
        (4,) float64 box x1, y1, x2, y2 in pixels (not clipped to any image).
    """
    uv = _project(pts, R, t, K)
    return np.concatenate([uv.min(axis=0), uv.max(axis=0)])


def pose_2d_iou(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, K: np.ndarray, pts: np.ndarray
) -> float:
    """The paper's 2D-pose metric: IoU of the boxes of the model projected with the GT and the estimated pose.

    A pose is correct when the IoU is above 0.5 (:data:`POSE2D_IOU_THRESHOLD`).

    Args:
        R_est, R_gt: (3, 3). t_est, t_gt: (3,) mm. K: (3, 3) px. pts: (N, 3) model points, mm.
    Returns:
        IoU in [0, 1].
    """
    return float(box_iou(projected_box(R_est, t_est, K, pts), projected_box(R_gt, t_gt, K, pts)))


def box_iou(a: np.ndarray, b: np.ndarray) -> float | np.ndarray:
    """Intersection over union of axis-aligned boxes x1, y1, x2, y2 (pixels).

    Args:
        a: (4,) or (N, 4). b: (4,) or (M, 4).
    Returns:
        A float when both are single boxes, else the (N, M) pairwise IoU matrix. Empty unions give 0.
    """
    a_ = np.asarray(a, dtype=np.float64)
    b_ = np.asarray(b, dtype=np.float64)
    single = a_.ndim == 1 and b_.ndim == 1
    a_, b_ = a_.reshape(-1, 4), b_.reshape(-1, 4)
    # Inverted boxes (x2 < x1) have no area rather than a negative one.
    area_a = np.clip(a_[:, 2] - a_[:, 0], 0, None) * np.clip(a_[:, 3] - a_[:, 1], 0, None)
    area_b = np.clip(b_[:, 2] - b_[:, 0], 0, None) * np.clip(b_[:, 3] - b_[:, 1], 0, None)
    lt = np.maximum(a_[:, None, :2], b_[None, :, :2])
    rb = np.minimum(a_[:, None, 2:], b_[None, :, 2:])
    wh = np.clip(rb - lt, 0, None)
    inter = wh[..., 0] * wh[..., 1]
    union = area_a[:, None] + area_b[None, :] - inter
    iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return float(iou[0, 0]) if single else iou


def mask_iou(a: np.ndarray, b: np.ndarray) -> float | np.ndarray:
    """Intersection over union of boolean masks.

    Args:
        a: (H, W) or (N, H, W). b: (H, W) or (M, H, W), same H, W.
    Returns:
        A float for two single masks, else the (N, M) pairwise IoU matrix. Two empty masks give 0.
    """
    a_, b_ = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a_.shape[-2:] != b_.shape[-2:]:
        raise InputError(f"mask_iou: masks must have the same (H, W), got {a_.shape} and {b_.shape}")
    single = a_.ndim == 2 and b_.ndim == 2
    fa = a_.reshape(-1, a_.shape[-2] * a_.shape[-1]).astype(np.float32)
    fb = b_.reshape(-1, b_.shape[-2] * b_.shape[-1]).astype(np.float32)
    inter = fa @ fb.T  # float32 counts are exact up to 2^24 pixels, far beyond any image here
    union = fa.sum(1)[:, None] + fb.sum(1)[None, :] - inter
    iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0).astype(np.float64)
    return float(iou[0, 0]) if single else iou


def cm_deg_correct(re_deg: float, te_mm: float, cm: float = CM_THRESHOLD, deg: float = DEG_THRESHOLD) -> bool:
    """The ``n cm n deg`` criterion (Shotton et al. 2013): ``te < cm * 10`` mm and ``re < deg`` degrees, strictly.

    Args:
        re_deg: rotational error, degrees (:func:`re`). te_mm: translational error, mm (:func:`te`).
    """
    return bool(te_mm < cm * 10.0 and re_deg < deg)


def add_correct(err_mm: float, diameter_mm: float, frac: float = ADD_FRACTION) -> bool:
    """ADD(-S) criterion: the error is below ``frac`` (10 %) of the object diameter, strictly; both in mm."""
    return bool(err_mm < frac * diameter_mm)


def is_symmetric(info: Mapping[str, Any]) -> bool:
    """Whether a BOP ``models_info.json`` entry declares ``symmetries_discrete`` or ``symmetries_continuous``."""
    return bool(info.get("symmetries_discrete")) or bool(info.get("symmetries_continuous"))


# --------------------------------------------------------------------------------------------------------------
# Matching and per-image evaluation
# --------------------------------------------------------------------------------------------------------------


@dataclass
class Matching:
    """Assignment of detections to ground-truth instances at one IoU threshold.

    Attributes:
        gt_to_det: per GT, the index of its detection or None.
        det_to_gt: per detection, the index of its GT or None.
        det_ignored: per detection, True when it overlaps only *ignored* GT instances (neither TP nor FP).
        iou: (D, G) pairwise IoU; 0 between different ``obj_id``.
        det_obj_ids, gt_obj_ids: the ``obj_id`` of each detection and GT. gt_ignored: per GT, ignored or not.
    """

    gt_to_det: list[int | None]
    det_to_gt: list[int | None]
    det_ignored: list[bool]
    iou: np.ndarray
    det_obj_ids: list[int]
    gt_obj_ids: list[int]
    gt_ignored: list[bool]

    def counts(self) -> dict[int, list[int]]:
        """Per ``obj_id``: ``[TP, FP, FN]``. Ignored GTs and detections matched to them count in none."""
        out: dict[int, list[int]] = {}
        for d, obj in enumerate(self.det_obj_ids):
            c = out.setdefault(obj, [0, 0, 0])
            if self.det_to_gt[d] is not None:
                c[0] += 1
            elif not self.det_ignored[d]:
                c[1] += 1
        for g, obj in enumerate(self.gt_obj_ids):
            if not self.gt_ignored[g] and self.gt_to_det[g] is None:
                out.setdefault(obj, [0, 0, 0])[2] += 1
        return out


def match_detections(
    dets: Sequence[Detection],
    gts: Sequence[GTInstance],
    iou_threshold: float = 0.5,
    use: Literal["box", "mask"] = "box",
    ignore: Sequence[bool] | None = None,
) -> Matching:
    """Greedy one-to-one matching of detections to ground truth, per ``obj_id`` (COCO / BOP style).

    Detections are visited by descending score (ties keep their input order). Each one takes, among the GT
    instances of the same ``obj_id`` not matched yet, the one with the highest IoU, provided that IoU is
    ``>= iou_threshold``. Every GT is matched at most once, so a duplicate detection of an already matched
    instance becomes a false positive. A detection whose only candidates are *ignored* GTs (e.g. too occluded)
    is marked ``det_ignored``; ignored GTs are never consumed and never count as misses.

    Args:
        dets: detections (``box`` x1, y1, x2, y2 px; ``mask`` (H, W) bool when ``use="mask"``).
        gts: ground-truth instances (``box``; ``mask_visib`` when ``use="mask"``).
        iou_threshold: minimum IoU of a match.
        use: ``"box"`` (box IoU) or ``"mask"`` (mask IoU, needs masks on every detection and GT).
        ignore: optional per-GT flags of instances excluded from the evaluation.
    Returns:
        The :class:`Matching`.
    Raises:
        InputError: ``use="mask"`` but a detection or GT has no mask, or an unknown ``use``.
    """
    D, G = len(dets), len(gts)
    gt_ignored = [False] * G if ignore is None else [bool(x) for x in ignore]
    if len(gt_ignored) != G:
        raise InputError(f"match_detections: ignore has {len(gt_ignored)} flags for {G} GT instances")
    iou = np.zeros((D, G), dtype=np.float64)
    if D and G:
        if use == "box":
            iou = box_iou(np.stack([d.box for d in dets]), np.stack([g.box for g in gts]))
        elif use == "mask":
            if any(d.mask is None for d in dets) or any(g.mask_visib is None for g in gts):
                raise InputError("match_detections(use='mask') needs Detection.mask and GTInstance.mask_visib")
            iou = mask_iou(np.stack([d.mask for d in dets]), np.stack([g.mask_visib for g in gts]))
        else:
            raise InputError(f"match_detections: use must be 'box' or 'mask', got {use!r}")
        same = np.array([d.obj_id for d in dets])[:, None] == np.array([g.obj_id for g in gts])[None, :]
        iou = np.where(same, iou, 0.0)
    elif use not in ("box", "mask"):
        raise InputError(f"match_detections: use must be 'box' or 'mask', got {use!r}")

    gt_to_det: list[int | None] = [None] * G
    det_to_gt: list[int | None] = [None] * D
    det_ignored = [False] * D
    ignored_arr = np.array(gt_ignored, dtype=bool)
    order = np.argsort(-np.array([float(d.score) for d in dets]), kind="stable") if D else []
    for d in order:
        ok = iou[d] >= iou_threshold
        free = ok & ~ignored_arr & np.array([m is None for m in gt_to_det], dtype=bool)
        if free.any():
            g = int(np.argmax(np.where(free, iou[d], -1.0)))
            gt_to_det[g], det_to_gt[d] = int(d), g
        elif (ok & ignored_arr).any():
            det_ignored[d] = True
    return Matching(gt_to_det, det_to_gt, det_ignored, iou, [d.obj_id for d in dets], [g.obj_id for g in gts], gt_ignored)


@dataclass
class GTRow:
    """Evaluation of one ground-truth instance (one row of an :class:`ImageResult`).

    Pose fields are None (and every ``*_pass`` False) when no detection matched the instance.

    Attributes:
        scene_id, im_id, obj_id, gt_id: BOP identifiers. visib_fract: visible fraction of the instance.
        det_index: index of the matched detection in the image's detection list, or None.
        score: the matched detection's score. box_iou: IoU of its box and the GT's box.
        mask_iou: IoU of its mask and ``mask_visib`` (None when either is missing).
        re: rotational error, degrees. te: translational error, mm, split into te_z = |t_z error| (depth along
            the optical axis) and te_xy = |(t_x, t_y) error|, mm.
        add: ADD, mm. adi: ADD-S, mm (computed for symmetric objects only, else None).
        add_s: the ADD(-S) error used for the criterion, mm; add_s_metric: "adi" or "add".
        add_threshold: 0.1 * diameter, mm. add_pass: add_s < add_threshold.
        pose2d_iou, pose2d_pass: the paper's 2D-pose IoU and whether it is > 0.5.
        cm5deg5_pass: te < 50 mm and re < 5 deg. proj: mean 2D projection error, px; proj_pass: proj < 5 px.
        other_obj_id: for an unmatched instance, the obj_id of the highest-scoring detection of *another* object
            whose box overlaps it at the matching IoU (the object it was mistaken for), else None.
    """

    scene_id: int
    im_id: int
    obj_id: int
    gt_id: int
    visib_fract: float
    add_threshold: float
    add_s_metric: str
    det_index: int | None = None
    score: float | None = None
    box_iou: float | None = None
    mask_iou: float | None = None
    re: float | None = None
    te: float | None = None
    te_z: float | None = None
    te_xy: float | None = None
    add: float | None = None
    adi: float | None = None
    add_s: float | None = None
    add_pass: bool = False
    pose2d_iou: float | None = None
    pose2d_pass: bool = False
    cm5deg5_pass: bool = False
    proj: float | None = None
    proj_pass: bool = False
    other_obj_id: int | None = None

    @property
    def matched(self) -> bool:
        return self.det_index is not None


@dataclass
class FPRow:
    """A detection matched to no ground-truth instance (a false positive at the pose-matching threshold).

    Attributes:
        det_index: index in the image's detection list. best_iou: its highest box IoU with a GT of the same
            ``obj_id`` (0 when there is none).
    """

    scene_id: int
    im_id: int
    obj_id: int
    det_index: int
    score: float
    best_iou: float


@dataclass
class ImageResult:
    """Evaluation of one image.

    Attributes:
        rows: one :class:`GTRow` per evaluated (not ignored) GT instance, matched or not.
        false_positives: detections matched to no GT (and not to an ignored one) by box IoU at the pose-matching
            threshold.
        counts: ``"box@0.5"``, ``"box@0.9"``, ``"mask@0.5"``, ``"mask@0.9"`` -> obj_id -> [TP, FP, FN]; the mask
            entries are None when the image has no GT masks (or a detection has no mask).
        num_ignored: GT instances left out (visible fraction below the threshold or an invalid box).
        time: seconds the predictor took on the image (None when not measured).
        estimates: the image's detections as BOP results rows (see :func:`write_bop_csv`).
    """

    scene_id: int
    im_id: int
    rows: list[GTRow]
    false_positives: list[FPRow]
    counts: dict[str, dict[int, list[int]] | None]
    num_ignored: int = 0
    time: float | None = None
    estimates: list[dict] = field(default_factory=list)


def _info(models_info: Mapping[Any, Mapping[str, Any]], obj_id: int) -> Mapping[str, Any]:
    """models_info entry of ``obj_id``; JSON-loaded dicts have string keys, so accept both."""
    info = models_info.get(obj_id, models_info.get(str(obj_id)))
    if info is None:
        raise InputError(f"models_info has no entry for obj_id {obj_id}")
    if "diameter" not in info:
        raise InputError(f"models_info entry of obj_id {obj_id} lacks 'diameter' (mm)")
    return info


def _points(model_points: Mapping[Any, np.ndarray], obj_id: int) -> np.ndarray:
    pts = model_points.get(obj_id, model_points.get(str(obj_id)))
    if pts is None:
        raise InputError(f"model_points has no entry for obj_id {obj_id}")
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3)


def _gt_ignored(gt: GTInstance, min_visib_fract: float) -> bool:
    box = np.asarray(gt.box, dtype=np.float64).reshape(4)
    # BOP marks instances that are not visible at all with bbox_visib = -1 (-> an empty or inverted box).
    return bool(gt.visib_fract < min_visib_fract or box[2] <= box[0] or box[3] <= box[1])


def evaluate_image(
    detections: Sequence[Detection],
    gts: Sequence[GTInstance],
    K: np.ndarray,
    models_info: Mapping[Any, Mapping[str, Any]],
    model_points: Mapping[Any, np.ndarray],
    symmetric_ids: Iterable[int] | None = None,
    *,
    iou_threshold: float = 0.5,
    min_visib_fract: float = 0.0,
    scene_id: int = 0,
    im_id: int = 0,
) -> ImageResult:
    """Evaluate one image's detections against its ground truth.

    Pose rows come from box matching at ``iou_threshold`` (:func:`match_detections`); detection counts at
    IoU 0.5 and 0.9 from box matching, segmentation counts from mask matching when every detection and every
    evaluated GT has a mask.

    Args:
        detections: the predictor's output. gts: the image's GT instances.
        K: (3, 3) intrinsics, px, for the 2D metrics.
        models_info: obj_id -> BOP ``models_info.json`` entry (``diameter`` mm, optional symmetries).
        model_points: obj_id -> (N, 3) model points, mm (BOP evaluates on the ``models_eval`` vertices).
        symmetric_ids: obj_ids evaluated with ADD-S; default: those whose models_info declares symmetries.
        iou_threshold: box IoU for a detection to count as the estimate of a GT instance.
        min_visib_fract: GT instances less visible than this are ignored (neither misses nor matches).
        scene_id, im_id: identifiers copied into the rows.
    Returns:
        The :class:`ImageResult`.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    ignore = [_gt_ignored(g, min_visib_fract) for g in gts]
    if symmetric_ids is None:
        sym = {g.obj_id for g in gts if is_symmetric(_info(models_info, g.obj_id))}
    else:
        sym = {int(i) for i in symmetric_ids}

    m = match_detections(detections, gts, iou_threshold, "box", ignore)
    # IoU across classes, for naming what a missed GT was taken for (match_detections masks it by class)
    missed = len(detections) > 0 and any(d is None and not ig for d, ig in zip(m.gt_to_det, ignore))
    any_iou = box_iou(np.stack([d.box for d in detections]), np.stack([g.box for g in gts])) if missed else None
    rows: list[GTRow] = []
    for g, gt in enumerate(gts):
        if ignore[g]:
            continue
        info = _info(models_info, gt.obj_id)
        symmetric = gt.obj_id in sym
        row = GTRow(
            scene_id=scene_id, im_id=im_id, obj_id=int(gt.obj_id), gt_id=int(gt.gt_id),
            visib_fract=float(gt.visib_fract), add_threshold=ADD_FRACTION * float(info["diameter"]),
            add_s_metric="adi" if symmetric else "add",
        )
        d = m.gt_to_det[g]
        if d is not None:
            det = detections[d]
            pts = _points(model_points, gt.obj_id)
            R_e, t_e, R_g, t_g = det.R, det.t, gt.R, gt.t
            row.det_index, row.score, row.box_iou = d, float(det.score), float(m.iou[d, g])
            if det.mask is not None and gt.mask_visib is not None:
                row.mask_iou = float(mask_iou(det.mask, gt.mask_visib))
            row.re, row.te = re(R_e, R_g), te(t_e, t_g)
            dt = np.asarray(t_e, dtype=np.float64).reshape(3) - np.asarray(t_g, dtype=np.float64).reshape(3)
            row.te_z, row.te_xy = float(abs(dt[2])), float(np.hypot(dt[0], dt[1]))
            row.add = add(R_e, t_e, R_g, t_g, pts)
            row.adi = adi(R_e, t_e, R_g, t_g, pts) if symmetric else None
            row.add_s = row.adi if symmetric else row.add
            row.add_pass = add_correct(row.add_s, float(info["diameter"]))
            row.pose2d_iou = pose_2d_iou(R_e, t_e, R_g, t_g, K, pts)
            row.pose2d_pass = row.pose2d_iou > POSE2D_IOU_THRESHOLD
            row.cm5deg5_pass = cm_deg_correct(row.re, row.te)
            row.proj = proj_error(R_e, t_e, R_g, t_g, K, pts)
            row.proj_pass = row.proj < PROJ_THRESHOLD_PX
        elif any_iou is not None:
            others = [k for k, det in enumerate(detections) if det.obj_id != gt.obj_id and any_iou[k, g] >= iou_threshold]
            if others:
                row.other_obj_id = int(detections[max(others, key=lambda k: detections[k].score)].obj_id)
        rows.append(row)

    estimates = [
        {"scene_id": scene_id, "im_id": im_id, "obj_id": int(d.obj_id), "score": float(d.score),
         "R": np.asarray(d.R, dtype=np.float64).reshape(3, 3), "t": np.asarray(d.t, dtype=np.float64).reshape(3)}
        for d in detections
    ]
    fps = [
        FPRow(scene_id, im_id, int(det.obj_id), d, float(det.score), float(m.iou[d].max()) if len(gts) else 0.0)
        for d, det in enumerate(detections)
        if m.det_to_gt[d] is None and not m.det_ignored[d]
    ]

    counts: dict[str, dict[int, list[int]] | None] = {}
    # Segmentation is countable only when every GT (ignored ones too: they may absorb detections) has a visible
    # mask and every detection a mask; LM-O has no GT masks, so its segmentation metrics are n/a.
    has_masks = all(g.mask_visib is not None for g in gts) and all(d.mask is not None for d in detections)
    for thr in F1_IOU_THRESHOLDS:
        counts[f"box@{thr}"] = (m if thr == iou_threshold else match_detections(detections, gts, thr, "box", ignore)).counts()
        counts[f"mask@{thr}"] = match_detections(detections, gts, thr, "mask", ignore).counts() if has_masks else None
    return ImageResult(scene_id, im_id, rows, fps, counts, num_ignored=int(sum(ignore)), estimates=estimates)


# --------------------------------------------------------------------------------------------------------------
# Per-dataset aggregation
# --------------------------------------------------------------------------------------------------------------


def f1_score(tp: int, fp: int, fn: int) -> float | None:
    """F1 = 2PR / (P + R) with P = TP / (TP + FP), R = TP / (TP + FN); None when there is nothing to count."""
    if tp + fp + fn == 0:
        return None
    if tp == 0:
        return 0.0
    p, r = tp / (tp + fp), tp / (tp + fn)
    return 2 * p * r / (p + r)


def _num(v: float | None, spec: str = ".1f", scale: float = 1.0) -> str:
    """A table cell: ``scale * v`` formatted with ``spec``, or "n/a" for None."""
    return "n/a" if v is None else format(scale * v, spec)


def sweep_markdown(sweep: Sequence[Mapping[str, Any]], chosen: float | None = None) -> str:
    """Rows of :meth:`DatasetReport.score_sweep` as a Markdown table; the row at ``chosen`` marked ``<-``."""
    lines = ["| score threshold | det F1 | 2D-pose | ADD(-S) | TP | FP | GT |", "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in sweep:
        mark = " **<-**" if chosen is not None and r["score_threshold"] == chosen else ""
        lines.append(f"| {r['score_threshold']:.2f}{mark} | {_num(r['det_f1'], scale=100.0)} | {_num(r['pose2d'])} | "
                     f"{_num(r['add_s'])} | {r['tp']} | {r['fp']} | {r['n_gt']} |")
    return "\n".join(lines) + "\n"


def misses_markdown(rows: Sequence[Mapping[str, Any]], name: Callable[[int], str]) -> str:
    """Rows of :meth:`DatasetReport.miss_rows` as a Markdown table; ``name(obj_id)`` labels the confused objects."""
    lines = ["| object | GT | missed | boxed as another object | mistaken for |", "|---|---:|---:|---:|---|"]
    for r in rows:
        which = ", ".join(f"{name(o)} ({o}) x{c}" for o, c in r["mistaken_for"].items()) or "-"
        lines.append(f"| {r['name']} ({r['obj_id']}) | {r['n_gt']} | {r['n_missed']} | {r['n_other']} | {which} |")
    return "\n".join(lines) + "\n"


def visibility_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """Rows of :meth:`DatasetReport.visibility_rows` as a Markdown table."""
    lines = ["| visible fraction | GT | detected | 2D-pose | ADD(-S) | med re (deg) | med dz (mm) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for k, r in enumerate(rows):
        close = "]" if k == len(rows) - 1 else ")"
        lines.append(f"| [{r['visib_lo']:.1f}, {r['visib_hi']:.1f}{close} | {r['n_gt']} | {_num(r['detected'])} | "
                     f"{_num(r['pose2d'])} | {_num(r['add_s'])} | {_num(r['median_re_deg'], '.2f')} | "
                     f"{_num(r['median_te_z_mm'], '.2f')} |")
    return "\n".join(lines) + "\n"


@dataclass
class DatasetReport:
    """Accumulates :class:`ImageResult` s into the per-object table of the paper plus an "average" row.

    Conventions:
        * Pose metrics (2D-pose, 5cm5deg, ADD(-S), 2D projection) are recalls over all evaluated GT instances:
          an instance without a matched detection counts as a failure (the BOP / paper convention).
        * Median re / te are over the matched instances only (an unmatched one has no estimate).
        * F1 = 2PR / (P + R) from TP / FP / FN summed over images, per object, at box (detection) or mask
          (segmentation) IoU 0.5 and 0.9. Segmentation F1 is n/a unless every image had GT masks.
        * The "average" row is the mean over objects of the per-object values (as the paper's tables);
          its counts are sums and its medians are over all matched instances.

    Attributes:
        names: obj_id -> object name for the table. results: the accumulated image results.
        sweep_thresholds: score thresholds of a :meth:`score_sweep` to add to the outputs (none by default).
    """

    names: dict[int, str] = field(default_factory=dict)
    results: list[ImageResult] = field(default_factory=list)
    sweep_thresholds: tuple[float, ...] = ()

    def add_image(self, result: ImageResult) -> None:
        """Accumulate one image."""
        self.results.append(result)

    # -- aggregation -------------------------------------------------------------------------------------------

    def _name(self, obj_id: int) -> str:
        return self.names.get(obj_id, f"obj_{obj_id:06d}")

    def _seg_available(self) -> bool:
        return bool(self.results) and all(r.counts.get("mask@0.5") is not None for r in self.results)

    def _object_ids(self) -> list[int]:
        ids = {row.obj_id for r in self.results for row in r.rows}
        for r in self.results:
            for c in r.counts.values():
                if c:
                    ids |= set(c)
        return sorted(ids)

    def _rows_by_object(self) -> dict[int, list[GTRow]]:
        """obj_id -> its GT rows over all images, for every object of :meth:`_object_ids` (possibly empty)."""
        out: dict[int, list[GTRow]] = {obj: [] for obj in self._object_ids()}
        for r in self.results:
            for row in r.rows:
                out[row.obj_id].append(row)
        return out

    def _summed_counts(self, key: str) -> dict[int, list[int]]:
        out: dict[int, list[int]] = {}
        for r in self.results:
            for obj, c in (r.counts.get(key) or {}).items():
                acc = out.setdefault(obj, [0, 0, 0])
                for i in range(3):
                    acc[i] += c[i]
        return out

    def object_rows(self) -> list[dict[str, Any]]:
        """One dict per obj_id: identifiers, counts, F1s (fractions in [0, 1]), pose recalls (%), medians."""
        seg = self._seg_available()
        counts = {k: self._summed_counts(k) for k in ("box@0.5", "box@0.9", "mask@0.5", "mask@0.9")}
        out = []
        for obj, rows in self._rows_by_object().items():
            matched = [row for row in rows if row.matched]
            n = len(rows)
            pct = lambda key: (100.0 * sum(getattr(row, key) for row in rows) / n) if n else None
            c50, c90 = counts["box@0.5"].get(obj, [0, 0, 0]), counts["box@0.9"].get(obj, [0, 0, 0])
            out.append({
                "obj_id": obj,
                "name": self._name(obj),
                "n_gt": n,
                "n_matched": len(matched),
                "n_fp": c50[1],
                "metric": "ADD-S" if any(row.add_s_metric == "adi" for row in rows) else "ADD",
                "det_f1_50": f1_score(*c50),
                "det_f1_90": f1_score(*c90),
                "seg_f1_50": f1_score(*counts["mask@0.5"].get(obj, [0, 0, 0])) if seg else None,
                "seg_f1_90": f1_score(*counts["mask@0.9"].get(obj, [0, 0, 0])) if seg else None,
                "pose2d": pct("pose2d_pass"),
                "cm5deg5": pct("cm5deg5_pass"),
                "add_s": pct("add_pass"),
                "proj5px": pct("proj_pass"),
                "median_re_deg": float(np.median([row.re for row in matched])) if matched else None,
                "median_te_mm": float(np.median([row.te for row in matched])) if matched else None,
                "median_te_z_mm": float(np.median([row.te_z for row in matched])) if matched else None,
                "tp_fp_fn": {k: counts[k].get(obj, [0, 0, 0]) if (seg or k.startswith("box")) else None for k in counts},
            })
        return out

    def average_row(self, object_rows: list[dict[str, Any]] | None = None) -> dict[str, Any]:
        """The "average" row: means over objects of the per-object values; summed counts; pooled medians."""
        objs = self.object_rows() if object_rows is None else object_rows
        mean = lambda key: (float(np.mean(v)) if (v := [o[key] for o in objs if o[key] is not None]) else None)
        matched = [row for r in self.results for row in r.rows if row.matched]
        avg: dict[str, Any] = {"obj_id": None, "name": "average"}
        for key in ("n_gt", "n_matched", "n_fp"):
            avg[key] = int(sum(o[key] for o in objs))
        for key in ("det_f1_50", "det_f1_90", "seg_f1_50", "seg_f1_90", "pose2d", "cm5deg5", "add_s", "proj5px"):
            avg[key] = mean(key)
        avg["median_re_deg"] = float(np.median([r.re for r in matched])) if matched else None
        avg["median_te_mm"] = float(np.median([r.te for r in matched])) if matched else None
        avg["median_te_z_mm"] = float(np.median([r.te_z for r in matched])) if matched else None
        return avg

    def score_sweep(self, thresholds: Sequence[float]) -> list[dict[str, Any]]:
        """The "average" row's detection F1 and pose recalls at each of ``thresholds``, from this one run.

        Matching is greedy by descending score (:func:`match_detections`), so dropping the detections scored below
        ``tau`` leaves every other match as it was: a matched instance stays matched iff its detection scores
        ``>= tau``, a false positive stays one iff it does. The sweep is therefore what a run at ``tau`` reports,
        exactly, for every ``tau`` at or above the threshold this run used (bar an image hitting the network's
        per-image detection cap). F1 is at the pose-matching IoU of the run (``iou_threshold``, 0.5 by default).

        Args:
            thresholds: score thresholds in [0, 1].
        Returns:
            one dict per threshold: ``score_threshold``, ``det_f1`` (mean over objects, a fraction), ``pose2d``,
            ``add_s`` (means over objects, %), ``tp`` and ``fp`` (sums), ``n_gt``.
        """
        grouped = self._rows_by_object()
        n_gt = sum(len(v) for v in grouped.values())
        fps = [fp for r in self.results for fp in r.false_positives]
        by_obj = {obj: (orows, [f.score for f in fps if f.obj_id == obj]) for obj, orows in grouped.items()}
        out = []
        for tau in thresholds:
            tau = float(tau)
            f1s, pose2d, add_s, tp_all, fp_all = [], [], [], 0, 0
            for orows, fp_scores in by_obj.values():
                kept = [row for row in orows if row.matched and row.score is not None and row.score >= tau]
                tp, fp = len(kept), sum(1 for score in fp_scores if score >= tau)
                tp_all, fp_all = tp_all + tp, fp_all + fp
                if (f1 := f1_score(tp, fp, len(orows) - tp)) is not None:
                    f1s.append(f1)
                if orows:
                    pose2d.append(100.0 * sum(row.pose2d_pass for row in kept) / len(orows))
                    add_s.append(100.0 * sum(row.add_pass for row in kept) / len(orows))
            mean = lambda v: float(np.mean(v)) if v else None
            out.append({"score_threshold": tau, "det_f1": mean(f1s), "pose2d": mean(pose2d), "add_s": mean(add_s),
                        "tp": tp_all, "fp": fp_all, "n_gt": n_gt})
        return out

    def miss_rows(self) -> list[dict[str, Any]]:
        """Per object: its unmatched GT instances, and how many of them a detection of another object boxed.

        Returns:
            one dict per obj_id with GT rows: ``obj_id``, ``name``, ``n_gt``, ``n_missed`` (no matched detection),
            ``n_other`` (missed, but boxed at the matching IoU by a detection of another object) and
            ``mistaken_for`` (other obj_id -> count, most frequent first).
        """
        out = []
        for obj, rows in self._rows_by_object().items():
            if not rows:
                continue
            missed = [row for row in rows if not row.matched]
            other = Counter(row.other_obj_id for row in missed if row.other_obj_id is not None)
            out.append({"obj_id": obj, "name": self._name(obj), "n_gt": len(rows), "n_missed": len(missed),
                        "n_other": int(sum(other.values())), "mistaken_for": dict(other.most_common())})
        return out

    def visibility_rows(self, edges: Sequence[float] = VISIB_BINS) -> list[dict[str, Any]]:
        """Detection and pose recalls of the GT instances binned by their visible fraction (occlusion).

        Pooled over instances of all objects (a bin holds too few of one object for a mean over objects). Bins are
        ``[lo, hi)``, the last one closed; instances outside ``[edges[0], edges[-1]]`` are not counted.

        Args:
            edges: increasing bin edges in [0, 1].
        Returns:
            one dict per bin: ``visib_lo``, ``visib_hi``, ``n_gt``, ``detected`` (% of the bin's instances with
            a matched detection), ``pose2d``, ``add_s`` (%, None for an empty bin), ``median_re_deg`` and
            ``median_te_z_mm`` (over the matched ones, None when there is none).
        """
        edges = [float(e) for e in edges]
        if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
            raise InputError(f"visibility_rows: edges must increase, got {edges}")
        rows = [row for r in self.results for row in r.rows]
        out = []
        for k, (lo, hi) in enumerate(zip(edges, edges[1:])):
            last = k == len(edges) - 2
            b = [row for row in rows if lo <= row.visib_fract and (row.visib_fract <= hi if last else row.visib_fract < hi)]
            matched = [row for row in b if row.matched]
            pct = lambda key: (100.0 * sum(getattr(row, key) for row in b) / len(b)) if b else None
            med = lambda key: float(np.median([getattr(row, key) for row in matched])) if matched else None
            out.append({"visib_lo": lo, "visib_hi": hi, "n_gt": len(b), "detected": pct("matched"),
                        "pose2d": pct("pose2d_pass"), "add_s": pct("add_pass"),
                        "median_re_deg": med("re"), "median_te_z_mm": med("te_z")})
        return out

    # -- output ------------------------------------------------------------------------------------------------

    _COLUMNS = (
        ("det F1@0.5", "det_f1_50", "f1"), ("det F1@0.9", "det_f1_90", "f1"),
        ("seg F1@0.5", "seg_f1_50", "f1"), ("seg F1@0.9", "seg_f1_90", "f1"),
        ("2D-pose", "pose2d", "pct"), ("5cm5deg", "cm5deg5", "pct"), ("ADD(-S)", "add_s", "pct"),
        ("proj 5px", "proj5px", "pct"), ("med re (deg)", "median_re_deg", "num"), ("med te (mm)", "median_te_mm", "num"),
        ("med dz (mm)", "median_te_z_mm", "num"), ("GT", "n_gt", "int"), ("matched", "n_matched", "int"), ("FP", "n_fp", "int"),
    )

    def to_markdown(self) -> str:
        """A Markdown table laid out like the paper's: one row per object, then "average". Values in %."""
        objs = self.object_rows()
        rows = objs + [self.average_row(objs)]

        cell = {"f1": lambda v: _num(v, scale=100.0),  # the paper prints F1 in percent (99.7)
                "pct": _num, "num": lambda v: _num(v, ".2f"), "int": lambda v: _num(v, ".0f")}

        head = "| object | " + " | ".join(c[0] for c in self._COLUMNS) + " |"
        sep = "|---|" + "---:|" * len(self._COLUMNS)
        lines = [head, sep]
        for r in rows:
            label = r["name"] if r["obj_id"] is None else f"{r['name']} ({r['obj_id']})" + (" *" if r.get("metric") == "ADD-S" else "")
            if r["obj_id"] is None:
                label = f"**{label}**"
            lines.append("| " + label + " | " + " | ".join(cell[kind](r[k]) for _, k, kind in self._COLUMNS) + " |")
        n_img = len(self.results)
        lines.append("")
        lines.append(
            f"{n_img} images. F1 in %, pose metrics in % of all GT instances (unmatched = failure). "
            "`*`: symmetric object, ADD-S (adi) instead of ADD. 2D-pose: IoU of projected-model boxes > 0.5; "
            "5cm5deg: te < 50 mm and re < 5 deg; ADD(-S) < 10% of the diameter; proj 5px: mean 2D projection "
            "error < 5 px. Medians over matched instances; dz: the depth part of te, |t_z error|."
            + ("" if self._seg_available() else " seg F1 n/a: the dataset has no GT visible masks.")
        )
        if any(r.rows for r in self.results):
            lines += ["", "Missed GT instances, and those boxed by a detection of another object (at the matching IoU):", "",
                      misses_markdown(self.miss_rows(), self._name).rstrip("\n")]
            lines += ["", "By visible fraction of the GT instance (pooled over objects; % of the bin's instances):", "",
                      visibility_markdown(self.visibility_rows()).rstrip("\n")]
        if self.sweep_thresholds:
            lines += ["", "By score threshold (average row; detections below the threshold dropped):", "",
                      sweep_markdown(self.score_sweep(self.sweep_thresholds)).rstrip("\n")]
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: per-object rows, the average row, the conventions and every GT / FP row."""
        objs = self.object_rows()
        times = [r.time for r in self.results if r.time is not None]
        return {
            "num_images": len(self.results),
            "num_ignored_gt": int(sum(r.num_ignored for r in self.results)),
            "mean_time_s": float(np.mean(times)) if times else None,
            "segmentation_available": self._seg_available(),
            "thresholds": {
                "pose2d_iou": POSE2D_IOU_THRESHOLD, "proj_px": PROJ_THRESHOLD_PX, "add_fraction": ADD_FRACTION,
                "cm": CM_THRESHOLD, "deg": DEG_THRESHOLD, "f1_iou": list(F1_IOU_THRESHOLDS),
            },
            "conventions": (
                "pose metrics are recalls over all evaluated GT instances (unmatched = failure); F1 values are "
                "fractions; average = mean over objects"
            ),
            "objects": objs,
            "average": self.average_row(objs),
            "gt_rows": [asdict(row) for r in self.results for row in r.rows],
            "false_positives": [asdict(fp) for r in self.results for fp in r.false_positives],
            "by_visibility": self.visibility_rows(),
            "misses": self.miss_rows(),
            **({"score_sweep": self.score_sweep(self.sweep_thresholds)} if self.sweep_thresholds else {}),
        }

    def bop_rows(self) -> list[dict[str, Any]]:
        """Every accumulated estimate as a BOP results row, with ``time`` (s per image, -1 when unknown)."""
        return [
            {**e, "time": -1.0 if r.time is None else float(r.time)} for r in self.results for e in r.estimates
        ]

    def to_json(self) -> str:
        """:meth:`to_dict` as an indented JSON string."""
        return json.dumps(json_value(self.to_dict()), indent=2)


# --------------------------------------------------------------------------------------------------------------
# BOP results CSV and atomic writes
# --------------------------------------------------------------------------------------------------------------

BOP_CSV_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


def write_bop_csv(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]]) -> None:
    """Write pose estimates in the BOP results format (as bop_toolkit's ``inout.save_bop_results``), atomically.

    Args:
        path: the ``.csv`` file.
        rows: dicts with ``scene_id``, ``im_id``, ``obj_id`` (ints), ``score`` (float), ``R`` (3, 3) model to
            camera, ``t`` (3,) mm, and optionally ``time`` (seconds for the whole image; -1 when unknown).
            The CSV stores ``R`` as 9 space-separated values, row-major, and ``t`` as 3.
    """
    buf = io.StringIO()
    buf.write(",".join(BOP_CSV_HEADER) + "\n")
    for r in rows:
        R = np.asarray(r["R"], dtype=np.float64).reshape(9)
        t = np.asarray(r["t"], dtype=np.float64).reshape(3)
        # repr-precision floats so a round trip is exact.
        buf.write(
            f"{int(r['scene_id'])},{int(r['im_id'])},{int(r['obj_id'])},{float(r['score'])!r},"
            f"{' '.join(repr(float(v)) for v in R)},{' '.join(repr(float(v)) for v in t)},"
            f"{float(r.get('time', -1.0))!r}\n"
        )
    atomic_write_text(path, buf.getvalue())


def read_bop_csv(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a BOP results CSV (header ``scene_id,im_id,obj_id,score,R,t,time``).

    Returns:
        One dict per line: ``scene_id``, ``im_id``, ``obj_id`` (int), ``score`` (float), ``R`` (3, 3) float64,
        ``t`` (3,) float64 mm, ``time`` (float seconds, -1 when unknown).
    Raises:
        BOPFormatError: missing file, wrong header, or a malformed line (named with its line number).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise BOPFormatError(f"{path}: cannot read BOP results CSV ({e.strerror})") from None
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None or tuple(h.strip() for h in header) != BOP_CSV_HEADER:
        raise BOPFormatError(f"{path}: header must be {','.join(BOP_CSV_HEADER)}, got {','.join(header or [])!r}")
    out = []
    for lineno, fields in enumerate(reader, start=2):
        if not fields:
            continue
        try:
            if len(fields) != 7:
                raise ValueError(f"expected 7 fields, got {len(fields)}")
            R = np.array([float(v) for v in fields[4].split()], dtype=np.float64)
            t = np.array([float(v) for v in fields[5].split()], dtype=np.float64)
            if R.size != 9 or t.size != 3:
                raise ValueError(f"R needs 9 values and t 3, got {R.size} and {t.size}")
            out.append({
                "scene_id": int(fields[0]), "im_id": int(fields[1]), "obj_id": int(fields[2]),
                "score": float(fields[3]), "R": R.reshape(3, 3), "t": t, "time": float(fields[6]),
            })
        except ValueError as e:
            raise BOPFormatError(f"{path}, line {lineno}: {e}") from None
    return out


__all__ = [
    "add", "adi", "add_or_adi", "re", "te", "proj_error", "projected_box", "pose_2d_iou", "box_iou", "mask_iou",
    "cm_deg_correct", "add_correct", "is_symmetric", "transform_pts", "f1_score",
    "Matching", "match_detections", "GTRow", "FPRow", "ImageResult", "evaluate_image", "DatasetReport",
    "write_bop_csv", "read_bop_csv", "BOP_CSV_HEADER",
]
