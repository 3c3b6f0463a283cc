"""One well-defined pose per symmetric object: the symmetric equivalent closest to a fixed reference.

A symmetric object looks the same in several poses: ``(R @ R_s, t + R @ t_s)`` for every symmetry ``(R_s, t_s)``
of its model (``x -> R_s x + t_s``, BOP's ``models_info.json``). A per-pixel target such as the model coordinates
of the surface seen there is then ambiguous; as in GDR-Net and EPOS, each ground-truth pose is first mapped to the
equivalent whose rotation is closest to the identity (the largest ``trace(R @ R_s)``), so that equivalent poses give
one and the same target. Continuous symmetries (rotation about an axis) are solved in closed form rather than by
sampling angles, so the choice is exact: the angle ``theta`` about axis ``a`` that maximises
``trace(M @ Rot(a, theta))`` is ``atan2(B, A)`` with ``A = trace(M) - a^T M a`` and ``B = trace(M @ [a]_x)``.

:func:`symmetry_transformations` lists an object's symmetries as bop_toolkit defines them (continuous ones
discretised), for the metrics and the losses that take the minimum over them.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from deep6dpose import limits
from deep6dpose.errors import InputError

__all__ = ["canonical_pose", "axis_rotation", "check_symmetry_count", "symmetry_rotations", "symmetry_transformations"]


def axis_rotation(axis: np.ndarray, theta: float) -> np.ndarray:
    """(3, 3) rotation by ``theta`` (rad) about the unit ``axis`` (3,) (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64).reshape(3)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(theta) * k + (1 - math.cos(theta)) * (k @ k)


