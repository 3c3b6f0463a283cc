"""Silhouette refinement (deep6dpose.inference.refine): it fits the projected model to a mask, rejects fits that stay poor,
picks the best of several starts, and the Predictor and the evaluation CLI run it on request."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deep6dpose.data.bop import load_ply
from deep6dpose.metrics import add
from deep6dpose.inference.refine import refine_pose, refine_poses, silhouette_cost, surface_points
from deep6dpose.geometry.symmetry import axis_rotation

ROOT = Path(__file__).resolve().parents[2]
OBJECTS = ROOT / "assets" / "objects"
BUNDLED = ROOT / "assets" / "checkpoints" / "objects.safetensors"
SAMPLE = ROOT / "assets" / "samples" / "test" / "000000" / "rgb" / "000000.jpg"
K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])


def _rendered_mask(obj: int, R: np.ndarray, t: np.ndarray, size: tuple[int, int] = (480, 640)) -> np.ndarray:
    """The object's silhouette drawn by the project's OpenGL renderer."""
    pytest.importorskip("moderngl")
    from deep6dpose.render.renderer import Renderer

    H, W = size
    with Renderer(W, H) as r:
        r.add_mesh(obj, load_ply(OBJECTS / f"obj_{obj:06d}.ply"))
        return r.render([(obj, R, t)], K).instance == 0


def _vertices(obj: int) -> np.ndarray:
    return np.asarray(load_ply(OBJECTS / f"obj_{obj:06d}.ply").vertices, np.float64)


@pytest.mark.parametrize("obj, depth_error, tilt_deg", [(5, 1.08, 6.0), (6, 0.93, 8.0), (1, 1.1, 0.0)])
def test_refinement_brings_a_wrong_depth_and_tilt_back_towards_the_rendered_pose(obj, depth_error, tilt_deg):
    R = axis_rotation(np.array([1.0, 0.3, 0.2]), 0.9)
    t = np.array([30.0, -20.0, 700.0])
    mask = _rendered_mask(obj, R, t)
    pts = surface_points(_vertices(obj))
    R0 = axis_rotation(np.array([0.0, 1.0, 0.0]), np.radians(tilt_deg)) @ R
    t0 = t * depth_error
    res = refine_pose([(R0, t0)], K, mask, pts)
    assert res.ok and res.accepted and res.cost_after < res.cost_before
    full = _vertices(obj)
    assert add(res.R, res.t, R, t, full) < 0.5 * add(R0, t0, R, t, full)
    assert abs(res.t[2] - t[2]) < 0.6 * abs(t0[2] - t[2])


def test_the_cost_is_near_zero_at_the_true_pose_and_grows_away_from_it():
    R, t = axis_rotation(np.array([0.2, 1.0, 0.0]), 0.5), np.array([0.0, 0.0, 800.0])
    mask = _rendered_mask(5, R, t)
    pts = surface_points(_vertices(5), 2000)
    at = silhouette_cost(R, t, K, mask, pts)
    assert at < 0.5
    # too far: the points fall short of the mask's edge; too near: the outer points spill over it
    assert silhouette_cost(R, t * 1.1, K, mask, pts) > at + 1.0
    assert silhouette_cost(R, t * 0.9, K, mask, pts) > at + 0.3
    assert silhouette_cost(R, t, K, np.zeros_like(mask), pts) == float("inf")


def test_a_mask_no_pose_can_fit_is_rejected_and_the_start_is_kept():
    """A thin ring around where the object is: every pose either spills out of it or fails to reach its edge."""
    R, t = np.eye(3), np.array([0.0, 0.0, 700.0])
    mask = np.zeros((480, 640), bool)
    yy, xx = np.mgrid[:480, :640]
    r = np.hypot(xx - 325.3, yy - 242.0)
    mask[(r > 60) & (r < 64)] = True
    res = refine_pose([(R, t)], K, mask, surface_points(_vertices(5)))
    assert res.ok and not res.accepted and res.cost_after > 0.5
    assert np.array_equal(res.R, R) and np.array_equal(res.t, t)


def test_the_best_of_several_starts_wins():
    R, t = axis_rotation(np.array([1.0, 0.0, 0.0]), 0.6), np.array([10.0, 5.0, 750.0])
    mask = _rendered_mask(6, R, t)
    pts = surface_points(_vertices(6))
    wrong = (axis_rotation(np.array([0.0, 0.0, 1.0]), 2.5) @ R, t * 1.25)
    res = refine_pose([wrong, (R, t * 1.03)], K, mask, pts)
    assert res.start == 1 and res.accepted


def test_several_detections_in_one_call_equal_one_at_a_time():
    R1, t1 = axis_rotation(np.array([1.0, 0.0, 0.0]), 0.6), np.array([-120.0, 0.0, 800.0])
    R2, t2 = axis_rotation(np.array([0.0, 1.0, 0.0]), 0.4), np.array([120.0, 30.0, 650.0])
    m1, m2 = _rendered_mask(5, R1, t1), _rendered_mask(6, R2, t2)
    p1, p2 = surface_points(_vertices(5)), surface_points(_vertices(6), 600)  # unequal: the batch pads
    together = refine_poses([([(R1, t1 * 1.05)], m1, p1, None), ([(R2, t2 * 0.95)], m2, p2, None)], K)
    alone = [refine_pose([(R1, t1 * 1.05)], K, m1, p1), refine_pose([(R2, t2 * 0.95)], K, m2, p2)]
    for a, b in zip(together, alone):
        assert np.allclose(a.t, b.t, atol=1e-2) and np.allclose(a.R, b.R, atol=1e-5)
        assert a.cost_after == pytest.approx(b.cost_after, abs=1e-4)


def test_nothing_to_fit_is_not_ok():
    R, t = np.eye(3), np.array([0.0, 0.0, 700.0])
    pts = surface_points(_vertices(5))
    assert not refine_pose([(R, t)], K, np.zeros((480, 640), bool), pts).ok
    mask = np.zeros((480, 640), bool)
    mask[200:260, 300:360] = True
    behind = refine_pose([(R, -t)], K, mask, pts)
    assert not behind.ok and np.array_equal(behind.t, -t)


def test_surface_points_are_a_fixed_subset_and_bad_vertices_are_refused():
    v = _vertices(5)
    a, b = surface_points(v, 100), surface_points(v, 100)
    assert a.shape == (100, 3) and np.array_equal(a, b)
    assert {tuple(p) for p in a} <= {tuple(p) for p in v}
    assert surface_points(v[:10], 100).shape == (10, 3)
    for bad in (np.zeros((0, 3)), np.zeros((5, 2)), np.full((4, 3), np.nan)):
        with pytest.raises(ValueError, match=r"\(V, 3\)"):
            surface_points(bad)


# ----------------------------------------------------------------------------------------------- Predictor
@pytest.fixture(scope="module")
def predictor():
    from deep6dpose.inference.predictor import Predictor

    return Predictor.from_checkpoint(BUNDLED)


def _all_vertices(predictor) -> dict[int, np.ndarray]:
    return {o: _vertices(o) for o, _ in predictor.classes}


def test_predictor_refines_on_request_and_leaves_its_default_alone(predictor):
    plain = predictor(SAMPLE)
    refined = predictor(SAMPLE, refine="mask", object_points=_all_vertices(predictor))
    assert not predictor.refine and not predictor.object_points  # a per-call option changes nothing for others
    again = predictor(SAMPLE)
    assert len(plain) == len(refined) == len(again) > 0
    # separate calls agree up to float rounding only: the thread policy may run each with another thread count
    for p, r, a in zip(plain, refined, again):
        assert np.allclose(p.t, a.t, rtol=0, atol=0.01) and not p.refined and p.silhouette_cost is None
        assert r.silhouette_cost is not None and r.silhouette_cost >= 0
        if r.refined:
            assert r.silhouette_cost <= 0.5 and not np.allclose(r.t, p.t, rtol=0, atol=0.01)
        else:
            assert np.allclose(r.t, p.t, rtol=0, atol=0.01) and np.allclose(r.R, p.R, atol=1e-5)
        assert np.allclose(r.box, p.box, rtol=0, atol=0.01) and (r.mask != p.mask).mean() < 1e-3
    assert any(r.refined for r in refined)
    assert predictor.last_timing["refine"] >= 0


def test_objects_without_points_keep_their_pose(predictor):
    plain = predictor(SAMPLE)
    oid = plain[0].obj_id
    some = {o: v for o, v in _all_vertices(predictor).items() if o != oid}
    dets = predictor(SAMPLE, refine="mask", object_points=some)
    for p, d in zip(plain, dets):
        if d.obj_id == oid:
            assert not d.refined and d.silhouette_cost is None and np.allclose(d.t, p.t, rtol=0, atol=0.01)


def test_object_points_for_an_unknown_object_or_of_a_bad_shape_are_refused_by_obj_id(predictor):
    from deep6dpose.errors import InputError

    with pytest.raises(InputError, match="obj_id 99: the checkpoint has no such object"):
        predictor(SAMPLE, refine="mask", object_points={99: _vertices(1)})
    with pytest.raises(InputError, match=r"obj_id 1: .*\(V, 3\)"):
        predictor.set_object_points({1: np.zeros((4, 2))})


def _results(path: Path) -> list[tuple[tuple[int, int, int], np.ndarray]]:
    """A BOP results CSV as ((scene_id, im_id, obj_id), [score, R (9), t (3)]) rows, the time column dropped."""
    rows = []
    for line in path.read_text().splitlines()[1:]:
        scene_id, im_id, obj_id, score, R, t, _time = line.split(",")
        rows.append(((int(scene_id), int(im_id), int(obj_id)),
                     np.array([float(score), *map(float, R.split()), *map(float, t.split())])))
    return rows


def test_evaluate_cli_refines_with_the_datasets_models(tmp_path):
    from deep6dpose.cli import evaluate

    data = ROOT / "assets" / "samples"
    out_plain, out_ref = tmp_path / "plain", tmp_path / "refine"
    common = ["--checkpoint", str(BUNDLED), "--data", str(data), "--split", "test", "--models",
              str(data / "models"), "--max-images", "3", "--no-progress"]
    assert evaluate.main([*common, "--out", str(out_plain)]) == 0
    assert evaluate.main([*common, "--out", str(out_ref), "--refine", "--refine-method", "mask"]) == 0
    plain = _results(out_plain / "results.csv")
    ref = _results(out_ref / "results.csv")
    assert len(plain) == len(ref) > 0  # the same detections
    assert [p[0] for p in plain] == [r[0] for r in ref]
    assert any(not np.allclose(p[1], r[1], atol=1e-3) for p, r in zip(plain, ref))  # some poses moved
    # a threshold no fit can meet keeps every network pose: the same poses as without --refine (up to the
    # float rounding the adaptive thread count changes from run to run)
    out_none = tmp_path / "none"
    assert evaluate.main([*common, "--out", str(out_none), "--refine", "--refine-method", "mask",
                          "--refine-option", "accept_cost=0"]) == 0
    none = _results(out_none / "results.csv")
    assert [n[0] for n in none] == [p[0] for p in plain]
    for n, p in zip(none, plain):
        np.testing.assert_allclose(n[1], p[1], rtol=1e-4, atol=1e-3)  # score, R, t (mm)
    with pytest.raises(SystemExit):
        evaluate.main([*common, "--out", str(out_none), "--refine", "--refine-option", "no_such=1"])
