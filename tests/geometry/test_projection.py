"""deep6dpose.geometry.projection: translation recovery, point projection (as OpenCV's), 3D box corners, and the
one projected-box function: a model's 2D box through the full K (skew included), used by the metrics and by the
GT instances of a dataset without ``scene_gt_info.json``."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deep6dpose import geometry as G
from deep6dpose import metrics
from deep6dpose.data.bop import projected_model_box
from deep6dpose.errors import InputError
from deep6dpose.geometry.symmetry import axis_rotation

INFO = {"diameter": 80.0, "min_x": -20.0, "min_y": -10.0, "min_z": -5.0, "size_x": 40.0, "size_y": 20.0,
        "size_z": 10.0}
K_SKEW = np.array([[600.0, 25.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])


def _by_hand(R, t, K, pts):
    cam = pts @ R.T + t
    uvw = cam @ K.T
    uv = uvw[:, :2] / uvw[:, 2:]
    return np.concatenate([uv.min(0), uv.max(0)])


def test_projected_box_uses_the_skew_term():
    R, t = axis_rotation(np.array([1.0, 2.0, 0.5]), 0.7), np.array([30.0, -20.0, 600.0])
    corners = G.box3d_corners(INFO)
    box = G.projected_box(R, t, K_SKEW, corners)
    np.testing.assert_allclose(box, _by_hand(R, t, K_SKEW, corners), rtol=1e-9)
    no_skew = K_SKEW.copy()
    no_skew[0, 1] = 0.0
    assert np.abs(box - G.projected_box(R, t, no_skew, corners)).max() > 1.0  # the skew moves the box
    assert metrics.projected_box is G.projected_box


def test_the_dataset_box_is_the_projected_box_of_the_model_box():
    R, t = axis_rotation(np.array([0.0, 1.0, 1.0]), 1.1), np.array([-15.0, 5.0, 450.0])
    np.testing.assert_allclose(projected_model_box(INFO, R, t, K_SKEW),
                               G.projected_box(R, t, K_SKEW, G.box3d_corners(INFO)), rtol=1e-12)
    # no extents, or a corner behind the camera: no box
    assert not projected_model_box({"diameter": 80.0}, R, t, K_SKEW).any()
    assert not projected_model_box(None, R, t, K_SKEW).any()
    assert not projected_model_box(INFO, np.eye(3), np.array([0.0, 0.0, 3.0]), K_SKEW).any()


def test_recover_translation_hand_computed_with_cx_ne_cy():
    K = np.array([[500.0, 0, 320.0], [0, 400.0, 100.0], [0, 0, 1]])
    t = G.recover_translation(np.array([420.0, 300.0]), np.array(1000.0), K)
    # t_x = (420 - 320) * 1000 / 500 = 200; t_y = (300 - 100) * 1000 / 400 = 500 (c_y, not c_x: the erratum)
    np.testing.assert_allclose(t, [200.0, 500.0, 1000.0])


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
