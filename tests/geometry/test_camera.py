"""The camera travels: a :class:`~deep6dpose.geometry.Camera` made at the boundary is taken as it is by the overlays,
the mesh overlay, the viewer, the renderer and the Predictor (``as_camera``), and must be of their image."""

from __future__ import annotations

import numpy as np
import pytest

from deep6dpose.errors import InputError
from deep6dpose.geometry import Camera, as_camera
from deep6dpose.geometry.symmetry import axis_rotation
from deep6dpose.structures import Detection

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
H, W = 480, 640
INFO = {1: {"diameter": 80.0, "min_x": -20.0, "min_y": -10.0, "min_z": -5.0, "size_x": 40.0, "size_y": 20.0,
            "size_z": 10.0}}


def test_as_camera_passes_a_camera_on_and_checks_a_raw_K():
    cam = Camera(K, (H, W))
    assert as_camera(cam, (H, W)) is cam
    raw = as_camera(K.tolist(), (H, W))
    assert isinstance(raw, Camera) and raw.size == (H, W) and np.allclose(raw.K, K, atol=0)
    assert np.allclose(as_camera(K.reshape(-1), (H, W)).K, K, atol=0)
    with pytest.raises(InputError, match=r"K: the camera is of a 640x480 image, the image is 320x240"):
        as_camera(cam, (240, 320))
    with pytest.raises(InputError, match="cam_K"):
        as_camera(np.zeros((3, 3)), (H, W), name="cam_K")
    with pytest.raises(InputError, match="principal point"):
        as_camera(K, (48, 64))  # a raw K is checked against the image it comes with


def _detection() -> Detection:
    return Detection(obj_id=1, name="thing", score=0.9, box=np.array([250.0, 200.0, 400.0, 300.0]),
                     mask=np.zeros((H, W), bool), R=axis_rotation(np.array([1.0, 0.3, 0.0]), 0.6),
                     t=np.array([10.0, -5.0, 600.0]))


def test_the_overlays_draw_the_same_with_a_camera_and_refuse_one_of_another_image():
    from deep6dpose.viz.overlay import draw_detections, draw_gt_vs_pred

    img = np.full((H, W, 3), 40, np.uint8)
    a = draw_detections(img, [_detection()], K, INFO)
    b = draw_detections(img, [_detection()], Camera(K, (H, W)), INFO)
    assert np.array_equal(a, b) and (a != img).any()
    with pytest.raises(InputError, match="the camera is of a 320x240 image"):
        draw_detections(img, [_detection()], Camera(K, (H, W)).scaled_to((240, 320)), INFO)
    with pytest.raises(InputError, match="the camera is of a 320x240 image"):
        draw_gt_vs_pred(img, [_detection()], [], Camera(K, (H, W)).scaled_to((240, 320)), INFO)


def test_the_renderer_and_mesh_overlay_take_a_camera_of_their_frame():
    pytest.importorskip("moderngl")
    from deep6dpose.render.renderer import Renderer
    from deep6dpose.viz.mesh_overlay import model_silhouettes

    V = np.array([[x, y, z] for x in (-30, 30) for y in (-30, 30) for z in (-30, 30)], np.float64)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                  [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])

    class Mesh:
        vertices, faces = V, F

    pose = (1, np.eye(3), np.array([0.0, 0.0, 600.0]))
    raw = model_silhouettes([pose], K, (H, W), {1: Mesh})
    cam = model_silhouettes([pose], Camera(K, (H, W)), (H, W), {1: Mesh})
    assert raw.any() and np.array_equal(raw, cam)
    with Renderer(W, H) as r:
        r.add_mesh(1, Mesh)
        with pytest.raises(InputError, match="the renderer's frame is 640x480"):
            r.render_masks_full([pose], Camera(K, (H, W)).scaled_to((240, 320)))
