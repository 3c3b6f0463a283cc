"""The one projected-box function: a model's 2D box through the full K (skew included), used by the metrics and
by the GT instances of a dataset without ``scene_gt_info.json``."""

from __future__ import annotations

import numpy as np

from deep6dpose import geometry as G
from deep6dpose import metrics
from deep6dpose.data.bop import projected_model_box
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
