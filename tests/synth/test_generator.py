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
from deep6dpose.cli.synth import main
from deep6dpose.synth.generator import SceneGenerator, SynthOptions, generate_dataset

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


# --------------------------------------------------------------------------------------------------------------
# Photo backgrounds from folders, camera effects, per-image metadata
# --------------------------------------------------------------------------------------------------------------


def ramp(w: int, h: int) -> np.ndarray:
    """(h, w, 3) uint8: red grows with x, green with y (so that a crop or a flip shows in the pixels)."""
    xs, ys = np.meshgrid(np.linspace(0, 255, w), np.linspace(0, 255, h))
    return np.stack([xs, ys, np.full_like(xs, 128)], -1).round().astype(np.uint8)


@pytest.fixture()
def photo_dir(tmp_path) -> Path:
    d = tmp_path / "photos"
    (d / "a" / "b").mkdir(parents=True)
    (d / "c").mkdir()
    cv2.imwrite(str(d / "a" / "b" / "ramp.PNG"), ramp(400, 300)[:, :, ::-1])
    cv2.imwrite(str(d / "c" / "big.png"), ramp(1200, 900)[:, :, ::-1])  # decoded downscaled (x 1/4)
    (d / "a" / "broken.jpg").write_bytes(b"\xff\xd8 not a jpeg at all")
    (d / "notes.txt").write_text("not a photo")
    (d / "logo.svg").write_text("<svg/>")
    return d


BG_OPTS = SynthOptions(**{**OPTS.__dict__, "objects_per_image": (0, 0), "distractors": (0, 0), "blur": 0.0,
                          "noise": 0.0, "photo_background": 1.0})


def test_backgrounds_read_recursively_broken_files_skipped_by_name(models, photo_dir):
    with pytest.warns(UserWarning, match=r"skipped .*broken\.jpg"):
        gen = SceneGenerator(models, SynthOptions(**{**BG_OPTS.__dict__, "backgrounds": (str(photo_dir),)}), seed=0)
    assert [f.rel for f in gen._background_files] == ["a/b/ramp.PNG", "c/big.png"]
    gen.close()


def test_empty_or_unreadable_background_folders_are_refused_by_name(models, tmp_path, photo_dir):
    empty = tmp_path / "empty_photos"
    (empty / "sub").mkdir(parents=True)
    (empty / "sub" / "readme.txt").write_text("no photos here")
    with pytest.raises(InputError, match="empty_photos holds no photos"):
        SynthOptions(backgrounds=(str(empty),))
    with pytest.raises(InputError, match="nowhere is not a folder"):
        SynthOptions(backgrounds=(str(tmp_path / "nowhere"),))
    bad = tmp_path / "bad_photos"
    bad.mkdir()
    (bad / "x.jpg").write_bytes(b"garbage")
    # each unreadable file is named: the fixture's own broken.jpg and this folder's x.jpg
    with pytest.warns(UserWarning, match="broken.jpg"), pytest.warns(UserWarning, match="x.jpg"), \
            pytest.raises(InputError, match="bad_photos: no readable photos"):
        SceneGenerator(models, SynthOptions(backgrounds=(str(photo_dir), str(bad))), seed=0)
    with pytest.raises(InputError, match="SynthOptions.hsv is a probability"):
        SynthOptions(hsv=1.5)


