"""Detections matched to ground-truth instances (greedy by score, per ``obj_id``) and one image evaluated:
an :class:`ImageResult` with one :class:`GTRow` per ground-truth instance and the false positives."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Literal, Mapping, Sequence

import numpy as np

from deep6dpose.errors import InputError
from deep6dpose.structures import Detection, GTInstance
from deep6dpose.metrics.pose_error import (ADD_FRACTION, F1_IOU_THRESHOLDS, POSE2D_IOU_THRESHOLD, PROJ_THRESHOLD_PX, add,
                         add_correct, adi, box_iou, cm_deg_correct, is_symmetric, mask_iou, pose_2d_iou, proj_error,
                         re, te)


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
        estimates: the image's detections as BOP results rows (see :func:`deep6dpose.data.bop_results.save_bop_results`).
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
    ignore_obj_ids: Iterable[int] = (),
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
        ignore_obj_ids: GT instances of these objects are ignored too (BOP targets that do not list them).
        scene_id, im_id: identifiers copied into the rows.
    Returns:
        The :class:`ImageResult`.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    skip = {int(o) for o in ignore_obj_ids}
    ignore = [_gt_ignored(g, min_visib_fract) or int(g.obj_id) in skip for g in gts]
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
