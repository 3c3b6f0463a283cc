"""Plain data records shared by inference, evaluation, visualisation and the app.

Units: pixels for boxes (x1, y1, x2, y2; original image coordinates), millimetres for ``t``; ``R`` maps model to
camera coordinates (BOP's ``cam_R_m2c``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Detection:
    """One detected object instance with its 6D pose.

    Attributes:
        obj_id: BOP object id.
        name: human-readable object name.
        score: classification score in [0, 1].
        box: (4,) float, x1, y1, x2, y2 in pixels.
        mask: (H, W) bool instance mask in the input image's resolution.
        R: (3, 3) float rotation, model to camera.
        t: (3,) float translation, mm.
    """

    obj_id: int
    name: str
    score: float
    box: np.ndarray
    mask: np.ndarray
    R: np.ndarray
    t: np.ndarray


@dataclass
class GTInstance:
    """One ground-truth object instance of an image (from BOP ``scene_gt.json`` and ``scene_gt_info.json``).

    Attributes:
        obj_id: BOP object id.
        R: (3, 3) ``cam_R_m2c``; t: (3,) ``cam_t_m2c`` in mm.
        box: (4,) x1, y1, x2, y2 in pixels of the visible part (``bbox_visib`` converted from x, y, w, h),
            or of the projected model when no visibility information exists.
        mask_visib: (H, W) bool visible mask, or None when the dataset has none.
        visib_fract: visible fraction of the silhouette in [0, 1] (1.0 when unknown).
        gt_id: index of the instance in the image's ``scene_gt.json`` list.
    """

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    box: np.ndarray
    mask_visib: np.ndarray | None = None
    visib_fract: float = 1.0
    gt_id: int = 0
    extra: dict = field(default_factory=dict)
