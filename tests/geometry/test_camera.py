"""deep6dpose.geometry.camera: intrinsics and image sizes checked once, K scaled with the image, and the camera
travels: a :class:`~deep6dpose.geometry.Camera` made at the boundary is taken as it is by the overlays, the mesh
overlay, the viewer, the renderer and the Predictor (``as_camera``), and must be of their image."""

from __future__ import annotations

import numpy as np
import pytest

from deep6dpose import geometry as G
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


@pytest.mark.parametrize(
    "K, match",
    [
        ([[0, 0, 320], [0, 500, 240], [0, 0, 1]], "positive focal"),
        ([[-500, 0, 320], [0, 500, 240], [0, 0, 1]], "positive focal"),
        ([[np.nan, 0, 320], [0, 500, 240], [0, 0, 1]], "non-finite"),
        ([[np.inf, 0, 320], [0, 500, 240], [0, 0, 1]], "non-finite"),
        ([[500, 0, 5000], [0, 500, 240], [0, 0, 1]], "far outside"),
        ([[500, 0, 320], [0, 500, 240], [0, 1, 1]], "look like"),
        ([1, 2, 3], "3x3"),
        ([[1e30, 0, 320], [0, 500, 240], [0, 0, 1]], r"focal lengths must be between 1 and 1e\+06 px"),
        ([[1e300, 0, 320], [0, 1e300, 240], [0, 0, 1]], r"focal lengths must be between 1 and 1e\+06 px"),
        ([[1e-30, 0, 320], [0, 500, 240], [0, 0, 1]], r"focal lengths must be between 1 and 1e\+06 px"),
        ([[500, 0, 320], [0, 0.5, 240], [0, 0, 1]], r"focal lengths must be between"),
        ([[500, 1e12, 320], [0, 500, 240], [0, 0, 1]], "skew"),
    ],
)
def test_check_intrinsics_rejects(K, match):
    with pytest.raises(InputError, match=match):
        G.check_intrinsics(K, (480, 640))


def test_check_intrinsics_focal_range_ends_are_accepted():
    for f in (G.FOCAL_MIN_PX, G.FOCAL_MAX_PX):
        K = G.check_intrinsics([[f, 0, 320], [0, f, 240], [0, 0, 1]], (480, 640))
        assert K[0, 0] == f
    with pytest.raises(InputError, match="principal point"):  # no image size: still bounded
        G.check_intrinsics([[500, 0, 1e9], [0, 500, 240], [0, 0, 1]])


@pytest.mark.parametrize("size, match", [
    ((0, 640), "height must be between 1 and 65536"), ((480, 1e30), "width must be between 1 and 65536"),
    ((480, 640.5), "width must be an integer"), ((480, "640"), "width must be an integer"),
    ((True, 640), "height must be an integer"), ((480,), r"\(height, width\)"), ("480x640", r"\(height, width\)"),
    ((480, float("nan")), "width must be an integer"),
])
def test_check_image_size_rejects(size, match):
    with pytest.raises(InputError, match=match):
        G.check_image_size(size)


def test_check_image_size_accepts_integral_values():
    assert G.check_image_size([480, 640.0]) == (480, 640) and G.check_image_size((np.int64(1), 65536)) == (1, 65536)


def test_scale_intrinsics_keeps_pixel_centres():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])  # principal point at the image centre
    K2 = G.scale_intrinsics(K, 0.5, 0.5)
    np.testing.assert_allclose(K2[:2, 2], [159.5, 119.5])  # still the centre of a 320x240 image
    np.testing.assert_allclose([K2[0, 0], K2[1, 1]], [250, 250])


def test_camera_checks_once_scales_and_crops():
    from deep6dpose.errors import InputError
    from deep6dpose.geometry import Camera, scale_intrinsics

    K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
    cam = Camera(K, (480, 640))
    assert cam.height == 480 and cam.width == 640 and not cam.K.flags.writeable
    half = cam.scaled_to((240, 320))
    assert np.allclose(half.K, scale_intrinsics(K, 0.5, 0.5)) and half.size == (240, 320)
    win = cam.cropped(400, 200, (240, 320))
    assert np.allclose(win.K[:2, 2], [325.3 - 400, 242.0 - 200]) and np.allclose(win.K[[0, 1], [0, 1]], K[[0, 1], [0, 1]])
    big = Camera([[1000, 0, 960], [0, 1000, 540], [0, 0, 1]], (1080, 1920))
    assert big.cropped(1600, 800, (240, 320)).K[0, 2] == -640  # far outside a small window: not an error
    with pytest.raises(InputError, match="positive focal lengths"):
        Camera([[0, 0, 320], [0, 500, 240], [0, 0, 1]], (480, 640))
    with pytest.raises(InputError, match="far outside the 640x480 image"):
        Camera([[500, 0, 5000], [0, 500, 240], [0, 0, 1]], (480, 640))
    with pytest.raises(InputError, match="image size height must be an integer"):
        Camera(K, (480.5, 640))
