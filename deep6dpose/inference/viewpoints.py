"""Sparse viewpoint models: each object's contour seen from a few hundred directions, rendered once and cached.

A region-based refiner (:mod:`deep6dpose.inference.region`) needs, for the current pose, points on the object's
projected outline and the outline's normals there. Rendering at run time would need an OpenGL context in every
thread; instead, as in SRT3D (Stoiber et al. 2022), the outline is precomputed from ``n_views`` directions spread
evenly on a sphere around the model (a Fibonacci lattice). For each view the model is rendered with the project's
renderer (:class:`deep6dpose.render.Renderer`), the silhouette's outer contours are traced and ``n_points`` points
are taken evenly along them; each keeps its 3D position on the surface (from the rendered depth), the outline's
outward normal (in the image plane of that view, lifted to 3D) and how far the silhouette reaches inside and
outside along that normal (``fg_dist`` / ``bg_dist``, mm). At run time the view nearest to the direction the
camera sees the object from is taken; a rotation about the viewing axis needs no other view, only the tilt does.

The model is stored per model file content (SHA-256 of the PLY's bytes plus the build settings), so a second
Predictor on the same folder reads the cache and an edited model rebuilds it. The cache folder is
``$DEEP6DPOSE_CACHE`` or ``$XDG_CACHE_HOME/deep6dpose`` (``~/.cache/deep6dpose``), or the one given; files are
written atomically.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

from deep6dpose.errors import InputError
from deep6dpose.fileio import atomic_output

__all__ = ["ViewpointModel", "build_viewpoint_model", "load_or_build", "load_models", "default_cache_dir", "sphere_directions",
           "FORMAT_VERSION"]

FORMAT_VERSION = 2  # bump when the content or the meaning of a cached model changes
DEFAULT_VIEWS = 642  # views on the sphere: about 8 degrees apart (chosen on validation renders, docs/refinement.md)
DEFAULT_POINTS = 200  # contour points per view
DEFAULT_SIZE = 400  # render side, px


def default_cache_dir() -> Path:
    """``$DEEP6DPOSE_CACHE``, else ``$XDG_CACHE_HOME/deep6dpose``, else ``~/.cache/deep6dpose``."""
    env = os.environ.get("DEEP6DPOSE_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "deep6dpose"


def sphere_directions(n: int) -> np.ndarray:
    """``n`` unit vectors spread evenly on the sphere (a Fibonacci lattice): (n, 3) float64."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def look_at(direction: np.ndarray, centre: np.ndarray, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """The pose (R (3, 3), t (3,) mm, BOP's model-to-camera) of a camera ``distance`` mm from ``centre`` in
    ``direction`` (model frame, from the centre towards the camera), looking at the centre."""
    v = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    z = -v  # the camera's optical axis, model frame
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: the camera's axes in the model frame
    p = np.asarray(centre, np.float64) + distance * v
    return R, -R @ p


@dataclass
class ViewpointModel:
    """One object's outline from ``V`` directions, ``N`` points each (model frame, mm).

    Attributes:
        obj_id: BOP object id; key: the content hash it was built from (model file + settings).
        directions: (V, 3) float32 unit vectors from the model's centre towards each view's camera.
        points: (V, N, 3) float32 points on the outline, mm; normals: (V, N, 3) float32 unit outward normals of
            the outline (perpendicular to the view's optical axis).
        fg_dist, bg_dist: (V, N) float32 how far (mm, along the normal) the silhouette stays object inside and
            background outside each point (capped at one diameter).
        loop: (V, N) int16 which outer contour of the view a point lies on (points are in order along it).
        diameter: the model's diameter (mm); centre: (3,) its bounding-box centre.
    """

    obj_id: int
    key: str
    directions: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    fg_dist: np.ndarray
    bg_dist: np.ndarray
    loop: np.ndarray
    diameter: float
    centre: np.ndarray

    def view_for(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Index of the view nearest to how a camera sees the object at each pose.

        Args:
            R: (..., 3, 3) ``cam_R_m2c``; t: (..., 3) ``cam_t_m2c`` mm.
        Returns:
            (...) int64 view indices.
        """
        R = np.asarray(R, np.float64)
        t = np.asarray(t, np.float64)
        c = R @ self.centre.astype(np.float64) + t  # the centre in the camera frame
        v = -np.einsum("...ji,...j->...i", R, c)  # towards the camera, model frame
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        return np.argmax(v @ self.directions.T.astype(np.float64), axis=-1)

    def save(self, path: Path) -> None:
        """Write the model to ``path`` (.npz) atomically."""
        with atomic_output(path, suffix=".npz") as tmp:
            np.savez(tmp, obj_id=self.obj_id, key=self.key, directions=self.directions, points=self.points,
                     normals=self.normals, fg_dist=self.fg_dist, bg_dist=self.bg_dist, loop=self.loop,
                     diameter=self.diameter, centre=self.centre, version=FORMAT_VERSION)

    @classmethod
    def load(cls, path: Path) -> "ViewpointModel":
        """Read a model written by :meth:`save`. Raises ValueError on a file of another format version."""
        with np.load(path, allow_pickle=False) as z:
            if int(z["version"]) != FORMAT_VERSION:
                raise ValueError(f"{path}: viewpoint model format {int(z['version'])}, expected {FORMAT_VERSION}")
            return cls(int(z["obj_id"]), str(z["key"]), z["directions"], z["points"], z["normals"], z["fg_dist"],
                       z["bg_dist"], z["loop"], float(z["diameter"]), z["centre"])


def _resample_contours(contours: list[np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` points evenly along closed pixel contours: positions (n, 2), outward-agnostic unit tangents (n, 2)
    and the contour index of each (n,)."""
    lengths = []
    for c in contours:
        d = np.diff(np.vstack([c, c[:1]]), axis=0)
        lengths.append(np.hypot(d[:, 0], d[:, 1]).sum())
    total = float(sum(lengths))
    counts = np.maximum(0, np.round(np.asarray(lengths) / total * n)).astype(int)
    counts[np.argmax(lengths)] += n - counts.sum()  # exactly n in all
    pos, tan, which = [], [], []
    for k, (c, m) in enumerate(zip(contours, counts)):
        if m <= 0:
            continue
        closed = np.vstack([c, c[:1]]).astype(np.float64)
        seg = np.hypot(*np.diff(closed, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        q = (np.arange(m) + 0.5) * (s[-1] / m)
        x = np.interp(q, s, closed[:, 0])
        y = np.interp(q, s, closed[:, 1])
        # the tangent from a few pixels either side (the pixel contour is jagged)
        h = min(3.0, s[-1] / 8.0)
        xa, ya = np.interp((q + h) % s[-1], s, closed[:, 0]), np.interp((q + h) % s[-1], s, closed[:, 1])
        xb, yb = np.interp((q - h) % s[-1], s, closed[:, 0]), np.interp((q - h) % s[-1], s, closed[:, 1])
        tg = np.stack([xa - xb, ya - yb], 1)
        tg /= np.maximum(np.linalg.norm(tg, axis=1, keepdims=True), 1e-9)
        pos.append(np.stack([x, y], 1))
        tan.append(tg)
        which.append(np.full(m, k))
    return np.concatenate(pos), np.concatenate(tan), np.concatenate(which)


def _march(mask: np.ndarray, p: np.ndarray, d: np.ndarray, inside: bool, max_px: int) -> np.ndarray:
    """For each point p (n, 2) and unit direction d (n, 2): how many pixels along d the mask stays ``inside``
    (True: object) before it changes, at most ``max_px``. (n,) float."""
    h, w = mask.shape
    steps = np.arange(1, max_px + 1, dtype=np.float64)
    q = p[:, None, :] + steps[None, :, None] * d[:, None, :]
    x = np.round(q[..., 0]).astype(int)
    y = np.round(q[..., 1]).astype(int)
    out = (x < 0) | (y < 0) | (x >= w) | (y >= h)
    val = np.zeros(x.shape, bool)
    ok = ~out
    val[ok] = mask[y[ok], x[ok]]
    same = val == inside
    if not inside:
        same |= out  # beyond the canvas is background
    changed = ~same
    first = np.where(changed.any(1), changed.argmax(1), max_px)
    return first.astype(np.float64)


def build_viewpoint_model(mesh: Any, obj_id: int, n_views: int = 642, n_points: int = 200, size: int = 400,
                          key: str = "", renderer: Any = None) -> ViewpointModel:
    """Render ``mesh`` from ``n_views`` directions and keep ``n_points`` outline points per view.

    Args:
        mesh: a :class:`deep6dpose.data.bop.Mesh` (vertices mm, faces).
        obj_id: its BOP id; key: the content hash to record.
        size: the render's side in pixels (the model spans about 80% of it).
        renderer: a :class:`deep6dpose.render.Renderer` of ``size`` x ``size`` to reuse (made and released here
            when None).
    Returns:
        the :class:`ViewpointModel`.
    Raises:
        InputError: a mesh that renders to nothing.
    """
    from deep6dpose.render.renderer import Renderer

    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    centre = (lo + hi) / 2.0
    diameter = float(np.linalg.norm(hi - lo))
    distance = 4.0 * diameter  # a typical working distance: the perspective of the outline is close to the test's
    f = 0.8 * size * distance / diameter
    K = np.array([[f, 0.0, (size - 1) / 2.0], [0.0, f, (size - 1) / 2.0], [0.0, 0.0, 1.0]])
    Kinv = np.linalg.inv(K)
    own = renderer is None
    r = Renderer(size, size, near=max(1.0, distance - 2 * diameter), far=distance + 2 * diameter) if own else renderer
    dirs = sphere_directions(n_views)
    P = np.zeros((n_views, n_points, 3), np.float32)
    Nrm = np.zeros((n_views, n_points, 3), np.float32)
    fg = np.zeros((n_views, n_points), np.float32)
    bg = np.zeros((n_views, n_points), np.float32)
    loop = np.zeros((n_views, n_points), np.int16)
    try:
        r.add_mesh("viewpoint-model", mesh)
        for i, dvec in enumerate(dirs):
            R, t = look_at(dvec, centre, distance)
            out = r.render([("viewpoint-model", R, t)], K)
            mask = out.instance >= 0
            contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            contours = [c[:, 0, :] for c in contours if len(c) >= 3]
            if not contours:
                raise InputError(f"obj_id {obj_id}: the model renders to nothing from direction {dvec.tolist()}")
            pos, tan, which = _resample_contours(contours, n_points)
            nrm = np.stack([tan[:, 1], -tan[:, 0]], 1)
            # outward: the side where the mask is not
            probe = np.round(pos + 2.0 * nrm).astype(int)
            px = np.clip(probe[:, 0], 0, size - 1)
            py = np.clip(probe[:, 1], 0, size - 1)
            flip = mask[py, px]
            nrm[flip] *= -1.0
            # the surface point behind each outline pixel: the nearest object pixel's depth
            ix = np.clip(np.round(pos[:, 0]).astype(int), 0, size - 1)
            iy = np.clip(np.round(pos[:, 1]).astype(int), 0, size - 1)
            z = out.depth[iy, ix].astype(np.float64)
            bad = z <= 0
            if bad.any():  # a pixel off the object (resampling between contour pixels): step inwards once
                jx = np.clip(np.round(pos[bad, 0] - nrm[bad, 0]).astype(int), 0, size - 1)
                jy = np.clip(np.round(pos[bad, 1] - nrm[bad, 1]).astype(int), 0, size - 1)
                z[bad] = out.depth[jy, jx]
                z[z <= 0] = distance
            # the outline lies half a pixel beyond the centres of its pixels
            edge = pos + 0.5 * nrm
            Xc = (np.concatenate([edge, np.ones((n_points, 1))], 1) @ Kinv.T) * z[:, None]
            P[i] = ((Xc - t) @ R).astype(np.float32)  # camera -> model: R^T (Xc - t)
            Nrm[i] = (np.concatenate([nrm, np.zeros((n_points, 1))], 1) @ R).astype(np.float32)
            mm_per_px = z / f
            cap = size // 2
            fg[i] = (_march(mask, pos, -nrm, True, cap) * mm_per_px).astype(np.float32)
            bg[i] = (_march(mask, pos, nrm, False, cap) * mm_per_px).astype(np.float32)
            loop[i] = which
    finally:
        if own:
            r.release()
        else:
            r.remove_mesh("viewpoint-model")
    return ViewpointModel(int(obj_id), key, dirs.astype(np.float32), P, Nrm, np.minimum(fg, diameter),
                          np.minimum(bg, diameter), loop, diameter, centre.astype(np.float32))


def content_key(model_file: Path, n_views: int, n_points: int, size: int) -> str:
    """SHA-256 of the model file's bytes and the build settings (hex)."""
    h = hashlib.sha256()
    h.update(Path(model_file).read_bytes())
    h.update(f"|views={n_views}|points={n_points}|size={size}|v{FORMAT_VERSION}".encode())
    return h.hexdigest()


def load_or_build(model_file: str | os.PathLike, obj_id: int, cache_dir: str | os.PathLike | None = None,
                  n_views: int | None = None, n_points: int | None = None, size: int | None = None,
                  renderer: Any = None) -> tuple[ViewpointModel, bool]:
    """The viewpoint model of one BOP model file, from the cache when its content was seen before.

    Args:
        model_file: the object's PLY (mm). obj_id: its BOP id. cache_dir: where models are kept
            (default :func:`default_cache_dir`). n_views, n_points, size: see :func:`build_viewpoint_model`
            (None: :data:`DEFAULT_VIEWS`, :data:`DEFAULT_POINTS`, :data:`DEFAULT_SIZE`).
    Returns:
        (model, built): built is True when it was rendered now (and written to the cache), False when read.
    Raises:
        InputError: the model file is missing or unreadable.
    """
    from deep6dpose.data.bop import load_ply

    n_views = DEFAULT_VIEWS if n_views is None else int(n_views)
    n_points = DEFAULT_POINTS if n_points is None else int(n_points)
    size = DEFAULT_SIZE if size is None else int(size)
    path = Path(model_file)
    if not path.is_file():
        raise InputError(f"models: {path} does not exist (the model of obj_id {obj_id})")
    key = content_key(path, n_views, n_points, size)
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    cached = cache / "viewpoints" / f"obj_{int(obj_id):06d}_{key[:24]}.npz"
    if cached.is_file():
        try:
            vm = ViewpointModel.load(cached)
            if vm.key == key:
                return vm, False
        except (OSError, ValueError, KeyError):
            pass  # a damaged or older file: build it again
    try:
        mesh = load_ply(path)
    except ValueError as e:
        raise InputError(f"models: cannot read {path}: {e}") from None
    vm = build_viewpoint_model(mesh, obj_id, n_views, n_points, size, key=key, renderer=renderer)
    vm.save(cached)
    return vm, True


def load_models(models: str | os.PathLike | Mapping[int, str | os.PathLike], obj_ids: Sequence[int],
                cache_dir: str | os.PathLike | None = None, **build: Any
                ) -> tuple[dict[int, ViewpointModel], dict[int, np.ndarray]]:
    """The viewpoint models and vertices of the objects ``obj_ids`` from a BOP models folder or a mapping.

    Args:
        models: a folder holding ``obj_XXXXXX.ply`` (BOP's models layout; other objects' files are not read), or
            obj_id -> PLY path. obj_ids: the objects wanted (a checkpoint's). cache_dir: see :func:`load_or_build`;
            build: its ``n_views``, ``n_points``, ``size``.
    Returns:
        (obj_id -> ViewpointModel, obj_id -> (V, 3) float64 vertices mm) of the wanted objects that have a model.
    Raises:
        InputError: the folder does not exist, holds none of the wanted objects, a mapping names an obj_id not
            wanted (unknown to the checkpoint), or a model file is missing or unreadable.
    """
    from deep6dpose.data.bop import load_ply

    wanted = [int(o) for o in obj_ids]
    if isinstance(models, Mapping):
        unknown = sorted(int(o) for o in models if int(o) not in wanted)
        if unknown:
            raise InputError(f"models: obj_id {', '.join(map(str, unknown))} unknown to the checkpoint "
                             f"(it knows {wanted})")
        files = {int(o): Path(p) for o, p in models.items()}
    else:
        folder = Path(models)
        if not folder.is_dir():
            raise InputError(f"models: {folder} is not a folder (a BOP models folder with obj_XXXXXX.ply files)")
        files = {o: folder / f"obj_{o:06d}.ply" for o in wanted if (folder / f"obj_{o:06d}.ply").is_file()}
        if not files:
            raise InputError(f"models: {folder} holds none of the checkpoint's objects "
                             f"({', '.join(f'obj_{o:06d}.ply' for o in wanted)})")
    vms, verts = {}, {}
    for o, f in sorted(files.items()):
        vms[o], _ = load_or_build(f, o, cache_dir, **build)
        try:
            verts[o] = np.asarray(load_ply(f).vertices, np.float64)
        except ValueError as e:
            raise InputError(f"models: cannot read {f}: {e}") from None
    return vms, verts
