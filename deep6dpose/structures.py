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
        pose_source: which part of the network gave ``R`` and ``t``: ``"regress"`` (the pose head) or ``"pnp"``
            (PnP-RANSAC on the predicted object coordinates, :mod:`deep6dpose.inference.pnp`).
        inliers: PnP's RANSAC inliers (0 when PnP did not run; with fewer than the config's ``pnp_min_inliers``
            the pose is the regressed one and ``pose_source`` says so).
        coords: (S, S, 3) float predicted model coordinates (mm) on the S x S grid of cells over ``box``, or None
            without a coordinate head; coords_mask: (S, S) mask probabilities on the same cells, or None.
        hypothesis: which of the region refiner's hypotheses won (:mod:`deep6dpose.inference.verify`: e.g.
            ``"regress"``, ``"pnp"``, ``"regress, depth +8%"``, ``"class"`` for another class of the box), None when
            it did not run; verification: that hypothesis' verification score (higher is better; contour colour
            agreement in [0.5, 0.93] plus half the outline's IoU with the mask), None when it did not run.
        refined: whether the pose was refined (by the region refiner, or against the mask with ``refine="mask"``,
            :mod:`deep6dpose.inference.refine`; False also where the fit
            was not good enough to be accepted); silhouette_cost: the refined fit's silhouette cost in pixels (mean
            spill plus mean shortfall of reach), None when refinement did not run.
    """

    obj_id: int
    name: str
    score: float
    box: np.ndarray
    mask: np.ndarray
    R: np.ndarray
    t: np.ndarray
    pose_source: str = "regress"
    inliers: int = 0
    coords: np.ndarray | None = None
    coords_mask: np.ndarray | None = None
    refined: bool = False
    silhouette_cost: float | None = None
    hypothesis: str | None = None
    verification: float | None = None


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