def _discrete(info: Mapping[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
    out = [(np.eye(3), np.zeros(3))]
    for s in info.get("symmetries_discrete", []) or []:
        T = np.asarray(s, dtype=np.float64).reshape(4, 4)
        out.append((T[:3, :3], T[:3, 3]))
    return out


def canonical_pose(R: np.ndarray, t: np.ndarray, info: Mapping[str, Any] | None) -> tuple[np.ndarray, np.ndarray]:
    """The equivalent of the pose ``(R, t)`` under the object's symmetries whose rotation is closest to identity.

    Args:
        R: (3, 3) ``cam_R_m2c``; t: (3,) ``cam_t_m2c`` mm; info: the object's ``models_info`` entry (its
            ``symmetries_discrete`` as 16 values or (4, 4) mm, its ``symmetries_continuous`` with ``axis`` and
            ``offset``); None or no symmetry: the pose is returned as it is.
    Returns:
        ``(R_c, t_c)``, float64: an equivalent pose (the model looks the same), the same for every equivalent input
        up to float rounding. Only the first continuous symmetry is used (BOP objects declare at most one axis).

    Example:
        >>> import numpy as np
        >>> info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
        >>> R = axis_rotation(np.array([1.0, 0, 0]), 0.3) @ axis_rotation(np.array([0, 0, 1.0]), 2.0)
        >>> Rc, _ = canonical_pose(R, np.zeros(3), info)
        >>> Rc2, _ = canonical_pose(R @ axis_rotation(np.array([0, 0, 1.0]), 1.1), np.zeros(3), info)
        >>> bool(np.allclose(Rc, Rc2))
        True
    """
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    if not info:
        return R, t
    discrete = _discrete(info)
    continuous = info.get("symmetries_continuous", []) or []
    if len(discrete) == 1 and not continuous:
        return R, t
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for R_d, t_d in discrete:
        R_s, t_s = R_d, t_d
        if continuous:
            a = np.asarray(continuous[0]["axis"], dtype=np.float64).reshape(3)
            a = a / np.linalg.norm(a)
            o = np.asarray(continuous[0].get("offset", (0.0, 0.0, 0.0)), dtype=np.float64).reshape(3)
            M = R_d @ R  # trace(R @ Rc @ R_d) = trace(R_d @ R @ Rc)
            k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
            A = np.trace(M) - a @ M @ a
            B = np.trace(M @ k)
            R_c = axis_rotation(a, math.atan2(B, A))
            t_c = o - R_c @ o  # rotation about the axis line through `offset`
            R_s, t_s = R_c @ R_d, R_c @ t_d + t_c  # x -> R_c (R_d x + t_d) + t_c
        R_eq = R @ R_s
        score = float(np.trace(R_eq))
        if best is None or score > best[0] + 1e-9:
            best = (score, R_eq, t + R @ t_s)
    assert best is not None
    return best[1], best[2]


def check_symmetry_count(n_discrete: int, n_continuous: int, n_steps: int = 315, where: str = "an object",
                         error: type[Exception] = InputError) -> int:
    """The number of symmetry transformations :func:`symmetry_transformations` builds for ``n_discrete`` discrete
    and ``n_continuous`` continuous symmetries of ``n_steps`` steps each (``(1 + n_discrete) x n_continuous x
    n_steps``, or ``1 + n_discrete``); ``error`` naming ``where`` when it is above the setting
    ``DEEP6DPOSE_MAX_SYMMETRIES`` (:mod:`deep6dpose.limits`). 315 steps: the default step of 0.01 diameters."""
    n = (1 + n_discrete) * (n_continuous * n_steps if n_continuous else 1)
    if n > limits.get("MAX_SYMMETRIES"):
        raise error(f"{where}, {n_discrete} discrete x {n_continuous} continuous symmetries make {n:,} symmetry "
                    f"transformations, too many to compare poses with ({limits.at_most('MAX_SYMMETRIES')})")
    return n


def symmetry_transformations(info: Mapping[str, Any], max_sym_disc_step: float = 0.01) -> list[tuple[np.ndarray, np.ndarray]]:
    """The set of symmetry transformations of an object (the identity included), as bop_toolkit defines it.

    A symmetry ``(R_s, t_s)`` maps the model onto itself: ``x -> R_s @ x + t_s`` (t_s in mm). Discrete symmetries
    are read from ``symmetries_discrete``; each continuous symmetry (rotation about ``axis`` through ``offset``) is
    discretised into ``n`` equal angle steps. A point at distance ``r`` from the axis moves by the chord
    ``2 r sin(theta / 2) <= r theta`` and ``r <= diameter / 2`` (the point's mirror across the axis lies on the
    model too), so ``theta = 2 pi / n <= 2 * max_sym_disc_step`` bounds every point's move by
    ``max_sym_disc_step * diameter``: ``n = ceil(pi / max_sym_disc_step)``. With both kinds present the result is
    every discrete symmetry (identity included) followed by every continuous step.

    Args:
        info: a ``models_info.json`` entry (:func:`deep6dpose.data.bop.load_models_info`: ``diameter``, optional
            ``symmetries_discrete`` as (4, 4) or 16 values, ``symmetries_continuous`` with ``axis`` and ``offset``).
        max_sym_disc_step: largest allowed move of a model point between two consecutive continuous steps, as a
            fraction of the diameter.
    Returns:
        list of ``(R (3, 3) float64, t (3,) float64 mm)``; the first is the identity.
    """
    if max_sym_disc_step <= 0:
        raise ValueError(f"max_sym_disc_step must be > 0, got {max_sym_disc_step}")
    n_steps = int(math.ceil(math.pi / max_sym_disc_step))
    check_symmetry_count(len(info.get("symmetries_discrete", []) or []),
                         len(info.get("symmetries_continuous", []) or []), n_steps)
    discrete = _discrete(info)

    continuous: list[tuple[np.ndarray, np.ndarray]] = []
    for s in info.get("symmetries_continuous", []) or []:
        offset = np.asarray(s.get("offset", (0.0, 0.0, 0.0)), dtype=np.float64).reshape(3)
        for i in range(n_steps):
            R = axis_rotation(s["axis"], 2.0 * math.pi * i / n_steps)
            continuous.append((R, offset - R @ offset))  # rotation about the axis line through `offset`

    if not continuous:
        return discrete
    out = []
    for R_d, t_d in discrete:
        for R_c, t_c in continuous:
            out.append((R_c @ R_d, R_c @ t_d + t_c))
    return out


def symmetry_rotations(classes: list[tuple[int, str]], models_info: Mapping[int, Mapping[str, Any]]
                       ) -> dict[int, list[np.ndarray]]:
    """Per class label (1-based, in the order of ``classes``), the rotation parts of the object's symmetry
    transformations; a continuous symmetry is sampled every ~10 deg. Objects without symmetries get no entry.

    Args:
        classes: ``(obj_id, name)`` per class, label ``i + 1`` for entry ``i``.
        models_info: BOP ``models_info`` per obj_id (``symmetries_discrete``, ``symmetries_continuous``).
    Returns:
        label -> list of (3, 3) float32 rotations, the identity first.
    """
    rots: dict[int, list[np.ndarray]] = {}
    for i, (obj_id, _) in enumerate(classes):
        info = models_info.get(obj_id, {})
        if info.get("symmetries_discrete") or info.get("symmetries_continuous"):
            step = 2 * math.sin(math.radians(5)) / 2  # ~10 deg between samples of a continuous symmetry
            trs = symmetry_transformations(info, max_sym_disc_step=step)
            rots[i + 1] = [np.asarray(R, dtype=np.float32) for R, _ in trs]
    return rots