def test_background_pixels_follow_the_recorded_crop_and_flip(models, photo_dir):
    """Re-create each background from what scene_synth records (file, crop, flips, colour shifts, camera LUT)."""
    opts = SynthOptions(**{**BG_OPTS.__dict__, "backgrounds": (str(photo_dir),)})
    with pytest.warns(UserWarning):
        gen = SceneGenerator(models, opts, seed=5)
    W, H = opts.width, opts.height
    seen_files, seen_flips = set(), set()
    for i in range(10):
        s = gen.generate(i)
        bg, cam = s.meta["background"], s.meta["camera"]
        assert bg["type"] == "photo" and bg["source"] == "folder" and bg["folder"] == 0
        assert cam["blur_sigma"] is None and cam["noise_sigma"] is None
        pw, ph = bg["size_wh"]
        assert (pw, ph) in ((400, 300), (1200, 900))
        x0, y0, x1, y1 = bg["crop_xyxy"]
        assert 0 <= x0 < x1 <= pw and 0 <= y0 < y1 <= ph
        assert (x1 - x0) / (y1 - y0) == pytest.approx(W / H, rel=1e-3)
        if bg["flip_h"]:
            x0, x1 = x1, x0
        if bg["flip_v"]:
            y0, y1 = y1, y0
        # texture sampling at the pixel centres, on the ramp (bilinear interpolation is exact on it)
        u = x0 + (np.arange(W) + 0.5) / W * (x1 - x0) - 0.5
        v = y0 + (np.arange(H) + 0.5) / H * (y1 - y0) - 0.5
        r = np.clip(u / (pw - 1), 0, 1)[None, :].repeat(H, 0)
        g = np.clip(v / (ph - 1), 0, 1)[:, None].repeat(W, 1)
        photo = np.stack([r, g, np.full_like(r, 128 / 255)], -1)
        shifted = np.clip(photo * bg["gain"] + bg["bias"], 0, 1)
        x = np.round(shifted * 255) / 255
        expect = np.clip(255 * x ** cam["gamma"] * np.array(cam["gain"]) + cam["bias"], 0, 255)
        ok = (expect > 4) & (expect < 251)
        ok[:2], ok[-2:], ok[:, :2], ok[:, -2:] = False, False, False, False
        err = np.abs(s.rgb.astype(np.float64) - np.floor(expect))[ok]
        assert ok.sum() > 0.3 * ok.size and np.percentile(err, 99) <= 3.0, (i, bg, np.percentile(err, 99))
        seen_files.add(bg["file"])
        seen_flips.add((bg["flip_h"], bg["flip_v"]))
    gen.close()
    assert seen_files == {"a/b/ramp.PNG", "c/big.png"} and len(seen_flips) >= 2


def test_every_new_option_is_recorded_and_a_seed_reproduces_a_scene_bit_for_bit(models, photo_dir, tmp_path):
    opts = SynthOptions(**{**OPTS.__dict__, "backgrounds": (str(photo_dir), str(photo_dir / "c")),
                           "photo_background": 0.9, "color_temperature": 0.7, "hsv": 0.7, "motion_blur": 0.6,
                           "jpeg_artefacts": 0.6, "blur": 0.5, "noise": 0.5, "cluster": 0.5})
    outs = []
    for name in ("a", "b"):
        with pytest.warns(UserWarning, match="broken.jpg"):
            generate_dataset(models, tmp_path / name, 7, seed=9, options=opts, workers=1, progress=False)
        outs.append(_files(tmp_path / name))
    assert outs[0].keys() == outs[1].keys() and all(outs[0][k] == outs[1][k] for k in outs[0])
    root = tmp_path / "a"
    cfg = bop.load_json(root / "synth_train_synth.json")["options"]
    for k in ("backgrounds", "photo_background", "color_temperature", "hsv", "motion_blur", "jpeg_artefacts",
              "blur", "noise", "cluster"):
        assert cfg[k] == (list(getattr(opts, k)) if k == "backgrounds" else getattr(opts, k)), k
    metas = {}
    for scene_dir in sorted((root / "train_synth").iterdir()):
        for im_id, m in bop.load_json(scene_dir / "scene_synth.json").items():
            metas[int(scene_dir.name) * opts.images_per_scene + int(im_id)] = m
    assert sorted(metas) == list(range(7))
    cams = [m["camera"] for m in metas.values()]
    for key in ("color_temperature_K", "hue_deg_saturation_gain", "motion_blur_px_deg", "jpeg_quality",
                "blur_sigma", "noise_sigma"):
        assert any(c[key] is not None for c in cams) and any(c[key] is None for c in cams), key
    photos = [m["background"] for m in metas.values() if m["background"]["type"] == "photo"]
    assert photos and all({"folder", "file", "crop_xyxy", "flip_h", "flip_v"} <= set(b) for b in photos)
    assert {(b["folder"], b["file"]) for b in photos} <= {(0, "a/b/ramp.PNG"), (0, "c/big.png"), (1, "big.png")}
    assert len(bop.BOPDataset(root, split="train_synth")) == 7  # the BOP side still loads
    # in memory, the same image as the CLI's, and the recorded choices with it
    with pytest.warns(UserWarning):
        gen = SceneGenerator(models, opts, seed=9)
    s = gen.generate(4)
    gen.close()
    assert s.meta == metas[4]
    scene, im = divmod(4, opts.images_per_scene)
    assert np.array_equal(s.instances[0].mask_visib,
                          bop.load_mask(bop.mask_path(root / "train_synth" / f"{scene:06d}", im, 0, visib=True)))


