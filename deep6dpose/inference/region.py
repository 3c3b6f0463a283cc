"""Region-based pose refinement on the image's own colours (after SRT3D, Stoiber et al. 2022).

For a pose of an object the outline is known from its sparse viewpoint model
(:mod:`deep6dpose.inference.viewpoints`): a few hundred points on the projected contour and their normals.
Across each point a short *correspondence line* is laid along the normal; the pixels on it are read through two
colour histograms, the object's (foreground) and its surroundings' (background), from the detection's predicted
mask (optionally updated from the lines at the current pose, ``learn_rate``; off by default: validation renders
preferred the mask's). Where along the line the contour really lies is
a discrete posterior: the product over the line's segments of ``p_f h_f(x - d) + p_b h_b(x - d)``, with
``p_f, p_b`` the segment's colour posteriors and ``h_f = 0.5 - alpha tanh((x - d) / (2 slope))`` a smoothed step
(``h_b = 1 - h_f``). Its mean and variance give each line a Gaussian residual along the normal, and Gauss-Newton
steps with a Tikhonov regulariser on rotation and translation move the pose: rotation about the object's centre
and translation, camera frame. This runs at several scales (segments of 5, 2, 1 pixels: coarse to fine), four
iterations each, for all hypotheses of a detection at once (numpy, batched over the hypotheses).

Lines whose middle falls on another detection's mask are left out (that part of the contour may be hidden), as
are lines running off the image and points whose silhouette is too thin along the normal for the line.

:func:`contour_score` rates a pose against the image: the mean agreement of the colour posterior with the step
the pose implies along its lines (0.5: no better than chance; near ``0.5 + alpha``: every line agrees), and
:func:`silhouette_iou` the overlap of the pose's outline (the view's contour loops filled) with a mask.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from deep6dpose.inference.viewpoints import ViewpointModel

__all__ = ["RegionOptions", "ColourImage", "Histograms", "refine_region", "contour_score", "silhouette_iou",
           "project_contour"]


@dataclass
class RegionOptions:
    """Settings of :func:`refine_region` (chosen on validation renders, docs/refinement.md).

    Attributes:
        scales: segment lengths in pixels, coarse to fine; iterations: Newton steps per scale.
        segments: segments per line (half inside, half outside the contour).
        alpha, slope: the smoothed step's amplitude and slope (in segments).
        min_variance: floor of a line's posterior variance (segments^2).
        reg_rotation: Tikhonov weight on the rotation step (1/rad^2); reg_translation: on the translation
            step (1/mm^2), both against the data term's 1/px^2.
        bins: histogram bins per colour channel; learn_rate: how much of the histograms each iteration's lines
            replace; hist_offset: pixels either side of the contour left out of the update.
        max_rotation_step: rad per step; max_depth_step: fraction of the depth per step.
        min_lines: fewer usable lines than this and the pose is left as it is.
        min_clear: a line is used only where the silhouette stays object (background) for this fraction of the
            line's inner (outer) half.
        mask_weight: log-odds per pixel that the detection's predicted mask adds to the colours' (0: colours only).
        hist_erode: the predicted mask is eroded by this fraction of its box's side for the foreground histogram
            (at least one pixel); hist_margin: the background histogram starts this fraction of the side beyond it.
    """

    scales: Sequence[int] = (5, 2, 1)
    iterations: int = 4
    segments: int = 12
    alpha: float = 0.43
    slope: float = 0.5
    min_variance: float = 0.25
    reg_rotation: float = 100.0
    reg_translation: float = 0.01
    bins: int = 8
    learn_rate: float = 0.0
    hist_offset: int = 2
    max_rotation_step: float = 0.15
    max_depth_step: float = 0.1
    min_lines: int = 20
    min_clear: float = 0.75
    mask_weight: float = 0.0
    hist_erode: float = 0.03
    hist_margin: float = 0.03


class ColourImage:
    """An image quantised once for every detection's histograms.

    Attributes:
        rgb: (H, W, 3) uint8; index: (H, W) int32 the histogram bin of each pixel; bins: per channel.
    """

    def __init__(self, rgb: np.ndarray, bins: int) -> None:
        if bins not in (2, 4, 8, 16, 32, 64):
            raise ValueError(f"bins must be a power of two in [2, 64], got {bins}")
        shift = 8 - int(np.log2(bins))
        q = (np.asarray(rgb, np.uint8) >> shift).astype(np.int32)
        self.index = (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]
        self.bins = bins
        self.shape = rgb.shape[:2]


@dataclass
class Histograms:
    """Foreground / background colour histograms of each hypothesis: (B, bins^3) float64 each, summing to 1."""

    fg: np.ndarray
    bg: np.ndarray

    @classmethod
    def from_mask(cls, img: ColourImage, mask: np.ndarray, box: np.ndarray, n: int = 1,
                  ring: float = 0.25, erode: float = 0.0, margin: float = 0.03) -> "Histograms":
        """Histograms from a (H, W) bool mask: foreground its pixels (eroded by ``erode`` of the box's side, at
        least one pixel), background those of a ring around it (a quarter of the box's size wide, inside the image)
        beyond ``margin`` of the side from the mask (at least one pixel), repeated for ``n`` hypotheses."""
        h, w = img.shape
        x1, y1, x2, y2 = [float(v) for v in box]
        side = max(x2 - x1, y2 - y1, 4.0)
        pad = int(np.ceil(ring * side)) + 2
        X1, Y1 = max(0, int(x1) - pad), max(0, int(y1) - pad)
        X2, Y2 = min(w, int(np.ceil(x2)) + pad + 1), min(h, int(np.ceil(y2)) + pad + 1)
        m = np.asarray(mask, bool)[Y1:Y2, X1:X2]
        idx = img.index[Y1:Y2, X1:X2]
        k = max(3, 2 * int(round(margin * side)) + 1)
        grown = cv2.dilate(m.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        e = max(3, 2 * int(round(erode * side)) + 1)
        inner = cv2.erode(m.astype(np.uint8), np.ones((e, e), np.uint8)) > 0
        if inner.sum() < 20:  # a thin mask: its lightly eroded pixels
            inner = cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        if not inner.any():
            inner = m
        nb = img.bins ** 3
        fg = np.bincount(idx[inner].ravel(), minlength=nb).astype(np.float64)
        bg = np.bincount(idx[~grown].ravel(), minlength=nb).astype(np.float64)
        fg = _normalise(fg)
        bg = _normalise(bg)
        return cls(np.repeat(fg[None], n, 0), np.repeat(bg[None], n, 0))

    def take(self, rows: np.ndarray | Sequence[int]) -> "Histograms":
        """Copies of the histograms of the hypotheses ``rows``."""
        return Histograms(self.fg[rows].copy(), self.bg[rows].copy())


def _normalise(h: np.ndarray) -> np.ndarray:
    h = h + 1e-3 * max(h.sum(), 1.0) / h.shape[-1]  # a little of every colour: no bin is impossible
    return h / h.sum(-1, keepdims=True)


def _so3_exp(w: np.ndarray) -> np.ndarray:
    """(B, 3) axis-angle -> (B, 3, 3) rotations."""
    th = np.linalg.norm(w, axis=-1)[:, None, None]
    k = np.zeros((len(w), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    safe = np.maximum(th, 1e-12)
    a = np.where(th > 1e-8, np.sin(th) / safe, 1.0)
    b = np.where(th > 1e-8, (1.0 - np.cos(th)) / (safe * safe), 0.5)
    return np.eye(3)[None] + a * k + b * (k @ k)


@dataclass
class _Lines:
    """Correspondence lines of B hypotheses, N points each, at the current poses."""

    centre: np.ndarray  # (B, N, 2) projected contour points, px
    normal: np.ndarray  # (B, N, 2) unit outward normals, image plane
    Xc: np.ndarray  # (B, N, 3) camera-frame points, mm
    valid: np.ndarray  # (B, N) bool
    view: np.ndarray  # (B,) the view used


def project_contour(vm: ViewpointModel, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> _Lines:
    """The contour of each pose: R (B, 3, 3), t (B, 3) mm, K (3, 3) -> :class:`_Lines` (all valid in front)."""
    view = vm.view_for(R, t)
    P = vm.points[view].astype(np.float64)  # (B, N, 3)
    Nm = vm.normals[view].astype(np.float64)
    Xc = np.einsum("bij,bnj->bni", R, P) + t[:, None, :]
    nc = np.einsum("bij,bnj->bni", R, Nm)
    z = Xc[..., 2]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    zs = np.maximum(z, 1e-6)
    u = fx * Xc[..., 0] / zs + cx
    v = fy * Xc[..., 1] / zs + cy
    # the image of the normal: the projection's Jacobian applied to the 3D normal
    nu = fx * (nc[..., 0] - Xc[..., 0] / zs * nc[..., 2]) / zs
    nv = fy * (nc[..., 1] - Xc[..., 1] / zs * nc[..., 2]) / zs
    norm = np.hypot(nu, nv)
    valid = (z > 1.0) & (norm > 1e-9)
    n2 = np.stack([nu, nv], -1) / np.maximum(norm, 1e-12)[..., None]
    return _Lines(np.stack([u, v], -1), n2, Xc, valid, view)


class _Sampler:
    """Per-pixel colour posteriors p_f = h_f / (h_f + h_b) read along lines, per hypothesis."""

    def __init__(self, img: ColourImage) -> None:
        self.img = img

    def bins_along(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) image positions -> (..., ) histogram bins and (..., ) bool inside the image."""
        h, w = self.img.shape
        x = np.rint(pts[..., 0]).astype(np.int64)
        y = np.rint(pts[..., 1]).astype(np.int64)
        inside = (x >= 0) & (y >= 0) & (x < w) & (y < h)
        xi = np.clip(x, 0, w - 1)
        yi = np.clip(y, 0, h - 1)
        return self.img.index[yi, xi], inside


def _line_samples(lines: _Lines, scale: int, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions along each line: (B, N, segments * scale, 2) and their offsets from the centre (px)."""
    n = segments * scale
    off = np.arange(n) - n / 2.0 + 0.5
    pts = lines.centre[:, :, None, :] + off[None, None, :, None] * lines.normal[:, :, None, :]
    return pts, off


def _segment_posteriors(bins: np.ndarray, hist: Histograms, scale: int, segments: int,
                        prior: np.ndarray | None = None) -> np.ndarray:
    """(B, N, segments * scale) pixel bins -> (B, N, segments) foreground posteriors of the segments (the product
    of the pixels' likelihoods, as SRT3D). ``prior``: (B, N, segments * scale) log-odds added per pixel (the
    predicted mask's term), or None."""
    B = bins.shape[0]
    rows = np.arange(B)[:, None, None]
    lf = np.log(hist.fg[rows, bins])
    lb = np.log(hist.bg[rows, bins])
    l = lf - lb
    if prior is not None:
        l = l + prior
    d = l.reshape(B, bins.shape[1], segments, scale).sum(-1)
    return 1.0 / (1.0 + np.exp(-np.clip(d, -30, 30)))


def _read(image: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(H, W) values at the nearest pixels of (..., 2) positions (clamped to the image)."""
    h, w = image.shape
    x = np.clip(np.rint(pts[..., 0]).astype(np.int64), 0, w - 1)
    y = np.clip(np.rint(pts[..., 1]).astype(np.int64), 0, h - 1)
    return image[y, x]


def _step(x: np.ndarray, alpha: float, slope: float) -> np.ndarray:
    """The smoothed step's foreground value h_f at signed distance x (segments; positive outside)."""
    return 0.5 - alpha * np.tanh(x / (2.0 * slope))


def _usable(vm: ViewpointModel, lines: _Lines, blocked: np.ndarray | None, scale: int, segments: int,
            img_shape: tuple[int, int], K: np.ndarray, min_clear: float = 0.75) -> np.ndarray:
    """(B, N) lines that can be trusted: in front, the whole line inside the image, the silhouette not thinner than
    the inner half of the line, the middle off other detections."""
    h, w = img_shape
    half = segments * scale / 2.0
    c, nrm = lines.centre, lines.normal
    a = c - half * nrm
    b = c + half * nrm
    inside = ((np.minimum(a[..., 0], b[..., 0]) >= 0) & (np.maximum(a[..., 0], b[..., 0]) <= w - 1)
              & (np.minimum(a[..., 1], b[..., 1]) >= 0) & (np.maximum(a[..., 1], b[..., 1]) <= h - 1))
    ok = lines.valid & inside
    # the step model holds only where the silhouette is object along the line's inner part and background along
    # its outer part (not across a thin part, a hole or a concavity)
    px_per_mm = K[0, 0] / np.maximum(lines.Xc[..., 2], 1e-6)
    need = min_clear * half
    ok &= vm.fg_dist[lines.view].astype(np.float64) * px_per_mm >= need
    ok &= vm.bg_dist[lines.view].astype(np.float64) * px_per_mm >= need
    if blocked is not None:
        x = np.clip(np.rint(c[..., 0]).astype(int), 0, w - 1)
        y = np.clip(np.rint(c[..., 1]).astype(int), 0, h - 1)
        ok &= ~blocked[y, x]
    return ok


def _jacobian(lines: _Lines, centre_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(B, N, 6) derivative of each contour point's image position along its normal (px) w.r.t. a rotation
    (rad, about the object's centre, camera frame) and a translation (mm, camera frame)."""
    Xc = lines.Xc
    z = np.maximum(Xc[..., 2], 1e-6)
    fx, fy = K[0, 0], K[1, 1]
    n = lines.normal
    # a = (du/dX)^T n: the 3-vector whose dot with a camera-frame displacement gives the move along the normal
    a = np.stack([fx * n[..., 0] / z, fy * n[..., 1] / z,
                  -(fx * n[..., 0] * Xc[..., 0] + fy * n[..., 1] * Xc[..., 1]) / (z * z)], -1)
    r = Xc - centre_cam[:, None, :]
    return np.concatenate([np.cross(r, a), a], -1)


def refine_region(img: ColourImage, K: np.ndarray, vm: ViewpointModel, R: np.ndarray, t: np.ndarray,
                  hist: Histograms, blocked: np.ndarray | None = None, mask: np.ndarray | None = None,
                  options: RegionOptions | None = None) -> tuple[np.ndarray, np.ndarray, Histograms]:
    """Refine B poses of one object against the image.

    Args:
        img: the quantised image; K: (3, 3) its intrinsics; vm: the object's viewpoint model.
        R: (B, 3, 3) ``cam_R_m2c``; t: (B, 3) ``cam_t_m2c`` mm: the starting poses (hypotheses).
        hist: (B, bins^3) histograms to start from (:meth:`Histograms.from_mask`); updated copies are returned.
        blocked: (H, W) bool pixels where the contour may be hidden (other detections' masks), or None.
        mask: (H, W) bool the detection's predicted mask: with ``options.mask_weight`` > 0 each pixel's colour
            log-odds get ``+-mask_weight`` inside / outside it (a second cue beside the colours), or None.
    Returns:
        (R (B, 3, 3), t (B, 3), histograms): the refined poses.
    """
    o = options or RegionOptions()
    R = np.array(R, np.float64, copy=True).reshape(-1, 3, 3)
    t = np.array(t, np.float64, copy=True).reshape(-1, 3)
    hist = Histograms(hist.fg.copy(), hist.bg.copy())
    B = len(R)
    sampler = _Sampler(img)
    centre = vm.centre.astype(np.float64)
    S = o.segments
    xk = np.arange(S) - S / 2.0 + 0.5  # segment centres, in segments, from the contour
    # candidate contour positions: between segments, keeping a few segments of context on either side
    dk = np.arange(-(S // 2) + 2, S // 2 - 1, dtype=np.float64)
    hf = _step(xk[None, :] - dk[:, None], o.alpha, o.slope)  # (D, S)
    reg = np.diag([o.reg_rotation] * 3 + [o.reg_translation] * 3)
    mask_sign = None
    if mask is not None and o.mask_weight > 0:
        mask_sign = np.where(np.asarray(mask, bool), o.mask_weight, -o.mask_weight).astype(np.float64)
    for scale in o.scales:
        for _ in range(o.iterations):
            lines = project_contour(vm, R, t, K)
            ok = _usable(vm, lines, blocked, scale, S, img.shape, K, o.min_clear)
            pts, off = _line_samples(lines, scale, S)
            bins, _ = sampler.bins_along(pts)
            prior = None
            if mask_sign is not None:
                prior = _read(mask_sign, pts)
            pf = _segment_posteriors(bins, hist, scale, S, prior)  # (B, N, S)
            pb = 1.0 - pf
            # log posterior of each candidate d: sum over segments of log(pf hf + pb hb)
            lik = pf[:, :, None, :] * hf[None, None] + pb[:, :, None, :] * (1.0 - hf[None, None])
            logp = np.log(np.maximum(lik, 1e-12)).sum(-1)  # (B, N, D)
            logp -= logp.max(-1, keepdims=True)
            p = np.exp(logp)
            p /= p.sum(-1, keepdims=True)
            mu = (p * dk).sum(-1)
            var = np.maximum((p * (dk - mu[..., None]) ** 2).sum(-1), o.min_variance)
            mu_px = mu * scale
            w = ok / (var * scale * scale)  # (B, N): 1 / variance in px^2, 0 for unused lines
            J = _jacobian(lines, R @ centre + t, K)  # (B, N, 6)
            H = np.einsum("bn,bni,bnj->bij", w, J, J) + reg[None]
            g = np.einsum("bn,bni,bn->bi", w, J, mu_px)
            enough = ok.sum(1) >= o.min_lines
            step = np.linalg.solve(H, g[..., None])[..., 0]
            step[~enough] = 0.0
            # bounded steps
            rn = np.linalg.norm(step[:, :3], axis=1, keepdims=True)
            step[:, :3] *= np.minimum(1.0, o.max_rotation_step / np.maximum(rn, 1e-12))
            tn = np.linalg.norm(step[:, 3:], axis=1, keepdims=True)
            lim = o.max_depth_step * np.abs(t[:, 2:3])
            step[:, 3:] *= np.minimum(1.0, lim / np.maximum(tn, 1e-12))
            Rot = _so3_exp(step[:, :3])
            c = R @ centre + t
            R = Rot @ R
            t = np.einsum("bij,bj->bi", Rot, t - c) + c + step[:, 3:]
            # the histograms from the lines at the new pose: inside the contour foreground, outside background
            _update_histograms(hist, img, vm, R, t, K, ok, o, sampler)
    return R, t, hist


def _update_histograms(hist: Histograms, img: ColourImage, vm: ViewpointModel, R: np.ndarray, t: np.ndarray,
                       K: np.ndarray, ok: np.ndarray, o: RegionOptions, sampler: _Sampler) -> None:
    if o.learn_rate <= 0:
        return
    lines = project_contour(vm, R, t, K)
    n = 2 * max(o.scales[-1], 1) * (o.segments // 2)
    off = np.arange(-n, n + 1, dtype=np.float64)
    pts = lines.centre[:, :, None, :] + off[None, None, :, None] * lines.normal[:, :, None, :]
    bins, inside = sampler.bins_along(pts)
    use = inside & ok[:, :, None]
    nb = img.bins ** 3
    for b in range(len(R)):
        fgm = use[b] & (off[None, :] < -o.hist_offset)
        bgm = use[b] & (off[None, :] > o.hist_offset)
        if fgm.sum() < 50 or bgm.sum() < 50:
            continue
        f = _normalise(np.bincount(bins[b][fgm], minlength=nb).astype(np.float64))
        g = _normalise(np.bincount(bins[b][bgm], minlength=nb).astype(np.float64))
        hist.fg[b] = (1 - o.learn_rate) * hist.fg[b] + o.learn_rate * f
        hist.bg[b] = (1 - o.learn_rate) * hist.bg[b] + o.learn_rate * g


def contour_score(img: ColourImage, K: np.ndarray, vm: ViewpointModel, R: np.ndarray, t: np.ndarray,
                  hist: Histograms, blocked: np.ndarray | None = None, scale: int = 2,
                  options: RegionOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
    """How well each pose's contour agrees with the image's colours.

    Args:
        R: (B, 3, 3), t: (B, 3) mm; hist: (B, bins^3) histograms (the same for all to compare hypotheses fairly).
    Returns:
        (score (B,), used (B,)): the mean over usable lines and their segments of ``p_f h_f + p_b h_b`` at the
        contour the pose implies (0.5 chance, up to 0.5 + alpha), and the fraction of lines that were usable.
    """
    o = options or RegionOptions()
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, 3)
    S = o.segments
    lines = project_contour(vm, R, t, K)
    ok = _usable(vm, lines, blocked, scale, S, img.shape, K, o.min_clear)
    pts, _ = _line_samples(lines, scale, S)
    bins, _ = _Sampler(img).bins_along(pts)
    pf = _segment_posteriors(bins, hist, scale, S)
    xk = np.arange(S) - S / 2.0 + 0.5
    hf = _step(xk, o.alpha, o.slope)
    agree = (pf * hf + (1.0 - pf) * (1.0 - hf)).mean(-1)  # (B, N)
    n_ok = ok.sum(1)
    score = np.where(n_ok > 0, (agree * ok).sum(1) / np.maximum(n_ok, 1), 0.0)
    return score, n_ok / ok.shape[1]


def silhouette_iou(vm: ViewpointModel, R: np.ndarray, t: np.ndarray, K: np.ndarray, mask: np.ndarray,
                   box: np.ndarray, blocked: np.ndarray | None = None) -> np.ndarray:
    """IoU of each pose's silhouette (its view's contour loops, filled) with ``mask`` (H, W) bool, in a window
    around ``box`` and the silhouettes; pixels in ``blocked`` (other detections) count for neither. (B,) float."""
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, 3)
    lines = project_contour(vm, R, t, K)
    h, w = mask.shape
    out = np.zeros(len(R))
    for b in range(len(R)):
        c = lines.centre[b]
        if not lines.valid[b].all():
            continue
        x1 = int(np.floor(min(c[:, 0].min(), box[0]))) - 2
        y1 = int(np.floor(min(c[:, 1].min(), box[1]))) - 2
        x2 = int(np.ceil(max(c[:, 0].max(), box[2]))) + 3
        y2 = int(np.ceil(max(c[:, 1].max(), box[3]))) + 3
        X1, Y1, X2, Y2 = max(0, x1), max(0, y1), min(w, x2), min(h, y2)
        if X2 <= X1 or Y2 <= Y1:
            continue
        sil = np.zeros((Y2 - Y1, X2 - X1), np.uint8)
        loops = vm.loop[lines.view[b]]
        polys = [np.round(c[loops == k] - [X1, Y1]).astype(np.int32) for k in np.unique(loops)]
        cv2.fillPoly(sil, [p for p in polys if len(p) >= 3], 1)
        m = mask[Y1:Y2, X1:X2]
        s = sil > 0
        if blocked is not None:
            free = ~blocked[Y1:Y2, X1:X2] | m
            s = s & free
        inter = (s & m).sum()
        union = (s | m).sum()
        out[b] = inter / union if union else 0.0
    return out
