"""Properties of deep6dpose.geometry: so(3) exp/log, 6D rotations, frames, translation recovery, projection."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from deep6dpose import geometry as G
from deep6dpose.errors import InputError


def random_rotvecs(n: int, max_angle: float = math.pi, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(n, 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    return axis * torch.rand(n, 1, generator=g, dtype=torch.float64) * max_angle


@pytest.mark.parametrize("batch", [(1,), (2,), (5,), (2, 3)])
def test_exp_is_rotation_and_log_round_trips(batch):
    r = random_rotvecs(int(np.prod(batch)), max_angle=math.pi * 0.999).reshape(*batch, 3)
    R = G.so3_exp(r)
    assert R.shape == (*batch, 3, 3)
    eye = torch.eye(3, dtype=R.dtype)
    assert torch.allclose(R @ R.transpose(-1, -2), eye.expand_as(R), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(batch, dtype=R.dtype), atol=1e-12)
    assert torch.allclose(G.so3_log(R), r, atol=1e-9)


def test_near_zero_angle():
    r = torch.tensor([[1e-9, -2e-9, 0.5e-9], [0.0, 0.0, 0.0], [3e-4, 0, 0]], dtype=torch.float64)
    R = G.so3_exp(r)
    assert torch.allclose(G.so3_log(R), r, atol=1e-12)
    assert torch.allclose(R[1], torch.eye(3, dtype=torch.float64))


def test_gradients_finite_at_zero():
    r = torch.zeros(4, 3, requires_grad=True)
    (G.so3_exp(r) * torch.randn(4, 3, 3)).sum().backward()
    assert torch.isfinite(r.grad).all()
    R = G.so3_exp(torch.zeros(2, 3)).requires_grad_(True)
    G.so3_log(R).sum().backward()
    assert torch.isfinite(R.grad).all()


@pytest.mark.parametrize("eps", [1e-3, 1e-5, 1e-7, 0.0])
def test_log_near_pi(eps):
    r = random_rotvecs(50, seed=3)
    r = r / r.norm(dim=-1, keepdim=True) * (math.pi - eps)
    R = G.so3_exp(r)
    r2 = G.so3_log(R)
    # at pi, r and -r are the same rotation: compare rotations, and the angle
    assert torch.allclose(G.so3_exp(r2), R, atol=1e-6)
    assert torch.allclose(r2.norm(dim=-1), torch.full((50,), math.pi - eps, dtype=r.dtype), atol=1e-6)


def test_agrees_with_opencv_rodrigues():
    r = random_rotvecs(20, seed=1).numpy()
    for v in r:
        R_cv, _ = cv2.Rodrigues(v)
        np.testing.assert_allclose(G.so3_exp(v), R_cv, atol=1e-12)
        np.testing.assert_allclose(G.so3_log(R_cv), cv2.Rodrigues(R_cv)[0].ravel(), atol=1e-9)


def test_numpy_in_numpy_out():
    R = G.so3_exp(np.array([0.1, 0.2, 0.3]))
    assert isinstance(R, np.ndarray) and R.dtype == np.float64


def test_rot6d_round_trip_and_gram_schmidt():
    R = G.so3_exp(random_rotvecs(10, seed=2))
    assert torch.allclose(G.rot6d_to_matrix(G.matrix_to_rot6d(R)), R, atol=1e-12)
    noisy = G.matrix_to_rot6d(R) * 3.0 + 0.01
    Rn = G.rot6d_to_matrix(noisy)
    assert torch.allclose(Rn @ Rn.transpose(-1, -2), torch.eye(3, dtype=R.dtype).expand_as(Rn), atol=1e-12)


def test_allocentric_round_trip_and_centred_object_is_unchanged():
    R = G.so3_exp(random_rotvecs(8, seed=4))
    t = torch.tensor([[100.0, -50.0, 800.0]], dtype=torch.float64).expand(8, 3)
    Ra = G.egocentric_to_allocentric(R, t)
    assert torch.allclose(G.allocentric_to_egocentric(Ra, t), R, atol=1e-12)
    on_axis = torch.tensor([[0.0, 0.0, 900.0]], dtype=torch.float64).expand(8, 3)
    assert torch.allclose(G.egocentric_to_allocentric(R, on_axis), R, atol=1e-12)
    ray = G.ray_rotation(t[0])
    assert torch.allclose(ray @ torch.tensor([0.0, 0, 1], dtype=torch.float64), t[0] / t[0].norm(), atol=1e-12)


def test_recover_translation_hand_computed_with_cx_ne_cy():
    K = np.array([[500.0, 0, 320.0], [0, 400.0, 100.0], [0, 0, 1]])
    t = G.recover_translation(np.array([420.0, 300.0]), np.array(1000.0), K)
    # t_x = (420 - 320) * 1000 / 500 = 200; t_y = (300 - 100) * 1000 / 400 = 500 (c_y, not c_x: the erratum)
    np.testing.assert_allclose(t, [200.0, 500.0, 1000.0])


def test_python_scalars_are_accepted_beside_numpy_and_torch():
    K = np.array([[500.0, 0, 320.0], [0, 400.0, 100.0], [0, 0, 1]])
    t = G.recover_translation(np.array([420.0, 300.0]), 1000.0, K)  # a Python-float depth
    assert isinstance(t, np.ndarray) and t.dtype == np.float64
    np.testing.assert_allclose(t, [200.0, 500.0, 1000.0])
    np.testing.assert_allclose(G.recover_translation(np.array([420.0, 300.0]), 1000, K), t)  # an int depth
    np.testing.assert_allclose(G.recover_translation(np.array([420.0, 300.0]), np.float32(1000.0), K), t)
    batch = G.recover_translation(np.array([[420.0, 300.0], [320.0, 100.0]]), 1000.0, K)  # one depth, two points
    np.testing.assert_allclose(batch, [[200.0, 500.0, 1000.0], [0.0, 0.0, 1000.0]])
    np.testing.assert_allclose(G.recover_translation([420.0, 300.0], 1000.0, K.tolist()), t)  # lists only
    # beside tensors, a scalar takes their dtype and device
    tt = G.recover_translation(torch.tensor([420.0, 300.0], dtype=torch.float32), 1000.0,
                               torch.tensor(K, dtype=torch.float32))
    assert isinstance(tt, torch.Tensor) and tt.dtype == torch.float32
    np.testing.assert_allclose(tt.numpy(), t, rtol=1e-6)
    # the other wrapped functions: lists and scalars in, numpy out, same values as with arrays
    r = [0.0, 0.0, math.pi / 2]
    np.testing.assert_allclose(G.so3_exp(r), G.so3_exp(np.array(r)))
    np.testing.assert_allclose(G.ray_rotation([0.0, 0.0, 5]), np.eye(3), atol=1e-12)
    uv = G.project_points([[0.0, 0.0, 0.0]], np.eye(3).tolist(), [0.0, 0.0, 1000.0], K)
    np.testing.assert_allclose(uv, [[320.0, 100.0]])
    assert isinstance(G.matrix_to_rot6d(np.eye(3).tolist()), np.ndarray)


def test_projection_of_recovered_translation_lands_on_box_centre():
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    uv = np.array([[100.0, 400.0], [600.0, 30.0]])
    t = G.recover_translation(uv, np.array([700.0, 1300.0]), K)
    proj = G.project_points(np.zeros((1, 3)), np.eye(3), t, K)[:, 0]
    np.testing.assert_allclose(proj, uv, atol=1e-9)


def test_project_points_matches_opencv():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(30, 3)) * 50
    r = np.array([0.3, -0.5, 0.2])
    t = np.array([20.0, -10.0, 700.0])
    K = np.array([[600.0, 0, 320], [0, 610, 240], [0, 0, 1]])
    uv_cv, _ = cv2.projectPoints(X, r, t, K, None)
    np.testing.assert_allclose(G.project_points(X, G.so3_exp(r), t, K), uv_cv[:, 0], atol=1e-9)


def test_box3d_corners_from_models_info_and_extents():
    info = {"min_x": -1.0, "min_y": -2.0, "min_z": -3.0, "size_x": 2.0, "size_y": 4.0, "size_z": 6.0}
    c = G.box3d_corners(info)
    assert c.shape == (8, 3)
    np.testing.assert_allclose(c.min(0), [-1, -2, -3])
    np.testing.assert_allclose(c.max(0), [1, 2, 3])
    np.testing.assert_allclose(G.box3d_corners([2, 4, 6]), c)
    assert len(G.BOX3D_EDGES) == 12
    for i, j in G.BOX3D_EDGES:  # every edge is parallel to one axis
        assert np.count_nonzero(c[i] - c[j]) == 1
    with pytest.raises(InputError, match="min_x"):
        G.box3d_corners({"size_x": 1})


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


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-4.0, 4.0), min_size=3, max_size=3))
def test_property_exp_log_exp(v):
    r = np.array(v, dtype=np.float64)
    R = G.so3_exp(r)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-10)
    np.testing.assert_allclose(G.so3_exp(G.so3_log(R)), R, atol=1e-7)
    assert np.linalg.norm(G.so3_log(R)) <= math.pi + 1e-9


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