def test_default_options_leave_the_new_keys_out(models):
    j = SynthOptions().to_json()
    assert not {"backgrounds", "color_temperature", "hsv", "motion_blur", "jpeg_artefacts", "cluster"} & set(j)
    gen = SceneGenerator(models, OPTS, seed=2)
    cam = gen.generate(0).meta["camera"]
    gen.close()
    assert set(cam) == {"gamma", "gain", "bias", "blur_sigma", "noise_sigma"}


def test_cluster_stands_the_targets_on_one_tilted_plane_and_records_it(models):
    opts = SynthOptions(**{**OPTS.__dict__, "cluster": 1.0, "objects_per_image": (3, 4), "distractors": (0, 0)})
    gen = SceneGenerator(models, opts, seed=3)
    samples = [gen.generate(i) for i in range(6)]
    again = SceneGenerator(models, opts, seed=3)
    assert np.array_equal(again.generate(2).rgb, samples[2].rgb)  # a seed still reproduces the image
    again.close()
    radius = dict(gen._radius)
    gen.close()
    tables = [s for s in samples if s.meta["cluster"] is not None]
    assert len(tables) >= 4
    spreads = []
    for s in tables:
        c = s.meta["cluster"]
        centre, normal = np.array(c["centre_mm"]), np.array(c["normal"])
        assert abs(np.linalg.norm(normal) - 1) < 1e-4 and 20 <= c["tilt_deg"] <= 70
        # the plane faces the camera at its tilt: the normal makes 90 - tilt degrees with the line of sight
        towards = -centre / np.linalg.norm(centre)
        assert np.degrees(np.arccos(normal @ towards)) == pytest.approx(90 - c["tilt_deg"], abs=0.01)
        assert len(s.instances) >= 2
        for inst in s.instances:
            off = inst.t - centre
            assert off @ normal == pytest.approx(radius[inst.obj_id], abs=0.05)  # resting on the plane
            assert np.linalg.norm(off - (off @ normal) * normal) <= c["radius_mm"] + 0.05
        ts = [inst.t for inst in s.instances]
        spreads.append(max(np.linalg.norm(a - b) for a in ts for b in ts) - 2 * c["radius_mm"])
        for inst in s.instances:  # the visibility ground truth stays what the written masks recompute to
            assert inst.gt_info["px_count_visib"] == int(inst.mask_visib.sum())
    assert max(spreads) <= max(radius.values()) + 0.1  # across the disc, plus the lifts of unequal radii
    plain = SceneGenerator(models, OPTS, seed=3)
    assert "cluster" not in plain.generate(0).meta
    plain.close()


