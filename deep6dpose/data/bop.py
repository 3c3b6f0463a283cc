"""BOP dataset I/O: object models, ``models_info.json``, camera and scene files, masks, images, a dataset index.

One function per file format, field names as in the BOP format (bop_toolkit's ``inout.py``):

* ``models/obj_{obj_id:06d}.ply`` and ``models/models_info.json`` (diameters, extents, symmetries; mm);
* ``camera.json`` (fx, fy, cx, cy, width, height, depth_scale);
* per scene ``{split}/{scene_id:06d}/``: ``scene_camera.json`` (``cam_K`` row-major 9 values, ``depth_scale``),
  ``scene_gt.json`` (``obj_id``, ``cam_R_m2c`` row-major 9 values, ``cam_t_m2c`` mm), ``scene_gt_info.json``
  (``bbox_obj``, ``bbox_visib`` as x, y, w, h, pixel counts, ``visib_fract``), ``rgb/{im_id:06d}.png|jpg`` (or
  ``gray/``), ``mask/{im_id:06d}_{gt_id:06d}.png`` and ``mask_visib/...`` (0/255 uint8 PNG).

Every loader validates what it reads and raises :class:`deep6dpose.errors.BOPFormatError` naming the file and
the field at fault. Every writer is atomic (temporary file in the same folder, then ``os.replace``), so a reader
never sees a half-written file.

Conventions: ``x_cam = R @ x_model + t``, ``R`` = ``cam_R_m2c``, ``t`` = ``cam_t_m2c`` in millimetres, model
vertices in millimetres. Boxes inside the library are x1, y1, x2, y2; BOP's x, y, w, h is converted here.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from deep6dpose import limits
from deep6dpose.fileio import atomic_write_bytes, check_path_name, json_value, parse_json, user_path
from deep6dpose.errors import BOPFormatError, InputError
from deep6dpose.geometry import MAX_IMAGE_SIDE, check_intrinsics
from deep6dpose.structures import GTInstance

PathLike = str | os.PathLike

# LM-O's stored rotations are orthonormal to ~1e-6; synthetic writers round to 8 digits. 1e-2 rejects matrices
# that are not rotations (scaled, sheared, transposed garbage) while accepting any honestly rounded rotation.
_ROTATION_TOL = 1e-2
# A translation whose |t_z| is below this (mm) for every instance of a file, for objects larger than it, is
# almost certainly in metres.
_METRES_SUSPECT_TZ = 10.0

_LM_NAMES = {
    1: "ape", 2: "benchvise", 3: "bowl", 4: "camera", 5: "can", 6: "cat", 7: "cup", 8: "driller", 9: "duck",
    10: "eggbox", 11: "glue", 12: "holepuncher", 13: "iron", 14: "lamp", 15: "phone",
}
_KNOWN_OBJECT_NAMES: dict[str, dict[int, str]] = {"lm": _LM_NAMES, "lmo": _LM_NAMES, "linemod": _LM_NAMES}


def known_object_names(dataset: str) -> dict[int, str]:
    """Human-readable object names of a known BOP dataset, used when ``models_info.json`` has no ``name``.

    Args:
        dataset: dataset name, case-insensitive: ``"lm"``, ``"lmo"`` (or ``"linemod"``).
    Returns:
        {obj_id: name}; an empty dict for an unknown dataset.
    """
    return dict(_KNOWN_OBJECT_NAMES.get(dataset.lower(), {}))


# ----------------------------------------------------------------------------------------------------------------
# Atomic writes and JSON helpers
# ----------------------------------------------------------------------------------------------------------------


def save_json(path: PathLike, content: Mapping | list) -> None:
    """Save a dict or list as JSON like bop_toolkit does: one top-level entry per line, atomically.

    Top-level keys are sorted numerically when they are integers (im_id, obj_id), so files diff cleanly.
    """
    content = json_value(content)
    if isinstance(content, dict):
        keys = sorted(content, key=lambda k: (0, int(k)) if str(k).lstrip("-").isdigit() else (1, str(k)))
        lines = [f"  {json.dumps(str(k))}: {json.dumps(content[k], sort_keys=True)}" for k in keys]
        text = "{\n" + ",\n".join(lines) + "\n}\n" if lines else "{}\n"
    elif isinstance(content, list):
        lines = [f"  {json.dumps(v, sort_keys=True)}" for v in content]
        text = "[\n" + ",\n".join(lines) + "\n]\n" if lines else "[]\n"
    else:
        raise TypeError(f"save_json: expected a dict or list, got {type(content).__name__}")
    atomic_write_bytes(path, text.encode("utf-8"))


def load_json(path: PathLike) -> Any:
    """Load a JSON file; a missing, unreadable or unparsable file (nesting too deep for the parser included)
    raises :class:`BOPFormatError` naming it."""
    path = check_path_name(path, BOPFormatError)
    if not path.is_file():
        raise BOPFormatError(f"{path}: file not found")
    limits.check_file_size(path, "MAX_JSON_BYTES", BOPFormatError)  # stat before reading
    try:
        data = path.read_bytes()
    except OSError as e:
        raise BOPFormatError(f"{path}: cannot read the file ({e.strerror or e})") from None
    return parse_json(data, str(path), BOPFormatError)


_READ: Any = object()  # a loader's ``content`` default: read the file at ``path``


def _document(path: Path, content: Any) -> Any:
    """The JSON document a loader validates: ``content`` when the caller already parsed it (an upload, named by
    ``path`` in messages), else the file at ``path``."""
    return load_json(path) if content is _READ else content


def _int_key(path: Path, key: str, what: str) -> int:
    try:
        return int(key)
    except (TypeError, ValueError):
        raise BOPFormatError(f"{path}: key {key!r} is not an integer {what}") from None


def _has_non_number(value: Any, depth: int = 0) -> bool:
    """Whether a JSON value holds, at any list depth, a leaf that is no number (a bool, a string, null, an
    object): numpy would turn ``true`` and ``"1"`` into 1.0 without a word."""
    if isinstance(value, (list, tuple)):
        return depth > 4 or any(_has_non_number(v, depth + 1) for v in value)
    if isinstance(value, np.ndarray):
        return value.dtype.kind not in "iuf"
    return isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating))


# Largest magnitude (mm) of a translation, a size or a diameter: 10 km; beyond that numbers overflow the
# geometry (1e300 squared is inf) and no camera sees the object.
MAX_MM = 1e7


def _numbers(path: Path, where: str, field: str, value: Any, n: int | None = None) -> np.ndarray:
    """Validate a flat list of ``n`` finite numbers (no bools, no strings) and return it as float64 (n,)."""
    prefix = f"{path}: {where}{', ' if where else ''}"
    if value is None:
        raise BOPFormatError(f"{prefix}{field} is missing")
    if _has_non_number(value):
        raise BOPFormatError(f"{prefix}{field} must be a list of numbers, got {value!r:.80}")
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError):  # OverflowError: JSON integers beyond float64
        raise BOPFormatError(f"{prefix}{field} must be a list of numbers, got {value!r:.80}") from None
    if n is not None and arr.size != n:
        raise BOPFormatError(f"{prefix}{field} must have {n} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise BOPFormatError(f"{prefix}{field} must be finite numbers, got {arr.tolist()}")
    return arr


def _list(path: Path, where: str, entry: Mapping, field: str) -> list:
    """An optional list field (absent or null: empty)."""
    value = entry.get(field) or []
    if not isinstance(value, list):
        raise BOPFormatError(f"{path}: {where}{', ' if where else ''}{field} must be a list, got {type(value).__name__}")
    return value


def _require(path: Path, where: str, entry: Any, field: str) -> Any:
    prefix = f"{path}: {where}{', ' if where else ''}"
    if not isinstance(entry, dict):
        raise BOPFormatError(f"{prefix}expected an object with {field!r}, got {type(entry).__name__}")
    if field not in entry:
        raise BOPFormatError(f"{prefix}missing key {field!r}")
    return entry[field]


# ----------------------------------------------------------------------------------------------------------------
# Object models
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class Mesh:
    """A triangle mesh of a BOP object model.

    Attributes:
        vertices: (N, 3) float32, model frame, millimetres.
        faces: (M, 3) int32 vertex indices (counter-clockwise seen from outside).
        colors: (N, 3) uint8 per-vertex RGB (textures are baked to vertex colours), or None.
        normals: (N, 3) float32 unit per-vertex normals, or None when the file has none.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None


