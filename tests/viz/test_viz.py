"""2D overlays: pixels change where the masks, boxes, 3D boxes and axes project, in the expected colours."""

from __future__ import annotations

import numpy as np
import pytest

from deep6dpose.errors import InputError
from deep6dpose.geometry import BOX3D_EDGES, box3d_corners, project_points
from deep6dpose.structures import Detection, GTInstance
from deep6dpose.viz.overlay import (
    AXIS_COLORS,
    GT_COLOR,
    PRED_COLOR,
    draw_detections,
    draw_gt_vs_pred,
    instance_color,
)

H, W = 480, 640
K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
# A 100 mm cube centred on the model origin (BOP models_info entry).
CUBE = {"min_x": -50.0, "min_y": -50.0, "min_z": -50.0, "size_x": 100.0, "size_y": 100.0, "size_z": 100.0,
        "diameter": 173.2}
INFO = {1: CUBE, 2: CUBE}


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _det(obj_id=1, R=None, t=(0.0, 0.0, 800.0), box=(200, 150, 300, 260), mask_box=None, score=0.9, name="cube"):
    mask = np.zeros((H, W), bool)
    if mask_box is not None:
        x1, y1, x2, y2 = mask_box
        mask[y1:y2, x1:x2] = True
    return Detection(obj_id=obj_id, name=name, score=score, box=np.array(box, float), mask=mask,
                     R=np.eye(3) if R is None else np.asarray(R, float), t=np.array(t, float))


def _edge_midpoints(R, t, info=CUBE):
    uv = project_points(box3d_corners(info), np.asarray(R, float), np.asarray(t, float), K)
    return [((uv[i] + uv[j]) / 2).round().astype(int) for i, j in BOX3D_EDGES]


def _near(img, uv, color, tol=60, r=1):
    """Some pixel within r of (u, v) is within tol (max abs per channel) of color."""
    u, v = int(uv[0]), int(uv[1])
    patch = img[max(0, v - r):v + r + 1, max(0, u - r):u + r + 1].reshape(-1, 3).astype(int)
    return bool((np.abs(patch - np.asarray(color)).max(axis=1) <= tol).any())


def test_box_edge_has_instance_colour_and_input_untouched():
    img = np.zeros((H, W, 3), np.uint8)
    out = draw_detections(img, [_det()], K, INFO, show_masks=False, show_box3d=False, show_axes=False,
                          show_labels=False)
    assert not img.any(), "the input image must not be modified"
    assert tuple(out[200, 200]) == instance_color(0)  # left edge of the 2D box, mid-height
    assert tuple(out[150, 250]) == instance_color(0)  # top edge
    assert not out[205, 250].any()  # inside the box nothing is drawn


def test_mask_is_blended_inside_only():
    img = np.full((H, W, 3), 100, np.uint8)
    d = _det(mask_box=(400, 300, 450, 350), box=(0, 0, 1, 1))
    out = draw_detections(img, [d], K, INFO, show_boxes=False, show_box3d=False, show_axes=False, show_labels=False)
    c = np.asarray(instance_color(0), float)
    expected = np.round(100 * 0.55 + c * 0.45)
    assert np.allclose(out[325, 425], expected, atol=1)
    assert (out[100, 100] == 100).all()  # far from the mask: unchanged


def test_projected_box3d_edges_drawn_in_instance_colour():
    img = np.zeros((H, W, 3), np.uint8)
    R, t = _rot_y(30), (40.0, -20.0, 700.0)
    out = draw_detections(img, [_det(R=R, t=t)], K, INFO, show_masks=False, show_boxes=False, show_axes=False,
                          show_labels=False)
    mids = _edge_midpoints(R, t)
    hits = sum(_near(out, m, instance_color(0)) for m in mids)
    assert hits == len(mids), f"only {hits} of 12 edge midpoints carry the box colour"
    # Without a models_info entry there is no 3D box at all.
    out2 = draw_detections(img, [_det(obj_id=99, R=R, t=t)], K, INFO, show_masks=False, show_boxes=False,
                           show_axes=False, show_labels=False)
    assert not out2.any()


