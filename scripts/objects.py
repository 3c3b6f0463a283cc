"""The procedural bundled objects of ``assets/objects`` (BOP models layout): the script that made them, kept
outside the library (nothing at run time needs it).

``python scripts/objects.py --out assets/objects [--preview docs/objects.png]`` writes
``obj_000001.ply`` ... (binary PLY: ``x y z`` mm, ``nx ny nz``, ``red green blue`` uchar) and
``models_info.json`` (diameter, extents, declared symmetries, a human ``name``). The output is deterministic:
the same bytes on every run (no randomness except fixed-seed generators, no timestamps).

Every object is built from *parts*: regular (u, v) grids of vertices on a parametric surface (surfaces of
revolution, bilinear box faces, ellipsoids, swept tubes). A grid gives consistently wound triangles for free;
each face is then oriented by an outward hint so normals point out of the material. Parts are not merged, so
creases between parts (box edges, can rims) stay sharp in the per-part smooth vertex normals. Prints (letters,
stripes, logos) are drawn with OpenCV into an image per part and sampled at the vertex (u, v); the grids are
dense enough (1-2 mm) for the prints to survive as per-vertex colours.

All objects stand on z = min_z (up is +z) and the model origin is the centre of the axis-aligned bounding box.
Object 4 (bottle) is continuously symmetric about z (geometry and bands); object 7 (domino) is symmetric under a
180 degree rotation about z; every other object has no symmetry (handles, logos, asymmetric print).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from deep6dpose.data import bop
from deep6dpose.fileio import atomic_write_bytes

# A colour spec of a part: an RGB triple, an (H, W, 3) uint8 print image sampled at the vertex (u, v), or a
# function (u, v, P) -> (nv, nu, 3) RGB of the grid's parameters and positions (mm).
ColorSpec = tuple | np.ndarray | Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]

OBJECT_NAMES: dict[int, str] = {
    1: "mug",
    2: "soda can",
    3: "cereal box",
    4: "shampoo bottle",
    5: "rubber duck",
    6: "power drill",
    7: "domino",
    8: "toy car",
}
CONTINUOUS_SYMMETRIC = {4}  # rotation about the model z axis through the origin
DISCRETE_SYMMETRIC = {7}  # 180 degrees about the model z axis

_FONT = cv2.FONT_HERSHEY_DUPLEX
_FONT_BOLD = cv2.FONT_HERSHEY_TRIPLEX


# ----------------------------------------------------------------------------------------------------------------
# Parts: gridded parametric surfaces
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class Part:
    """One smooth piece of an object surface.

    Attributes:
        vertices: (N, 3) float64, millimetres.
        faces: (M, 3) int64, counter-clockwise seen from outside (the right-hand normal points out).
        colors: (N, 3) float64 RGB in [0, 255].
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray


def _colors_of(spec: ColorSpec, u: np.ndarray, v: np.ndarray, P: np.ndarray, wrap_u: bool) -> np.ndarray:
    """Evaluate a colour spec on a grid: (nv, nu) parameters u, v in [0, 1], positions P (nv, nu, 3) -> (nv, nu, 3)."""
    if callable(spec):
        return np.asarray(spec(u, v, P), dtype=np.float64)
    arr = np.asarray(spec)
    if arr.ndim == 1:
        return np.broadcast_to(arr.astype(np.float64), u.shape + (3,)).copy()
    return _sample_image(arr, u, v, wrap_u)


def _sample_image(img: np.ndarray, u: np.ndarray, v: np.ndarray, wrap_u: bool) -> np.ndarray:
    """Bilinearly sample a print image at (u, v): u left to right, v bottom (0) to top (1).

    The image is first area-resampled to the grid's own resolution so fine print is averaged (anti-aliased)
    instead of aliased by point sampling. Wrapped grids (u = j / n) and open grids (u = j / (n - 1)) hit pixel
    centres, which keeps a symmetric print symmetric after sampling.
    """
    nv, nu = u.shape
    img = np.asarray(img, dtype=np.float32)
    h, w = img.shape[:2]
    interp = cv2.INTER_AREA if (nu < w or nv < h) else cv2.INTER_LINEAR
    small = cv2.resize(img, (nu, nv), interpolation=interp)
    x = (u * nu if wrap_u else u * (nu - 1)).astype(np.float32)
    y = np.clip((1.0 - v) * (nv - 1), 0, nv - 1).astype(np.float32)
    border = cv2.BORDER_WRAP if wrap_u else cv2.BORDER_REPLICATE
    return cv2.remap(small, x, y, interpolation=cv2.INTER_LINEAR, borderMode=border).astype(np.float64)