def _texture_file_from_header(path: Path) -> str | None:
    """The ``comment TextureFile name`` of a PLY header, or None."""
    with open(path, "rb") as f:
        for _ in range(200):
            line = f.readline()
            if not line or line.strip() == b"end_header":
                break
            m = re.match(rb"comment\s+TextureFile\s+(.+)", line.strip())
            if m:
                return m.group(1).decode("utf-8", "replace").strip()
    return None


def load_ply(path: PathLike) -> Mesh:
    """Load a BOP object model (PLY, ASCII or binary) with its per-vertex colours and normals.

    Textured models (``comment TextureFile`` + per-vertex UVs) are baked to per-vertex colours. trimesh silently
    drops a texture whose path contains ``..``; the texture is then resolved here relative to the PLY file.

    Args:
        path: the ``.ply`` file. Units are whatever the file holds (BOP: millimetres).
    Returns:
        :class:`Mesh`.
    Raises:
        BOPFormatError: the file is missing, unparsable, or not a triangle mesh.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise BOPFormatError(f"{path}: model file not found")
    limits.check_file_size(path, "MAX_PLY_BYTES", BOPFormatError)  # stat before reading
    try:
        # trimesh's default resolver refuses texture paths with ".." (and substitutes a gray placeholder).
        resolver = trimesh.resolvers.FilePathResolver(str(path.parent), allow_anywhere=True)
        tm = trimesh.load(str(path), file_type="ply", process=False, force="mesh", resolver=resolver)
    except Exception as e:  # trimesh raises many types for malformed files
        raise BOPFormatError(f"{path}: cannot parse PLY ({type(e).__name__}: {e})") from e
    if not isinstance(tm, trimesh.Trimesh) or len(tm.vertices) == 0:
        raise BOPFormatError(f"{path}: not a triangle mesh with vertices")
    vertices = np.asarray(tm.vertices, dtype=np.float32)
    if not np.all(np.isfinite(vertices)):
        bad = int((~np.isfinite(vertices).all(axis=1)).sum())
        raise BOPFormatError(f"{path}: {bad} of {len(vertices)} vertices are not finite (NaN or inf)")
    faces = np.asarray(tm.faces, dtype=np.int32).reshape(-1, 3)

    raw = tm.metadata.get("_ply_raw", {}).get("vertex", {}).get("data", {})
    raw_keys = set(raw.keys()) if hasattr(raw, "keys") else set(getattr(getattr(raw, "dtype", None), "names", ()) or ())
    normals = None
    if {"nx", "ny", "nz"} <= raw_keys:
        normals = np.stack([np.asarray(raw[k], dtype=np.float32).reshape(-1) for k in ("nx", "ny", "nz")], axis=1)

    colors = None
    visual = tm.visual
    if visual.kind == "vertex":
        colors = np.asarray(visual.vertex_colors, dtype=np.uint8)[:, :3].copy()
    elif visual.kind == "texture" or isinstance(visual, trimesh.visual.TextureVisuals):
        uv = getattr(visual, "uv", None)
        material = getattr(visual, "material", None)
        image = getattr(material, "image", None) if material is not None else None
        name = _texture_file_from_header(path)
        tex_path = (path.parent / name) if name else None
        if uv is not None and tex_path is not None and tex_path.is_file():
            # Read the texture named in the header ourselves, so a failed trimesh lookup (which yields a gray
            # placeholder image, not None) cannot silently grey out the model.
            from PIL import Image

            image = Image.open(tex_path).convert("RGB")
            visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
        if image is not None and uv is not None:
            colors = np.asarray(visual.to_color().vertex_colors, dtype=np.uint8)[:, :3].copy()
    if colors is not None and len(colors) != len(vertices):
        colors = None
    return Mesh(vertices=vertices, faces=faces, colors=colors, normals=normals)


def save_ply(
    path: PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray | None = None,
    normals: np.ndarray | None = None,
) -> None:
    """Save a triangle mesh as binary little-endian PLY (BOP's model layout), atomically.

    Args:
        path: output ``.ply``.
        vertices: (N, 3) float, millimetres (stored as float32 ``x y z``).
        faces: (M, 3) int vertex indices (stored as ``list uchar int vertex_indices``).
        colors: optional (N, 3) uint8 RGB (``uchar red green blue``); float input in [0, 1] is scaled to 255.
        normals: optional (N, 3) float (``float nx ny nz``).
    """
    vertices = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = len(vertices)
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        if len(normals) != n:
            raise ValueError(f"save_ply: normals must be ({n}, 3), got {normals.shape}")
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.dtype != np.uint8:
            colors = np.clip(np.round(colors.astype(np.float64) * (255.0 if colors.max() <= 1.0 else 1.0)), 0, 255)
        colors = colors.astype(np.uint8).reshape(-1, colors.shape[-1])[:, :3]
        if len(colors) != n:
            raise ValueError(f"save_ply: colors must be ({n}, 3), got {colors.shape}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise ValueError(f"save_ply: face indices must be in [0, {n}), got [{faces.min()}, {faces.max()}]")

    vdata = np.empty(n, dtype=np.dtype(fields))
    vdata["x"], vdata["y"], vdata["z"] = vertices.T
    if normals is not None:
        vdata["nx"], vdata["ny"], vdata["nz"] = normals.T
    if colors is not None:
        vdata["red"], vdata["green"], vdata["blue"] = colors.T
    fdata = np.empty(len(faces), dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    fdata["n"] = 3
    fdata["i"] = faces.astype(np.int32)

    ply_type = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by deep6dpose", f"element vertex {n}"]
    header += [f"property {ply_type[t]} {name}" for name, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + vdata.tobytes() + fdata.tobytes())


def model_info_from_vertices(vertices: np.ndarray) -> dict:
    """BOP ``models_info`` entry of a model: diameter and axis-aligned extents (mm).

    The diameter is the largest distance between two model points; it is attained by two vertices of the convex
    hull, so pairwise distances are computed on the hull vertices only (a few hundred points, not N).

    Args:
        vertices: (N, 3) float, millimetres.
    Returns:
        ``{"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"}`` (floats, mm).
    """
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import pdist

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0:
        raise ValueError("model_info_from_vertices: no vertices")
    try:
        pts = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):  # flat or degenerate point sets have no 3D hull
        pts = np.unique(v, axis=0)
    if len(pts) > 6000:  # guard memory of pdist on pathological hulls (round shapes with many hull vertices)
        pts = pts[np.linspace(0, len(pts) - 1, 6000).astype(int)]
    diameter = float(pdist(pts).max()) if len(pts) > 1 else 0.0
    vmin, vmax = v.min(0), v.max(0)
    size = vmax - vmin
    return {
        "diameter": diameter,
        "min_x": float(vmin[0]), "min_y": float(vmin[1]), "min_z": float(vmin[2]),
        "size_x": float(size[0]), "size_y": float(size[1]), "size_z": float(size[2]),
    }


_INFO_FLOAT_KEYS = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")


def load_models_info(path: PathLike) -> dict[int, dict]:
    """Load ``models_info.json``.

    Args:
        path: the JSON file.
    Returns:
        {obj_id: info} with ``diameter``, ``min_x/y/z``, ``size_x/y/z`` (float, mm), optional ``name`` (str),
        ``symmetries_discrete``: list of (4, 4) float64 transforms (translation in mm; empty when none) and
        ``symmetries_continuous``: list of ``{"axis": (3,) float64, "offset": (3,) float64 mm}`` (empty when none).
    Raises:
        BOPFormatError: unparsable JSON, a non-integer obj_id, a missing ``diameter``, wrong-sized symmetry
            matrices or non-finite numbers.
    """
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, dict):
        raise BOPFormatError(f"{path}: expected an object {{obj_id: info}}, got {type(data).__name__}")
    infos: dict[int, dict] = {}
    for key, entry in data.items():
        obj_id = _int_key(path, key, "obj_id")
        where = f"obj_id {obj_id}"
        info: dict[str, Any] = {}
        _require(path, where, entry, "diameter")
        for k in _INFO_FLOAT_KEYS:
            if k in entry:
                info[k] = float(_numbers(path, where, k, entry[k], 1)[0])
        if info["diameter"] <= 0:
            raise BOPFormatError(f"{path}: {where}, diameter must be > 0 mm, got {info['diameter']}")
        for k in _INFO_FLOAT_KEYS:
            if abs(info.get(k, 0.0)) > MAX_MM:
                raise BOPFormatError(f"{path}: {where}, {k} must be at most {MAX_MM:g} mm (10 km), got {info[k]:g}")
        if "name" in entry:
            info["name"] = str(entry["name"])
        info["symmetries_discrete"] = [
            _numbers(path, where, f"symmetries_discrete[{i}]", s, 16).reshape(4, 4)
            for i, s in enumerate(_list(path, where, entry, "symmetries_discrete"))
        ]
        conts = []
        for i, s in enumerate(_list(path, where, entry, "symmetries_continuous")):
            w = f"{where}, symmetries_continuous[{i}]"
            axis = _numbers(path, w, "axis", _require(path, w, s, "axis"), 3)
            if np.linalg.norm(axis) < 1e-9:
                raise BOPFormatError(f"{path}: {w}, axis must be non-zero")
            offset = _numbers(path, w, "offset", s.get("offset", [0.0, 0.0, 0.0]), 3)
            conts.append({"axis": axis, "offset": offset})
        info["symmetries_continuous"] = conts
        check_symmetry_count(len(info["symmetries_discrete"]), len(conts), where=f"{path}: {where}",
                             error=BOPFormatError)
        infos[obj_id] = info
    return infos


def save_models_info(path: PathLike, infos: Mapping[int, Mapping]) -> None:
    """Save ``models_info.json`` (the inverse of :func:`load_models_info`), atomically.

    Symmetries are written flattened as BOP does (16 row-major values; ``axis``/``offset`` lists); empty symmetry
    lists are omitted.
    """
    out: dict[str, dict] = {}
    for obj_id, info in infos.items():
        e: dict[str, Any] = {k: float(info[k]) for k in _INFO_FLOAT_KEYS if k in info}
        if info.get("name") is not None:
            e["name"] = str(info["name"])
        disc = [np.asarray(s, dtype=np.float64).reshape(16).tolist() for s in info.get("symmetries_discrete", []) or []]
        if disc:
            e["symmetries_discrete"] = disc
        cont = [
            {"axis": np.asarray(s["axis"], float).reshape(3).tolist(),
             "offset": np.asarray(s.get("offset", (0, 0, 0)), float).reshape(3).tolist()}
            for s in info.get("symmetries_continuous", []) or []
        ]
        if cont:
            e["symmetries_continuous"] = cont
        out[str(int(obj_id))] = e
    save_json(path, out)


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
        info: a :func:`load_models_info` entry (``diameter``, optional ``symmetries_discrete`` as (4, 4) or 16
            values, ``symmetries_continuous`` with ``axis`` and ``offset``).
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
    discrete: list[tuple[np.ndarray, np.ndarray]] = [(np.eye(3), np.zeros(3))]
    for s in info.get("symmetries_discrete", []) or []:
        T = np.asarray(s, dtype=np.float64).reshape(4, 4)
        discrete.append((T[:3, :3].copy(), T[:3, 3].copy()))

    continuous: list[tuple[np.ndarray, np.ndarray]] = []
    for s in info.get("symmetries_continuous", []) or []:
        axis = np.asarray(s["axis"], dtype=np.float64).reshape(3)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(s.get("offset", (0.0, 0.0, 0.0)), dtype=np.float64).reshape(3)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        for i in range(n_steps):
            theta = 2.0 * math.pi * i / n_steps
            R = np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * (K @ K)
            continuous.append((R, offset - R @ offset))  # rotation about the axis line through `offset`

    if not continuous:
        return discrete
    out = []
    for R_d, t_d in discrete:
        for R_c, t_c in continuous:
            out.append((R_c @ R_d, R_c @ t_d + t_c))
    return out


# ----------------------------------------------------------------------------------------------------------------
# Camera and scene files
# ----------------------------------------------------------------------------------------------------------------


def _check_K(path: Path, where: str, value: Any) -> np.ndarray:
    """Validate a row-major ``cam_K`` (9 finite values, positive focal lengths, last row 0 0 1)."""
    K = _numbers(path, where, "cam_K", value, 9).reshape(3, 3)
    try:
        return check_intrinsics(K, name="cam_K")
    except InputError as e:
        raise BOPFormatError(f"{path}: {where}{', ' if where else ''}{e}") from None


def load_camera(path: PathLike, *, content: Any = _READ) -> dict:
    """Load a dataset's ``camera.json``.

    Args:
        content: the document already parsed (an upload; ``path`` then only names it in messages), else ``path``
            is read.
    Returns:
        ``{"K": (3, 3) float64, "width": int, "height": int, "depth_scale": float, "fx", "fy", "cx", "cy"}``.
    Raises:
        BOPFormatError: missing file or key, non-finite or non-positive values.
    """
    path = Path(path)
    data = _document(path, content)
    if not isinstance(data, dict):
        raise BOPFormatError(f"{path}: expected an object with fx, fy, cx, cy, width, height, got {type(data).__name__}")
    vals = {}
    for k in ("fx", "fy", "cx", "cy", "width", "height"):
        vals[k] = float(_numbers(path, "", k, _require(path, "", data, k), 1)[0])
    for k in ("fx", "fy", "width", "height"):
        if vals[k] <= 0:
            raise BOPFormatError(f"{path}: {k} must be > 0, got {vals[k]}")
    for k in ("width", "height"):
        if vals[k] != int(vals[k]) or vals[k] > MAX_IMAGE_SIDE:
            raise BOPFormatError(f"{path}: {k} must be an integer number of pixels in [1, {MAX_IMAGE_SIDE}], "
                                 f"got {vals[k]:g}")
    depth_scale = float(_numbers(path, "", "depth_scale", data.get("depth_scale", 1.0), 1)[0])
    K = np.array([[vals["fx"], 0.0, vals["cx"]], [0.0, vals["fy"], vals["cy"]], [0.0, 0.0, 1.0]])
    try:
        K = check_intrinsics(K, (int(vals["height"]), int(vals["width"])), name="camera")
    except InputError as e:
        raise BOPFormatError(f"{path}: {e}") from None
    return {"K": K, "width": int(vals["width"]), "height": int(vals["height"]), "depth_scale": depth_scale,
            **{k: vals[k] for k in ("fx", "fy", "cx", "cy")}}


def save_camera(path: PathLike, K: np.ndarray, width: int, height: int, depth_scale: float = 1.0) -> None:
    """Save ``camera.json`` from a (3, 3) ``K`` and the image size in pixels, atomically."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    content = {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": float(depth_scale), "fx": K[0, 0], "fy": K[1, 1],
               "height": int(height), "width": int(width)}
    atomic_write_bytes(path, (json.dumps(json_value(content), indent=2, sort_keys=True) + "\n").encode())


