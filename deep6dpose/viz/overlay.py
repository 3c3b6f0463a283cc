"""2D overlays of detections and ground truth on an RGB image: masks, 2D boxes, projected 3D boxes, object axes.

Pure numpy + OpenCV, no Streamlit: the app, the benchmarks and the tests call the same functions. Poses follow
BOP's convention (``x_cam = R @ X + t``, ``t`` in mm, ``K`` in pixels of the image drawn on); the projected 3D box
of an object is the box of its ``models_info.json`` entry (``min_x .. size_z``, mm).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from deep6dpose.errors import InputError
from deep6dpose.geometry import BOX3D_EDGES, Camera, as_camera, box3d_corners, project_points
from deep6dpose.structures import Detection, GTInstance

# One colour per instance (RGB), a qualitative palette (Tableau 10) so neighbouring instances stay distinct.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)
GT_COLOR: tuple[int, int, int] = (0, 255, 0)  # the paper's figures: ground truth green ...
PRED_COLOR: tuple[int, int, int] = (255, 0, 0)  # ... and the prediction red
AXIS_COLORS: tuple[tuple[int, int, int], ...] = ((255, 0, 0), (0, 255, 0), (0, 0, 255))  # x, y, z = R, G, B

_MASK_ALPHA = 0.45
_MIN_DEPTH_MM = 1.0  # 3D-box corners closer than this to the camera plane are not drawn (projection explodes)
_COORD_LIMIT = 1 << 15  # OpenCV draws with int coordinates; clamp far-away projections to keep them in range


def instance_color(i: int) -> tuple[int, int, int]:
    """The RGB colour of instance ``i`` (cycling through :data:`PALETTE`)."""
    return PALETTE[i % len(PALETTE)]


def object_color(obj_id: int) -> tuple[int, int, int]:
    """The RGB colour of object ``obj_id`` (BOP ids start at 1: object 1 has :data:`PALETTE`'s first colour), the
    same in every image and frame, whatever the detection's place in the list."""
    return instance_color(int(obj_id) - 1)


def as_rgb_uint8(image: Any) -> np.ndarray:
    """Check an image to draw on and return a contiguous copy as (H, W, 3) uint8 RGB.

    Args:
        image: (H, W, 3) or (H, W) uint8 array (grayscale is replicated to three channels).
    Raises:
        InputError: another dtype or shape.
    """
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise InputError(f"image must be uint8, got dtype {a.dtype}")
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.shape[0] == 0 or a.shape[1] == 0:
        raise InputError(f"image must have shape (H, W, 3), got {a.shape}")
    return np.ascontiguousarray(a[..., :3]).copy()


def model_info(models_info: Mapping[Any, Mapping[str, float]] | None, obj_id: int) -> Mapping[str, float] | None:
    """The ``models_info`` entry of ``obj_id`` (keys may be ints or the strings of ``models_info.json``)."""
    if not models_info:
        return None
    info = models_info.get(obj_id)
    if info is None:
        info = models_info.get(str(obj_id))
    return info


def _pt(p: np.ndarray) -> tuple[int, int]:
    q = np.clip(np.round(p), -_COORD_LIMIT, _COORD_LIMIT).astype(np.int64)
    return int(q[0]), int(q[1])


def _thickness(image: np.ndarray) -> int:
    """Line width that stays visible on large images: 2 px at 640x480, growing with the image diagonal."""
    return max(1, round(float(np.hypot(*image.shape[:2])) / 400))


def draw_mask(image: np.ndarray, mask: np.ndarray | None, color: Sequence[int], alpha: float = _MASK_ALPHA) -> None:
    """Blend ``color`` into ``image`` (in place) where the (H, W) bool ``mask`` is set; other sizes are ignored."""
    if mask is None:
        return
    m = np.asarray(mask).astype(bool)
    if m.shape != image.shape[:2] or not m.any():
        return
    blended = image[m].astype(np.float32) * (1 - alpha) + np.asarray(color, np.float32) * alpha
    image[m] = np.clip(np.round(blended), 0, 255).astype(np.uint8)
    # Outline the mask so overlapping instances stay distinguishable.
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(image, contours, -1, tuple(int(c) for c in color), 1, cv2.LINE_AA)


def draw_box2d(image: np.ndarray, box: np.ndarray, color: Sequence[int], thickness: int | None = None) -> None:
    """Draw an axis-aligned box (4,) ``x1, y1, x2, y2`` in pixels on ``image`` in place."""
    b = np.asarray(box, dtype=np.float64).reshape(4)
    if not np.all(np.isfinite(b)):
        return
    t = thickness or _thickness(image)
    cv2.rectangle(image, _pt(b[:2]), _pt(b[2:]), tuple(int(c) for c in color), t, cv2.LINE_8)


def draw_label(image: np.ndarray, text: str, anchor: tuple[int, int], color: Sequence[int]) -> None:
    """Write ``text`` in white on a filled ``color`` tag whose bottom-left corner is ``anchor`` (kept in view)."""
    h, w = image.shape[:2]
    scale = max(0.4, np.hypot(h, w) / 1600)
    thick = max(1, round(scale * 2))
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    x = int(np.clip(anchor[0], 0, max(0, w - tw - 4)))
    y = int(np.clip(anchor[1], th + base + 2, h - 1))
    cv2.rectangle(image, (x, y - th - base - 2), (x + tw + 4, y), tuple(int(c) for c in color), -1)
    cv2.putText(image, text, (x + 2, y - base), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick, cv2.LINE_AA)


def draw_box3d(image: np.ndarray, info: Mapping[str, float], R: np.ndarray, t: np.ndarray, K: np.ndarray,
               color: Sequence[int], thickness: int | None = None) -> None:
    """Draw the 12 edges of an object's 3D bounding box projected with pose (R, t) and intrinsics K, in place.

    Args:
        info: the object's ``models_info`` entry (mm). R: (3, 3) ``cam_R_m2c``; t: (3,) ``cam_t_m2c`` mm;
            K: (3, 3) pixels. Edges with a corner behind (or nearly on) the camera plane are skipped.
    """
    X = box3d_corners(info)
    R = np.asarray(R, np.float64).reshape(3, 3)
    t = np.asarray(t, np.float64).reshape(3)
    depth = X @ R[2] + t[2]
    uv = project_points(X, R, t, np.asarray(K, np.float64))
    th = thickness or _thickness(image)
    col = tuple(int(c) for c in color)
    for i, j in BOX3D_EDGES:
        if depth[i] > _MIN_DEPTH_MM and depth[j] > _MIN_DEPTH_MM:
            cv2.line(image, _pt(uv[i]), _pt(uv[j]), col, th, cv2.LINE_AA)


def draw_axes(image: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, length_mm: float,
              thickness: int | None = None) -> None:
    """Draw the object frame's x, y, z axes (red, green, blue), each ``length_mm`` long, in place."""
    R = np.asarray(R, np.float64).reshape(3, 3)
    t = np.asarray(t, np.float64).reshape(3)
    X = np.vstack([np.zeros(3), np.eye(3) * float(length_mm)])
    depth = X @ R[2] + t[2]
    if depth[0] <= _MIN_DEPTH_MM:
        return
    uv = project_points(X, R, t, np.asarray(K, np.float64))
    th = (thickness or _thickness(image)) + 1
    for k in range(3):
        if depth[k + 1] > _MIN_DEPTH_MM:
            cv2.arrowedLine(image, _pt(uv[0]), _pt(uv[k + 1]), AXIS_COLORS[k], th, cv2.LINE_AA, tipLength=0.15)


def axis_length_mm(info: Mapping[str, float] | None, t: np.ndarray) -> float:
    """A readable axis length: half the largest model extent, or 5 % of the distance when the size is unknown."""
    if info is not None and all(k in info for k in ("size_x", "size_y", "size_z")):
        return 0.5 * max(float(info["size_x"]), float(info["size_y"]), float(info["size_z"]))
    return 0.05 * float(np.linalg.norm(np.asarray(t, np.float64)))


def draw_detections(image: np.ndarray, detections: Sequence[Detection], K: Camera | np.ndarray,
                    models_info: Mapping[Any, Mapping[str, float]] | None, show_masks: bool = True,
                    show_boxes: bool = True, show_box3d: bool = True, show_axes: bool = True,
                    show_labels: bool = True, highlight: int | None = None) -> np.ndarray:
    """Overlay detections on an image: one colour per object (:func:`object_color`), masks, 2D boxes, labels,
    3D boxes, axes.

    Args:
        image: (H, W, 3) uint8 RGB (not modified). detections: from the predictor, in this image's pixels.
        K: the camera of ``image``: a :class:`~deep6dpose.geometry.Camera` of its size (checked when made) or
            its (3, 3) intrinsics in pixels (checked here). models_info: obj_id -> BOP ``models_info`` entry (mm);
            objects without an entry get no 3D box.
        show_*: switch each layer on or off. Labels read ``"<name> <score>"``.
        highlight: index of one detection to stand out: the others are drawn faded (30 % over the image), it
            on top at full strength, in its usual colour. None: all alike.
    Returns:
        (H, W, 3) uint8 RGB, a new array.
    Raises:
        InputError: malformed image or K.
    """
    out = as_rgb_uint8(image)
    K = as_camera(K, out.shape[:2]).K
    layers = dict(show_masks=show_masks, show_boxes=show_boxes, show_box3d=show_box3d, show_axes=show_axes,
                  show_labels=show_labels)
    items = list(enumerate(detections))
    if highlight is None or not 0 <= int(highlight) < len(items):
        return _draw_items(out, items, K, models_info, **layers)
    others = _draw_items(out.copy(), [it for it in items if it[0] != highlight], K, models_info, **layers)
    faded = (0.3 * others.astype(np.float32) + 0.7 * out.astype(np.float32)).round().astype(np.uint8)
    return _draw_items(faded, [items[int(highlight)]], K, models_info, **layers)


def _draw_items(out: np.ndarray, items: Sequence[tuple[int, Detection]], K: np.ndarray,
                models_info: Mapping[Any, Mapping[str, float]] | None, show_masks: bool, show_boxes: bool,
                show_box3d: bool, show_axes: bool, show_labels: bool) -> np.ndarray:
    """Draw (index, detection) pairs on ``out`` in place, each in its object's colour; returns it."""
    if show_masks:  # masks first, so lines stay crisp on top of them
        for i, d in items:
            draw_mask(out, d.mask, object_color(d.obj_id))
    for i, d in items:
        color = object_color(d.obj_id)
        info = model_info(models_info, d.obj_id)
        if show_box3d and info is not None:
            draw_box3d(out, info, d.R, d.t, K, color)
        if show_axes:
            draw_axes(out, d.R, d.t, K, axis_length_mm(info, d.t))
        if show_boxes:
            draw_box2d(out, d.box, color)
    if show_labels:  # labels last, so no line crosses them
        for i, d in items:
            b = np.asarray(d.box, np.float64).reshape(4)
            if np.all(np.isfinite(b)):
                draw_label(out, f"{d.name} {d.score:.2f}", _pt(b[:2]), object_color(d.obj_id))
    return out


def draw_gt_vs_pred(image: np.ndarray, detections: Sequence[Detection], gts: Sequence[GTInstance],
                    K: Camera | np.ndarray,
                    models_info: Mapping[Any, Mapping[str, float]] | None, names: Mapping[int, str] | None = None,
                    show_labels: bool = True) -> np.ndarray:
    """The paper's comparison figure: ground-truth 3D boxes in green, predicted 3D boxes in red.

    Args:
        image: (H, W, 3) uint8 RGB. detections: predictions; gts: ground-truth instances of the image.
        K: the camera of ``image`` (a Camera or (3, 3) pixels, as :func:`draw_detections`). models_info: obj_id ->
            ``models_info`` entry (mm); objects without one are skipped.
        names: optional obj_id -> name for the labels (predictions carry their own names).
    Returns:
        (H, W, 3) uint8 RGB, a new array.
    """
    out = as_rgb_uint8(image)
    K = as_camera(K, out.shape[:2]).K
    for g in gts:
        info = model_info(models_info, g.obj_id)
        if info is not None:
            draw_box3d(out, info, g.R, g.t, K, GT_COLOR)
    for d in detections:
        info = model_info(models_info, d.obj_id)
        if info is not None:
            draw_box3d(out, info, d.R, d.t, K, PRED_COLOR)
    if show_labels:
        for g in gts:
            b = np.asarray(g.box, np.float64).reshape(4)
            if np.all(np.isfinite(b)):
                name = (names or {}).get(g.obj_id, f"obj {g.obj_id}")
                draw_label(out, f"GT {name}", _pt(b[[0, 3]]) if b[3] < out.shape[0] - 20 else _pt(b[:2]), (0, 140, 0))
        for d in detections:
            b = np.asarray(d.box, np.float64).reshape(4)
            if np.all(np.isfinite(b)):
                draw_label(out, f"{d.name} {d.score:.2f}", _pt(b[:2]), (200, 0, 0))
    return out


def coords_colours(coords: np.ndarray, info: Mapping[str, float] | None) -> np.ndarray:
    """Model coordinates (..., 3) mm as NOCS-style colours (..., 3) uint8: x, y, z across the model's bounding box
    (``models_info``'s ``min_*`` and ``size_*``) mapped to red, green, blue. Without ``info`` the coordinates'
    own range is used."""
    c = np.asarray(coords, dtype=np.float64)
    if info is not None and all(f"min_{a}" in info and f"size_{a}" in info for a in "xyz"):
        lo = np.array([float(info[f"min_{a}"]) for a in "xyz"])
        size = np.array([max(float(info[f"size_{a}"]), 1e-6) for a in "xyz"])
    else:
        flat = c.reshape(-1, 3)
        lo, size = flat.min(0), np.maximum(np.ptp(flat, axis=0), 1e-6)
    return np.clip((c - lo) / size * 255.0, 0, 255).astype(np.uint8)


def draw_coords(image: Any, detections: Sequence[Detection], models_info: Mapping[Any, Mapping[str, float]] | None = None,
                alpha: float = 0.85) -> np.ndarray:
    """The predicted object-coordinate maps of the detections as a colour overlay (the picture of NOCS-style methods).

    Each detection's S x S map (``Detection.coords``, from a network with a coordinate head) is coloured by
    :func:`coords_colours`, stretched over its box and drawn where the detection's mask is; detections without a
    map are left out. Returns a new (H, W, 3) uint8 image.
    """
    out = as_rgb_uint8(image).copy()
    H, W = out.shape[:2]
    for d in sorted(detections, key=lambda d: d.score):  # the best on top
        if d.coords is None:
            continue
        x1, y1, x2, y2 = (int(round(v)) for v in d.box)
        x1, y1, x2, y2 = max(x1, 0), max(y1, 0), min(x2, W), min(y2, H)
        if x2 <= x1 or y2 <= y1:
            continue
        colours = coords_colours(d.coords, model_info(models_info, d.obj_id))
        # the map's cells span the whole (unclipped) box: resize to it, then cut the part inside the image
        bx1, by1, bx2, by2 = d.box
        bw, bh = max(int(round(bx2 - bx1)), 1), max(int(round(by2 - by1)), 1)
        full = cv2.resize(colours, (bw, bh), interpolation=cv2.INTER_NEAREST)
        ox, oy = int(round(bx1)), int(round(by1))
        patch = full[y1 - oy:y2 - oy, x1 - ox:x2 - ox]
        h, w = patch.shape[:2]
        if h == 0 or w == 0:
            continue
        region = out[y1:y1 + h, x1:x1 + w]
        m = np.asarray(d.mask, bool)[y1:y1 + h, x1:x1 + w]
        region[m] = (alpha * patch[m] + (1 - alpha) * region[m]).astype(np.uint8)
    return out
