"""Silhouette refinement: a few gradient steps on R and t that fit the projected object model to its predicted mask.

The network's pose (regressed, or solved by PnP) is only the start. The mask head's silhouette carries what the
pose is worst at, the depth (the object's size in the image) and the out-of-plane tilt (its outline), so
:func:`refine_pose` moves the pose until the model's projected points and the mask agree. The cost, in pixels:

- *spill*: every projected model point should fall inside the region the object may cover, its own mask plus the
  masks of the other detections in the image (an object hidden behind a detected one may extend under it); the
  cost of a point is its distance to that region, read from a distance transform (bilinear, so differentiable);
  the mean over the points;
- *reach*: in each of ``directions`` directions the points should reach as far as the mask does (its support
  function: the largest projection of a mask pixel on the direction; for the points a smooth maximum); the cost is
  the mean shortfall. Unlike a chamfer from every mask pixel to its nearest point, it does not depend on how
  densely the points cover the object, so it does not pull a sparse model nearer.

The optimisation is Adam on a rotation increment (axis-angle, camera frame), the image position of the object's
origin and its log depth, in a crop of the mask (at most ``crop_px`` on its long side) so that the cost does not
depend on the image size; all detections of an image and all their starts are one batch. It needs the model's
points (:func:`surface_points` takes a fixed subset of a mesh's vertices) and never renders, so it runs on any
thread. Several starting poses may be given (e.g. the regressed one and PnP's): each is refined and the one with
the lowest cost is returned.

A fit is trusted only when its cost ends at or below ``accept_cost`` (0.5 px, chosen on validation renders with
1000 points per model; fewer points raise the cost floor, so the threshold belongs to that density); otherwise the
start is kept. That is what keeps occluded objects safe: parts hidden by something that is not detected read as
not there, so such an object cannot fit its mask, and an unchecked fit would pull it smaller or farther.
``max_depth_change`` bounds how far the depth may move in any case.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import cv2
import numpy as np
import torch

from deep6dpose.geometry import project_points, so3_exp

__all__ = ["RefineResult", "refine_pose", "refine_poses", "surface_points", "silhouette_cost"]


@dataclass
class RefineResult:
    """The outcome of :func:`refine_pose`.

    Attributes:
        R: (3, 3) refined ``cam_R_m2c``; t: (3,) refined ``cam_t_m2c`` mm.
        start: index of the starting pose it came from; cost_before, cost_after: the silhouette cost (mean chamfer,
            pixels of the full image) of that start and of the result.
        ok: False when there was nothing to fit (an empty mask, no points, a start behind the camera); ``R`` and ``t``
            are then the first start unchanged.
        accepted: whether the fit is good enough to be trusted (``cost_after <= accept_cost``); where it is not (an
            object hidden by something undetected cannot fit its mask) ``R`` and ``t`` are the best start unchanged.
    """

    R: np.ndarray
    t: np.ndarray
    start: int
    cost_before: float
    cost_after: float
    ok: bool
    accepted: bool = False


def surface_points(vertices: np.ndarray, n: int = 1000, seed: int = 0) -> np.ndarray:
    """At most ``n`` of a model's vertices, chosen at random with a fixed seed: (n, 3) float64 mm.

    Args:
        vertices: (V, 3) model vertices, mm.
    Raises:
        ValueError: ``vertices`` is not a non-empty (V, 3) array of finite numbers.
    """
    v = np.asarray(vertices, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.all(np.isfinite(v)):
        raise ValueError(f"model vertices must be a non-empty (V, 3) array of finite numbers, got shape {v.shape}")
    if len(v) <= n:
        return v.copy()
    return v[np.random.default_rng(seed).choice(len(v), size=n, replace=False)]


@dataclass
class _Crop:
    """The part of the image the fit works in: offset (x0, y0) and scale s from image to crop pixels."""

    x0: float
    y0: float
    s: float
    width: int
    height: int

    def K(self, K: np.ndarray) -> np.ndarray:
        A = np.array([[self.s, 0.0, -self.s * self.x0], [0.0, self.s, -self.s * self.y0], [0.0, 0.0, 1.0]])
        return A @ K

    def warp(self, image: np.ndarray) -> np.ndarray:
        """(H, W) float image -> (height, width) float crop (area-averaged)."""
        M = np.array([[self.s, 0.0, -self.s * self.x0], [0.0, self.s, -self.s * self.y0]])
        interp = cv2.INTER_AREA if self.s < 1.0 else cv2.INTER_LINEAR
        return cv2.warpAffine(image.astype(np.float32), M, (self.width, self.height), flags=interp,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def _crop_for(mask: np.ndarray, crop_px: int, margin: float) -> _Crop | None:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    x1, y1, x2, y2 = xs.min(), ys.min(), xs.max() + 1.0, ys.max() + 1.0
    side = max(x2 - x1, y2 - y1)
    pad = margin * side
    x0, y0 = x1 - pad, y1 - pad
    w, h = (x2 - x1) + 2 * pad, (y2 - y1) + 2 * pad
    s = min(1.0, crop_px / max(w, h)) if max(w, h) > crop_px else 1.0
    return _Crop(float(x0), float(y0), float(s), max(2, int(np.ceil(w * s))), max(2, int(np.ceil(h * s))))


class _Target:
    """One detection's fitting target in its crop: the mask's reach (coverage) and the allowed region's distance
    transform (spill)."""

    def __init__(self, mask: np.ndarray, allowed: np.ndarray, crop: _Crop, K: np.ndarray, dirs: np.ndarray) -> None:
        m = crop.warp(mask.astype(np.float32)) >= 0.5
        a = crop.warp(allowed.astype(np.float32)) > 0.0
        a |= m
        ys, xs = np.nonzero(m)
        self.empty = len(xs) == 0
        # the mask's support function: how far it reaches in each direction (pixel centres are integer indices,
        # as in project_points and K; half a pixel more reaches the pixel's edge)
        self.reach = (np.stack([xs, ys], 1) @ dirs.T).max(0) + 0.5 if not self.empty else np.zeros(len(dirs))
        self.dt = cv2.distanceTransform((~a).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        self.crop = crop
        self.K = crop.K(K)


# single precision: pixels and millimetres need no more
_DTYPE = torch.float32


class _Batch:
    """Fitting problems stacked for one vectorised optimisation: item b is one start of one detection."""

    def __init__(self, targets: list[_Target], points: list[np.ndarray], starts: list[tuple[np.ndarray, np.ndarray]],
                 dirs: np.ndarray, softness: float, spill_weight: float = 1.0) -> None:
        B = len(targets)
        hm = max(t.dt.shape[0] for t in targets)
        wm = max(t.dt.shape[1] for t in targets)
        nm = max(len(p) for p in points)
        dt = np.zeros((B, 1, hm, wm))
        pts = np.zeros((B, nm, 3))
        valid = np.zeros((B, nm), bool)  # models with fewer points are padded
        for b, (t, p) in enumerate(zip(targets, points)):
            h, w = t.dt.shape
            # replicate the border, so a padded crop reads as its own edge
            dt[b, 0] = np.pad(t.dt, ((0, hm - h), (0, wm - w)), mode="edge")
            pts[b, : len(p)] = p
            valid[b, : len(p)] = True
        self.dt = torch.as_tensor(dt, dtype=_DTYPE)
        self.grid_size = torch.tensor([wm, hm], dtype=_DTYPE)
        self.size = torch.tensor([[t.crop.width, t.crop.height] for t in targets], dtype=_DTYPE)  # (B, 2)
        self.points = torch.as_tensor(pts, dtype=_DTYPE)
        self.weight = torch.as_tensor(valid, dtype=_DTYPE)
        self.pad = torch.as_tensor(np.where(valid, 0.0, -1e6), dtype=_DTYPE)  # padded points reach nowhere
        self.reach = torch.as_tensor(np.stack([t.reach for t in targets]), dtype=_DTYPE)  # (B, D)
        self.dirs = torch.as_tensor(dirs, dtype=_DTYPE)
        self.K = torch.as_tensor(np.stack([t.K for t in targets]), dtype=_DTYPE)
        self.R0 = torch.as_tensor(np.stack([np.asarray(r, np.float64) for r, _ in starts]), dtype=_DTYPE)
        self.t0 = torch.as_tensor(np.stack([np.asarray(v, np.float64) for _, v in starts]), dtype=_DTYPE)
        self.softness = float(softness)
        self.spill_weight = float(spill_weight)

    def cost(self, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(B,) mean spill plus mean shortfall of reach (crop pixels) of each item's points at poses R (B, 3, 3),
        t (B, 3)."""
        uv = project_points(self.points, R, t, self.K)  # (B, N, 2)
        # grid_sample's align_corners=True maps -1 / +1 to the centres of the first / last pixel
        g = 2.0 * uv / (self.grid_size - 1.0) - 1.0
        spill = torch.nn.functional.grid_sample(self.dt, g[:, None], mode="bilinear", padding_mode="border",
                                                align_corners=True)[:, 0, 0]  # (B, N)
        # points beyond the crop keep a gradient back towards it
        size = self.size[:, None]
        spill = spill + (torch.relu(-uv) + torch.relu(uv - (size - 1.0))).sum(-1)
        spill = (spill * self.weight).sum(1) / self.weight.sum(1)
        # how far the points reach in each direction (a smooth maximum), against how far the mask does
        tau = self.softness
        along = uv @ self.dirs.T + self.pad[..., None]  # (B, N, D); padded points far behind
        if tau > 0:
            reach = tau * torch.logsumexp(along / tau, dim=1)  # (B, D)
        else:
            reach = along.amax(dim=1)
        return self.spill_weight * spill + torch.relu(self.reach - reach).mean(1)