def load_scene_camera(path: PathLike, *, content: Any = _READ) -> dict[int, dict]:
    """Load ``scene_camera.json``.

    Args:
        content: the document already parsed (an upload; ``path`` then only names it in messages), else ``path``
            is read.
    Returns:
        {im_id: {"cam_K": (3, 3) float64, "depth_scale": float, and when present "cam_R_w2c": (3, 3),
        "cam_t_w2c": (3,) mm}}.
    Raises:
        BOPFormatError: unparsable JSON, a non-integer im_id, missing ``cam_K``, wrong sizes, non-finite values.
    """
    path = Path(path)
    data = _document(path, content)
    if not isinstance(data, dict):
        raise BOPFormatError(f"{path}: expected an object {{im_id: camera}}, got {type(data).__name__}")
    out: dict[int, dict] = {}
    for key, entry in data.items():
        im_id = _int_key(path, key, "im_id")
        where = f"im_id {im_id}"
        cam = {"cam_K": _check_K(path, where, _require(path, where, entry, "cam_K")),
               "depth_scale": float(_numbers(path, where, "depth_scale", entry.get("depth_scale", 1.0), 1)[0])}
        if "cam_R_w2c" in entry:
            cam["cam_R_w2c"] = _numbers(path, where, "cam_R_w2c", entry["cam_R_w2c"], 9).reshape(3, 3)
        if "cam_t_w2c" in entry:
            cam["cam_t_w2c"] = _numbers(path, where, "cam_t_w2c", entry["cam_t_w2c"], 3)
        out[im_id] = cam
    return out


