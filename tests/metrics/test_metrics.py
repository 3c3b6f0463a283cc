"""Known-answer tests of deep6dpose.metrics: pose errors, IoUs, criteria, matching, F1, reports, BOP CSV."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from deep6dpose import metrics as M
from deep6dpose.data import bop_results
from deep6dpose.errors import BOPFormatError, InputError
from deep6dpose.geometry import so3_exp
from deep6dpose.structures import Detection, GTInstance

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
EYE = np.eye(3)
T0 = np.array([10.0, -20.0, 800.0])


def _pts(n: int = 200, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-40, 40, size=(n, 3))


def _rot(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    return so3_exp(a / np.linalg.norm(a) * math.radians(deg))


# ---------------------------------------------------------------------------------------------- pose errors


def test_identity_pose_gives_zero_errors():
    pts = _pts()
    assert M.add(EYE, T0, EYE, T0, pts) == pytest.approx(0.0, abs=1e-12)
    assert M.adi(EYE, T0, EYE, T0, pts) == pytest.approx(0.0, abs=1e-12)
    assert M.re(EYE, EYE) == pytest.approx(0.0, abs=1e-6)
    assert M.te(T0, T0) == 0.0
    assert M.proj_error(EYE, T0, EYE, T0, K, pts) == pytest.approx(0.0, abs=1e-12)
    assert M.pose_2d_iou(EYE, T0, EYE, T0, K, pts) == pytest.approx(1.0)


def test_translation_offset_gives_add_and_te_equal_to_its_norm():
    pts = _pts()
    R = _rot([1, 2, 3], 40)
    offset = np.array([3.0, 4.0, 12.0])  # |offset| = 13 mm
    assert M.add(R, T0 + offset, R, T0, pts) == pytest.approx(13.0)
    assert M.te(T0 + offset, T0) == pytest.approx(13.0)
    # The closest-point distance can only be smaller than the corresponding-point one.
    assert M.adi(R, T0 + offset, R, T0, pts) <= 13.0 + 1e-9


def test_symmetric_object_rotated_by_its_symmetry_has_zero_adi_but_large_add():
    half = _pts(150)
    pts = np.concatenate([half, half * [-1, -1, 1]])  # invariant under 180 deg about the model z axis
    R_gt = _rot([0.3, -0.2, 1.0], 25)
    R_est = R_gt @ _rot([0, 0, 1], 180)
    assert M.adi(R_est, T0, R_gt, T0, pts) == pytest.approx(0.0, abs=1e-6)
    assert M.add(R_est, T0, R_gt, T0, pts) > 20.0
    assert M.add_or_adi(R_est, T0, R_gt, T0, pts, symmetric=True) == pytest.approx(0.0, abs=1e-6)
    assert M.add_or_adi(R_est, T0, R_gt, T0, pts, symmetric=False) > 20.0


@pytest.mark.parametrize("deg", [0.5, 5.0, 30.0, 90.0, 179.0])
def test_re_of_a_known_rotation(deg):
    R_gt = _rot([1, -1, 0.5], 33)
    assert M.re(_rot([0.2, 0.7, -0.4], deg) @ R_gt, R_gt) == pytest.approx(deg, abs=1e-5)


def test_proj_error_of_a_sideways_shift_of_a_fronto_parallel_plane():
    pts = _pts() * [1, 1, 0]  # every point at the same depth, so the image shift is uniform
    dx = 8.0  # mm at depth 800 mm and fx 500 px -> 5 px
    assert M.proj_error(EYE, T0 + [dx, 0, 0], EYE, T0, K, pts) == pytest.approx(500 * dx / 800)


def test_projected_box_and_pose_2d_iou():
    corners = np.array([[-10, -10, 0], [10, 10, 0]], dtype=np.float64)
    box = M.projected_box(EYE, np.array([0.0, 0.0, 500.0]), K, corners)
    np.testing.assert_allclose(box, [310, 230, 330, 250])  # +-10 mm at 500 mm, fx 500 -> +-10 px
    # Shift by half the box width: intersection 10x20, union 30x20 -> 1/3.
    t_shift = np.array([10.0, 0.0, 500.0])
    assert M.pose_2d_iou(EYE, t_shift, EYE, np.array([0.0, 0.0, 500.0]), K, corners) == pytest.approx(1 / 3)


# ---------------------------------------------------------------------------------------------- IoUs, criteria


def test_box_iou_single_and_pairwise():
    assert M.box_iou([0, 0, 2, 2], [1, 1, 3, 3]) == pytest.approx(1 / 7)
    assert M.box_iou([0, 0, 1, 1], [2, 2, 3, 3]) == 0.0
    assert M.box_iou([0, 0, 0, 0], [0, 0, 0, 0]) == 0.0  # empty union
    a = np.array([[0, 0, 2, 2], [0, 0, 4, 4]], dtype=float)
    b = np.array([[0, 0, 2, 2], [1, 1, 3, 3], [10, 10, 11, 11]], dtype=float)
    iou = M.box_iou(a, b)
    assert iou.shape == (2, 3)
    np.testing.assert_allclose(iou, [[1.0, 1 / 7, 0.0], [4 / 16, 4 / 16, 0.0]])


def test_mask_iou_single_and_pairwise():
    a = np.zeros((4, 4), bool)
    a[:2] = True  # 8 px
    b = np.zeros((4, 4), bool)
    b[1:3] = True  # 8 px, 4 shared
    assert M.mask_iou(a, b) == pytest.approx(4 / 12)
    assert M.mask_iou(np.zeros((4, 4), bool), np.zeros((4, 4), bool)) == 0.0
    np.testing.assert_allclose(M.mask_iou(np.stack([a, b]), np.stack([b])), [[4 / 12], [1.0]])
    with pytest.raises(InputError, match="same"):
        M.mask_iou(a, np.zeros((3, 4), bool))


def test_5cm5deg_boundary_is_strict():
    assert M.cm_deg_correct(4.99, 49.9)
    assert not M.cm_deg_correct(5.0, 10.0)
    assert not M.cm_deg_correct(1.0, 50.0)
    assert not M.cm_deg_correct(5.0, 50.0)
    assert M.cm_deg_correct(9.0, 90.0, cm=10, deg=10)


def test_add_correct_boundary_is_strict():
    assert M.add_correct(9.99, 100.0)
    assert not M.add_correct(10.0, 100.0)


def test_is_symmetric_from_models_info():
    assert M.is_symmetric({"diameter": 1.0, "symmetries_discrete": [list(range(16))]})
    assert M.is_symmetric({"diameter": 1.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    assert not M.is_symmetric({"diameter": 1.0})
    assert not M.is_symmetric({"diameter": 1.0, "symmetries_discrete": []})


# ---------------------------------------------------------------------------------------------- matching


def _det(obj_id, box, score, R=EYE, t=T0, mask=None) -> Detection:
    return Detection(obj_id, f"o{obj_id}", score, np.asarray(box, float), mask, np.asarray(R, float), np.asarray(t, float))


def _gt(obj_id, box, gt_id=0, R=EYE, t=T0, mask=None, visib=1.0) -> GTInstance:
    return GTInstance(obj_id, np.asarray(R, float), np.asarray(t, float), np.asarray(box, float), mask, visib, gt_id)


def test_matching_two_instances_of_one_object_and_a_duplicate():
    gts = [_gt(1, [0, 0, 10, 10], 0), _gt(1, [20, 0, 30, 10], 1)]
    dets = [
        _det(1, [20, 0, 30, 10], 0.6),  # instance B exactly
        _det(1, [0, 0, 10, 11], 0.8),  # duplicate of A (IoU 0.91), listed first: A goes to the better score -> FP
        _det(1, [0, 0, 10, 10], 0.9),  # instance A exactly, highest score of obj 1
        _det(2, [20, 0, 30, 10], 0.95),  # right place, wrong object -> FP
    ]
    m = M.match_detections(dets, gts, 0.5)
    assert m.gt_to_det == [2, 0]
    assert m.det_to_gt == [1, None, 0, None]
    assert m.counts() == {1: [2, 1, 0], 2: [0, 1, 0]}


def test_matching_is_greedy_by_score_to_the_highest_iou_free_gt():
    gts = [_gt(1, [0, 0, 10, 10], 0), _gt(1, [4, 0, 14, 10], 1)]
    # IoU with A: 8/12 = 0.667, with B: 10/10... box [4, 0, 14, 10] == B -> 1.0; the high-score one takes B.
    dets = [_det(1, [0, 0, 10, 10], 0.5), _det(1, [4, 0, 14, 10], 0.9)]
    m = M.match_detections(dets, gts, 0.5)
    assert m.gt_to_det == [0, 1]
    # The same lower-score box alone, after B is taken by a better-scored det, still gets A.
    dets2 = [_det(1, [2, 0, 12, 10], 0.9), _det(1, [2, 0, 12, 10], 0.8)]
    m2 = M.match_detections(dets2, gts, 0.5)
    assert sorted(g for g in m2.det_to_gt) == [0, 1]
    assert m.iou[0, 1] == pytest.approx(6 / 14)


def test_matching_respects_threshold_and_ignored_gt():
    gts = [_gt(1, [0, 0, 10, 10], 0), _gt(1, [50, 50, 60, 60], 1)]
    dets = [_det(1, [5, 0, 15, 10], 0.9), _det(1, [50, 50, 60, 60], 0.8)]  # first: IoU 1/3
    m = M.match_detections(dets, gts, 0.5, ignore=[False, True])
    assert m.det_to_gt == [None, None]
    assert m.det_ignored == [False, True]
    assert m.counts() == {1: [0, 1, 1]}  # the ignored GT is neither a miss nor does its detection count


def test_mask_matching_needs_masks():
    with pytest.raises(InputError, match="mask"):
        M.match_detections([_det(1, [0, 0, 1, 1], 0.9)], [_gt(1, [0, 0, 1, 1])], use="mask")
    with pytest.raises(InputError, match="use"):
        M.match_detections([], [], use="polygon")


# ---------------------------------------------------------------------------------------------- per image, F1


MODELS_INFO = {1: {"diameter": 100.0}, 2: {"diameter": 50.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, 3: {"diameter": 80.0}}
POINTS = {1: _pts(100, 1), 2: _pts(100, 2) * 0.5, 3: _pts(100, 3)}


def test_f1_on_a_hand_made_set_of_boxes():
    gts = [_gt(1, [0, 0, 100, 100], 0), _gt(1, [200, 0, 300, 100], 1), _gt(2, [0, 200, 100, 300], 2)]
    dets = [
        _det(1, [0, 0, 100, 100], 0.99),  # TP for GT0 at 0.5 and 0.9
        _det(1, [2, 0, 102, 100], 0.90),  # duplicate of GT0 -> FP at both thresholds
        _det(2, [0, 220, 100, 320], 0.95),  # IoU 80/120 = 0.667: TP at 0.5; at 0.9 FP + FN
        _det(3, [400, 400, 450, 450], 0.7),  # no GT of obj 3 -> FP
    ]  # GT1 is missed -> FN
    res = M.evaluate_image(dets, gts, K, MODELS_INFO, POINTS)
    # Expected by hand: obj 1 @0.5: TP 1, FP 1, FN 1; @0.9 the same. obj 2: @0.5 1/0/0, @0.9 0/1/1. obj 3: 0/1/0.
    assert res.counts["box@0.5"] == {1: [1, 1, 1], 2: [1, 0, 0], 3: [0, 1, 0]}
    assert res.counts["box@0.9"] == {1: [1, 1, 1], 2: [0, 1, 1], 3: [0, 1, 0]}
    assert res.counts["mask@0.5"] is None  # no masks anywhere
    rep = M.DatasetReport(names={1: "ape", 2: "can", 3: "cat"})
    rep.add_image(res)
    rows = {r["obj_id"]: r for r in rep.object_rows()}
    # obj 1: P = 1/2, R = 1/2 -> F1 = 0.5. obj 2 @0.5: 1.0; @0.9: 0. obj 3: 0.
    assert rows[1]["det_f1_50"] == pytest.approx(0.5)
    assert rows[2]["det_f1_50"] == pytest.approx(1.0)
    assert rows[2]["det_f1_90"] == pytest.approx(0.0)
    assert rows[3]["det_f1_50"] == 0.0
    assert rows[1]["seg_f1_50"] is None
    avg = rep.average_row()
    assert avg["det_f1_50"] == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    assert avg["n_gt"] == 3 and avg["n_fp"] == 2
    # Rows: one per GT, matched or not; pose metrics of the unmatched GT fail.
    assert [r.det_index for r in res.rows] == [0, None, 2]
    assert not res.rows[1].add_pass and res.rows[1].add is None
    assert {(fp.obj_id, fp.det_index) for fp in res.false_positives} == {(1, 1), (3, 3)}
    assert rows[1]["add_s"] == pytest.approx(50.0)  # 1 of 2 GT instances: the unmatched one is a failure
    assert rows[3]["add_s"] is None and rows[3]["n_gt"] == 0


def test_f1_score_formula():
    assert M.f1_score(0, 0, 0) is None
    assert M.f1_score(0, 3, 1) == 0.0
    assert M.f1_score(3, 1, 2) == pytest.approx(2 * 0.75 * 0.6 / (0.75 + 0.6))


def test_evaluate_image_pose_fields_and_symmetry():
    R_gt = _rot([1, 0, 0], 20)
    gts = [_gt(1, [0, 0, 100, 100], 0, R=R_gt), _gt(2, [200, 0, 300, 100], 1, R=R_gt)]
    off = np.array([0.0, 6.0, 8.0])  # 10 mm: ADD of obj 1 = 10 = threshold (not < 10) -> fail
    sym_R = R_gt @ _rot([0, 0, 1], 90)  # obj 2 has a continuous symmetry about z
    dets = [_det(1, [0, 0, 100, 100], 0.9, R=R_gt, t=T0 + off), _det(2, [200, 0, 300, 100], 0.9, R=sym_R)]
    pts2 = np.array([[25 * math.cos(a), 25 * math.sin(a), z] for a in np.linspace(0, 2 * np.pi, 73)[:-1] for z in (-10, 10)])
    res = M.evaluate_image(dets, gts, K, MODELS_INFO, {1: POINTS[1], 2: pts2})
    r1, r2 = res.rows
    assert r1.add == pytest.approx(10.0) and r1.te == pytest.approx(10.0) and r1.add_s_metric == "add"
    assert r1.add_threshold == pytest.approx(10.0) and not r1.add_pass
    assert r1.cm5deg5_pass and r1.re == pytest.approx(0.0, abs=1e-6)
    assert r2.add_s_metric == "adi" and r2.add_s == pytest.approx(0.0, abs=1e-6) and r2.add_pass
    assert r2.add > 10 and r2.re == pytest.approx(90.0, abs=1e-6) and not r2.cm5deg5_pass
    # symmetric_ids overrides models_info: obj 2 evaluated with plain ADD fails.
    res2 = M.evaluate_image(dets, gts, K, MODELS_INFO, {1: POINTS[1], 2: pts2}, symmetric_ids=[])
    assert res2.rows[1].add_s_metric == "add" and not res2.rows[1].add_pass


def test_evaluate_image_ignores_occluded_and_invalid_gt():
    gts = [_gt(1, [0, 0, 100, 100], 0, visib=0.05), _gt(1, [-1, -1, -2, -2], 1, visib=0.0), _gt(1, [200, 0, 300, 100], 2)]
    dets = [_det(1, [0, 0, 100, 100], 0.9)]
    res = M.evaluate_image(dets, gts, K, MODELS_INFO, POINTS, min_visib_fract=0.1)
    assert [r.gt_id for r in res.rows] == [2]
    assert res.num_ignored == 2
    assert res.false_positives == []  # its detection matched an ignored GT
    assert res.counts["box@0.5"] == {1: [0, 0, 1]}


def test_evaluate_image_missing_model_info_is_named():
    with pytest.raises(InputError, match="obj_id 7"):
        M.evaluate_image([], [_gt(7, [0, 0, 1, 1])], K, MODELS_INFO, POINTS)


def test_segmentation_counts_with_masks():
    H, W = 40, 40
    m_gt = np.zeros((H, W), bool)
    m_gt[0:20, 0:20] = True
    m_det = np.zeros((H, W), bool)
    m_det[0:20, 0:15] = True  # IoU 0.75: TP at 0.5, miss at 0.9
    res = M.evaluate_image([_det(1, [0, 0, 20, 20], 0.9, mask=m_det)], [_gt(1, [0, 0, 20, 20], mask=m_gt)], K, MODELS_INFO, POINTS)
    assert res.counts["mask@0.5"] == {1: [1, 0, 0]}
    assert res.counts["mask@0.9"] == {1: [0, 1, 1]}
    assert res.rows[0].mask_iou == pytest.approx(0.75)
    rep = M.DatasetReport()
    rep.add_image(res)
    row = rep.object_rows()[0]
    assert row["seg_f1_50"] == 1.0 and row["seg_f1_90"] == 0.0 and row["det_f1_90"] == 1.0


# ---------------------------------------------------------------------------------------------- report output


def _report() -> M.DatasetReport:
    rep = M.DatasetReport(names={1: "ape", 2: "can"})
    gts = [_gt(1, [0, 0, 100, 100], 0), _gt(2, [200, 0, 300, 100], 1)]
    dets = [_det(1, [0, 0, 100, 100], 0.9), _det(2, [200, 0, 300, 100], 0.8, t=T0 + [0, 0, 100])]
    res = M.evaluate_image(dets, gts, K, MODELS_INFO, POINTS, scene_id=2, im_id=5)
    res.time = 0.25
    rep.add_image(res)
    return rep


def test_markdown_table_has_a_row_per_object_and_an_average():
    md = _report().to_markdown()
    lines = [l for l in md.split("\n\n")[0].splitlines() if l.startswith("|")]  # the first table
    assert len(lines) == 2 + 2 + 1  # header, separator, 2 objects, average
    assert lines[0].startswith("| object |") and "ADD(-S)" in lines[0] and "5cm5deg" in lines[0] and "2D-pose" in lines[0]
    assert lines[2].startswith("| ape (1) |") and lines[3].startswith("| can (2) *")
    assert lines[4].startswith("| **average** |")
    # ape is perfect, can is 100 mm off in depth: ADD(-S) 100 and 0 -> average 50.
    add_col = lines[0].split("|").index(" ADD(-S) ")
    assert [l.split("|")[add_col].strip() for l in lines[2:]] == ["100.0", "0.0", "50.0"]
    assert "n/a" in lines[2]  # segmentation without masks


def test_to_json_round_trips_through_json():
    d = json.loads(_report().to_json())
    assert d["num_images"] == 1 and d["mean_time_s"] == pytest.approx(0.25)
    assert [o["name"] for o in d["objects"]] == ["ape", "can"]
    assert d["average"]["add_s"] == pytest.approx(50.0)
    assert d["objects"][1]["median_te_mm"] == pytest.approx(100.0)
    assert d["objects"][1]["median_te_z_mm"] == pytest.approx(100.0)  # the 100 mm are all along t_z
    assert d["gt_rows"][1]["te_xy"] == pytest.approx(0.0, abs=1e-9)
    assert len(d["gt_rows"]) == 2 and d["gt_rows"][0]["scene_id"] == 2


def test_visibility_rows_bin_instances_by_visible_fraction():
    # Five instances of one image: visible 0.15 (missed), 0.25 (matched, 100 mm off in depth), 0.6 (matched,
    # exact), 1.0 (matched, exact; the closed last bin) and 0.05 (ignored below min_visib_fract).
    boxes = [[0, 0, 50, 50], [100, 0, 150, 50], [200, 0, 250, 50], [300, 0, 350, 50], [400, 0, 450, 50]]
    visib = [0.15, 0.25, 0.6, 1.0, 0.05]
    gts = [_gt(1, b, i, visib=v) for i, (b, v) in enumerate(zip(boxes, visib))]
    dets = [_det(1, boxes[1], 0.9, t=T0 + [0, 0, 100]), _det(1, boxes[2], 0.8), _det(1, boxes[3], 0.7)]
    rep = M.DatasetReport()
    rep.add_image(M.evaluate_image(dets, gts, K, MODELS_INFO, POINTS, min_visib_fract=0.1))
    rows = rep.visibility_rows((0.1, 0.3, 0.9, 1.0))
    assert [(r["visib_lo"], r["visib_hi"], r["n_gt"]) for r in rows] == [(0.1, 0.3, 2), (0.3, 0.9, 1), (0.9, 1.0, 1)]
    assert rows[0]["detected"] == pytest.approx(50.0) and rows[0]["add_s"] == pytest.approx(0.0)
    assert rows[0]["median_te_z_mm"] == pytest.approx(100.0)  # over the one matched instance
    assert rows[1]["detected"] == rows[1]["add_s"] == rows[1]["pose2d"] == pytest.approx(100.0)
    assert rows[2]["detected"] == pytest.approx(100.0)
    empty = rep.visibility_rows((0.4, 0.5))[0]
    assert empty["n_gt"] == 0 and empty["detected"] is None and empty["median_re_deg"] is None
    with pytest.raises(InputError, match="increase"):
        rep.visibility_rows((0.5, 0.3))
    md = rep.to_markdown().split("By visible fraction")[1]
    assert "| [0.1, 0.3) | 2 | 50.0 |" in md and "| [0.9, 1.0] | 1 | 100.0 |" in md
    assert json.loads(rep.to_json())["by_visibility"] == json.loads(json.dumps(rep.visibility_rows()))


def test_miss_rows_name_the_object_a_missed_instance_was_mistaken_for():
    # obj 1 at A is boxed only by detections of obj 2 (0.6) and obj 3 (0.9): mistaken for 3, the higher score;
    # obj 1 at B has a detection of obj 2 that overlaps it too little (IoU 1/3); obj 2 at C is matched.
    A, B, C = [0, 0, 100, 100], [200, 0, 300, 100], [400, 0, 500, 100]
    gts = [_gt(1, A, 0), _gt(1, B, 1), _gt(2, C, 2)]
    dets = [_det(2, A, 0.6), _det(3, A, 0.9), _det(2, [250, 0, 350, 100], 0.8), _det(2, C, 0.7)]
    res = M.evaluate_image(dets, gts, K, MODELS_INFO, POINTS)
    assert [r.other_obj_id for r in res.rows] == [3, None, None]
    rep = M.DatasetReport(names={1: "ape", 2: "can", 3: "cat"})
    rep.add_image(res)
    rep.add_image(res)
    assert rep.miss_rows() == [
        {"obj_id": 1, "name": "ape", "n_gt": 4, "n_missed": 4, "n_other": 2, "mistaken_for": {3: 2}},
        {"obj_id": 2, "name": "can", "n_gt": 2, "n_missed": 0, "n_other": 0, "mistaken_for": {}},
    ]
    assert "| ape (1) | 4 | 4 | 2 | cat (3) x2 |" in rep.to_markdown()
    assert json.loads(rep.to_json())["misses"][0]["mistaken_for"] == {"3": 2}


# ---------------------------------------------------------------------------------------------- BOP CSV


def test_bop_csv_round_trip(tmp_path):
    rows = _report().bop_rows()
    rows.append({"scene_id": 3, "im_id": 1, "obj_id": 9, "score": 1 / 3, "R": _rot([1, 2, 3], 77), "t": [1.5e-3, -2.0, 1234.5678901]})
    path = tmp_path / "results.csv"
    bop_results.save_bop_results(path, rows)
    text = path.read_text()
    assert text.splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    fields = text.splitlines()[1].split(",")
    assert len(fields[4].split()) == 9 and len(fields[5].split()) == 3 and float(fields[6]) == 0.25
    back = bop_results.load_bop_results(path)
    assert len(back) == 3
    for a, b in zip(rows, back):
        assert (a["scene_id"], a["im_id"], a["obj_id"]) == (b["scene_id"], b["im_id"], b["obj_id"])
        assert b["score"] == a["score"]
        np.testing.assert_array_equal(b["R"], np.asarray(a["R"], float).reshape(3, 3))
        np.testing.assert_array_equal(b["t"], np.asarray(a["t"], float))
    assert back[2]["time"] == -1.0
    assert not list(tmp_path.glob(".*tmp"))  # the atomic write left no temporary file


def test_bop_csv_errors_name_file_and_line(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("scene,im\n1,2\n")
    with pytest.raises(BOPFormatError, match="header"):
        bop_results.load_bop_results(p)
    p.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,0.5,1 0 0 0 1 0 0 0,0 0 1,-1\n")
    with pytest.raises(BOPFormatError, match="line 2.*9 values"):
        bop_results.load_bop_results(p)
    with pytest.raises(BOPFormatError, match="cannot read"):
        bop_results.load_bop_results(tmp_path / "missing.csv")
