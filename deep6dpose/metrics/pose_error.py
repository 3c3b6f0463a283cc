"""Pose errors and correctness criteria of 6D pose estimation, one pure numpy function each (bop_toolkit's
``pose_error.py`` vocabulary; BOP units: ``R`` model-to-camera, ``t`` and model points in mm, ``K`` in pixels),
with the thresholds of the paper's metrics."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
from scipy.spatial import cKDTree

from deep6dpose.errors import InputError
from deep6dpose.geometry import project_points, projected_box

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