_Problem = tuple[Sequence[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray, "np.ndarray | None"]


def _directions(n: int) -> np.ndarray:
    ang = np.arange(n) * (2.0 * np.pi / n)
    return np.stack([np.cos(ang), np.sin(ang)], 1)


def silhouette_cost(R: np.ndarray, t: np.ndarray, K: np.ndarray, mask: np.ndarray, points: np.ndarray,
                    allowed: np.ndarray | None = None, **options: Any) -> float:
    """The cost :func:`refine_pose` minimises, for one pose, in pixels of the full image (inf when undefined).
    ``options``: those of :func:`refine_poses` that shape the cost (crop_px, margin, directions, softness,
    spill_weight)."""
    return refine_pose([(R, t)], K, mask, points, allowed, **{**options, "iterations": 0}).cost_before


def refine_poses(
    problems: Sequence[_Problem],
    K: np.ndarray,
    iterations: int = 40,
    crop_px: int = 128,
    margin: float = 0.5,
    directions: int = 16,
    softness: float = 0.5,
    spill_weight: float = 1.0,
    max_depth_change: float = 0.3,
    accept_cost: float = 0.5,
    lr_rotation: float = 0.04,
    lr_pixels: float = 0.5,
    lr_log_depth: float = 0.01,
) -> list[RefineResult]:
    """:func:`refine_pose` for several detections of one image at once (one vectorised optimisation).

    Args:
        problems: per detection ``(starts, mask, points, allowed)`` as the arguments of :func:`refine_pose`.
        K, and the options: see :func:`refine_pose`.
    Returns:
        one :class:`RefineResult` per problem.
    """
    K = np.asarray(K, np.float64)
    dirs = _directions(directions)
    results: list[RefineResult | None] = [None] * len(problems)
    targets, points, starts, owner, crops = [], [], [], [], {}
    for i, (sts, mask, pts, allowed) in enumerate(problems):
        mask = np.asarray(mask, bool)
        R0, t0 = (np.asarray(a, np.float64) for a in sts[0])
        results[i] = RefineResult(R0, t0, 0, float("inf"), float("inf"), False)
        pts = np.asarray(pts, np.float64)
        crop = _crop_for(mask, crop_px, margin)
        if crop is None or len(pts) == 0:
            continue
        target = _Target(mask, mask if allowed is None else np.asarray(allowed, bool) | mask, crop, K, dirs)
        if target.empty:
            continue
        crops[i] = crop
        for k, (R_s, t_s) in enumerate(sts):
            R_s, t_s = np.asarray(R_s, np.float64), np.asarray(t_s, np.float64)
            if np.all(np.isfinite(R_s)) and np.all(np.isfinite(t_s)) and t_s[2] > 0:
                targets.append(target)
                points.append(pts)
                starts.append((R_s, t_s))
                owner.append((i, k))
    if not targets:
        return results  # type: ignore[return-value]
    batch = _Batch(targets, points, starts, dirs, softness, spill_weight)
    B = len(targets)
    uv0 = (batch.K @ batch.t0[..., None])[..., :2, 0] / batch.t0[:, 2:3]  # (B, 2) the starts' origins in the crops
    K_inv = torch.linalg.inv(batch.K)
    w = torch.zeros(B, 3, dtype=_DTYPE, requires_grad=True)
    d_uv = torch.zeros(B, 2, dtype=_DTYPE, requires_grad=True)
    rho = torch.zeros(B, 1, dtype=_DTYPE, requires_grad=True)
    # the items are independent and Adam's steps are per element, so one summed loss optimises each on its own
    opt = torch.optim.Adam([{"params": [w], "lr": lr_rotation}, {"params": [d_uv], "lr": lr_pixels},
                            {"params": [rho], "lr": lr_log_depth}])
    bound = float(np.log1p(max_depth_change))

    def pose() -> tuple[torch.Tensor, torch.Tensor]:
        z = batch.t0[:, 2:3] * torch.exp(rho.clamp(-bound, bound))
        ray = (K_inv @ torch.cat([uv0 + d_uv, torch.ones(B, 1, dtype=_DTYPE)], 1)[..., None])[..., 0]
        return so3_exp(w) @ batch.R0, ray * z

    with torch.no_grad():
        before = batch.cost(batch.R0, batch.t0)
    best_cost, best_R, best_t = before.clone(), batch.R0.clone(), batch.t0.clone()
    for step in range(int(iterations) + 1):
        opt.zero_grad()
        R, t = pose()
        c = batch.cost(R, t)
        with torch.no_grad():
            better = c < best_cost
            best_cost = torch.where(better, c, best_cost)
            best_R[better], best_t[better] = R[better], t[better]
        if step < iterations:
            c.sum().backward()
            opt.step()
    for b, (i, k) in enumerate(owner):
        s = crops[i].s
        R_b, t_b = best_R[b].detach().numpy().astype(np.float64), best_t[b].detach().numpy().astype(np.float64)
        res = RefineResult(R_b, t_b, k, float(before[b]) / s, float(best_cost[b]) / s, True)
        cur = results[i]
        if not cur.ok or res.cost_after < cur.cost_after:
            results[i] = res
    for i, res in enumerate(results):
        if res.ok:
            res.accepted = res.cost_after <= accept_cost
            if not res.accepted:
                R_b, t_b = problems[i][0][res.start]
                res.R, res.t = np.asarray(R_b, np.float64), np.asarray(t_b, np.float64)
    return results  # type: ignore[return-value]


def refine_pose(
    starts: Sequence[tuple[np.ndarray, np.ndarray]],
    K: np.ndarray,
    mask: np.ndarray,
    points: np.ndarray,
    allowed: np.ndarray | None = None,
    **options: Any,
) -> RefineResult:
    """Refine one detection's pose against its mask.

    Args:
        starts: one or more starting poses ``(R (3, 3), t (3,) mm)``.
        K: (3, 3) intrinsics of the image ``mask`` is in.
        mask: (H, W) bool predicted mask of the detection.
        points: (N, 3) model surface points, mm (:func:`surface_points`).
        allowed: (H, W) bool region the object may cover (its mask and the other detections' masks); None: the
            mask itself.
        options: keyword arguments of :func:`refine_poses`:

            - iterations (40): Adam steps; crop_px (128): long side of the working crop; margin (0.5): the crop's
              padding around the mask as a fraction of its long side;
            - directions (16): how many directions the reach of the mask and of the points is compared in;
              softness (0.5): the smooth maximum's temperature, crop pixels;
            - max_depth_change (0.3): the depth stays within this fraction of the start's;
            - accept_cost (0.5): the refined pose is accepted only at or below this cost (pixels of the full
              image; chosen on validation renders, ``docs/refinement.md``);
            - lr_rotation (0.04 rad), lr_pixels (0.5 crop pixels), lr_log_depth (0.01): Adam's step sizes.
    Returns:
        :class:`RefineResult` of the start whose refined cost is lowest.

    Example (a box 100 mm across seen 10% too far away comes back to its depth):
        >>> import numpy as np
        >>> K = np.array([[572.0, 0, 320], [0, 573, 240], [0, 0, 1]])
        >>> g = np.linspace(-50, 50, 11)
        >>> pts = np.array([(x, y, z) for x in g for y in g for z in (-50, 50)])
        >>> pts = np.concatenate([pts, pts[:, [2, 0, 1]], pts[:, [1, 2, 0]]])
        >>> R, t = np.eye(3), np.array([0.0, 0.0, 800.0])
        >>> u = project_points(pts, R, t, K)
        >>> mask = np.zeros((480, 640), bool)
        >>> x1, y1 = np.floor(u.min(0)).astype(int); x2, y2 = np.ceil(u.max(0)).astype(int)
        >>> mask[y1:y2 + 1, x1:x2 + 1] = True
        >>> r = refine_pose([(R, t * 1.1)], K, mask, pts, iterations=80)
        >>> bool(r.ok and r.accepted and abs(r.t[2] - 800) < 15 and r.cost_after < r.cost_before)
        True
    """
    return refine_poses([(starts, mask, points, allowed)], K, **options)[0]
