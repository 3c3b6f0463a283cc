"""The model-outline layer: meshes rendered at their poses by the project's renderer, outlined on the image."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from deep6dpose.data.bop import load_ply
from deep6dpose.geometry.symmetry import axis_rotation

pytest.importorskip("moderngl")

ROOT = Path(__file__).resolve().parents[2]
OBJECTS = ROOT / "assets" / "objects"
K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
H, W = 480, 640


def _meshes() -> dict:
    return {o: load_ply(OBJECTS / f"obj_{o:06d}.ply") for o in (1, 5)}


def _poses():
    return [(1, axis_rotation(np.array([1.0, 0.2, 0.0]), 0.8), np.array([-90.0, 10.0, 700.0])),
            (5, axis_rotation(np.array([0.0, 1.0, 0.3]), 2.0), np.array([110.0, -30.0, 650.0]))]


def test_silhouettes_match_the_renderers_masks_of_each_object_alone():
    from deep6dpose.render.renderer import Renderer
    from deep6dpose.viz.mesh_overlay import model_silhouettes

    meshes = _meshes()
    sil = model_silhouettes(_poses(), K, (H, W), meshes)
    assert sil.shape == (2, H, W)
    with Renderer(W, H) as r:
        for oid, m in meshes.items():
            r.add_mesh(oid, m)
        for k, (oid, R, t) in enumerate(_poses()):
            alone = r.render([(oid, R, t)], K).instance == 0
            iou = (alone & sil[k]).sum() / (alone | sil[k]).sum()
            assert iou > 0.95


def test_outlines_trace_each_silhouettes_edge_in_its_colour():
    from deep6dpose.viz.mesh_overlay import draw_model_outlines, model_silhouettes

    meshes = _meshes()
    colors = [(255, 0, 0), (0, 0, 255)]
    img = np.zeros((H, W, 3), np.uint8)
    out = draw_model_outlines(img, _poses(), K, meshes, colors, thickness=1)
    assert not img.any()  # the input is not modified
    sil = model_silhouettes(_poses(), K, (H, W), meshes)
    for m, channel in zip(sil, (0, 2)):  # red, blue (antialiased lines: the colour's own channel is strong)
        drawn = out[..., channel] > 100
        edge = m ^ cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        near = cv2.dilate(edge.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        assert drawn.sum() > 100 and (drawn & near).sum() / drawn.sum() > 0.95
        assert (edge & cv2.dilate(drawn.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)).sum() \
            > 0.9 * edge.sum()


def test_objects_without_a_mesh_or_behind_the_camera_draw_nothing():
    from deep6dpose.viz.mesh_overlay import draw_model_outlines

    img = np.full((H, W, 3), 40, np.uint8)
    poses = [(3, np.eye(3), np.array([0.0, 0.0, 700.0])), (1, np.eye(3), np.array([0.0, 0.0, -700.0]))]
    out = draw_model_outlines(img, poses, K, _meshes(), [(255, 0, 0), (0, 255, 0)])
    assert np.array_equal(out, img)
