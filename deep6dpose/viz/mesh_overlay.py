"""The object models drawn on the image: each mesh rendered at its pose (the project's OpenGL renderer) and its
silhouette's outline drawn in the instance's colour.

The renderer's contexts are bound to the thread that made them, so each call makes its own renderer (about
0.3 s for the context on a 2-core CPU, plus one mask pass for all objects); callers that draw often should cache
the picture, as the app does through its prediction cache.
"""

from __future__ import annotations

import functools
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

from deep6dpose.geometry import Camera, as_camera
from deep6dpose.viz.overlay import _thickness, as_rgb_uint8

__all__ = ["model_silhouettes", "draw_model_outlines", "renderer_available"]


@functools.lru_cache(maxsize=1)
def renderer_available() -> bool:
    """Whether the OpenGL renderer can be used here (moderngl installed and a headless context creatable); tried
    once per process."""
    try:
        from deep6dpose.render.renderer import Renderer

        with Renderer(8, 8):
            return True
    except Exception:  # noqa: BLE001 - no moderngl, no EGL, no driver: the layer is just not offered
        return False


def model_silhouettes(poses: Sequence[tuple[int, np.ndarray, np.ndarray]], K: Camera | np.ndarray,
                      image_size: tuple[int, int], meshes: Mapping[int, Any]) -> np.ndarray:
    """Each model's full silhouette at its pose, as if alone in the scene.

    Args:
        poses: ``(obj_id, R (3, 3) cam_R_m2c, t (3,) cam_t_m2c mm)`` per object; K: the image's camera, a
        :class:`~deep6dpose.geometry.Camera` (checked when made, passed to the renderer as it is) or (3, 3)
        intrinsics in pixels (checked here); image_size: (H, W); meshes: obj_id -> mesh with ``vertices`` (mm) and ``faces``.
    Returns:
        (N, H, W) bool, in the order of ``poses``; an object without a mesh, or behind the camera, gets an empty mask.
    """
    from deep6dpose.render.renderer import Renderer

    H, W = image_size
    camera = as_camera(K, (H, W))
    out = np.zeros((len(poses), H, W), dtype=bool)
    todo = [i for i, (oid, _R, t) in enumerate(poses) if int(oid) in meshes and float(np.asarray(t).reshape(3)[2]) > 0]
    if not todo:
        return out
    with Renderer(W, H) as r:
        for oid in {int(poses[i][0]) for i in todo}:
            r.add_mesh(oid, meshes[oid])
        masks = r.render_masks_full([(int(poses[i][0]), poses[i][1], poses[i][2]) for i in todo], camera)
    out[todo] = masks
    return out


def draw_model_outlines(image: np.ndarray, poses: Sequence[tuple[int, np.ndarray, np.ndarray]],
                        K: Camera | np.ndarray,
                        meshes: Mapping[int, Any], colors: Sequence[tuple[int, int, int]],
                        thickness: int | None = None) -> np.ndarray:
    """Outline each model's rendered silhouette on the image.

    Args:
        image: (H, W, 3) uint8 RGB (not modified); poses, K, meshes: see :func:`model_silhouettes`;
        colors: one RGB colour per pose; thickness: line width (default: scaled with the image).
    Returns:
        (H, W, 3) uint8 RGB, a new array.
    """
    out = as_rgb_uint8(image)
    masks = model_silhouettes(poses, K, out.shape[:2], meshes)
    th = thickness or _thickness(out)
    for m, c in zip(masks, colors):
        if m.any():
            contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)  # holes too (a handle)
            cv2.drawContours(out, contours, -1, tuple(int(v) for v in c), th, lineType=cv2.LINE_AA)
    return out
