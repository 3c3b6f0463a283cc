"""Dense object-coordinate targets: for each visible pixel of an instance, where that pixel lies on the model.

The targets of the coordinate head (:class:`deep6dpose.model.network.CoordsPredictor`) come from the model and the ground
truth pose alone, so any BOP dataset with poses and models trains the head (the generator's output and real BOP
training sets alike):

1. :func:`render_depth` renders the image's annotated objects at their GT poses with the project's OpenGL renderer
   (:class:`deep6dpose.render.renderer.Renderer`, full-resolution meshes): the camera-frame depth of the front surface and
   which instance it belongs to.
2. :func:`model_coordinates` back-projects each pixel of an instance (``K^-1 (u, v, 1) * z``) and maps it into the
   model frame of the instance's canonical pose (:func:`deep6dpose.geometry.symmetry.canonical_pose`):
   ``x_model = R^T (x_cam - t)`` mm. Pixels outside the instance's visible mask (``mask_visib``, which also knows
   the occluders that are not annotated) get no target.
3. :func:`sample_on_boxes` reads those maps on the S x S grid of cells of a box, the grid the head predicts on: cell
   ``(i, j)`` of box ``(x1, y1, x2, y2)`` is the pixel that contains the point ``(x1 + (j + 0.5) w / S,
   y1 + (i + 0.5) h / S)`` (boxes in continuous pixel coordinates, pixel ``u`` spanning ``[u, u + 1)``), the nearest
   pixel rather than an average, so no target mixes two surfaces across an edge.

Pixel convention: ``K`` is OpenCV's (the centre of pixel ``u`` is at ``x = u``), as everywhere in the project.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from deep6dpose.geometry.symmetry import canonical_pose

__all__ = ["render_depth", "model_coordinates", "sample_on_boxes", "cell_centres", "instance_coordinates"]


def render_depth(renderer: Any, objects: Sequence[tuple[Any, np.ndarray, np.ndarray]], K: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) float32 mm (0 = empty) and instance index (H, W) int32 (-1 = none) of ``objects``.

    Args:
        renderer: a :class:`deep6dpose.render.renderer.Renderer` of the image's size with the meshes added by key;
        objects: ``(mesh key, R (3, 3), t (3,) mm)`` per instance; K: (3, 3).
    """
    out = renderer.render(list(objects), K)
    return out.depth, out.instance


def model_coordinates(depth: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Model-frame coordinates (H, W, 3) float32 mm of every pixel of a depth map, for the pose ``(R, t)``.

    ``x_cam = z K^-1 (u, v, 1)`` at pixel (row v, column u); ``x_model = R^T (x_cam - t)``. Pixels with depth 0 give
    ``R^T (-t)`` (meaningless): mask them.
    """
    H, W = depth.shape
    K = np.asarray(K, dtype=np.float64)
    u = (np.arange(W, dtype=np.float64) - K[0, 2]) / K[0, 0]
    v = (np.arange(H, dtype=np.float64) - K[1, 2]) / K[1, 1]
    z = depth.astype(np.float64)
    # with zero skew (the renderer's condition): x = (u - cx) / fx * z, y = (v - cy) / fy * z
    x_cam = np.stack([u[None, :] * z, v[:, None] * z, z], axis=-1)
    return ((x_cam - np.asarray(t, np.float64).reshape(3)) @ np.asarray(R, np.float64).reshape(3, 3)).astype(np.float32)


def instance_coordinates(depth: np.ndarray, instance: np.ndarray, K: np.ndarray,
                         poses: Sequence[tuple[np.ndarray, np.ndarray]], masks_visib: Sequence[np.ndarray | None],
                         infos: Sequence[Mapping[str, Any] | None]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per instance: (H, W, 3) float32 model coordinates (mm, canonical pose) and (H, W) bool where they are valid.

    Valid: the rendered front surface there is the instance's own (``instance == k``) and, when given, the dataset's
    visible mask says the instance is seen there.

    Args:
        depth, instance: :func:`render_depth` of all the instances, in this order; K: (3, 3);
        poses: ``(R, t)`` GT pose per instance; masks_visib: (H, W) bool per instance or None;
        infos: ``models_info`` entry per instance (its symmetries; None: none).
    """
    out = []
    K = np.asarray(K, dtype=np.float64)
    for k, ((R, t), m, info) in enumerate(zip(poses, masks_visib, infos)):
        Rc, tc = canonical_pose(R, t, info)
        valid = (instance == k) & (depth > 0)
        if m is not None:
            valid &= np.asarray(m, bool)
        coords = np.zeros((*depth.shape, 3), np.float32)  # 0 where invalid
        v, u = np.nonzero(valid)
        z = depth[v, u].astype(np.float64)
        x_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
        coords[v, u] = (x_cam - tc) @ Rc  # the pixels of model_coordinates(depth, K, Rc, tc) that are valid
        out.append((coords, valid))
    return out


def cell_centres(boxes: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates of the S x S cell centres of each box.

    Args:
        boxes: (N, 4) x1, y1, x2, y2 (continuous, pixel ``u`` spans ``[u, u + 1)``); size: S.
    Returns:
        ``x`` (N, S), ``y`` (N, S): cell ``(i, j)`` of box ``n`` is at ``(x[n, j], y[n, i])``. In OpenCV's
        convention (the one of ``K``) that point is ``(x - 0.5, y - 0.5)``.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    f = (np.arange(size, dtype=np.float64) + 0.5) / size
    x = b[:, 0:1] + f[None] * (b[:, 2:3] - b[:, 0:1])
    y = b[:, 1:2] + f[None] * (b[:, 3:4] - b[:, 1:2])
    return x, y


def sample_on_boxes(coords: np.ndarray, valid: np.ndarray, boxes: np.ndarray, size: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The coordinate targets of the head for boxes around one instance.

    Args:
        coords: (H, W, 3) model coordinates; valid: (H, W) bool; boxes: (N, 4) x1, y1, x2, y2; size: S.
    Returns:
        targets (N, S, S, 3) float32 mm and valid (N, S, S) bool: the nearest pixel of each cell centre (cells
        outside the image are invalid).
    """
    H, W = valid.shape
    x, y = cell_centres(boxes, size)
    ix, iy = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    inside_x, inside_y = (ix >= 0) & (ix < W), (iy >= 0) & (iy < H)
    ixc, iyc = ix.clip(0, W - 1), iy.clip(0, H - 1)
    rows, cols = iyc[:, :, None], ixc[:, None, :]  # (N, S, 1), (N, 1, S)
    tgt = coords[rows, cols]  # (N, S, S, 3)
    ok = valid[rows, cols] & inside_y[:, :, None] & inside_x[:, None, :]
    return tgt.astype(np.float32), ok