def save_scene_camera(path: PathLike, scene_camera: Mapping[int, Mapping]) -> None:
    """Save ``scene_camera.json`` (inverse of :func:`load_scene_camera`): ``cam_K`` flattened row-major."""
    out = {}
    for im_id, cam in scene_camera.items():
        e: dict[str, Any] = {"cam_K": np.asarray(cam["cam_K"], np.float64).reshape(9).tolist(),
                             "depth_scale": float(cam.get("depth_scale", 1.0))}
        if "cam_R_w2c" in cam:
            e["cam_R_w2c"] = np.asarray(cam["cam_R_w2c"], np.float64).reshape(9).tolist()
        if "cam_t_w2c" in cam:
            e["cam_t_w2c"] = np.asarray(cam["cam_t_w2c"], np.float64).reshape(3).tolist()
        out[str(int(im_id))] = e
    save_json(path, out)


MAX_GT_INSTANCES = 1000
"""Ground-truth instances one image of ``scene_gt.json`` may have (BOP's busiest scenes have a few dozen; 20,000
drove the 3D viewer past 8 GB)."""


def load_scene_gt(path: PathLike, models_info: Mapping[int, Mapping] | None = None, *,
                  content: Any = _READ) -> dict[int, list[dict]]:
    """Load ``scene_gt.json`` and validate every pose.

    Args:
        path: the JSON file.
        models_info: optional :func:`load_models_info` result; when given, every ``obj_id`` must be in it and the
            units check below uses the diameters.
        content: the document already parsed (an upload; ``path`` then only names it in messages), else ``path``
            is read.
    Returns:
        {im_id: [{"obj_id": int, "cam_R_m2c": (3, 3) float64, "cam_t_m2c": (3,) float64 mm}, ...]} in file order
        (the list index is the ``gt_id`` used by mask file names).
    Raises:
        BOPFormatError: unparsable JSON, missing keys, wrong sizes, non-finite numbers, a ``cam_R_m2c`` that is
            not a rotation (``|R R^T - I| > 1e-2`` or ``det R < 0``), an unknown ``obj_id``, translations that
            look like metres (every ``|t_z| < 10`` while the objects are larger than 10 mm), or more than
            :data:`MAX_GT_INSTANCES` instances in one image.
    """
    path = Path(path)
    data = _document(path, content)
    if not isinstance(data, dict):
        raise BOPFormatError(f"{path}: expected an object {{im_id: [instances]}}, got {type(data).__name__}")
    out: dict[int, list[dict]] = {}
    for key, entries in data.items():
        im_id = _int_key(path, key, "im_id")
        if not isinstance(entries, list):
            raise BOPFormatError(f"{path}: im_id {im_id}: expected a list of instances, got {type(entries).__name__}")
        if len(entries) > MAX_GT_INSTANCES:
            raise BOPFormatError(f"{path}: im_id {im_id}: {len(entries)} instances, more than any real image holds "
                                 f"(at most {MAX_GT_INSTANCES}, deep6dpose.data.bop.MAX_GT_INSTANCES)")
        insts = []
        for gt_id, e in enumerate(entries):
            where = f"im_id {im_id}, gt {gt_id}"
            obj_id_raw = _require(path, where, e, "obj_id")
            if (isinstance(obj_id_raw, bool) or not isinstance(obj_id_raw, (int, float))
                    or not math.isfinite(obj_id_raw) or int(obj_id_raw) != obj_id_raw):
                raise BOPFormatError(f"{path}: {where}: obj_id must be an integer, got {obj_id_raw!r}")
            obj_id = int(obj_id_raw)
            if models_info is not None and obj_id not in models_info:
                raise BOPFormatError(f"{path}: {where}: obj_id {obj_id} is not in models_info "
                                     f"(known: {sorted(models_info)})")
            R = _numbers(path, where, "cam_R_m2c", _require(path, where, e, "cam_R_m2c"), 9).reshape(3, 3)
            err = float(np.abs(R @ R.T - np.eye(3)).max())
            if err > _ROTATION_TOL or np.linalg.det(R) < 0:
                raise BOPFormatError(f"{path}: {where}: cam_R_m2c is not a rotation matrix "
                                     f"(max |R R^T - I| = {err:.3g}, det = {np.linalg.det(R):.3g})")
            t = _numbers(path, where, "cam_t_m2c", _require(path, where, e, "cam_t_m2c"), 3)
            if np.abs(t).max() > MAX_MM:
                raise BOPFormatError(f"{path}: {where}, cam_t_m2c must be at most {MAX_MM:g} mm (10 km) in each "
                                     f"coordinate, got {t.tolist()}")
            insts.append({"obj_id": obj_id, "cam_R_m2c": R, "cam_t_m2c": t})
        out[im_id] = insts
    _check_translation_units(path, out, models_info)
    return out


