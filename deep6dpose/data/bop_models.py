"""BOP object models: ``models/obj_{obj_id:06d}.ply`` meshes and ``models/models_info.json`` (diameters, extents,
symmetries; mm), and the names of known datasets' objects.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from deep6dpose import limits
from deep6dpose.data.bop_json import MAX_MM, PathLike, _int_key, _list, _numbers, _require, load_json, save_json
from deep6dpose.fileio import atomic_write_bytes
from deep6dpose.errors import BOPFormatError, InputError
from deep6dpose.geometry.symmetry import check_symmetry_count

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