def _grid_part(P: np.ndarray, colors: np.ndarray, hint: np.ndarray, wrap_u: bool = False) -> Part:
    """Triangulate a (nv, nu) grid of points into a part whose faces point along ``hint``.

    Args:
        P: (nv, nu, 3) positions, mm.
        colors: (nv, nu, 3) RGB.
        hint: (nv, nu, 3) or (3,) outward directions; each face is wound so its normal agrees with the mean hint
            of its corners (analytic normals of the surface, or position minus an interior point).
        wrap_u: the last column connects back to the first (closed around u, no duplicated seam).
    Returns:
        :class:`Part` without degenerate (zero-area) faces and unreferenced vertices.
    """
    nv, nu = P.shape[:2]
    idx = np.arange(nv * nu).reshape(nv, nu)
    c0 = idx[:-1, :] if wrap_u else idx[:-1, :-1]
    c1 = np.roll(idx, -1, axis=1)[:-1, :] if wrap_u else idx[:-1, 1:]
    d0 = idx[1:, :] if wrap_u else idx[1:, :-1]
    d1 = np.roll(idx, -1, axis=1)[1:, :] if wrap_u else idx[1:, 1:]
    faces = np.concatenate(
        [np.stack([c0, c1, d1], -1).reshape(-1, 3), np.stack([c0, d1, d0], -1).reshape(-1, 3)], axis=0
    )
    V = P.reshape(-1, 3).astype(np.float64)
    H = np.broadcast_to(np.asarray(hint, dtype=np.float64), P.shape).reshape(-1, 3)
    n = np.cross(V[faces[:, 1]] - V[faces[:, 0]], V[faces[:, 2]] - V[faces[:, 0]])
    area2 = np.linalg.norm(n, axis=1)
    keep = area2 > 1e-9 * max(1.0, float(np.ptp(V, axis=0).max()) ** 2)
    faces, n = faces[keep], n[keep]
    flip = np.einsum("ij,ij->i", n, H[faces].sum(1)) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    used = np.unique(faces)
    remap = np.full(len(V), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return Part(V[used], remap[faces], colors.reshape(-1, 3)[used].astype(np.float64))


def _transformed(parts: Sequence[Part], R: np.ndarray, t: Sequence[float] = (0.0, 0.0, 0.0)) -> list[Part]:
    """Parts moved by ``x -> R @ x + t`` (R a proper rotation, so the winding stays outward)."""
    R = np.asarray(R, dtype=np.float64)
    return [Part(p.vertices @ R.T + np.asarray(t, float), p.faces, p.colors) for p in parts]


def _steps(length: float, step: float, minimum: int = 2) -> int:
    """Number of grid samples covering ``length`` mm at about ``step`` mm spacing."""
    return max(minimum, int(math.ceil(length / step)) + 1)


def _line(p0: Sequence[float], p1: Sequence[float], step: float = 1.5) -> np.ndarray:
    """Profile polyline (k, 2) of (r, z) points from p0 to p1 (mm)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    k = _steps(float(np.linalg.norm(p1 - p0)), step)
    return p0 + np.linspace(0.0, 1.0, k)[:, None] * (p1 - p0)


def _arc(center: Sequence[float], radius: float, a0: float, a1: float, step: float = 1.5) -> np.ndarray:
    """Profile arc (k, 2) of (r, z) points, angles in degrees measured from +r towards +z."""
    k = _steps(abs(math.radians(a1 - a0)) * radius, step, minimum=3)
    a = np.radians(np.linspace(a0, a1, k))
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], -1)


def _revolve(profile: Sequence[tuple[np.ndarray, ColorSpec]], n_theta: int) -> list[Part]:
    """Surface of revolution about +z, one part per profile segment (so corners between segments stay sharp).

    Args:
        profile: segments of (r, z) polylines (k, 2) in mm, traversed counter-clockwise in the (r, z) half plane
            (from the axis at the bottom, up the outside, back to the axis at the top): the outward normal of a
            segment with tangent (dr, dz) is then (dz, -dr). Each segment's colour spec sees u = theta / 2 pi
            (theta from +x towards +y) and v = normalised arc length along the segment.
        n_theta: samples around the axis.
    """
    theta = 2.0 * math.pi * np.arange(n_theta) / n_theta
    cos, sin = np.cos(theta), np.sin(theta)
    parts = []
    for rz, spec in profile:
        rz = np.asarray(rz, float)
        r, z = rz[:, 0], rz[:, 1]
        d = np.gradient(rz, axis=0)
        nr, nz = d[:, 1], -d[:, 0]
        P = np.stack([r[:, None] * cos, r[:, None] * sin, np.broadcast_to(z[:, None], (len(r), n_theta))], -1)
        hint = np.stack([nr[:, None] * cos, nr[:, None] * sin, np.broadcast_to(nz[:, None], P.shape[:2])], -1)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(rz, axis=0), axis=1))])
        v = np.broadcast_to((s / max(s[-1], 1e-9))[:, None], P.shape[:2])
        u = np.broadcast_to((theta / (2 * math.pi))[None, :], P.shape[:2])
        parts.append(_grid_part(P, _colors_of(spec, u, v, P, wrap_u=True), hint, wrap_u=True))
    return parts


def _ellipsoid(
    center: Sequence[float],
    radii: Sequence[float],
    n_u: int,
    n_v: int,
    spec: ColorSpec,
    deform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Part:
    """Ellipsoid (optionally deformed by ``deform(P) -> P``) with u around z and v from the south pole up."""
    theta = 2.0 * math.pi * np.arange(n_u) / n_u
    phi = np.linspace(0.0, math.pi, n_v)
    T, F = np.meshgrid(theta, phi)
    c = np.asarray(center, float)
    P = c + np.stack([radii[0] * np.sin(F) * np.cos(T), radii[1] * np.sin(F) * np.sin(T), -radii[2] * np.cos(F)], -1)
    if deform is not None:
        P = deform(P)
    u, v = T / (2 * math.pi), F / math.pi
    return _grid_part(P, _colors_of(spec, u, v, P, wrap_u=True), P - c, wrap_u=True)


def _tube(curve: np.ndarray, normal: np.ndarray, binormal: np.ndarray, a: float, b: float, n_around: int,
          spec: ColorSpec) -> Part:
    """Tube of elliptical cross-section (semi-axes a along ``normal``, b along ``binormal``, mm) swept along a
    curve (k, 3); ends stay open (they are buried in another part)."""
    phi = 2.0 * math.pi * np.arange(n_around) / n_around
    cph, sph = np.cos(phi)[None, :, None], np.sin(phi)[None, :, None]
    N, B = normal[:, None, :], binormal[:, None, :]
    P = curve[:, None, :] + a * cph * N + b * sph * B
    hint = cph / a * N + sph / b * B
    u = np.broadcast_to((phi / (2 * math.pi))[None, :], P.shape[:2])
    v = np.broadcast_to(np.linspace(0, 1, len(curve))[:, None], P.shape[:2])
    return _grid_part(P, _colors_of(spec, u, v, P, wrap_u=True), hint, wrap_u=True)


# Corner indices (bit 0: +x, bit 1: +y, bit 2: +z) of each face at (u, v) = (0, 0), (1, 0), (0, 1), (1, 1), chosen
# so that u runs left to right and v bottom to top seen from outside, with the top face's v along +y and the
# bottom face's v along -y. Prints therefore read correctly from outside.
_HEXA_FACES = {
    "+x": (1, 3, 5, 7), "-x": (2, 0, 6, 4), "+y": (3, 2, 7, 6), "-y": (0, 1, 4, 5), "+z": (4, 5, 6, 7), "-z": (2, 3, 0, 1),
}


def _hexa(corners: np.ndarray, specs: dict[str, ColorSpec], step: float | dict[str, float] = 2.0) -> list[Part]:
    """A hexahedron (box, or any convex 8-corner solid) with one bilinear grid part per face.

    Args:
        corners: (8, 3) mm, index bits (x, y, z) as in ``_HEXA_FACES``.
        specs: colour spec per face name ``"+x"``, ``"-x"``, ... (missing faces are skipped: buried faces).
        step: grid spacing in mm, one value or per face.
    """
    corners = np.asarray(corners, float)
    parts = []
    for name, (i00, i10, i01, i11) in _HEXA_FACES.items():
        if name not in specs:
            continue
        c00, c10, c01, c11 = corners[[i00, i10, i01, i11]]
        st = step[name] if isinstance(step, dict) else step
        nu = _steps(max(np.linalg.norm(c10 - c00), np.linalg.norm(c11 - c01)), st)
        nv = _steps(max(np.linalg.norm(c01 - c00), np.linalg.norm(c11 - c10)), st)
        U, Vv = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv))
        w = [((1 - U) * (1 - Vv))[..., None], (U * (1 - Vv))[..., None], ((1 - U) * Vv)[..., None], (U * Vv)[..., None]]
        P = w[0] * c00 + w[1] * c10 + w[2] * c01 + w[3] * c11
        hint = np.cross(c10 - c00 + c11 - c01, c01 - c00 + c11 - c10)
        parts.append(_grid_part(P, _colors_of(specs[name], U, Vv, P, wrap_u=False), hint))
    return parts


def _box_corners(lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box [lo, hi] (mm) in ``_HEXA_FACES`` bit order."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return np.array([[hi[0] if i & 1 else lo[0], hi[1] if i & 2 else lo[1], hi[2] if i & 4 else lo[2]] for i in range(8)])


# ----------------------------------------------------------------------------------------------------------------
# Print images (cv2 drawing; RGB tuples)
# ----------------------------------------------------------------------------------------------------------------


def _canvas(w: int, h: int, rgb: Sequence[int]) -> np.ndarray:
    img = np.empty((h, w, 3), np.uint8)
    img[:] = rgb
    return img


def _text(img: np.ndarray, text: str, center: tuple[float, float], height: float, rgb: Sequence[int],
          thickness: int | None = None, font: int = _FONT_BOLD, max_width: float | None = None) -> None:
    """Draw ``text`` centred at ``center`` (fractions of width, height) with cap height ``height`` (fraction of H)."""
    h, w = img.shape[:2]
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, 1)
    scale = height * h / th
    if max_width is not None:
        scale = min(scale, max_width * w / tw)
    thickness = thickness if thickness is not None else max(1, int(round(scale * 2.2)))
    (tw, th), _ = cv2.getTextSize(text, font, scale, thickness)
    org = (int(round(center[0] * w - tw / 2)), int(round(center[1] * h + th / 2)))
    cv2.putText(img, text, org, font, scale, tuple(int(c) for c in rgb), thickness, cv2.LINE_AA)


def _barcode(img: np.ndarray, x0: int, y0: int, w: int, h: int, seed: int) -> None:
    """A white patch with black bars of pseudo-random widths (fixed seed: deterministic)."""
    cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), (255, 255, 255), -1)
    rng = np.random.default_rng(seed)
    x = x0 + w // 12
    while x < x0 + w - w // 12:
        bw = int(rng.integers(1, 4)) * max(1, w // 60)
        if rng.random() < 0.55:
            cv2.rectangle(img, (x, y0 + h // 10), (x + bw - 1, y0 + h - h // 10), (20, 20, 20), -1)
        x += bw


# ----------------------------------------------------------------------------------------------------------------
# The objects
# ----------------------------------------------------------------------------------------------------------------


def _mug() -> list[Part]:
    """Ceramic mug (r 40 mm, h 95 mm) with a handle at +x and a red logo and a slogan printed on its side."""
    R, H, wall, floor = 40.0, 95.0, 4.5, 7.0
    cream, navy = (244, 238, 222), (28, 52, 110)
    side = _canvas(1600, 590, cream)
    side[18:42] = navy  # a band under the rim
    # a "dipped" navy lower quarter: upside down the mug reads differently, not only by its floor
    xs = np.arange(side.shape[1])
    edge = (450 + 12 * np.sin(xs / side.shape[1] * 2 * math.pi * 6)).astype(int)
    for x in xs:
        side[edge[x]:, x] = navy
    # logo opposite the handle (u = 0.5): red disc with "6D" and a caption
    cv2.circle(side, (800, 270), 150, (205, 35, 40), -1, cv2.LINE_AA)
    cv2.circle(side, (800, 270), 150, navy, 10, cv2.LINE_AA)
    _text(side, "6D", (0.5, 0.455), 0.28, (255, 255, 255), font=_FONT_BOLD)
    _text(side, "POSE CAFE", (0.5, 0.7), 0.07, navy, font=_FONT_BOLD, max_width=0.2)
    # slogan on the -y side (u = 0.75), stars on the +y side (u = 0.25)
    _text(side, "I <3", (0.75, 0.35), 0.16, (205, 35, 40))
    _text(side, "MONDAYS", (0.75, 0.62), 0.12, navy, max_width=0.2)
    for k, (x, y) in enumerate([(340, 200), (420, 330), (300, 420), (460, 160)]):
        cv2.circle(side, (x, y), 26 + 6 * k, (60 + 40 * k, 150, 70), -1, cv2.LINE_AA)
    inner = (92, 120, 170)
    profile = [
        (_line((0, 0), (R - 4, 0), 4.0), (215, 205, 185)),
        (_arc((R - 4, 4), 4, -90, 0, 1.5), navy),
        (_line((R, 4), (R, H - 2), 1.4), side),
        (_arc((R - wall / 2, H - 2), wall / 2, 0, 180, 1.0), cream),
        (_line((R - wall, H - 2), (R - wall, floor), 3.0), inner),
        (_line((R - wall, floor), (0, floor), 4.0), inner),
    ]
    parts = _revolve(profile, n_theta=176)
    # handle: a D-shaped elliptical arc in the xz plane whose ends are buried in the wall
    a_deg = np.linspace(-90, 90, 64)
    a = np.radians(a_deg)
    cx, cz, ax, az = R - wall / 2, H * 0.52, 26.0, 30.0
    curve = np.stack([cx + ax * np.cos(a), np.zeros_like(a), cz + az * np.sin(a)], -1)
    tangent = np.stack([-ax * np.sin(a), np.zeros_like(a), az * np.cos(a)], -1)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    binormal = np.tile([0.0, 1.0, 0.0], (len(a), 1))
    normal = np.cross(binormal, tangent)
    normal *= np.sign(np.einsum("ij,ij->i", normal, curve - [cx, 0, cz]))[:, None]  # away from the arc centre
    parts.append(_tube(curve, normal, binormal, 2.2, 7.0, 20, cream))
    return parts


def _soda_can() -> list[Part]:
    """330 ml can (r 33 mm, h 122 mm): red label with a white wave and "FIZZ", aluminium lid with a pull tab."""
    R = 33.0
    alu, alu_dark = (196, 198, 204), (150, 152, 160)
    # two-tone label (red front half with the brand, white back half with the small print): turning the can
    # about its axis changes what is seen, which a one-colour label would hide
    label = _canvas(1660, 740, (196, 18, 34))
    label[:, 830:] = (244, 244, 246)
    xs = np.arange(1660)
    wave_top = (330 + 60 * np.sin(xs / 1660 * 2 * math.pi * 2)).astype(int)
    for x in xs:
        label[wave_top[x]: wave_top[x] + 95, x] = (255, 255, 255) if x < 830 else (196, 18, 34)
        label[wave_top[x] + 95: wave_top[x] + 118, x] = (250, 200, 40)
    _text(label, "FIZZ", (0.25, 0.3), 0.2, (255, 255, 255), font=_FONT_BOLD, max_width=0.3)
    _text(label, "COLA", (0.25, 0.75), 0.11, (255, 255, 255), font=_FONT_BOLD, max_width=0.2)
    _text(label, "zero sugar", (0.7, 0.22), 0.06, (196, 18, 34), font=_FONT, max_width=0.16)
    cv2.rectangle(label, (1140, 470), (1400, 700), (255, 255, 255), -1)
    cv2.rectangle(label, (1140, 470), (1400, 700), (40, 40, 40), 3)
    for k in range(6):
        cv2.line(label, (1160, 500 + 32 * k), (1380, 500 + 32 * k), (40, 40, 40), 4)
    _barcode(label, 1460, 480, 160, 200, seed=2)
    _text(label, "330 ml", (0.62, 0.9), 0.05, (196, 18, 34), font=_FONT)

    def lid(u: np.ndarray, v: np.ndarray, P: np.ndarray) -> np.ndarray:
        # the opening (a dark rounded slot) sits on +x of the lid, the rivet at the centre
        c = np.broadcast_to(np.asarray(alu, float), P.shape).copy()
        slot = ((P[..., 0] - 16.0) / 7.5) ** 2 + (P[..., 1] / 9.0) ** 2 < 1
        c[slot] = (95, 97, 104)
        c[np.hypot(P[..., 0], P[..., 1]) < 3.0] = alu_dark
        return c

    profile = [
        (_line((0, 7), (24, 1.2), 2.0), alu_dark),
        (_arc((26, 1.5), 2.0, 190, 360, 1.0), alu),
        (_line((28, 1.5), (R, 11), 1.2), alu),
        (_line((R, 11), (R, 106), 1.2), label),
        (_line((R, 106), (27.0, 117.5), 1.2), alu),
        (_arc((26.3, 119.2), 1.8, -60, 180, 0.8), alu),
        (_line((24.5, 119.2), (24.5, 117.0), 0.8), alu),
        (_line((24.5, 117.0), (0, 117.0), 1.2), lid),
    ]
    parts = _revolve(profile, n_theta=168)
    # pull tab: a flat plate lying on the lid, pointing to -x from the rivet
    parts.append(_ellipsoid((-6.0, 0.0, 118.0), (13.0, 7.5, 1.0), 28, 10, alu_dark))
    return parts


def _cereal_box() -> list[Part]:
    """Cereal box 130 x 50 x 190 mm: a different print on every face (title, bowl, maze, nutrition, barcode)."""
    W, D, H = 130.0, 50.0, 190.0
    front = _canvas(650, 950, (252, 200, 30))
    cv2.rectangle(front, (0, 0), (650, 170), (200, 30, 40), -1)
    _text(front, "CRUNCHY", (0.5, 0.09), 0.09, (255, 255, 255), max_width=0.85)
    _text(front, "OATS", (0.5, 0.3), 0.14, (120, 30, 20), max_width=0.9)
    cv2.ellipse(front, (325, 700), (230, 95), 0, 0, 180, (240, 240, 250), -1, cv2.LINE_AA)
    cv2.ellipse(front, (325, 640), (250, 60), 0, 0, 360, (40, 90, 170), -1, cv2.LINE_AA)
    rng = np.random.default_rng(3)
    for _ in range(28):
        x, y = int(rng.integers(130, 520)), int(rng.integers(600, 670))
        cv2.circle(front, (x, y), int(rng.integers(14, 24)), (190, 120, 50), -1, cv2.LINE_AA)
    cv2.circle(front, (545, 460), 80, (40, 160, 60), -1, cv2.LINE_AA)
    _text(front, "NEW!", (545 / 650, 460 / 950), 0.035, (255, 255, 255), max_width=0.2)
    cv2.rectangle(front, (0, 860), (650, 950), (40, 90, 170), -1)
    _text(front, "whole grain", (0.5, 0.955), 0.035, (255, 255, 255), font=_FONT, max_width=0.8)

    back = _canvas(650, 950, (120, 190, 235))
    _text(back, "MAZE GAME", (0.5, 0.08), 0.06, (20, 40, 120), max_width=0.85)
    cv2.rectangle(back, (65, 160), (585, 760), (255, 255, 255), -1)
    rng = np.random.default_rng(4)
    for i in range(9):
        for j in range(11):
            x, y = 65 + i * 65, 160 + j * 60
            if rng.random() < 0.5:
                cv2.line(back, (x, y), (x + 65, y), (20, 20, 20), 7)
            else:
                cv2.line(back, (x, y), (x, y + 60), (20, 20, 20), 7)
    cv2.circle(back, (100, 190), 20, (220, 40, 40), -1)
    cv2.rectangle(back, (0, 820), (650, 950), (252, 200, 30), -1)
    _text(back, "play & win", (0.5, 0.93), 0.05, (120, 30, 20), max_width=0.8)

    side_r = _canvas(250, 950, (255, 255, 255))
    cv2.rectangle(side_r, (0, 0), (250, 120), (200, 30, 40), -1)
    _text(side_r, "NUTRITION", (0.5, 0.065), 0.035, (255, 255, 255), max_width=0.9)
    for k in range(14):
        y = 170 + 48 * k
        cv2.line(side_r, (20, y), (230, y), (30, 30, 30), 6 if k % 4 == 0 else 3)
        cv2.rectangle(side_r, (20, y + 12), (20 + 40 + (k * 37) % 150, y + 30), (90, 90, 90), -1)
    side_l = _canvas(250, 950, (240, 120, 30))
    for k in range(7):
        cv2.rectangle(side_l, (0, 60 + 130 * k), (250, 110 + 130 * k), (252, 200, 30), -1)
    _text(side_l, "OATS", (0.5, 0.5), 0.05, (120, 30, 20), max_width=0.9)
    top = _canvas(650, 250, (252, 200, 30))
    _text(top, "OPEN HERE", (0.42, 0.5), 0.25, (200, 30, 40), max_width=0.65)
    cv2.arrowedLine(top, (520, 200), (600, 60), (200, 30, 40), 14, cv2.LINE_AA, tipLength=0.35)
    bottom = _canvas(650, 250, (190, 160, 120))
    _barcode(bottom, 60, 40, 260, 170, seed=5)
    _text(bottom, "500 g", (0.75, 0.5), 0.25, (60, 40, 20))
    specs = {"-y": front, "+y": back, "+x": side_r, "-x": side_l, "+z": top, "-z": bottom}
    steps = {"-y": 1.7, "+y": 1.9, "+x": 2.0, "-x": 2.4, "+z": 2.0, "-z": 2.6}
    return _hexa(_box_corners((0, 0, 0), (W, D, H)), specs, steps)


def _bottle() -> list[Part]:
    """Shampoo bottle (r 34 mm, h 212 mm): smooth body of revolution printed with horizontal bands only, so it is
    continuously symmetric about its axis in shape and colour."""
    R = 34.0

    def bands(stops: Sequence[tuple[float, tuple[int, int, int]]]) -> Callable:
        # colour as a function of the profile parameter v only: invariant under rotation about the axis
        def f(u: np.ndarray, v: np.ndarray, P: np.ndarray) -> np.ndarray:
            out = np.empty(v.shape + (3,))
            for v0, rgb in stops:
                out[v >= v0] = rgb
            return out
        return f

    body = bands([(0.0, (236, 240, 246)), (0.16, (30, 110, 190)), (0.2, (236, 240, 246)), (0.24, (30, 110, 190)),
                  (0.3, (255, 210, 60)), (0.33, (30, 110, 190)), (0.72, (255, 210, 60)), (0.75, (30, 110, 190)),
                  (0.8, (236, 240, 246)), (0.86, (30, 110, 190)), (0.9, (236, 240, 246))])
    white, cap = (236, 240, 246), (200, 40, 90)
    shoulder = bands([(0.0, white), (0.45, (150, 200, 235)), (0.55, white)])
    cap_side = bands([(0.0, cap), (0.3, (235, 120, 160)), (0.4, cap), (0.6, (235, 120, 160)), (0.7, cap)])
    profile = [
        (_line((0, 4), (R - 6, 0.5), 3.0), (200, 205, 215)),
        (_arc((R - 6, 6.5), 6.0, -90, 0, 1.5), white),
        (_line((R, 6.5), (R, 140), 1.5), body),
        (_arc((R - 16, 140), 16.0, 0, 75, 1.5), shoulder),
        (_line((R - 16 + 16 * math.cos(math.radians(75)), 140 + 16 * math.sin(math.radians(75))), (14, 168), 1.5), white),
        (_line((14, 168), (14, 176), 1.5), white),
        (_line((14, 176), (17, 178), 1.0), cap),
        (_line((17, 178), (17, 208), 1.5), cap_side),
        (_arc((14, 208), 3.0, 0, 90, 1.0), cap),
        (_line((14, 211), (0, 211), 2.0), bands([(0.0, (235, 120, 160)), (0.5, cap)])),
    ]
    return _revolve(profile, n_theta=120)


def _rubber_duck() -> list[Part]:
    """Rubber duck: yellow body with a raised tail and painted wings, round head, orange beak, black eyes."""
    yellow = np.array([252, 212, 30], float)
    bc, br = np.array([0.0, 0.0, 38.0]), np.array([56.0, 42.0, 36.0])

    def body_deform(P: np.ndarray) -> np.ndarray:
        P = P.copy()
        xn, zn = (P[..., 0] - bc[0]) / br[0], (P[..., 2] - bc[2]) / br[2]
        P[..., 2] += 30.0 * np.clip(-xn - 0.35, 0, None) ** 2 * np.clip(zn + 0.3, 0, None)  # tail sweeps up
        P[..., 2] = np.maximum(P[..., 2], 6.0)  # flat bottom so it stands
        return P

    def body_colors(u: np.ndarray, v: np.ndarray, P: np.ndarray) -> np.ndarray:
        shade = 0.86 + 0.14 * np.clip((P[..., 2] - 6) / 60, 0, 1)
        c = yellow * shade[..., None]
        wing = (((P[..., 0] + 8) / 30) ** 2 + ((P[..., 2] - 52 + 0.25 * (P[..., 0] + 8)) / 13) ** 2 < 1) & (np.abs(P[..., 1]) > 22)
        c[wing] = (240, 160, 20)
        rim = (((P[..., 0] + 8) / 33) ** 2 + ((P[..., 2] - 52 + 0.25 * (P[..., 0] + 8)) / 16) ** 2 < 1) & ~wing & (np.abs(P[..., 1]) > 22)
        c[rim] = (200, 120, 10)
        c[P[..., 2] < 8] = (210, 170, 20)
        # a small printed heart on the chest (+x, -y side)
        d = np.hypot((P[..., 0] - 44) / 6, (P[..., 2] - 40) / 6)
        c[(d < 1) & (P[..., 1] < -5) & (P[..., 1] > -22)] = (220, 40, 50)
        return c

    hc, hr = np.array([30.0, 0.0, 90.0]), 28.0
    parts = [
        _ellipsoid(bc, br, 128, 64, body_colors, deform=body_deform),
        _ellipsoid(hc, (hr, hr * 0.95, hr), 96, 48, lambda u, v, P: yellow * (0.93 + 0.07 * (P[..., 2:3] - 62) / 56)),
    ]

    def beak_colors(u: np.ndarray, v: np.ndarray, P: np.ndarray) -> np.ndarray:
        c = np.broadcast_to(np.array([250, 120, 20], float), P.shape).copy()
        c[np.abs(P[..., 2] - 84.0) < 0.8] = (170, 60, 10)  # the mouth line
        return c

    parts.append(_ellipsoid((hc[0] + 25, 0.0, 84.0), (17.0, 13.0, 6.0), 48, 20, beak_colors))
    for s in (-1.0, 1.0):
        d = np.array([0.62, 0.52 * s, 0.58])
        d /= np.linalg.norm(d)
        ec = hc + (hr - 2.5) * d

        def eye_colors(u: np.ndarray, v: np.ndarray, P: np.ndarray, ec=ec, d=d) -> np.ndarray:
            c = np.broadcast_to(np.array([20, 20, 25], float), P.shape).copy()
            hl = (P - ec) / 5.5 @ (d + np.array([0.0, 0.0, 0.6])) / np.linalg.norm(d + [0, 0, 0.6]) > 0.75
            c[hl] = (250, 250, 250)
            return c

        parts.append(_ellipsoid(ec, (5.5, 5.5, 5.5), 24, 12, eye_colors))
    return parts


def _power_drill() -> list[Part]:
    """Cordless drill: yellow and black barrel along +x with printed "D6D 18V", grey chuck, bit, black grip with a
    red trigger, battery pack."""
    yellow, black, grey = (250, 190, 20), (32, 32, 34), (150, 152, 158)
    axis_z = 124.0
    # barrel print: rows = position along the barrel (top row = front), columns = angle around it
    tex = _canvas(720, 540, yellow)
    tex[430:] = black  # back cap and vents
    for k in range(5):
        cv2.rectangle(tex, (120 + 90 * k, 460), (150 + 90 * k, 520), (80, 80, 80), -1)
        cv2.rectangle(tex, (480 + 40 * k, 460), (495 + 40 * k, 520), (80, 80, 80), -1)
    tex[:40] = black  # the front collar
    tex[:, 300:420] = black  # a black stripe along the top (angle 180 deg = up)
    for side, rot in ((0.25, cv2.ROTATE_90_CLOCKWISE), (0.75, cv2.ROTATE_90_COUNTERCLOCKWISE)):
        band = _canvas(360, 150, yellow)
        _text(band, "D6D", (0.33, 0.5), 0.5, black, max_width=0.5)
        _text(band, "18V", (0.8, 0.5), 0.35, (200, 30, 30), max_width=0.3)
        band = cv2.rotate(band, rot)
        x0 = int(side * 720) - 75
        tex[60:420, x0:x0 + 150] = band
    L0, L1, Rb = -58.0, 45.0, 21.0
    barrel = [
        (_line((0, L0), (Rb - 6, L0), 2.0), black),
        (_arc((Rb - 6, L0 + 6), 6.0, -90, 0, 1.2), black),
        (_line((Rb, L0 + 6), (Rb, L1), 1.3), tex),
        (_line((Rb, L1), (15, L1 + 2), 1.2), black),
        (_line((15, L1 + 2), (0, L1 + 2), 2.0), black),
    ]

    def chuck_colors(u: np.ndarray, v: np.ndarray, P: np.ndarray) -> np.ndarray:
        c = np.broadcast_to(np.asarray(grey, float), P.shape).copy()
        ribs = (np.floor(u * 24) % 2 == 0) & (v < 0.7)
        c[ribs] = (60, 60, 64)
        return c

    chuck = [
        (_line((0, L1 + 2), (14, L1 + 2), 2.0), black),
        (_line((14, L1 + 2), (14, L1 + 30), 1.2), chuck_colors),
        (_line((14, L1 + 30), (7, L1 + 40), 1.0), (185, 187, 192)),
        (_line((7, L1 + 40), (0, L1 + 40), 1.0), (120, 120, 125)),
    ]

    def bit_colors(u: np.ndarray, v: np.ndarray, P: np.ndarray) -> np.ndarray:
        c = np.broadcast_to(np.array([205, 205, 212], float), P.shape).copy()
        c[((u * 2 + v * 5) % 1.0) < 0.35] = (110, 110, 118)  # the flute spiral
        return c

    bit = [(_line((3.5, L1 + 38), (3.5, L1 + 75), 1.2), bit_colors), (_line((3.5, L1 + 75), (0, L1 + 80), 1.0), bit_colors)]
    z_to_x = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # +90 deg about y: model z -> +x
    parts = _transformed(_revolve(barrel, 96) + _revolve(chuck, 64) + _revolve(bit, 24), z_to_x, (0, 0, axis_z))
    # grip: a rounded-square tube from inside the battery up into the barrel, slanting back at the bottom
    k, n = 50, 48
    zs = np.linspace(20.0, 118.0, k)
    phi = 2 * math.pi * np.arange(n) / n
    e = 0.5  # superellipse exponent 2/4
    cu, su = np.cos(phi), np.sin(phi)
    sx, sy = np.sign(cu) * np.abs(cu) ** e, np.sign(su) * np.abs(su) ** e
    cx = -22.0 - 0.12 * (118.0 - zs)
    P = np.stack([cx[:, None] + 17.0 * sx[None, :], np.broadcast_to(14.5 * sy[None, :], (k, n)),
                  np.broadcast_to(zs[:, None], (k, n))], -1)
    hint = P - np.stack([np.broadcast_to(cx[:, None], (k, n)), np.zeros((k, n)), P[..., 2]], -1)  # from the centre line
    U, V = np.broadcast_to(phi[None, :] / (2 * math.pi), (k, n)), np.broadcast_to(np.linspace(0, 1, k)[:, None], (k, n))

    def grip_colors(u: np.ndarray, v: np.ndarray, P: np.ndarray) -> np.ndarray:
        c = np.broadcast_to(np.asarray(black, float), P.shape).copy()
        c[(np.floor(v * 18) % 2 == 0) & (np.abs(P[..., 1]) > 10)] = (70, 70, 74)  # rubber ridges on the sides
        c[(u > 0.44) & (u < 0.56)] = yellow  # a yellow spine at the back (-x)
        return c

    parts.append(_grid_part(P, grip_colors(U, V, P), hint, wrap_u=True))
    parts += _hexa(_box_corners((-4.0, -5.5, 84.0), (8.0, 5.5, 103.0)), {f: (210, 35, 35) for f in ("+x", "-y", "+y", "-z")}, 1.5)
    batt_front = _canvas(270, 280, black)
    _text(batt_front, "18V", (0.3, 0.45), 0.3, yellow, max_width=0.45)
    for k_ in range(3):
        cv2.circle(batt_front, (190 + 25 * k_, 130), 9, (60, 220, 80) if k_ < 2 else (80, 80, 80), -1, cv2.LINE_AA)
    batt_side = _canvas(950, 280, black)
    batt_side[:40] = yellow
    _text(batt_side, "Li-ion  POWER", (0.5, 0.6), 0.22, (235, 235, 235), font=_FONT, max_width=0.8)
    batt_top = _canvas(950, 640, (50, 50, 52))
    parts += _hexa(_box_corners((-68.0, -32.0, 0.0), (27.0, 32.0, 28.0)),
                   {"+x": batt_front, "-x": black, "+y": batt_side, "-y": batt_side, "+z": batt_top, "-z": (45, 45, 45)},
                   {"+x": 1.2, "-x": 4.0, "+y": 1.4, "-y": 1.4, "+z": 3.0, "-z": 5.0})
    return parts


def _domino() -> list[Part]:
    """Toy domino 100 x 50 x 18 mm, double three with a brass spinner: symmetric under 180 deg about z only
    (the pips are on the top face only, so flipping it over is not a symmetry)."""
    Lx, Ly, Lz = 100.0, 50.0, 18.0
    ivory, ink = np.array([240, 232, 210], float), np.array([22, 22, 26], float)
    w, h = 1000, 500
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    # pixel centres relative to the face centre (mm); the pattern is built from |x|, |y| pairs (p, -p) so a
    # 180 degree turn maps it exactly onto itself
    X, Y = (xx - (w - 1) / 2) / w * Lx, ((h - 1) / 2 - yy) / h * Ly
    ink_cover = np.zeros((h, w))
    left = [(-37.0, 13.0), (-25.0, 0.0), (-13.0, -13.0)]  # a diagonal "three" on the left half
    for px, py in left + [(-px, -py) for px, py in left]:
        ink_cover = np.maximum(ink_cover, np.clip(4.6 - np.hypot(X - px, Y - py), 0, 1))
    ink_cover = np.maximum(ink_cover, (np.abs(X) < 1.1) & (np.abs(Y) < 20.0))
    top = ivory * (1 - ink_cover[..., None]) + ink * ink_cover[..., None]
    brass = np.hypot(X, Y) < 3.4
    top[brass] = (200, 160, 60)
    top = ((top + top[::-1, ::-1]) / 2).round().astype(np.uint8)  # exact symmetry despite float rounding

    def side(u: np.ndarray, v: np.ndarray, P: np.ndarray) -> np.ndarray:
        c = np.broadcast_to(ivory, P.shape).copy()
        c[np.abs(v - 0.5) < 0.08] = (180, 40, 40)  # a red seam around the waist
        return c

    # a plain dark-blue back: turning the domino over is visibly different (the back itself is rotation-invariant,
    # so it keeps the 180 degree symmetry about z)
    specs = {"+z": top, "-z": (30, 50, 110), "+x": side, "-x": side, "+y": side, "-y": side}
    return _hexa(_box_corners((-Lx / 2, -Ly / 2, -Lz / 2), (Lx / 2, Ly / 2, Lz / 2)), specs,
                 {"+z": 1.0, "-z": 3.0, "+x": 1.5, "-x": 1.5, "+y": 1.5, "-y": 1.5})


def _toy_car() -> list[Part]:
    """Toy race car 150 x 76 x 80 mm: red body with a white number roundel on each door, windows, grille and
    headlights at the front (+x), tail lights and a plate at the back, four wheels with five-hole hubs."""
    red, dark = (205, 25, 30), (40, 40, 44)
    glass, frame = (150, 200, 235), (30, 30, 34)

    # livery: the front of the car (u = 0 on the +y side, whose u runs to -x) is white with a blue flash, the back
    # red, so turning the car end for end is visible even on its silhouette-symmetric body
    door = _canvas(1500, 320, red)
    cv2.fillConvexPoly(door, np.array([[0, 0], [560, 0], [380, 320], [0, 320]], np.int32), (245, 245, 245))
    cv2.fillConvexPoly(door, np.array([[560, 0], [640, 0], [460, 320], [380, 320]], np.int32), (30, 70, 170))
    cv2.line(door, (520, 0), (520, 320), (120, 10, 15), 6)
    cv2.line(door, (980, 0), (980, 320), (120, 10, 15), 6)
    cv2.circle(door, (750, 170), 120, (255, 255, 255), -1, cv2.LINE_AA)
    door[290:] = (30, 30, 30)

    def door_print(mirror: bool) -> np.ndarray:
        # the -y side is the mirror layout (door handle towards the back), but its number must still read
        d = door.copy()
        cv2.rectangle(d, (1200, 120), (1320, 150), (250, 250, 250), -1)  # door handle behind the roundel
        d = d[:, ::-1].copy() if mirror else d
        _text(d, "18", (0.5, 0.53), 0.42, (20, 20, 20), max_width=0.14)
        return d

    front = _canvas(680, 320, (245, 245, 245))
    cv2.rectangle(front, (190, 90), (490, 250), (25, 25, 25), -1)
    for xg in range(200, 490, 30):
        cv2.line(front, (xg, 95), (xg, 245), (110, 110, 115), 5)
    for xc in (95, 585):
        cv2.circle(front, (xc, 150), 55, (255, 245, 170), -1, cv2.LINE_AA)
        cv2.circle(front, (xc, 150), 55, (150, 150, 150), 8, cv2.LINE_AA)
    front[290:] = (30, 30, 30)
    back = _canvas(680, 320, red)
    for xc in (40, 520):
        cv2.rectangle(back, (xc, 70), (xc + 120, 150), (255, 60, 40), -1)
        cv2.rectangle(back, (xc, 70), (xc + 120, 150), (90, 10, 10), 6)
    cv2.rectangle(back, (230, 170), (450, 260), (250, 250, 250), -1)
    _text(back, "D6D 18", (0.5, 0.67), 0.16, (20, 20, 20), font=_FONT, max_width=0.3)
    back[290:] = (30, 30, 30)
    deck = _canvas(1500, 680, red)
    deck[:, 1000:] = (245, 245, 245)  # the white hood (+x is u = 1 on the top face)
    deck[:, 960:1000] = (30, 70, 170)
    deck[260:300, :960] = (255, 255, 255)
    deck[380:420, :960] = (255, 255, 255)
    deck[260:300, 1000:] = (30, 70, 170)
    deck[380:420, 1000:] = (30, 70, 170)
    body = _box_corners((-75, -34, 14), (75, 34, 46))
    body[[5, 7], 2] = 40.0  # the hood slopes down to the front bumper
    parts = _hexa(body, {"+x": front, "-x": back, "+y": door_print(False), "-y": door_print(True), "+z": deck, "-z": dark},
                  {"+x": 1.6, "-x": 1.6, "+y": 1.7, "-y": 1.7, "+z": 2.2, "-z": 6.0})

    def window(w_: int, h_: int, panes: Sequence[tuple[float, float]]) -> np.ndarray:
        img = _canvas(w_, h_, red)
        for a, b in panes:
            cv2.rectangle(img, (int(a * w_), int(0.12 * h_)), (int(b * w_), int(0.9 * h_)), glass, -1)
            cv2.rectangle(img, (int(a * w_), int(0.12 * h_)), (int(b * w_), int(0.9 * h_)), frame, 8)
        return img

    cabin = _box_corners((-47, -31, 46), (27, 31, 78))
    cabin[[4, 6], 0] = -36.0  # rear window leans back
    cabin[[5, 7], 0] = 6.0  # windscreen leans forward
    cabin[[4, 5], 1] = -26.0
    cabin[[6, 7], 1] = 26.0
    side_win = window(740, 320, [(0.1, 0.48), (0.55, 0.86)])
    roof = _canvas(420, 520, red)
    roof[190:230] = (255, 255, 255)
    roof[290:330] = (255, 255, 255)
    _text(roof, "7", (0.5, 0.5), 0.5, (255, 255, 255))
    parts += _hexa(cabin, {"+x": window(620, 360, [(0.08, 0.92)]), "-x": window(620, 360, [(0.15, 0.85)]),
                           "+y": side_win, "-y": side_win[:, ::-1].copy(), "+z": roof}, 1.5)

    def hub(u: np.ndarray, v: np.ndarray, P: np.ndarray) -> np.ndarray:
        r = np.hypot(P[..., 0], P[..., 1])
        c = np.broadcast_to(np.array([205, 205, 212], float), P.shape).copy()
        holes = np.zeros(r.shape, bool)
        for k in range(5):
            a = 2 * math.pi * k / 5
            holes |= np.hypot(P[..., 0] - 7.5 * math.cos(a), P[..., 1] - 7.5 * math.sin(a)) < 2.3
        c[holes] = (60, 60, 66)
        c[r < 2.5] = (200, 30, 30)
        c[r > 12.0] = (28, 28, 30)
        return c

    tyre = [
        (_line((0, -7), (13, -7), 2.0), (70, 70, 74)),
        (_line((13, -7), (15.5, -7), 1.0), (28, 28, 30)),
        (_arc((15.5, -4.5), 2.5, -90, 0, 1.0), (28, 28, 30)),
        (_line((18, -4.5), (18, 4.5), 1.2), (28, 28, 30)),
        (_arc((15.5, 4.5), 2.5, 0, 90, 1.0), (28, 28, 30)),
        (_line((15.5, 7), (0, 7), 0.8), hub),
    ]
    wheel = _revolve(tyre, 72)
    to_plus_y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # axis z -> +y (hub outward)
    to_minus_y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # axis z -> -y
    for x in (-47.0, 47.0):
        parts += _transformed(wheel, to_plus_y, (x, 31.0, 18.0))
        parts += _transformed(wheel, to_minus_y, (x, -31.0, 18.0))
    return parts


_BUILDERS: dict[int, Callable[[], list[Part]]] = {
    1: _mug, 2: _soda_can, 3: _cereal_box, 4: _bottle, 5: _rubber_duck, 6: _power_drill, 7: _domino, 8: _toy_car,
}


# ----------------------------------------------------------------------------------------------------------------
# Assembly and writing
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class ObjectModel:
    """One bundled object, ready to be written as a BOP model.

    Attributes:
        obj_id: BOP object id (1-based).
        name: short human name.
        vertices: (N, 3) float32, model frame, mm, origin at the bounding-box centre.
        faces: (M, 3) int32, counter-clockwise seen from outside.
        colors: (N, 3) uint8 RGB.
        normals: (N, 3) float32 unit outward vertex normals.
        symmetries_discrete: list of (4, 4) float64 transforms (translation mm), identity excluded.
        symmetries_continuous: list of ``{"axis": (3,), "offset": (3,) mm}``.
    """

    obj_id: int
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    symmetries_discrete: list
    symmetries_continuous: list


def _vertex_normals(p: Part) -> np.ndarray:
    """Area-weighted vertex normals of one part (smooth inside the part; parts keep their own copies at creases)."""
    v, f = p.vertices, p.faces
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 * area: area weighting
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def build_object(obj_id: int) -> ObjectModel:
    """Build one bundled object.

    Args:
        obj_id: one of :data:`OBJECT_NAMES`.
    Returns:
        :class:`ObjectModel` centred at its bounding-box centre, with its declared symmetries.
    Raises:
        KeyError: unknown ``obj_id``.
    """
    parts = _BUILDERS[obj_id]()
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    V = np.concatenate([p.vertices for p in parts])
    F = np.concatenate([p.faces + o for p, o in zip(parts, offsets[:-1])])
    N = np.concatenate([_vertex_normals(p) for p in parts])
    C = np.clip(np.round(np.concatenate([p.colors for p in parts])), 0, 255).astype(np.uint8)
    V = V - (V.min(0) + V.max(0)) / 2.0  # BOP models are centred; symmetries below are about this origin
    disc, cont = [], []
    if obj_id in DISCRETE_SYMMETRIC:
        disc.append(np.diag([-1.0, -1.0, 1.0, 1.0]))  # 180 deg about z
    if obj_id in CONTINUOUS_SYMMETRIC:
        cont.append({"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]})
    return ObjectModel(obj_id, OBJECT_NAMES[obj_id], V.astype(np.float32), F.astype(np.int32), C,
                       N.astype(np.float32), disc, cont)


def write_objects(out_dir: str | Path, obj_ids: Sequence[int] | None = None) -> dict[int, dict]:
    """Write the bundled objects in BOP models layout: ``obj_{obj_id:06d}.ply`` and ``models_info.json``.

    Args:
        out_dir: target folder (created if needed).
        obj_ids: which objects (default: all of :data:`OBJECT_NAMES`).
    Returns:
        the models_info written, {obj_id: info}.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    infos: dict[int, dict] = {}
    for obj_id in obj_ids or sorted(OBJECT_NAMES):
        m = build_object(obj_id)
        bop.save_ply(out_dir / f"obj_{obj_id:06d}.ply", m.vertices, m.faces, colors=m.colors, normals=m.normals)
        info = bop.model_info_from_vertices(m.vertices)
        info = {k: round(v, 4) for k, v in info.items()}  # stable, readable JSON (0.1 um is far below mesh error)
        info["name"] = m.name
        info["symmetries_discrete"] = m.symmetries_discrete
        info["symmetries_continuous"] = m.symmetries_continuous
        infos[obj_id] = info
    bop.save_models_info(out_dir / "models_info.json", infos)
    return infos


# ----------------------------------------------------------------------------------------------------------------
# Preview (software painter's algorithm: no OpenGL needed)
# ----------------------------------------------------------------------------------------------------------------


def _look_at_R(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Rotation ``cam_R_m2c`` of a camera on a sphere around the origin looking at it, model +z up on screen."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    eye = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    z = -eye  # camera looks along +z_cam towards the origin
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image y points down: model up maps to -y_cam
    return np.stack([x, y, z])


def render_preview(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, normals: np.ndarray,
                   R: np.ndarray, size: int = 280, supersample: int = 2) -> np.ndarray:
    """Shade a coloured mesh seen by an orthographic camera with rotation R (painter's algorithm, back faces culled).

    Args:
        vertices: (N, 3) mm; faces (M, 3); colors (N, 3) uint8; normals (N, 3).
        R: (3, 3) ``cam_R_m2c``; the object is scaled to fill the image.
        size: output side in pixels.
    Returns:
        (size, size, 3) uint8 RGB on a light grey background.
    """
    s = size * supersample
    v = np.asarray(vertices, float) @ R.T
    n = np.asarray(normals, float) @ R.T
    scale = 0.9 * s / (2 * np.linalg.norm(vertices, axis=1).max())
    xy = v[:, :2] * scale + s / 2
    tri = v[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    front = fn[:, 2] < 0  # normal towards the camera (camera looks along +z)
    f = faces[front]
    order = np.argsort(-v[f].mean(1)[:, 2], kind="stable")  # far to near
    f = f[order]
    light = np.array([-0.4, -0.6, -0.7])
    light /= np.linalg.norm(light)
    shade = 0.5 + 0.55 * np.clip(-(n[f].mean(1) @ light), 0, 1)
    col = np.clip(colors[f].astype(float).mean(1) * shade[:, None], 0, 255).astype(np.uint8)
    img = np.full((s, s, 3), 235, np.uint8)
    pts = np.round(xy[f] * 4).astype(np.int32)  # 2 fractional bits for sub-pixel accuracy
    for p, c in zip(pts, col):
        cv2.fillConvexPoly(img, p, (int(c[0]), int(c[1]), int(c[2])), cv2.LINE_8, 2)
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def _gl_views(mesh: "bop.Mesh", diameter: float, views: Sequence[tuple[float, float]], size: int) -> list[np.ndarray] | None:
    """The views rendered with :mod:`deep6dpose.render.renderer` (OpenGL on EGL), or None where no context can be made."""
    try:
        from ..render import Light, Renderer

        renderer = Renderer(size, size)
    except Exception:  # no EGL/OpenGL on this machine: the caller falls back to the software preview
        return None
    try:
        renderer.add_mesh(0, mesh)
        f = 1.35 * size  # focal length (px): one diameter spans ~77% of the frame at 1.75 diameters
        K = np.array([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]])
        t = np.array([0.0, 0.0, 1.75 * diameter])
        bg = np.full((size, size, 3), 235, np.uint8)
        light = Light(direction=(-0.4, -0.7, -0.6), ambient=0.45, diffuse=0.6, specular=0.12)
        return [renderer.render([(0, _look_at_R(a, e), t)], K, background=bg, light=light).rgb for a, e in views]
    finally:
        renderer.release()


def save_preview(models_dir: str | Path, png_path: str | Path, size: int = 260, backend: str = "auto") -> str:
    """Grid preview of every object of a BOP models folder from two views each (one object per cell pair).

    Args:
        models_dir: folder with ``models_info.json`` and ``obj_*.ply``.
        png_path: output PNG.
        size: side of one view, pixels.
        backend: ``"gl"`` (:mod:`deep6dpose.render.renderer`), ``"software"`` (:func:`render_preview`) or ``"auto"``
            (OpenGL when an EGL context can be created, else software).
    Returns:
        the backend used.
    """
    models_dir = Path(models_dir)
    infos = bop.load_models_info(models_dir / "models_info.json")
    views = [(-60.0, 25.0), (150.0, 40.0)]
    cells, used = [], "software"
    for obj_id, info in sorted(infos.items()):
        mesh = bop.load_ply(models_dir / f"obj_{obj_id:06d}.ply")
        tiles = _gl_views(mesh, info["diameter"], views, size) if backend in ("auto", "gl") else None
        if tiles is None:
            if backend == "gl":
                raise RuntimeError("save_preview: backend 'gl' requested but no OpenGL context could be created")
            tiles = [render_preview(mesh.vertices, mesh.faces, mesh.colors, mesh.normals, _look_at_R(a, e), size)
                     for a, e in views]
        else:
            used = "gl"
        cell = np.concatenate(tiles, axis=1)
        sym = "continuous sym." if info["symmetries_continuous"] else ("discrete sym." if info["symmetries_discrete"] else "")
        label = f"{obj_id}: {info.get('name', '')}  d={info['diameter']:.0f} mm  {sym}"
        cv2.putText(cell, label, (8, 22), _FONT, 0.55, (20, 20, 20), 1, cv2.LINE_AA)
        cells.append(cell)
    cols = 2
    while len(cells) % cols:
        cells.append(np.full_like(cells[0], 235))
    rows = [np.concatenate(cells[i:i + cols], axis=1) for i in range(0, len(cells), cols)]
    grid = np.concatenate(rows, axis=0)
    grid[:, size * 2 - 1: size * 2 + 1] = 200
    ok, buf = cv2.imencode(".png", cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"cannot encode {png_path}")
    atomic_write_bytes(png_path, buf.tobytes())
    return used


def main(argv: Sequence[str] | None = None) -> None:
    """CLI: ``python scripts/objects.py --out assets/objects [--preview docs/objects.png]``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="output folder (BOP models layout)")
    ap.add_argument("--preview", default=None, help="also write a PNG grid preview of the objects here")
    ap.add_argument("--preview-backend", choices=("auto", "gl", "software"), default="auto",
                    help="preview renderer: OpenGL (deep6dpose.render.renderer) or the software painter")
    ap.add_argument("--ids", type=int, nargs="*", default=None, help="only these obj_ids (default: all)")
    args = ap.parse_args(argv)
    infos = write_objects(args.out, args.ids)
    for obj_id, info in infos.items():
        size = (Path(args.out) / f"obj_{obj_id:06d}.ply").stat().st_size
        print(f"obj {obj_id}: {info['name']:<15} diameter {info['diameter']:7.1f} mm  {size / 1e6:.2f} MB")
    if args.preview:
        used = save_preview(args.out, args.preview, backend=args.preview_backend)
        print(f"preview ({used}): {args.preview}")


if __name__ == "__main__":
    main()