def _check_translation_units(path: Path, scene_gt: Mapping[int, list[dict]], models_info: Mapping | None) -> None:
    """Reject a file whose translations all look like metres: every |t_z| < 10 for objects larger than 10 mm.

    A real camera cannot image an object from under 1 cm away, so a whole file of such depths means ``cam_t_m2c``
    was written in metres (a common mistake; BOP uses millimetres).
    """
    tz = [abs(float(e["cam_t_m2c"][2])) for insts in scene_gt.values() for e in insts]
    if not tz or max(tz) >= _METRES_SUSPECT_TZ:
        return
    if models_info is not None:
        diams = [models_info[e["obj_id"]]["diameter"] for insts in scene_gt.values() for e in insts]
        if max(diams) <= _METRES_SUSPECT_TZ:
            return  # tiny objects really can be this close
    raise BOPFormatError(f"{path}: cam_t_m2c looks like metres (every |t_z| < {_METRES_SUSPECT_TZ:g}, largest "
                         f"{max(tz):.3g}); BOP expects millimetres")


def save_scene_gt(path: PathLike, scene_gt: Mapping[int, Sequence[Mapping]]) -> None:
    """Save ``scene_gt.json`` (inverse of :func:`load_scene_gt`): rotations flattened row-major, t in mm."""
    out = {}
    for im_id, insts in scene_gt.items():
        out[str(int(im_id))] = [
            {"cam_R_m2c": np.asarray(e["cam_R_m2c"], np.float64).reshape(9).tolist(),
             "cam_t_m2c": np.asarray(e["cam_t_m2c"], np.float64).reshape(3).tolist(),
             "obj_id": int(e["obj_id"])}
            for e in insts
        ]
    save_json(path, out)


_GT_INFO_INT_KEYS = ("px_count_all", "px_count_valid", "px_count_visib")


def load_scene_gt_info(path: PathLike, *, content: Any = _READ) -> dict[int, list[dict]]:
    """Load ``scene_gt_info.json``.

    Args:
        content: the document already parsed (an upload; ``path`` then only names it in messages), else ``path``
            is read.
    Returns:
        {im_id: [{"bbox_obj": (4,) int64 x, y, w, h, "bbox_visib": (4,) int64 x, y, w, h (-1s when invisible),
        "px_count_all", "px_count_valid", "px_count_visib": int, "visib_fract": float}, ...]} aligned with
        ``scene_gt.json``. Pixel counts absent from the file are omitted; ``visib_fract`` and both boxes are
        required.
    Raises:
        BOPFormatError: unparsable JSON, missing keys, boxes without 4 integers, non-finite numbers,
            ``visib_fract`` outside [0, 1].
    """
    path = Path(path)
    data = _document(path, content)
    if not isinstance(data, dict):
        raise BOPFormatError(f"{path}: expected an object {{im_id: [infos]}}, got {type(data).__name__}")
    out: dict[int, list[dict]] = {}
    for key, entries in data.items():
        im_id = _int_key(path, key, "im_id")
        if not isinstance(entries, list):
            raise BOPFormatError(f"{path}: im_id {im_id}: expected a list of infos, got {type(entries).__name__}")
        infos = []
        for gt_id, e in enumerate(entries):
            where = f"im_id {im_id}, gt {gt_id}"
            info: dict[str, Any] = {}
            for k in ("bbox_obj", "bbox_visib"):
                b = _numbers(path, where, k, _require(path, where, e, k), 4)
                if not np.all(b == np.round(b)):
                    raise BOPFormatError(f"{path}: {where}: {k} must be 4 integers x, y, w, h, got {b.tolist()}")
                info[k] = b.astype(np.int64)
            for k in _GT_INFO_INT_KEYS:
                if k in e:
                    info[k] = int(_numbers(path, where, k, e[k], 1)[0])
            vf = float(_numbers(path, where, "visib_fract", _require(path, where, e, "visib_fract"), 1)[0])
            if not -1e-6 <= vf <= 1.01:  # renderers' edge pixels can overshoot 1 by a hair: tolerated, clamped
                raise BOPFormatError(f"{path}: {where}: visib_fract must be in [0, 1], got {vf}")
            info["visib_fract"] = min(max(vf, 0.0), 1.0)
            infos.append(info)
        out[im_id] = infos
    return out


def save_scene_gt_info(path: PathLike, scene_gt_info: Mapping[int, Sequence[Mapping]]) -> None:
    """Save ``scene_gt_info.json`` (inverse of :func:`load_scene_gt_info`)."""
    out = {}
    for im_id, infos in scene_gt_info.items():
        rows = []
        for e in infos:
            r: dict[str, Any] = {k: [int(v) for v in np.asarray(e[k]).reshape(4)] for k in ("bbox_obj", "bbox_visib")}
            r.update({k: int(e[k]) for k in _GT_INFO_INT_KEYS if k in e})
            r["visib_fract"] = float(e["visib_fract"])
            rows.append(r)
        out[str(int(im_id))] = rows
    save_json(path, out)


def gt_info_from_masks(mask: np.ndarray | None, mask_visib: np.ndarray) -> dict:
    """A ``scene_gt_info`` entry computed from an instance's full and visible masks (no depth: valid = all).

    Args:
        mask: (H, W) bool silhouette of the whole object (unoccluded), or None (then the visible mask is used).
        mask_visib: (H, W) bool visible part.
    Returns:
        dict with ``bbox_obj``, ``bbox_visib`` (x, y, w, h; -1s when empty), pixel counts and ``visib_fract``.
    """
    mask_visib = np.asarray(mask_visib, bool)
    mask = mask_visib if mask is None else np.asarray(mask, bool)
    n_all, n_visib = int(mask.sum()), int(mask_visib.sum())
    return {"bbox_obj": mask_to_bbox_xywh(mask), "bbox_visib": mask_to_bbox_xywh(mask_visib),
            "px_count_all": n_all, "px_count_valid": n_all, "px_count_visib": n_visib,
            "visib_fract": float(n_visib / n_all) if n_all > 0 else 0.0}