def reproducible_samples(models: Path, opts: SynthOptions, seed: int, n: int, k: int) -> list:
    """The first ``n`` images of a generator, after a second generator of the same seed redrew image ``k``."""
    gen = SceneGenerator(models, opts, seed=seed)
    samples = [gen.generate(i) for i in range(n)]
    gen.close()
    again = SceneGenerator(models, opts, seed=seed)
    assert np.array_equal(again.generate(k).rgb, samples[k].rgb)  # a seed still reproduces the image
    again.close()
    return samples


def test_lights_and_shadows_are_drawn_recorded_and_reproducible(models):
    lit = SynthOptions(**{**OPTS.__dict__, "lights": 3, "shadows": 1.0, "blur": 0.0, "noise": 0.0})
    samples = reproducible_samples(models, lit, seed=4, n=6, k=3)
    counts = [len(s.meta["lights"]) for s in samples]
    assert all(1 <= n <= 3 for n in counts) and max(counts) > 1
    for s in samples:
        assert s.meta["shadows"] is True
        key, *fills = s.meta["lights"]
        assert key["ambient"] >= 0.15 and all(f["ambient"] == 0.0 for f in fills)
        assert all(f["direction"][2] < 0 and abs(np.linalg.norm(f["direction"]) - 1) < 1e-4 for f in s.meta["lights"])
    # the same draws with (almost) no chance of shadows: the same scene, unshadowed, with the same ground truth
    unshadowed = SceneGenerator(models, SynthOptions(**{**lit.__dict__, "shadows": 1e-12}), seed=4)
    darker = 0
    for i, s in enumerate(samples):
        u = unshadowed.generate(i)
        assert u.meta["shadows"] is False and u.meta["lights"] == s.meta["lights"]
        assert [x.mask_visib.tobytes() for x in u.instances] == [x.mask_visib.tobytes() for x in s.instances]
        objects = np.any([x.mask_visib for x in s.instances], axis=0) if s.instances else np.zeros(s.rgb.shape[:2], bool)
        darker += int(s.rgb[objects].astype(int).sum() < u.rgb[objects].astype(int).sum())
    unshadowed.close()
    assert darker >= 4  # shadows only take light away (where objects shadow each other or themselves)
    plain = SceneGenerator(models, OPTS, seed=4)
    assert "lights" not in plain.generate(0).meta and "shadows" not in plain.generate(0).meta
    plain.close()
    with pytest.raises(InputError, match="lights must be an integer in"):
        SynthOptions(lights=0)


def test_soft_light_softens_darkens_and_is_recorded(models):
    base = {**OPTS.__dict__, "blur": 0.0, "noise": 0.0}
    soft = reproducible_samples(models, SynthOptions(**{**base, "soft_light": 1.0}), seed=5, n=4, k=2)
    # the same draws before the soft-light step, with (almost) no chance of it: the same scenes, key-lit
    hard_gen = SceneGenerator(models, SynthOptions(**{**base, "soft_light": 1e-12}), seed=5)
    darker = 0
    for i, s in enumerate(soft):
        e = s.meta["soft_light"]["exposure"]
        assert 0.6 <= e <= 1.0
        key = s.meta["lights"][0]
        assert 0.45 <= key["ambient"] <= 0.75 and 0.25 <= key["diffuse"] <= 0.55 and key["specular"] <= 0.15
        h = hard_gen.generate(i)
        assert h.meta["soft_light"] is None
        assert [x.mask_visib.tobytes() for x in h.instances] == [x.mask_visib.tobytes() for x in s.instances]
        objects = np.any([x.mask_visib for x in s.instances], axis=0) if s.instances else np.zeros(s.rgb.shape[:2], bool)
        darker += int(s.rgb[objects].astype(int).std() < h.rgb[objects].astype(int).std())
    hard_gen.close()
    assert darker >= 3  # the softer, darker light spreads the objects' brightness less
    plain = SceneGenerator(models, OPTS, seed=5)
    assert "soft_light" not in plain.generate(0).meta and "soft_light" not in OPTS.to_json()
    plain.close()
    with pytest.raises(InputError, match="soft_light is a probability"):
        SynthOptions(soft_light=1.5)


