"""Properties of deep6dpose.geometry.so3 (so(3) exp/log, 6D rotations, frames) and of the numpy-in, numpy-out
wrapper the geometry functions share (deep6dpose.geometry.arrays)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from deep6dpose import geometry as G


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


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-4.0, 4.0), min_size=3, max_size=3))
def test_property_exp_log_exp(v):
    r = np.array(v, dtype=np.float64)
    R = G.so3_exp(r)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-10)
    np.testing.assert_allclose(G.so3_exp(G.so3_log(R)), R, atol=1e-7)
    assert np.linalg.norm(G.so3_log(R)) <= math.pi + 1e-9