def projected_model_box(info: Mapping[str, Any] | None, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Box (4,) x1, y1, x2, y2 px of a model's projected 3D bounding box (``models_info`` extents; not clipped to
    the image); zeros without the extents or when a corner is behind the camera."""
    if info is None or not all(k in info for k in ("min_x", "size_x")):
        return np.zeros(4)
    lo = np.array([info["min_x"], info["min_y"], info["min_z"]], np.float64)
    hi = lo + np.array([info["size_x"], info["size_y"], info["size_z"]], np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cam = corners @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(3)
    if np.any(cam[:, 2] <= 0):
        return np.zeros(4)
    uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return np.concatenate([uv.min(0), uv.max(0)])


def gt_instances(entries: Sequence[Mapping[str, Any]], infos: Sequence[Mapping[str, Any]] | None, K: np.ndarray,
                 models_info: Mapping[int, Mapping[str, Any]], scene_id: int = 0, im_id: int = 0,
                 masks_visib: Sequence[np.ndarray | None] | None = None) -> list[GTInstance]:
    """The :class:`GTInstance` s of one image, however its BOP files arrived (a dataset folder or uploads).

    Args:
        entries: the image's :func:`load_scene_gt` entries; infos: its :func:`load_scene_gt_info` entries (same
            order) or None; K: (3, 3) of the image; models_info: for the boxes without ``infos``.
        scene_id, im_id: kept in ``extra``; masks_visib: per entry, the visible mask or None.
    Returns:
        one instance per entry: ``box`` is ``bbox_visib`` as x1, y1, x2, y2 (zeros when not visible) and
        ``visib_fract`` the file's; without ``infos`` the box of the projected 3D bounding box
        (:func:`projected_model_box`) and ``visib_fract`` 1.
    Raises:
        BOPFormatError: ``infos`` has another number of entries than ``entries``.
    """
    if infos is not None and len(infos) != len(entries):
        raise BOPFormatError(f"im_id {im_id}: scene_gt_info has {len(infos)} entries for {len(entries)} instances "
                             "of scene_gt")
    out = []
    for gt_id, e in enumerate(entries):
        extra: dict[str, Any] = {"scene_id": scene_id, "im_id": im_id}
        visib_fract = 1.0
        if infos is not None:
            info = infos[gt_id]
            bv = info["bbox_visib"]
            box = bbox_xywh_to_xyxy(bv) if bv[2] > 0 and bv[3] > 0 else np.zeros(4)
            visib_fract = info["visib_fract"]
            extra["bbox_obj"] = bbox_xywh_to_xyxy(info["bbox_obj"])
            if "px_count_visib" in info:
                extra["px_count_visib"] = info["px_count_visib"]
        else:
            box = projected_model_box(models_info.get(e["obj_id"]), e["cam_R_m2c"], e["cam_t_m2c"], K)
        mask = None if masks_visib is None else masks_visib[gt_id]
        out.append(GTInstance(obj_id=e["obj_id"], R=np.array(e["cam_R_m2c"], np.float64),
                              t=np.array(e["cam_t_m2c"], np.float64), box=box, mask_visib=mask,
                              visib_fract=float(visib_fract), gt_id=gt_id, extra=extra))
    return out


def mask_to_bbox_xywh(mask: np.ndarray) -> np.ndarray:
    """BOP box of a mask: (4,) int64 ``x, y, w, h`` with ``w = x_max - x_min + 1``; ``[-1, -1, -1, -1]`` if empty."""
    ys, xs = np.nonzero(np.asarray(mask))
    if len(xs) == 0:
        return np.full(4, -1, dtype=np.int64)
    x, y = xs.min(), ys.min()
    return np.array([x, y, xs.max() - x + 1, ys.max() - y + 1], dtype=np.int64)


def bbox_xywh_to_xyxy(b: Sequence[float]) -> np.ndarray:
    """BOP ``x, y, w, h`` to the library's ``x1, y1, x2, y2`` (float64, ``x2 = x + w``: the right pixel edge)."""
    x, y, w, h = (float(v) for v in b)
    return np.array([x, y, x + w, y + h], dtype=np.float64)


# ----------------------------------------------------------------------------------------------------------------
# Images and masks
# ----------------------------------------------------------------------------------------------------------------


def mask_path(scene_dir: PathLike, im_id: int, gt_id: int, visib: bool = True) -> Path:
    """``{scene_dir}/mask_visib/{im_id:06d}_{gt_id:06d}.png`` (or ``mask/`` when ``visib`` is False)."""
    return Path(scene_dir) / ("mask_visib" if visib else "mask") / f"{im_id:06d}_{gt_id:06d}.png"