def test_confusers_wear_a_target_s_colours_and_are_recorded(models):
    from deep6dpose.synth.distractors import _confusers, _distractor_bank

    bank = _distractor_bank(4)
    model = bop.load_ply(models / "obj_000002.ply")  # its 8 vertices: one colour, (140, 200, 90)
    painted = _confusers(model, bank)
    assert [m.vertices.shape for m in painted] == [m.vertices.shape for m in bank]
    assert all(np.array_equal(m.faces, b.faces) for m, b in zip(painted, bank))
    assert all((m.colors == model.colors[0]).all() for m in painted)
    v, f = box(80.0, 40.0, 20.0)
    halves = bop.Mesh(vertices=v, faces=f, colors=np.where(v[:, :1] < 0, [255, 0, 0], [0, 0, 255]).astype(np.uint8))
    for m in _confusers(halves, bank):  # its nearest box corner lies on the same side: red left, blue right
        x = m.vertices[:, 0]
        assert (m.colors[x < -1e-6] == [255, 0, 0]).all() and (m.colors[x > 1e-6] == [0, 0, 255]).all()

    opts = SynthOptions(**{**OPTS.__dict__, "confusers": 1.0, "distractors": (2, 3)})
    samples = reproducible_samples(models, opts, seed=6, n=4, k=1)
    assert sum(len(s.meta["confusers"]) for s in samples) >= 4
    assert all(set(s.meta["confusers"]) <= set(EXTENTS) for s in samples)
    plain = SceneGenerator(models, OPTS, seed=6)
    assert "confusers" not in plain.generate(0).meta
    plain.close()


def test_blur_and_noise_options_take_effect(models):
    """SynthOptions.blur / noise are read: 0 never applies them, 1 always does (seen in the pixels)."""
    def sharpness(opts: SynthOptions) -> tuple[list[float], list[dict]]:
        gen = SceneGenerator(models, opts, seed=3)
        samples = [gen.generate(i) for i in range(4)]
        gen.close()
        return [float(cv2.Laplacian(s.rgb, cv2.CV_64F).var()) for s in samples], [s.meta["camera"] for s in samples]

    base = {**OPTS.__dict__, "blur": 0.0, "noise": 0.0}
    sharp, cam0 = sharpness(SynthOptions(**base))
    blurred, cam1 = sharpness(SynthOptions(**{**base, "blur": 1.0}))
    noisy, cam2 = sharpness(SynthOptions(**{**base, "noise": 1.0}))
    assert all(c["blur_sigma"] is None and c["noise_sigma"] is None for c in cam0)
    assert all(c["blur_sigma"] is not None for c in cam1) and all(c["noise_sigma"] is not None for c in cam2)
    assert all(b < s for b, s in zip(blurred, sharp)) and all(n > s for n, s in zip(noisy, sharp))


def test_white_balance_gains():
    from deep6dpose.synth.scene import _white_balance_gains

    assert np.allclose(_white_balance_gains(6500.0), 1.0)
    warm, cold = _white_balance_gains(3000.0), _white_balance_gains(10000.0)
    assert warm[0] > warm[1] > warm[2] and cold[2] > cold[1] > cold[0]
    assert warm.mean() == pytest.approx(1.0) and cold.mean() == pytest.approx(1.0)


