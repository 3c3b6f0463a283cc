"""Pose geometry: so(3) exp/log, 6D rotations, allocentric frames, translation recovery, projection.

Conventions are BOP's: a model point ``X`` (mm) maps to the camera frame as ``x_cam = R @ X + t`` with ``t`` in
millimetres, and to pixels with the intrinsic matrix ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (OpenCV
convention: the centre of pixel (0, 0) is at coordinate (0, 0)).

All functions are batch-first: leading dimensions ``...`` broadcast. They take torch tensors (any device and
float dtype, differentiable) or numpy arrays, lists and Python scalars (computed in float64, returned as numpy);
a scalar beside tensors takes their dtype and device.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, Mapping, TypeVar

import numpy as np
import torch

from deep6dpose.errors import InputError

F = TypeVar("F", bound=Callable[..., Any])

_EPS_SMALL_ANGLE2 = 1e-6  # theta^2 below which the Taylor branch of exp/log is used (theta < 1e-3 rad)
_NEAR_PI = 1e-2  # pi - theta below which the log map reads the axis from the symmetric part of R


def _is_number(a: Any) -> bool:
    """A Python or numpy real scalar (bools are flags, not numbers)."""
    return isinstance(a, (int, float, np.integer, np.floating)) and not isinstance(a, (bool, np.bool_))


def _numpy_in_numpy_out(fn: F) -> F:
    """Let a torch function take numpy arrays, lists and Python scalars as well as tensors.

    Without a tensor among the arguments, every array-like argument (numpy array, list, tuple, scalar) becomes a
    float64 tensor and the result comes back as numpy. With one, the scalars and array-likes become tensors of the
    first floating tensor's dtype and device (so ``recover_translation(uv, 1000.0, K)`` works in both worlds).
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        values = list(args) + list(kwargs.values())
        tensors = [a for a in values if isinstance(a, torch.Tensor)]
        array_like = lambda a: isinstance(a, (np.ndarray, list, tuple)) or _is_number(a)
        if tensors:
            if not any(array_like(a) for a in values):
                return fn(*args, **kwargs)
            ref = next((t for t in tensors if t.is_floating_point()), tensors[0])
            dtype = ref.dtype if ref.is_floating_point() else torch.get_default_dtype()
            conv = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype, device=ref.device) \
                if array_like(a) else a
            return fn(*[conv(a) for a in args], **{k: conv(v) for k, v in kwargs.items()})
        conv = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64)) if array_like(a) else a
        out = fn(*[conv(a) for a in args], **{k: conv(v) for k, v in kwargs.items()})
        return out.numpy() if isinstance(out, torch.Tensor) else out

    return wrapper  # type: ignore[return-value]


def hat(r: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix of a 3-vector: ``hat(r) @ x == cross(r, x)``.

    Args:
        r: (..., 3).
    Returns:
        (..., 3, 3).
    """
    x, y, z = r.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(r.shape[:-1] + (3, 3))


def _vee(S: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`hat` applied to ``S - S^T``: (..., 3, 3) -> (..., 3) equal to ``2 * vee(skew(S))``."""
    return torch.stack([S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0], S[..., 1, 0] - S[..., 0, 1]], -1)


@_numpy_in_numpy_out
def so3_exp(r: torch.Tensor) -> torch.Tensor:
    """Exponential map so(3) -> SO(3) (Rodrigues' formula): axis-angle vector to rotation matrix.

    ``|r|`` is the angle in radians and ``r / |r|`` the axis. A Taylor expansion is used for angles below 1e-3 rad,
    so values and gradients are finite at ``r = 0``.

    Args:
        r: (..., 3) axis-angle vectors.
    Returns:
        R: (..., 3, 3) rotation matrices.

    Example:
        >>> so3_exp(torch.tensor([0.0, 0.0, math.pi / 2])).round(decimals=6)
        tensor([[ 0., -1.,  0.],
                [ 1.,  0.,  0.],
                [ 0.,  0.,  1.]])
    """
    theta2 = (r * r).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta2 < _EPS_SMALL_ANGLE2
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1 - theta2 / 6 + theta2 * theta2 / 120, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24 + theta2 * theta2 / 720, (1 - torch.cos(theta)) / theta2_safe)
    K = hat(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device).expand(K.shape)
    return eye + a * K + b * (K @ K)