def load_mask(path: PathLike) -> np.ndarray:
    """Load a BOP mask PNG (0 / 255; any non-zero counts) as an (H, W) bool array."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise BOPFormatError(f"{path}: mask file not found")
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise BOPFormatError(f"{path}: cannot decode mask image")
    if m.ndim == 3:
        m = m.max(axis=2)
    return m > 0


def save_mask(path: PathLike, mask: np.ndarray) -> None:
    """Save an (H, W) bool (or 0/1, 0/255) mask as a 0/255 uint8 PNG, atomically."""
    import cv2

    m = (np.asarray(mask) > 0).astype(np.uint8) * 255
    if m.ndim != 2:
        raise ValueError(f"save_mask: expected an (H, W) mask, got shape {m.shape}")
    ok, buf = cv2.imencode(".png", m)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def image_path(scene_dir: PathLike, im_id: int) -> Path:
    """The image file of ``im_id``: ``rgb/{im_id:06d}.png`` or ``.jpg``, else ``gray/{im_id:06d}.png|.tif|.jpg``.

    Raises:
        BOPFormatError: no such file.
    """
    scene_dir = Path(scene_dir)
    for sub, exts in (("rgb", (".png", ".jpg", ".jpeg")), ("gray", (".png", ".tif", ".jpg"))):
        for ext in exts:
            p = scene_dir / sub / f"{im_id:06d}{ext}"
            if p.is_file():
                return p
    raise BOPFormatError(f"{scene_dir}: image of im_id {im_id} not found (looked for rgb/{im_id:06d}.png|jpg, "
                         f"gray/{im_id:06d}.png|tif|jpg)")


def _check_image_bytes(path: Path, data: bytes) -> None:
    """Refuse, before decoding, what OpenCV would decode badly: empty files, images larger than
    :data:`deep6dpose.images.MAX_PIXELS` (a decompression bomb makes OpenCV allocate gigabytes) and truncated
    JPEGs (OpenCV fills their missing part with grey and only prints a warning)."""
    from deep6dpose.images import MAX_PIXELS, header_size, too_large_message

    if not data:
        raise BOPFormatError(f"{path}: the image file is empty")
    w, h = header_size(data) or (0, 0)  # the header only; not a format Pillow knows: OpenCV decides below
    if w * h > MAX_PIXELS:
        raise BOPFormatError(too_large_message(str(path), f"{w}x{h}"))
    # JPEG: the end-of-image marker must follow the last start-of-scan (stuffed scan data holds neither marker).
    if data[:2] == b"\xff\xd8" and data.rfind(b"\xff\xd9") < data.rfind(b"\xff\xda"):
        raise BOPFormatError(f"{path}: truncated JPEG (no end-of-image marker after the last scan)")


def load_image(path: PathLike) -> np.ndarray:
    """Load an image file as (H, W, 3) uint8 RGB (grayscale is repeated to 3 channels, 16-bit scaled to 8).

    Pixels are returned as stored: an EXIF orientation tag is not applied, because ``cam_K`` and the masks of
    a BOP scene refer to the stored pixel grid.

    Raises:
        BOPFormatError: missing, empty, undecodable or truncated files, images above ``images.MAX_PIXELS``.
    """
    import cv2

    from deep6dpose.images import to_uint8

    path = Path(path)
    if not path.is_file():
        raise BOPFormatError(f"{path}: image file not found")
    limits.check_file_size(path, "MAX_IMAGE_BYTES", BOPFormatError)  # stat before reading
    try:
        data = path.read_bytes()
    except OSError as e:
        raise BOPFormatError(f"{path}: cannot read the file ({e.strerror or e})") from None
    _check_image_bytes(path, data)
    im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise BOPFormatError(f"{path}: cannot decode image")
    if im.dtype == np.uint16:
        im = to_uint8(im, 65535.0)  # the uploads' rule (deep6dpose.images)
    if im.ndim == 2:
        im = np.repeat(im[:, :, None], 3, axis=2)
    elif im.shape[2] == 4:
        im = cv2.cvtColor(im, cv2.COLOR_BGRA2RGB)
    else:
        im = cv2.cvtColor(im, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(im)


def save_image(path: PathLike, rgb: np.ndarray, jpg_quality: int = 95) -> None:
    """Save an (H, W, 3) uint8 RGB image as PNG or JPEG (by the file extension), atomically."""
    import cv2

    path = Path(path)
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"save_image: expected (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    ext = path.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpg_quality)] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise OSError(f"{path}: image encoding failed")
    atomic_write_bytes(path, buf.tobytes())


# ----------------------------------------------------------------------------------------------------------------
# Dataset index and scene writer
# ----------------------------------------------------------------------------------------------------------------

_SCENE_DIR = re.compile(r"^\d{6}$")


def _is_split_dir(p: Path) -> bool:
    return p.is_dir() and any(_SCENE_DIR.match(c.name) and (c / "scene_gt.json").is_file() for c in p.iterdir())


@dataclass
class _Scene:
    scene_id: int
    dir: Path
    camera: dict[int, dict]
    gt: dict[int, list[dict]]
    gt_info: dict[int, list[dict]] | None
    has_mask_visib: bool
    has_mask: bool


class BOPDataset:
    """Read-only index of a BOP dataset split: images, intrinsics, ground-truth poses, boxes, masks and models.

    All scene files are loaded and validated up front (a malformed file fails at construction with a
    :class:`BOPFormatError` naming it); images and masks are read on demand.

    Args:
        path: a split folder (it holds 6-digit scene folders with ``scene_gt.json``, e.g. ``lmo/test``) or a
            dataset root (then ``split`` names the subfolder; when omitted the only split folder is used).
        split: split folder name under a dataset root (``"test"``, ``"train_pbr"``, ...).
        models: the models folder (with ``models_info.json`` and ``obj_{obj_id:06d}.ply``), or an already loaded
            ``{obj_id: info}`` dict; defaults to ``<root>/models`` when it exists. When models are known, every
            ``obj_id`` of ``scene_gt.json`` must be among them.
        dataset_name: name used for :func:`known_object_names` (defaults to the root folder's name).

    Attributes:
        root: dataset root; split_dir: the split folder.
        images: list of ``(scene_id, im_id)``, sorted; the index ``i`` of every per-image method.
        models_info: ``{obj_id: info}`` (:func:`load_models_info`), empty when no models are known.
        obj_ids: sorted object ids (of the models when known, else those seen in the ground truth).
        names: ``{obj_id: name}`` (``models_info`` ``name``, else the known table, else ``obj_{obj_id:06d}``).
        camera: :func:`load_camera` of ``<root>/camera.json``, or None.
        models_dir: the models folder, or None.
    """

    def __init__(self, path: PathLike, split: str | None = None, models: PathLike | Mapping[int, Mapping] | None = None,
                 dataset_name: str | None = None) -> None:
        path = user_path(path, BOPFormatError)  # "~/data", "~nosuchuser/x", over-long names: a message each
        if not path.is_dir():
            raise BOPFormatError(f"{path}: dataset folder not found")
        if split is not None:
            split_dir = path / split
            if not _is_split_dir(split_dir):
                raise BOPFormatError(f"{split_dir}: split {split!r} not found (no 6-digit scene folders with "
                                     f"scene_gt.json)")
        elif _is_split_dir(path):
            split_dir = path
        else:
            splits = sorted(c.name for c in path.iterdir() if _is_split_dir(c))
            if not splits:
                raise BOPFormatError(f"{path}: neither a BOP split folder (6-digit scene folders with scene_gt.json)"
                                     f" nor a dataset root holding one")
            if len(splits) > 1:
                raise BOPFormatError(f"{path}: several splits {splits}; pass split=")
            split_dir = path / splits[0]
        self.split_dir = split_dir
        self.root = split_dir.parent
        self.dataset_name = dataset_name or self.root.name

        self.models_dir: Path | None = None
        if models is None:
            if (self.root / "models" / "models_info.json").is_file():
                self.models_dir = self.root / "models"
            self.models_info: dict[int, dict] = load_models_info(self.models_dir / "models_info.json") if self.models_dir else {}
        elif isinstance(models, Mapping):
            self.models_info = {int(k): dict(v) for k, v in models.items()}
        else:
            self.models_dir = user_path(models, BOPFormatError)
            self.models_info = load_models_info(self.models_dir / "models_info.json")
        self.camera = load_camera(self.root / "camera.json") if (self.root / "camera.json").is_file() else None

        known = self.models_info or None
        self._scenes: dict[int, _Scene] = {}
        self.images: list[tuple[int, int]] = []
        self._image_paths: dict[tuple[int, int], Path] = {}
        for d in sorted(c for c in split_dir.iterdir() if _SCENE_DIR.match(c.name) and c.is_dir()):
            if not (d / "scene_gt.json").is_file():
                continue
            scene = self._load_scene(d, known)
            self._scenes[scene.scene_id] = scene
            self.images += [(scene.scene_id, im_id) for im_id in sorted(scene.gt)]

        seen = sorted({e["obj_id"] for s in self._scenes.values() for insts in s.gt.values() for e in insts})
        self.obj_ids: list[int] = sorted(self.models_info) if self.models_info else seen
        table = known_object_names(self.dataset_name)
        self.names: dict[int, str] = {
            o: self.models_info.get(o, {}).get("name") or table.get(o) or f"obj_{o:06d}" for o in self.obj_ids}
        self._meshes: dict[int, Mesh] = {}

    def _load_scene(self, d: Path, models_info: Mapping | None) -> _Scene:
        scene_id = int(d.name)
        gt = load_scene_gt(d / "scene_gt.json", models_info)
        camera = load_scene_camera(d / "scene_camera.json")
        gt_info = load_scene_gt_info(d / "scene_gt_info.json") if (d / "scene_gt_info.json").is_file() else None
        for im_id, insts in gt.items():
            if im_id not in camera:
                raise BOPFormatError(f"{d / 'scene_camera.json'}: im_id {im_id} (in scene_gt.json) is missing")
            if gt_info is not None:
                if im_id not in gt_info:
                    raise BOPFormatError(f"{d / 'scene_gt_info.json'}: im_id {im_id} (in scene_gt.json) is missing")
                if len(gt_info[im_id]) != len(insts):
                    raise BOPFormatError(f"{d / 'scene_gt_info.json'}: im_id {im_id} has {len(gt_info[im_id])} "
                                         f"entries, scene_gt.json has {len(insts)}")
        # One listing per folder instead of a stat per file: missing files fail here, with their names.
        listing = {sub: set(os.listdir(d / sub)) if (d / sub).is_dir() else set()
                   for sub in ("rgb", "gray", "mask", "mask_visib")}
        for im_id in sorted(gt):
            stem = f"{im_id:06d}"
            for sub, ext in (("rgb", ".png"), ("rgb", ".jpg"), ("rgb", ".jpeg"), ("gray", ".png"), ("gray", ".tif"),
                             ("gray", ".jpg")):
                if stem + ext in listing[sub]:
                    self._image_paths[(scene_id, im_id)] = d / sub / (stem + ext)
                    break
            else:
                raise BOPFormatError(f"{d / 'rgb' / (stem + '.png')}: image file of im_id {im_id} not found (also looked "
                                     f"for rgb/{stem}.jpg and gray/{stem}.png|tif|jpg)")
            for sub in ("mask", "mask_visib"):
                if not listing[sub]:
                    continue
                for gt_id in range(len(gt[im_id])):
                    name = f"{stem}_{gt_id:06d}.png"
                    if name not in listing[sub]:
                        raise BOPFormatError(f"{d / sub / name}: mask file not found (im_id {im_id}, gt {gt_id})")
        return _Scene(scene_id, d, camera, gt, gt_info, bool(listing["mask_visib"]), bool(listing["mask"]))

    def __len__(self) -> int:
        return len(self.images)

    def __repr__(self) -> str:
        return (f"BOPDataset({str(self.split_dir)!r}, {len(self._scenes)} scenes, {len(self.images)} images, "
                f"{self.num_instances} instances, obj_ids={self.obj_ids})")

    @property
    def scene_ids(self) -> list[int]:
        return sorted(self._scenes)

    @property
    def num_instances(self) -> int:
        """Number of ground-truth instances over all images (visible or not)."""
        return sum(len(s.gt[im]) for s in self._scenes.values() for im in s.gt)

    def _scene(self, i: int) -> tuple[_Scene, int]:
        scene_id, im_id = self.images[i]
        return self._scenes[scene_id], im_id

    def image_path(self, i: int) -> Path:
        """Path of image ``i``'s RGB (or gray) file."""
        return self._image_paths[self.images[i]]

    def rgb(self, i: int) -> np.ndarray:
        """Image ``i`` as (H, W, 3) uint8 RGB."""
        return load_image(self.image_path(i))

    def K(self, i: int) -> np.ndarray:
        """Intrinsics of image ``i``: (3, 3) float64 ``cam_K`` in pixels."""
        scene, im_id = self._scene(i)
        return scene.camera[im_id]["cam_K"].copy()

    def scene_camera(self, i: int) -> dict:
        """The full ``scene_camera.json`` entry of image ``i``."""
        scene, im_id = self._scene(i)
        return scene.camera[im_id]

    def has_masks(self, i: int) -> bool:
        """Whether image ``i``'s scene has ``mask_visib/`` files."""
        return self._scene(i)[0].has_mask_visib

    def mask_visib(self, i: int, gt_id: int) -> np.ndarray | None:
        """(H, W) bool visible mask of instance ``gt_id`` of image ``i``, or None when the scene has no masks."""
        scene, im_id = self._scene(i)
        return load_mask(mask_path(scene.dir, im_id, gt_id, visib=True)) if scene.has_mask_visib else None

    def mask(self, i: int, gt_id: int) -> np.ndarray | None:
        """(H, W) bool full (unoccluded) silhouette of instance ``gt_id`` of image ``i``, or None."""
        scene, im_id = self._scene(i)
        return load_mask(mask_path(scene.dir, im_id, gt_id, visib=False)) if scene.has_mask else None

    def gt_info(self, i: int) -> list[dict] | None:
        """The ``scene_gt_info.json`` entries of image ``i`` (aligned with :meth:`gt`), or None."""
        scene, im_id = self._scene(i)
        return None if scene.gt_info is None else scene.gt_info[im_id]

    def gt(self, i: int, load_masks: bool = True) -> list[GTInstance]:
        """Ground truth of image ``i``, one :class:`GTInstance` per ``scene_gt.json`` entry (invisible ones too).

        ``box`` is ``bbox_visib`` as x1, y1, x2, y2 (all zeros when the instance is not visible, ``bbox_visib``
        = -1s); without ``scene_gt_info.json`` it is the box of the projected 3D bounding box of the model (needs
        models_info; else zeros). ``mask_visib`` is loaded when ``load_masks`` and the scene has masks.
        ``extra`` holds ``scene_id``, ``im_id``, and when known ``bbox_obj`` (x1, y1, x2, y2) and ``px_count_visib``.
        """
        scene, im_id = self._scene(i)
        infos = scene.gt_info[im_id] if scene.gt_info is not None else None
        masks = None
        if load_masks and scene.has_mask_visib:
            masks = [load_mask(mask_path(scene.dir, im_id, gt_id, visib=True)) for gt_id in range(len(scene.gt[im_id]))]
        return gt_instances(scene.gt[im_id], infos, scene.camera[im_id]["cam_K"], self.models_info,
                            scene_id=scene.scene_id, im_id=im_id, masks_visib=masks)

    def model_path(self, obj_id: int) -> Path:
        """``models/obj_{obj_id:06d}.ply``."""
        if self.models_dir is None:
            raise BOPFormatError(f"{self.root}: no models folder known (pass models=)")
        return self.models_dir / f"obj_{obj_id:06d}.ply"

    def model(self, obj_id: int) -> Mesh:
        """The object model of ``obj_id`` (:func:`load_ply`, cached)."""
        if obj_id not in self._meshes:
            self._meshes[obj_id] = load_ply(self.model_path(obj_id))
        return self._meshes[obj_id]
