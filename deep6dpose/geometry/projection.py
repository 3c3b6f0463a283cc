"""Projection: model points to pixels through ``K (R X + t)``, translation recovered from a pixel and a depth,
the 3D bounding box of a model and its projected 2D box.

Batch-first (leading dimensions broadcast); torch tensors (differentiable) or numpy arrays.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from deep6dpose.errors import InputError
from deep6dpose.geometry.arrays import _numpy_in_numpy_out


@_numpy_in_numpy_out
def recover_translation(uv: torch.Tensor, t_z: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """The paper's translation recovery from an image point and a depth (Deep-6DPose, Eq. 4, erratum fixed).

    ``t_x = (u0 - c_x) t_z / f_x`` and ``t_y = (v0 - c_y) t_z / f_y``. The paper prints ``c_x`` in the second
    formula; that is a typo: the vertical coordinate uses the vertical principal point ``c_y``.

    Args:
        uv: (..., 2) pixel coordinates (u0, v0) of the projected object origin (the paper uses the box centre).
        t_z: (...) depth of the object origin, mm (a scalar is broadcast to every point).
        K: (..., 3, 3) intrinsics, pixels, in the same image coordinates as ``uv``.
    Returns:
        t: (..., 3) translation in mm.

    Example:
        >>> K = np.array([[500.0, 0, 320.0], [0, 400.0, 100.0], [0, 0, 1]])
        >>> recover_translation(np.array([420.0, 300.0]), 1000.0, K)
        array([ 200.,  500., 1000.])
    """
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    tx = (uv[..., 0] - cx) * t_z / fx
    ty = (uv[..., 1] - cy) * t_z / fy
    return torch.stack(torch.broadcast_tensors(tx, ty, t_z), dim=-1)


@_numpy_in_numpy_out
def project_points(X: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Project model points to pixels: ``K (R X + t)`` divided by depth.

    Args:
        X: (..., N, 3) model points, mm.
        R: (..., 3, 3); t: (..., 3) mm; K: (..., 3, 3) pixels.
    Returns:
        (..., N, 2) pixel coordinates (u, v). Points behind the camera get a depth clamped to 1e-6 mm.
    """
    x_cam = X @ R.transpose(-1, -2) + t[..., None, :]
    uvw = x_cam @ K.transpose(-1, -2)
    return uvw[..., :2] / uvw[..., 2:3].clamp_min(1e-6)


def box3d_corners(info: Mapping[str, float] | np.ndarray | torch.Tensor | list[float]) -> np.ndarray:
    """The 8 corners of an object's 3D bounding box in model coordinates, mm.

    Args:
        info: a BOP ``models_info.json`` entry (``min_x, min_y, min_z, size_x, size_y, size_z``), or extents
            (3,) of a box centred at the origin.
    Returns:
        (8, 3) float64 corners; corner ``i`` has bit 0 -> x max, bit 1 -> y max, bit 2 -> z max.
    """
    if isinstance(info, Mapping):
        try:
            lo = np.array([info["min_x"], info["min_y"], info["min_z"]], dtype=np.float64)
            size = np.array([info["size_x"], info["size_y"], info["size_z"]], dtype=np.float64)
        except KeyError as e:
            raise InputError(f"model info lacks {e.args[0]!r}: expected min_x, min_y, min_z, size_x, size_y, size_z (mm)") from None
    else:
        size = np.asarray(info, dtype=np.float64).reshape(-1)
        if size.shape != (3,):
            raise InputError(f"extents must have 3 values (mm), got shape {np.shape(info)}")
        lo = -size / 2
    idx = np.arange(8)
    bits = np.stack([(idx >> 0) & 1, (idx >> 1) & 1, (idx >> 2) & 1], axis=1)
    return lo + bits * size


# Edges of the box of :func:`box3d_corners`, as pairs of corner indices (corners differing in one bit).
BOX3D_EDGES: tuple[tuple[int, int], ...] = tuple(
    (i, i | (1 << b)) for i in range(8) for b in range(3) if not i & (1 << b)
)


def projected_box(R: np.ndarray, t: np.ndarray, K: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Tight 2D box of model points projected with a pose: the one projected-box function (the metrics'
    2D-pose IoU, the boxes of GT instances without ``scene_gt_info.json``).

    Args:
        R: (3, 3). t: (3,) mm. K: (3, 3) px, the skew term included. pts: (N, 3) model points, mm (the 8
            :func:`box3d_corners` for the box of the 3D bounding box).
    Returns:
        (4,) float64 box x1, y1, x2, y2 in pixels (not clipped to any image).
    """
    uv = project_points(
        np.asarray(pts, dtype=np.float64).reshape(-1, 3),
        np.asarray(R, dtype=np.float64).reshape(3, 3),
        np.asarray(t, dtype=np.float64).reshape(3),
        np.asarray(K, dtype=np.float64).reshape(3, 3),
    )
    return np.concatenate([uv.min(axis=0), uv.max(axis=0)])
