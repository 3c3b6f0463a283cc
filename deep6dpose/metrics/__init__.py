"""Evaluation metrics of 6D object pose estimation, per-image matching and per-dataset reports.

The pose errors imitate bop_toolkit's ``pose_error.py``: one pure numpy function per metric, BOP units
(rotations ``R`` model-to-camera, translations ``t`` and model points in millimetres, ``K`` in pixels).
On top of them:

* :func:`match_detections` assigns detections to ground-truth instances (greedy by score, per ``obj_id``);
* :func:`evaluate_image` turns one image's detections and GT into an :class:`ImageResult` (one row per GT);
* :class:`DatasetReport` accumulates image results into the per-object tables of the paper
  (detection / segmentation F1 at IoU 0.5 and 0.9, 2D-pose, 5cm5deg, ADD(-S)) as Markdown and JSON;

Split along bop_toolkit's seams: :mod:`.pose_error` (errors and criteria), :mod:`.matching` (matching and
per-image evaluation), :mod:`.report` (aggregation), :mod:`.formatting` (the extra Markdown tables). Everything
public is importable from ``deep6dpose.metrics``. The BOP results CSV is read and written by
:mod:`deep6dpose.data.bop_results`.

Recall convention (BOP's and the paper's): pose metrics are computed over **all** ground-truth instances that are
evaluated; an instance without a matched detection counts as a failure of every pose metric.
"""

from __future__ import annotations

from deep6dpose.metrics.formatting import misses_markdown, sweep_markdown, visibility_markdown
from deep6dpose.metrics.matching import FPRow, GTRow, ImageResult, Matching, evaluate_image, match_detections
from deep6dpose.metrics.pose_error import (
    ADD_FRACTION,
    CM_THRESHOLD,
    DEG_THRESHOLD,
    F1_IOU_THRESHOLDS,
    POSE2D_IOU_THRESHOLD,
    PROJ_THRESHOLD_PX,
    VISIB_BINS,
    add,
    add_correct,
    add_or_adi,
    adi,
    box_iou,
    cm_deg_correct,
    is_symmetric,
    mask_iou,
    pose_2d_iou,
    proj_error,
    projected_box,
    re,
    te,
    transform_pts,
)
from deep6dpose.metrics.report import DatasetReport, f1_score

__all__ = [
    "add", "adi", "add_or_adi", "re", "te", "proj_error", "projected_box", "pose_2d_iou", "box_iou", "mask_iou",
    "cm_deg_correct", "add_correct", "is_symmetric", "transform_pts", "f1_score",
    "Matching", "match_detections", "GTRow", "FPRow", "ImageResult", "evaluate_image", "DatasetReport",
    "sweep_markdown", "misses_markdown", "visibility_markdown",
    "POSE2D_IOU_THRESHOLD", "PROJ_THRESHOLD_PX", "ADD_FRACTION", "CM_THRESHOLD", "DEG_THRESHOLD",
    "F1_IOU_THRESHOLDS", "VISIB_BINS",
]