@_numpy_in_numpy_out
def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Logarithm map SO(3) -> so(3): rotation matrix to axis-angle vector with angle in [0, pi].

    Three regimes: a Taylor branch near angle 0; the standard formula ``theta / (2 sin theta) * vee(R - R^T)``;
    and near pi, where ``sin theta`` vanishes, the axis is read from the symmetric part
    ``(R + R^T) / 2 - cos(theta) I = (1 - cos theta) n n^T``, with its sign taken from ``vee(R - R^T)``.

    Args:
        R: (..., 3, 3) rotation matrices.
    Returns:
        r: (..., 3) axis-angle vectors, ``|r| <= pi``.
    """
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos = ((tr - 1) / 2).clamp(-1.0, 1.0)
    theta = torch.acos(cos)[..., None]  # (..., 1)
    v = _vee(R)  # 2 sin(theta) n
    sin = torch.sin(theta)
    small = theta < 1e-3
    sin_safe = torch.where(small, torch.ones_like(sin), sin)
    factor = torch.where(small, 0.5 + theta * theta / 12, theta / (2 * sin_safe))
    r_regular = factor * v

    # Near pi: n_i n_j = (S_ij - cos) / (1 - cos) for the symmetric part S; use the row of the largest diagonal.
    one_minus_cos = (1 - cos)[..., None, None].clamp_min(1e-12)
    S = 0.5 * (R + R.transpose(-1, -2))
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    nnT = (S - cos[..., None, None] * eye) / one_minus_cos
    diag = torch.diagonal(nnT, dim1=-2, dim2=-1)  # (..., 3)
    k = diag.argmax(-1, keepdim=True)  # (..., 1)
    row = torch.gather(nnT, -2, k[..., None].expand(k.shape[:-1] + (1, 3))).squeeze(-2)  # (..., 3) = n_k n
    n = row / row.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    sign = torch.where((n * v).sum(-1, keepdim=True) < 0, -torch.ones_like(theta), torch.ones_like(theta))
    r_pi = sign * n * theta
    near_pi = theta > (math.pi - _NEAR_PI)
    return torch.where(near_pi, r_pi, r_regular)


@_numpy_in_numpy_out
def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """6D rotation representation (Zhou et al., CVPR 2019) to rotation matrix by Gram-Schmidt.

    Args:
        x: (..., 6) the first two columns of R, concatenated: ``[R[:, 0], R[:, 1]]``; need not be orthonormal.
    Returns:
        R: (..., 3, 3).
    """
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    a2p = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2p / a2p.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


@_numpy_in_numpy_out
def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix (..., 3, 3) to its 6D representation (..., 6): the first two columns."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


@_numpy_in_numpy_out
def ray_rotation(t: torch.Tensor) -> torch.Tensor:
    """Rotation that takes the camera's optical axis (0, 0, 1) onto the viewing ray through ``t``.

    Args:
        t: (..., 3) a point in the camera frame (any unit), ``t_z > 0``.
    Returns:
        R_ray: (..., 3, 3), the shortest rotation with ``R_ray @ [0, 0, 1] == t / |t|``.
    """
    d = t / t.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    z = torch.zeros_like(d)
    z[..., 2] = 1
    axis = torch.cross(z, d, dim=-1)  # |axis| = sin(angle)
    angle = torch.acos(d[..., 2].clamp(-1.0, 1.0))[..., None]
    s = axis.norm(dim=-1, keepdim=True)
    scale = torch.where(s < 1e-8, torch.ones_like(s), angle / s.clamp_min(1e-8))
    return so3_exp(axis * scale)


@_numpy_in_numpy_out
def egocentric_to_allocentric(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Egocentric rotation (BOP's ``cam_R_m2c``) to allocentric: the rotation as seen along the viewing ray.

    An object translated sideways in the image looks rotated under a fixed egocentric R; the allocentric
    rotation ``R_ray^T @ R`` is what its appearance inside a box actually determines.

    Args:
        R: (..., 3, 3) egocentric rotations; t: (..., 3) translations (any unit).
    Returns:
        (..., 3, 3) allocentric rotations.
    """
    return ray_rotation(t).transpose(-1, -2) @ R


