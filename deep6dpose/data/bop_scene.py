"""BOP camera and scene files: ``camera.json``, per scene ``scene_camera.json``, ``scene_gt.json`` and
``scene_gt_info.json``, and the ground-truth instances built from them (boxes converted from BOP's x, y, w, h).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from deep6dpose.data.bop_json import MAX_MM, PathLike, _READ, _document, _int_key, _numbers, _require, save_json
from deep6dpose.fileio import atomic_write_bytes, json_value
from deep6dpose.errors import BOPFormatError, InputError
from deep6dpose.geometry import MAX_IMAGE_SIDE, box3d_corners, check_intrinsics, projected_box
from deep6dpose.structures import GTInstance

# LM-O's stored rotations are orthonormal to ~1e-6; synthetic writers round to 8 digits. 1e-2 rejects matrices
# that are not rotations (scaled, sheared, transposed garbage) while accepting any honestly rounded rotation.
_ROTATION_TOL = 1e-2
# A translation whose |t_z| is below this (mm) for every instance of a file, for objects larger than it, is
# almost certainly in metres.
_METRES_SUSPECT_TZ = 10.0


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
    the image): :func:`deep6dpose.geometry.projected_box` of the :func:`~deep6dpose.geometry.box3d_corners`;
    zeros without the extents or when a corner is behind the camera."""
    if info is None or not all(k in info for k in ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z")):
        return np.zeros(4)
    corners = box3d_corners(info)
    R, t = np.asarray(R, np.float64).reshape(3, 3), np.asarray(t, np.float64).reshape(3)
    if np.any(corners @ R[2] + t[2] <= 0):
        return np.zeros(4)
    return projected_box(R, t, K, corners)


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
