"""The pose from predicted 2D-3D correspondences: PnP-RANSAC on the cells of a detection's mask.

The coordinate head predicts, on an S x S grid of cells over each box, the model coordinates (mm) of the surface
seen in each cell, and the mask head says which cells show the object. Each such cell is one correspondence: its
pixel in the image (the pixel that contains the cell centre, :func:`deep6dpose.data.coords.cell_centres`) and its
predicted 3D point. :func:`solve_pose` runs OpenCV's ``solvePnPRansac`` (EPnP hypotheses) on them, then
``solvePnPRefineLM`` on the inliers. Depth comes out of the geometry (the spread of known 3D points in the image),
and the visible cells of an occluded object still carry correct coordinates, so a cut-off box does not read as a
farther object.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from deep6dpose.data.coords import cell_centres

__all__ = ["PnPResult", "solve_pose", "correspondences"]


@dataclass
class PnPResult:
    """The outcome of :func:`solve_pose`.

    Attributes:
        ok: whether a pose was found with at least the requested inliers (and in front of the camera).
        R: (3, 3) ``cam_R_m2c`` or None; t: (3,) ``cam_t_m2c`` mm or None.
        inliers: RANSAC inliers (0 when no pose); points: correspondences it had.
    """

    ok: bool
    R: np.ndarray | None
    t: np.ndarray | None
    inliers: int
    points: int


def correspondences(coords: np.ndarray, mask_prob: np.ndarray, box: np.ndarray, mask_thresh: float = 0.5
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The 2D-3D pairs of one detection.

    Args:
        coords: (S, S, 3) predicted model coordinates, mm; mask_prob: (S, S) mask probabilities on the same cells;
            box: (4,) x1, y1, x2, y2 in the pixels of the image ``K`` belongs to.
    Returns:
        points_3d (M, 3) float64 mm and points_2d (M, 2) float64 px (OpenCV convention: the centre of the pixel
        that contains the cell's centre, the pixel its target was read from) of the cells with
        ``mask_prob >= mask_thresh``.
    """
    S = coords.shape[0]
    x, y = cell_centres(np.asarray(box, np.float64)[None], S)
    # the head was trained on the pixel that contains each cell centre (deep6dpose.data.coords.sample_on_boxes): that
    # pixel's centre, in OpenCV's convention its integer index, is the 2D point of the cell
    xx, yy = np.meshgrid(np.floor(x[0]), np.floor(y[0]))  # (S, S): column j, row i
    sel = np.asarray(mask_prob) >= mask_thresh
    p3 = np.asarray(coords, np.float64)[sel]
    p2 = np.stack([xx[sel], yy[sel]], axis=1)
    return p3, p2


def solve_pose(coords: np.ndarray, mask_prob: np.ndarray, box: np.ndarray, K: np.ndarray, min_inliers: int = 12,
               reprojection_px: float = 3.0, mask_thresh: float = 0.5, iterations: int = 150,
               min_inlier_ratio: float = 0.0) -> PnPResult:
    """The pose of one detection from its predicted coordinates.

    Args:
        coords, mask_prob, box: see :func:`correspondences`; K: (3, 3) intrinsics of the image the box is in.
        min_inliers: fewer RANSAC inliers (or fewer points) than this is a failure (``ok`` False);
        min_inlier_ratio: so is a smaller fraction of inliers among the points (a head that has not learnt the
            object fits a few points by chance, not most of them).
        reprojection_px: the RANSAC inlier threshold in pixels; iterations: RANSAC hypotheses.
    Returns:
        :class:`PnPResult`; poses behind the camera or non-finite are failures.

    Example (a plane 600 mm in front of the camera, seen in a box; its exact coordinates give back its pose):
        >>> import numpy as np
        >>> from deep6dpose.data.coords import cell_centres
        >>> K = np.array([[572.0, 0, 320], [0, 573, 240], [0, 0, 1]])
        >>> box = np.array([280.0, 200.0, 360.0, 280.0])
        >>> x, y = cell_centres(box[None], 28)
        >>> u, v = np.meshgrid(np.floor(x[0]), np.floor(y[0]))
        >>> z = 600.0 + 0.5 * (u - 320)  # a tilted plane, so the points are not coplanar with the image
        >>> cam = np.stack([(u - 320) / 572 * z, (v - 240) / 573 * z, z], -1)
        >>> r = solve_pose(cam - [0.0, 0.0, 600.0], np.ones((28, 28)), box, K)
        >>> bool(r.ok and np.allclose(r.t, [0, 0, 600], atol=1e-3) and np.allclose(r.R, np.eye(3), atol=1e-6))
        True
    """
    p3, p2 = correspondences(coords, mask_prob, box, mask_thresh)
    n = len(p3)
    if n < max(6, min_inliers) or not np.all(np.isfinite(p3)):
        return PnPResult(False, None, None, 0, n)
    K = np.asarray(K, dtype=np.float64)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(p3, p2, K, None, iterationsCount=int(iterations),
                                                 reprojectionError=float(reprojection_px), confidence=0.999,
                                                 flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:
        return PnPResult(False, None, None, 0, n)
    if not ok or inl is None or len(inl) < max(6, min_inliers, min_inlier_ratio * n):
        return PnPResult(False, None, None, 0 if inl is None else len(inl), n)
    idx = inl[:, 0]
    try:
        rvec, tvec = cv2.solvePnPRefineLM(p3[idx], p2[idx], K, None, rvec, tvec)
    except cv2.error:
        pass
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3).astype(np.float64)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and t[2] > 0):
        return PnPResult(False, None, None, len(idx), n)
    return PnPResult(True, R.astype(np.float64), t, len(idx), n)
