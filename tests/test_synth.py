"""Tests of the synthetic scene generator: determinism, resume, and ground truth consistent with the geometry."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from deep6dpose.data import bop
from deep6dpose.errors import InputError
from deep6dpose.geometry import project_points
from deep6dpose.geometry import ray_rotation
from deep6dpose.synth import SceneGenerator, SynthOptions, generate_dataset, main

EXTENTS = {1: (60.0, 40.0, 30.0), 2: (30.0, 30.0, 70.0), 3: (50.0, 50.0, 50.0)}
OPTS = SynthOptions(width=160, height=120, K=(150.0, 148.0, 81.2, 58.9), objects_per_image=(3, 5),
                    max_instances_per_object=2, distance=(250.0, 600.0), distractors=(1, 2), images_per_scene=3)


def box(ex: float, ey: float, ez: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x, y, z] for x in (-ex / 2, ex / 2) for y in (-ey / 2, ey / 2) for z in (-ez / 2, ez / 2)])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("models")
    infos = {}
    for obj_id, ext in EXTENTS.items():
        v, f = box(*ext)
        bop.save_ply(d / f"obj_{obj_id:06d}.ply", v, f, colors=np.tile([[70 * obj_id, 200, 90]], (8, 1)).astype(np.uint8))
        infos[obj_id] = bop.model_info_from_vertices(v)
    bop.save_models_info(d / "models_info.json", infos)
    return d


@pytest.fixture(scope="module")
def gen(models):
    g = SceneGenerator(models, OPTS, seed=7)
    yield g
    g.close()


def hull_fill(uv: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: pixels whose centre (integer coordinates, OpenCV) lies inside the convex hull of uv."""
    from scipy.spatial import ConvexHull

    eq = ConvexHull(uv).equations  # n . p + c <= 0 inside
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]]
    p = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    return (p @ eq[:, :2].T + eq[:, 2] <= 0).all(axis=1).reshape(shape)


def test_same_seed_same_sample(models, gen):
    other = SceneGenerator(models, OPTS, seed=7)
    for i in (0, 5):
        a, b = gen.generate(i), other.generate(i)
        assert np.array_equal(a.rgb, b.rgb)
        assert [x.obj_id for x in a.instances] == [x.obj_id for x in b.instances]
        for x, y in zip(a.instances, b.instances):
            assert np.array_equal(x.R, y.R) and np.array_equal(x.t, y.t) and np.array_equal(x.mask, y.mask)
            assert x.gt_info == y.gt_info
    other.close()
    assert not np.array_equal(gen.generate(1).rgb, gen.generate(2).rgb)
    assert not np.array_equal(SceneGenerator(models, OPTS, seed=8).generate(1).rgb, gen.generate(1).rgb)


def test_ground_truth_matches_projection(gen):
    """Full masks against the projected box (convex: the hull fill is the exact silhouette), BOP info fields."""
    K = OPTS.K_matrix
    H, W = OPTS.height, OPTS.width
    n_checked = n_trunc = n_occluded = 0
    per_obj_counts = []
    for i in range(12):
        s = gen.generate(i)
        assert s.rgb.shape == (H, W, 3) and s.rgb.dtype == np.uint8
        assert OPTS.objects_per_image[0] <= len(s.instances) <= OPTS.objects_per_image[1]
        ids = [x.obj_id for x in s.instances]
        per_obj_counts.append(max(ids.count(o) for o in set(ids)))
        assert max(ids.count(o) for o in set(ids)) <= OPTS.max_instances_per_object
        for inst in s.instances:
            v, _ = box(*EXTENTS[inst.obj_id])
            uv = project_points(v, inst.R, inst.t, K)
            info = inst.gt_info
            assert OPTS.distance[0] <= inst.t[2] <= OPTS.distance[1]
            assert np.allclose(inst.R @ inst.R.T, np.eye(3), atol=1e-9)
            assert not (inst.mask_visib & ~inst.mask).any()  # visible part within the full silhouette
            assert info["px_count_visib"] == inst.mask_visib.sum() and info["px_count_valid"] == inst.mask.sum()
            assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / info["px_count_all"])
            assert list(bop.mask_to_bbox_xywh(inst.mask_visib)) == info["bbox_visib"]
            # bbox_obj is the whole projected silhouette, also beyond the frame.
            x, y, w, h = info["bbox_obj"]
            assert abs(x - uv[:, 0].min()) <= 1.5 and abs(x + w - 1 - uv[:, 0].max()) <= 1.5
            assert abs(y - uv[:, 1].min()) <= 1.5 and abs(y + h - 1 - uv[:, 1].max()) <= 1.5
            hull = hull_fill(uv, (H, W))
            if inst.mask.sum() > 30:
                iou = (hull & inst.mask).sum() / (hull | inst.mask).sum()
                assert iou > 0.95, iou
                # Mask pixels inside the hull, dilated by one pixel for rounding on the boundary.
                assert not (inst.mask & ~cv2.dilate(hull.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)).any()
                n_checked += 1
            inside = (uv[:, 0].min() >= 0) & (uv[:, 0].max() <= W - 1) & (uv[:, 1].min() >= 0) & (uv[:, 1].max() <= H - 1)
            if inside:
                assert info["px_count_all"] == info["px_count_valid"]
                assert list(bop.mask_to_bbox_xywh(inst.mask)) == info["bbox_obj"]
            else:
                n_trunc += info["px_count_all"] > info["px_count_valid"]
            n_occluded += info["visib_fract"] < 0.99 and inside
    assert n_checked >= 20 and n_trunc >= 1 and n_occluded >= 1  # the scenes do contain truncation and occlusion
    assert max(per_obj_counts) == 2  # multi-instance happens


