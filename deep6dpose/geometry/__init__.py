"""Pose geometry: the camera, rotations, projection and symmetries, one module each.

* :mod:`~deep6dpose.geometry.camera`: intrinsics and image size checked once (``check_intrinsics``,
  ``check_image_size``, ``Camera``, ``as_camera``), ``scale_intrinsics``;
* :mod:`~deep6dpose.geometry.so3`: so(3) exp/log, 6D rotations, allocentric frames;
* :mod:`~deep6dpose.geometry.projection`: ``project_points``, ``recover_translation``, ``box3d_corners``,
  ``projected_box`` (the one 2D box of a projected model);
* :mod:`~deep6dpose.geometry.symmetry`: symmetric objects' poses and symmetry transformations;
* :mod:`~deep6dpose.geometry.arrays`: numpy arrays in, numpy out for the torch functions.

Every public name is importable from ``deep6dpose.geometry``:

    >>> from deep6dpose.geometry import Camera, projected_box
    >>> cam = Camera([[500, 0, 320], [0, 500, 240], [0, 0, 1]], (480, 640))
    >>> projected_box([[1, 0, 0], [0, 1, 0], [0, 0, 1]], [0, 0, 1000.0], cam.K, [[-50, -50, 0], [50, 50, 0]]).tolist()
    [295.0, 215.0, 345.0, 265.0]

Conventions are BOP's: a model point ``X`` (mm) maps to the camera frame as ``x_cam = R @ X + t`` with ``t`` in
millimetres, and to pixels with the intrinsic matrix ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (OpenCV
convention: the centre of pixel (0, 0) is at coordinate (0, 0); the skew ``s`` is 0 for real cameras).

All functions are batch-first: leading dimensions ``...`` broadcast. They take torch tensors (any device and
float dtype, differentiable) or numpy arrays, lists and Python scalars (computed in float64, returned as numpy);
a scalar beside tensors takes their dtype and device.
"""

from __future__ import annotations

from deep6dpose.geometry.camera import (FOCAL_MAX_PX, FOCAL_MIN_PX, MAX_IMAGE_SIDE, PRINCIPAL_MAX_PX, Camera,
                                        as_camera, check_image_size, check_intrinsics, scale_intrinsics)
from deep6dpose.geometry.projection import (BOX3D_EDGES, box3d_corners, project_points, projected_box,
                                            recover_translation)
from deep6dpose.geometry.so3 import (allocentric_to_egocentric, egocentric_to_allocentric, hat, matrix_to_rot6d,
                                     ray_rotation, rot6d_to_matrix, so3_exp, so3_log)

__all__ = [
    "FOCAL_MAX_PX", "FOCAL_MIN_PX", "MAX_IMAGE_SIDE", "PRINCIPAL_MAX_PX", "Camera", "as_camera", "check_image_size",
    "check_intrinsics", "scale_intrinsics",
    "BOX3D_EDGES", "box3d_corners", "project_points", "projected_box", "recover_translation",
    "allocentric_to_egocentric", "egocentric_to_allocentric", "hat", "matrix_to_rot6d", "ray_rotation",
    "rot6d_to_matrix", "so3_exp", "so3_log",
]