@_numpy_in_numpy_out
def allocentric_to_egocentric(R_allo: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`egocentric_to_allocentric`: ``R = R_ray(t) @ R_allo``; shapes (..., 3, 3), (..., 3)."""
    return ray_rotation(t) @ R_allo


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


# Physical range of a camera, in pixels: a focal length below 1 px or above 1e6 px (a 0.5 deg field of view on
# an 8k sensor) is a unit mistake or hostile input, and breaks the geometry downstream (SVD of 1e300 values).
FOCAL_MIN_PX = 1.0
FOCAL_MAX_PX = 1e6
# Largest principal point coordinate and skew magnitude (px) accepted without an image size.
PRINCIPAL_MAX_PX = 1e6
# Largest image side (px) a camera may describe (``camera.json`` width / height, checkpoint ``image_size``).
MAX_IMAGE_SIDE = 65536


def check_image_size(size: Any, name: str = "image_size") -> tuple[int, int]:
    """Validate an image size ``(height, width)`` in pixels: two integers in ``[1, MAX_IMAGE_SIDE]``.

    Args:
        size: ``(height, width)``; integral floats (``480.0``) are accepted, bools and strings are not.
        name: the field name to use in error messages.
    Returns:
        ``(height, width)`` as ints.
    Raises:
        InputError: not two numbers, not integers, or outside ``[1, MAX_IMAGE_SIDE]``.
    """
    if isinstance(size, (str, bytes)) or not hasattr(size, "__len__") or len(size) != 2:
        raise InputError(f"{name} must be (height, width) in pixels, got {size!r:.80}")
    out = []
    for what, v in zip(("height", "width"), size):
        if not _is_number(v) or not math.isfinite(float(v)) or float(v) != int(v):
            raise InputError(f"{name} {what} must be an integer number of pixels, got {v!r:.40}")
        if not 1 <= int(v) <= MAX_IMAGE_SIDE:
            raise InputError(f"{name} {what} must be between 1 and {MAX_IMAGE_SIDE} px, got {int(v)}")
        out.append(int(v))
    return out[0], out[1]


def _holds_non_numbers(a: Any, depth: int = 0) -> bool:
    """Whether ``a`` (an array, a tensor or nested lists) holds booleans, strings or other non-numbers."""
    dtype = getattr(a, "dtype", None)
    if dtype is not None and not isinstance(a, (np.generic,)):
        kind = getattr(np.dtype(dtype), "kind", "O") if isinstance(dtype, np.dtype) else (
            "b" if "bool" in str(dtype) else "f")
        return kind not in "iuf"
    if isinstance(a, (list, tuple)):
        return depth > 3 or any(_holds_non_numbers(v, depth + 1) for v in a)
    return not _is_number(a)


def check_intrinsics(K: Any, image_size: tuple[int, int] | None = None, name: str = "K") -> np.ndarray:
    """Validate a camera intrinsic matrix and return it as a (3, 3) float64 array.

    The one place where intrinsics are checked: every reader of ``cam_K``, ``camera.json``, checkpoint ``K`` and
    user input goes through it.

    Args:
        K: 3x3 matrix or 9 values (row-major, as BOP's ``cam_K``).
        image_size: optional (height, width); the principal point must then lie within one image size of it.
        name: the field name to use in error messages.
    Raises:
        InputError: non-finite values, non-positive focal lengths or ones outside ``[FOCAL_MIN_PX,
            FOCAL_MAX_PX]``, a principal point or skew beyond ``PRINCIPAL_MAX_PX``, a non-zero skew row, or a
            principal point far from the image.
    """
    if _holds_non_numbers(K):  # numpy turns True and "572.4" into numbers without a word
        raise InputError(f"{name} must be a 3x3 intrinsic matrix (or 9 values) of numbers, not booleans or "
                         f"strings, got {K!r:.80}")
    try:
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    except (ValueError, TypeError, OverflowError):
        raise InputError(f"{name} must be a 3x3 intrinsic matrix (or 9 values), got {np.shape(K)}") from None
    if not np.all(np.isfinite(K)):
        raise InputError(f"{name} has non-finite values (NaN or inf): {K.tolist()}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise InputError(f"{name} must have positive focal lengths, got fx={fx}, fy={fy}")
    if not (FOCAL_MIN_PX <= fx <= FOCAL_MAX_PX and FOCAL_MIN_PX <= fy <= FOCAL_MAX_PX):
        raise InputError(f"{name} focal lengths must be between {FOCAL_MIN_PX:g} and {FOCAL_MAX_PX:g} px, got "
                         f"fx={fx:g}, fy={fy:g}")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputError(f"{name} must look like [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if max(abs(cx), abs(cy), abs(K[0, 1])) > PRINCIPAL_MAX_PX:
        raise InputError(f"{name} principal point ({cx:g}, {cy:g}) and skew {K[0, 1]:g} must be within "
                         f"{PRINCIPAL_MAX_PX:g} px")
    if image_size is not None:
        h, w = image_size
        if not (-w <= cx <= 2 * w and -h <= cy <= 2 * h):
            raise InputError(f"{name} principal point ({cx:.1f}, {cy:.1f}) is far outside the {w}x{h} image")
    return K


class Camera:
    """A pinhole camera: the intrinsics ``K`` (3, 3) in pixels of an image of ``size`` = (height, width), checked
    once when made (:func:`check_intrinsics`, :func:`check_image_size`), as kornia's ``PinholeCamera``. The one
    place where K is scaled to another image size or cropped with the image.

    >>> cam = Camera([[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]], (480, 640))
    >>> cam.scaled_to((240, 320)).K[0].tolist(), cam.cropped(100, 50, (240, 320)).K[:2, 2].tolist()
    ([250.0, 0.0, 159.5], [219.5, 189.5])
    """

    __slots__ = ("K", "size")

    def __init__(self, K: Any, size: Any, name: str = "K") -> None:
        self.size: tuple[int, int] = check_image_size(size, f"{name} image size")
        self.K: np.ndarray = check_intrinsics(K, self.size, name=name)
        self.K.setflags(write=False)

    @property
    def height(self) -> int:
        return self.size[0]

    @property
    def width(self) -> int:
        return self.size[1]

    def scaled_to(self, size: tuple[int, int]) -> Camera:
        """The camera of the same view resized to ``size`` = (h, w) (pixel centres kept aligned)."""
        h, w = check_image_size(size)
        return Camera(scale_intrinsics(self.K, w / self.width, h / self.height), (h, w))

    def cropped(self, x0: int, y0: int, size: tuple[int, int]) -> Camera:
        """The camera of the ``size`` = (h, w) window whose top-left pixel is (x0, y0): K's principal point moves,
        nothing else (it may then lie far outside a small window of a large image, which is not an error here)."""
        K = np.array(self.K)
        K[0, 2] -= x0
        K[1, 2] -= y0
        cam = Camera.__new__(Camera)
        cam.size = check_image_size(size, "crop size")
        cam.K = check_intrinsics(K)
        cam.K.setflags(write=False)
        return cam

    def __repr__(self) -> str:
        return f"Camera(fx={self.K[0, 0]:g}, fy={self.K[1, 1]:g}, cx={self.K[0, 2]:g}, cy={self.K[1, 2]:g}, " \
               f"size={self.size})"


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy), with pixel centres kept aligned (``c' = (c + 0.5) s - 0.5``).

    Args:
        K: (3, 3) intrinsics of the original image. sx, sy: new width / old width, new height / old height.
    Returns:
        (3, 3) float64 intrinsics of the resized image.
    """
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0] *= sx
    K2[0, 1] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2
