"""Rotations: so(3) exp/log, the 6D rotation representation, and allocentric <-> egocentric frames.

Batch-first (leading dimensions broadcast); torch tensors (differentiable) or numpy arrays (see
:mod:`deep6dpose.geometry.arrays`).
"""

from __future__ import annotations

import math

import torch

from deep6dpose.geometry.arrays import _numpy_in_numpy_out


_EPS_SMALL_ANGLE2 = 1e-6  # theta^2 below which the Taylor branch of exp/log is used (theta < 1e-3 rad)
_NEAR_PI = 1e-2  # pi - theta below which the log map reads the axis from the symmetric part of R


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