def test_elevation_convention(models):
    """elevation 90: the camera looks down the model's -z axis (allocentrically), so model +z faces the camera."""
    g = SceneGenerator(models, SynthOptions(**{**OPTS.__dict__, "elevation": (90.0, 90.0)}), seed=1)
    for inst in g.generate(0).instances:
        z_allo = ray_rotation(inst.t).T @ inst.R @ np.array([0.0, 0.0, 1.0])
        assert np.allclose(z_allo, [0.0, 0.0, -1.0], atol=1e-6)
    g.close()


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_cli_workers_resume_and_layout(models, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    generate_dataset(models, a, 4, seed=11, options=OPTS, split="train_synth", workers=1, progress=False)
    first = _files(a)
    mtimes = {p: p.stat().st_mtime_ns for p in (a / "train_synth").rglob("*.jpg")}
    n = generate_dataset(models, a, 8, seed=11, options=OPTS, split="train_synth", workers=1, progress=False)
    assert n == 4
    # Resumed: the first four images are untouched (not even rewritten).
    assert all(p.stat().st_mtime_ns == m for p, m in mtimes.items())
    for name, data in first.items():
        if name.endswith((".jpg", ".png")):
            assert _files(a)[name] == data
    ds = bop.BOPDataset(a, split="train_synth")
    assert len(ds) == 8 and ds.scene_ids == [0, 1, 2]  # images_per_scene = 3
    assert (a / "camera.json").is_file() and (a / "models" / "models_info.json").is_file()
    assert len(list((a / "models").glob("obj_*.ply"))) == 3
    gt = ds.gt(4)
    assert gt and gt[0].mask_visib is not None and ds.mask(4, 0) is not None
    # Two workers write byte-identical files (same seed -> same images, wherever they are rendered).
    generate_dataset(models, b, 8, seed=11, options=OPTS, split="train_synth", workers=2, progress=False)
    fa, fb = _files(a), _files(b)
    assert fa.keys() == fb.keys() and all(fa[k] == fb[k] for k in fa)
    # Nothing to do on a third run; other settings on the same folder are refused.
    assert generate_dataset(models, a, 8, seed=11, options=OPTS, workers=1, progress=False) == 0
    with pytest.raises(InputError, match="other settings"):
        generate_dataset(models, a, 8, seed=12, options=OPTS, workers=1, progress=False)


def test_cli_entry_point(models, tmp_path, capsys):
    rc = main(["--models", str(models), "--out", str(tmp_path / "o"), "--num-images", "2", "--seed", "3",
               "--width", "96", "--height", "72", "--K", "90,90,47.5,35.5", "--objects-per-image", "1", "2",
               "--workers", "1", "--split", "test", "--no-progress", "--elevation", "-90", "90"])
    assert rc == 0
    ds = bop.BOPDataset(tmp_path / "o", split="test")
    assert len(ds) == 2 and ds.rgb(0).shape == (72, 96, 3)
    assert np.allclose(ds.K(0), [[90, 0, 47.5], [0, 90, 35.5], [0, 0, 1]])
    assert main(["--models", str(tmp_path), "--out", str(tmp_path / "x"), "--num-images", "1"]) == 2
    assert "no BOP models" in capsys.readouterr().err


def test_model_distractors_are_drawn_at_their_size_and_never_annotated(models, tmp_path):
    """--distractor-models: real meshes (here one 90 mm cube) are drawn, unscaled, but never annotated."""
    d = tmp_path / "distractor_models"
    d.mkdir()
    v, f = box(90.0, 90.0, 90.0)
    bop.save_ply(d / "obj_000042.ply", v, f, colors=np.tile([[250, 20, 20]], (8, 1)).astype(np.uint8))
    opts = SynthOptions(**{**OPTS.__dict__, "distractors": (2, 2), "distractor_models": str(d)})
    gen = SceneGenerator(models, opts, seed=1)
    drawn = []
    gen.generate(0)  # creates the renderer; then record what each render call draws
    render = gen._renderer.render
    gen._renderer.render = lambda objects, *a, **k: (drawn.append(list(objects)), render(objects, *a, **k))[1]
    samples = [gen.generate(i) for i in range(8)]
    gen.close()
    cubes = [o for objs in drawn for o in objs if o[0] == ("distractor_model", 0)]
    assert len(cubes) >= 2  # about half of the 16 distractors
    for _, R, t, _tint in cubes:  # a pure rotation: the cube keeps its 90 mm
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    assert gen._radius[("distractor_model", 0)] == pytest.approx(np.sqrt(3) * 45.0, rel=1e-4)
    for objs, s in zip(drawn, samples):  # targets are annotated, distractors are not
        assert len(s.instances) == sum(isinstance(o[0], int) for o in objs)
    # the option is recorded for resume, and absent from the JSON of datasets made without it
    assert opts.to_json()["distractor_models"] == str(d) and "distractor_models" not in OPTS.to_json()
    with pytest.raises(InputError, match="distractor_models .*obj_XXXXXX.ply"):
        SynthOptions(distractor_models=str(tmp_path / "nothing"))