def test_occluders_keep_the_visibility_ground_truth_exact(models, photo_dir, tmp_path):
    opts = SynthOptions(**{**OPTS.__dict__, "occluders": 1.0, "backgrounds": (str(photo_dir),)})
    with pytest.warns(UserWarning):
        gen = SceneGenerator(models, opts, seed=4)
    seen = []
    occlude = gen._occlude

    def spy(rgb, instance, n, rng):
        before = rgb.copy()
        occ, rec = occlude(rgb, instance, n, rng)
        seen.append((instance.copy(), occ, rec, before, rgb.copy()))
        return occ, rec

    gen._occlude = spy
    n_hit = 0
    for i in range(6):
        s = gen.generate(i)
        instance, occ, rec, before, after = seen[-1]
        assert s.meta["occluders"] == rec and occ.any()
        assert (before[occ] != after[occ]).any(axis=-1).mean() > 0.5  # the patch pixels were painted
        assert not (before[~occ] != after[~occ]).any()  # and nothing else
        for gt_id, inst in enumerate(s.instances):
            # exactly the rendered visible part minus the patches
            assert np.array_equal(inst.mask_visib, (instance == gt_id) & inst.mask & ~occ)
            n_hit += bool(((instance == gt_id) & occ).any())
    gen.close()
    assert n_hit >= 6

    # written dataset: mask_visib, px counts, visib_fract and bbox_visib recompute from the written masks
    with pytest.warns(UserWarning):
        generate_dataset(models, tmp_path / "occ", 6, seed=4, options=opts, workers=1, progress=False)
    n_occluded = 0
    for scene_dir in sorted((tmp_path / "occ" / "train_synth").iterdir()):
        infos = bop.load_scene_gt_info(scene_dir / "scene_gt_info.json")
        synth = bop.load_json(scene_dir / "scene_synth.json")
        for im_id, entries in infos.items():
            targets = {r["target"] for r in synth[str(im_id)]["occluders"]}
            for gt_id, info in enumerate(entries):
                full = bop.load_mask(bop.mask_path(scene_dir, im_id, gt_id, visib=False))
                visib = bop.load_mask(bop.mask_path(scene_dir, im_id, gt_id, visib=True))
                assert info["px_count_valid"] == int(full.sum()) and info["px_count_visib"] == int(visib.sum())
                assert info["visib_fract"] == pytest.approx(visib.sum() / info["px_count_all"], abs=1e-12)
                assert list(bop.mask_to_bbox_xywh(visib)) == list(info["bbox_visib"])
                assert not (visib & ~full).any()
                n_occluded += gt_id in targets and info["visib_fract"] < 0.95
    assert n_occluded >= 3


REPO = Path(__file__).resolve().parents[2]
LMO_MODELS = REPO.parent / "shared" / "data" / "lmo" / "models"


@pytest.mark.parametrize("models_dir", [REPO / "assets" / "objects", LMO_MODELS], ids=["bundled", "lmo"])
def test_written_masks_match_the_full_model_silhouette(models_dir):
    """The masks the generator writes are the silhouettes of the undecimated model at the GT pose (IoU >= 0.97 for
    every silhouette over 1000 px, for every object), not of a visibly different decimated mesh."""
    if not models_dir.is_dir():
        pytest.skip(f"{models_dir} not present")
    opts = SynthOptions(objects_per_image=(4, 6), distractors=(0, 1))
    gen = SceneGenerator(models_dir, opts, seed=0)
    gen.generate(0)
    ref = gen._renderer  # one OpenGL context per thread: the full meshes join the generator's own renderer
    for obj_id, path in gen.model_paths.items():
        ref.add_mesh(("full", obj_id), bop.load_ply(path))
    worst: dict[int, float] = {}
    for i in range(40):
        s = gen.generate(i)
        if not s.instances:
            continue
        full = ref.render_masks_full([(("full", x.obj_id), x.R, x.t) for x in s.instances], s.K)
        for x, m in zip(s.instances, full):
            if m.sum() > 1000:
                iou = (m & x.mask).sum() / (m | x.mask).sum()
                worst[x.obj_id] = min(worst.get(x.obj_id, 1.0), float(iou))
        if set(worst) == set(gen.obj_ids) and i >= 10:
            break
    faces = dict(gen.render_faces)
    gen.close()
    assert set(worst) == set(gen.obj_ids), (sorted(worst), gen.obj_ids)
    assert min(worst.values()) >= 0.97, (worst, faces)