def test_axes_are_rgb_along_model_axes():
    img = np.zeros((H, W, 3), np.uint8)
    t = np.array([0.0, 0.0, 800.0])
    out = draw_detections(img, [_det(t=t)], K, INFO, show_masks=False, show_boxes=False, show_box3d=False,
                          show_labels=False)
    length = 50.0  # half the largest extent
    for k in range(3):
        if k == 2:
            continue  # the z axis points at the camera: it projects onto the origin
        X = np.zeros((1, 3))
        X[0, k] = length * 0.5  # halfway along the axis
        uv = project_points(X, np.eye(3), t, K)[0]
        assert _near(out, uv, AXIS_COLORS[k], tol=40), f"axis {k} not drawn in {AXIS_COLORS[k]}"


def test_instances_get_distinct_colours_and_labels_write_pixels():
    img = np.zeros((H, W, 3), np.uint8)
    d1 = _det(box=(50, 100, 150, 200))
    d2 = _det(obj_id=2, box=(400, 100, 500, 200))
    out = draw_detections(img, [d1, d2], K, INFO, show_masks=False, show_box3d=False, show_axes=False)
    assert tuple(out[150, 50]) == instance_color(0)
    assert tuple(out[150, 400]) == instance_color(1)
    assert instance_color(0) != instance_color(1)
    # The label tag sits above the box top-left corner, filled with the instance colour, white text inside.
    tag = out[70:100, 50:150].reshape(-1, 3)
    assert (tag == instance_color(0)).all(axis=1).sum() > 100
    assert (tag == 255).all(axis=1).sum() > 10


def test_toggles_off_draw_nothing():
    img = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    out = draw_detections(img, [_det(mask_box=(10, 10, 50, 50))], K, INFO, show_masks=False, show_boxes=False,
                          show_box3d=False, show_axes=False, show_labels=False)
    assert np.array_equal(out, img)


def test_object_behind_camera_and_grayscale_image():
    gray = np.zeros((H, W), np.uint8)
    out = draw_detections(gray, [_det(t=(0, 0, -500.0))], K, INFO, show_masks=False, show_boxes=False,
                          show_labels=False)
    assert out.shape == (H, W, 3) and not out.any()  # nothing in front of the camera: nothing drawn


def test_gt_green_prediction_red():
    img = np.zeros((H, W, 3), np.uint8)
    R_gt, t_gt = np.eye(3), np.array([-150.0, 0.0, 900.0])
    R_pr, t_pr = _rot_y(20), np.array([150.0, 0.0, 900.0])
    gt = GTInstance(obj_id=1, R=R_gt, t=t_gt, box=np.array([100, 150, 250, 300.0]))
    out = draw_gt_vs_pred(img, [_det(R=R_pr, t=t_pr)], [gt], K, INFO, show_labels=False)
    assert all(_near(out, m, GT_COLOR) for m in _edge_midpoints(R_gt, t_gt))
    assert all(_near(out, m, PRED_COLOR) for m in _edge_midpoints(R_pr, t_pr))
    assert not any(_near(out, m, PRED_COLOR, tol=10) for m in _edge_midpoints(R_gt, t_gt))


def test_bad_inputs_raise_input_error():
    with pytest.raises(InputError, match="uint8"):
        draw_detections(np.zeros((H, W, 3), np.float32), [], K, INFO)
    with pytest.raises(InputError, match="shape"):
        draw_detections(np.zeros((H, W, 5), np.uint8), [], K, INFO)
    with pytest.raises(InputError, match="focal"):
        draw_detections(np.zeros((H, W, 3), np.uint8), [], np.diag([0.0, 1.0, 1.0]), INFO)
