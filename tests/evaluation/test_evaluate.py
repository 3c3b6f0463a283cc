"""deep6dpose.evaluation.evaluate: an oracle predictor built from GT scores 100 % everywhere, a perturbed one gives the
known ADD / te, and the CLI writes its three files or fails with one clear line.

The tiny BOP dataset is written in tmp with deep6dpose.data.bop's writers; the LM-O smoke test reads
../shared and is skipped when it is absent.
"""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deep6dpose.cli import evaluate as EC
from deep6dpose.evaluation import evaluate as E
from deep6dpose.data import bop
from deep6dpose.geometry import so3_exp
from deep6dpose.data.bop_results import load_bop_results
from deep6dpose.data.bop_targets import keep_targets, load_test_targets
from deep6dpose.errors import BOPFormatError, InputError
from deep6dpose.metrics import box_iou
from deep6dpose.structures import Detection
from bop_writer import SceneWriter

SHARED = Path(__file__).resolve().parents[3] / "shared"
LMO = SHARED / "data" / "lmo"
H, W = 96, 128
K = np.array([[200.0, 0.0, 64.0], [0.0, 200.0, 48.0], [0.0, 0.0, 1.0]])


def _box_mesh(sx: float, sy: float, sz: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x, y, z] for z in (-sz / 2, sz / 2) for y in (-sy / 2, sy / 2) for x in (-sx / 2, sx / 2)])
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return v, f


def _cylinder_mesh(r: float, h: float, n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    v = np.array([[r * math.cos(t), r * math.sin(t), z] for z in (-h / 2, h / 2) for t in a])
    f = [[i, (i + 1) % n, n + i] for i in range(n)] + [[(i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
    return v, np.array(f)


def _rect(x1: int, y1: int, x2: int, y2: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y1:y2, x1:x2] = True
    return m


@pytest.fixture(scope="module")
def tiny_bop(tmp_path_factory) -> Path:
    """3 images: two instances of obj 1 + obj 2; obj 2 alone; obj 1 + a 5 %-visible obj 1 (ignored)."""
    root = tmp_path_factory.mktemp("tiny_bop")
    infos = {}
    for obj_id, (v, f) in {1: _box_mesh(40, 30, 20), 2: _cylinder_mesh(12, 30)}.items():
        bop.save_ply(root / "models" / f"obj_{obj_id:06d}.ply", v, f)
        infos[obj_id] = bop.model_info_from_vertices(v)
    infos[2]["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    bop.save_models_info(root / "models" / "models_info.json", infos)
    bop.save_camera(root / "camera.json", K, W, H)
    rng = np.random.default_rng(0)
    R = lambda: so3_exp(rng.normal(size=3))
    images = [
        [(1, [-60, -20, 600], _rect(10, 20, 40, 50)), (1, [60, -20, 600], _rect(80, 20, 110, 50)),
         (2, [0, 60, 700], _rect(50, 60, 70, 90))],
        [(2, [0, 0, 500], _rect(55, 35, 75, 65))],
        [(1, [0, 0, 600], _rect(40, 30, 80, 60)), (1, [100, 50, 900], _rect(100, 70, 102, 72))],
    ]
    with SceneWriter(root / "test", scene_id=3) as w:
        for im_id, insts in enumerate(images):
            full = [m for _, _, m in insts]
            full[-1] = _rect(90, 60, 118, 90) if im_id == 2 else full[-1]  # the last of image 2 is mostly hidden
            w.add_image(
                im_id, rng.integers(0, 255, (H, W, 3), dtype=np.uint8), K,
                [{"obj_id": o, "cam_R_m2c": R(), "cam_t_m2c": np.array(t, float)} for o, t, _ in insts],
                masks=full, masks_visib=[m for _, _, m in insts],
            )
    return root


class Oracle:
    """A predictor that returns the ground truth of the image it is given (found by the image's hash)."""

    classes = [(1, "brick"), (2, "can")]

    def __init__(self, dataset, n: int | None = None, t_offset=(0.0, 0.0, 0.0), drop: set | None = None):
        self.dataset, self.t_offset, self.drop = dataset, np.asarray(t_offset, float), drop or set()
        self.index = {hashlib.sha1(dataset.rgb(i).tobytes()).hexdigest(): i for i in range(n or len(dataset.images))}
        self.calls: list[dict] = []

    def __call__(self, image, K=None, score_threshold=None) -> list[Detection]:
        i = self.index[hashlib.sha1(image.tobytes()).hexdigest()]
        self.calls.append({"K": K, "score_threshold": score_threshold})
        return [
            Detection(g.obj_id, "x", 1.0 - 0.01 * g.gt_id, g.box.copy(), g.mask_visib, g.R.copy(), g.t + self.t_offset)
            for g in self.dataset.gt(i) if g.box[2] > g.box[0] and (i, g.gt_id) not in self.drop
        ]


def test_oracle_scores_100_percent_everywhere(tiny_bop):
    ds = bop.BOPDataset(tiny_bop, split="test")
    oracle = Oracle(ds)
    report = E.evaluate_dataset(oracle, ds, score_threshold=0.7, progress=False)
    assert [c["score_threshold"] for c in oracle.calls] == [0.7] * 3
    np.testing.assert_allclose(oracle.calls[0]["K"], K)
    objs = report.object_rows()
    assert [(o["obj_id"], o["name"], o["n_gt"]) for o in objs] == [(1, "brick", 3), (2, "can", 2)]
    for row in objs + [report.average_row()]:
        for key in ("det_f1_50", "det_f1_90", "seg_f1_50", "seg_f1_90"):
            assert row[key] == pytest.approx(1.0), (row["name"], key)
        for key in ("pose2d", "cm5deg5", "add_s", "proj5px"):
            assert row[key] == pytest.approx(100.0), (row["name"], key)
        assert row["median_te_mm"] == pytest.approx(0.0, abs=1e-9)
    assert objs[1]["metric"] == "ADD-S" and objs[0]["metric"] == "ADD"
    d = json.loads(report.to_json())
    assert d["num_ignored_gt"] == 1  # the 5 %-visible instance, below min_visib_fract = 0.1
    assert d["segmentation_available"] is True


@pytest.mark.parametrize("offset, expect_pass", [((0.0, 30.0, 40.0), False), ((0.0, 0.3, 0.4), True)])
def test_perturbed_predictor_gives_known_add_and_te(tiny_bop, offset, expect_pass):
    ds = bop.BOPDataset(tiny_bop, split="test")
    report = E.evaluate_dataset(Oracle(ds, t_offset=offset), ds, progress=False)
    norm = float(np.linalg.norm(offset))
    rows = [r for res in report.results for r in res.rows]
    assert len(rows) == 5 and all(r.matched for r in rows)
    for r in rows:
        assert r.te == pytest.approx(norm) and r.add == pytest.approx(norm) and r.re == pytest.approx(0.0, abs=1e-6)
        assert r.add_pass == expect_pass and r.cm5deg5_pass == expect_pass  # 50 mm is not < 50 mm
        assert r.te_z == pytest.approx(offset[2]) and r.te_xy == pytest.approx(np.hypot(offset[0], offset[1]))
    avg = report.average_row()
    assert avg["median_te_mm"] == pytest.approx(norm)
    assert avg["median_te_z_mm"] == pytest.approx(offset[2])
    assert avg["add_s"] == (100.0 if expect_pass else 0.0) and avg["cm5deg5"] == (100.0 if expect_pass else 0.0)
    assert avg["det_f1_90"] == pytest.approx(1.0)  # the boxes are the GT boxes


def test_missed_instance_counts_as_pose_failure(tiny_bop):
    ds = bop.BOPDataset(tiny_bop, split="test")
    report = E.evaluate_dataset(Oracle(ds, drop={(0, 1)}), ds, progress=False)
    brick = report.object_rows()[0]
    assert brick["n_gt"] == 3 and brick["n_matched"] == 2
    assert brick["add_s"] == pytest.approx(200 / 3) and brick["pose2d"] == pytest.approx(200 / 3)
    assert brick["det_f1_50"] == pytest.approx(2 * 1.0 * (2 / 3) / (1.0 + 2 / 3))  # P = 1, R = 2/3


def test_max_images_and_best_per_object(tiny_bop):
    ds = bop.BOPDataset(tiny_bop, split="test")
    report = E.evaluate_dataset(Oracle(ds), ds, max_images=1, best_per_object=True, progress=False)
    assert len(report.results) == 1
    # Image 0 has two bricks; keeping one detection per object misses the other.
    assert report.object_rows()[0]["n_matched"] == 1 and report.object_rows()[0]["n_gt"] == 2


def _write_targets(path: Path, entries: list[tuple[int, int, int, int]]) -> Path:
    path.write_text(json.dumps([{"scene_id": s, "im_id": i, "obj_id": o, "inst_count": c} for s, i, o, c in entries]))
    return path


def test_targets_evaluate_only_their_images_and_keep_the_counted_best(tiny_bop, tmp_path):
    ds = bop.BOPDataset(tiny_bop, split="test")
    # image 0: one of its two bricks and no can are asked for; image 1 is not listed; image 2: its brick
    targets = load_test_targets(_write_targets(tmp_path / "t.json", [(3, 0, 1, 1), (3, 2, 1, 1), (3, 9, 2, 1)]))
    assert targets == {(3, 0): {1: 1}, (3, 2): {1: 1}, (3, 9): {2: 1}}
    report = E.evaluate_dataset(Oracle(ds), ds, targets=targets, progress=False)
    assert [(r.scene_id, r.im_id) for r in report.results] == [(3, 0), (3, 2)]
    rows = {r["obj_id"]: r for r in report.object_rows()}
    # 3 bricks (the 5 %-visible one ignored); the can of image 0 is not a target, so neither its GT nor the
    # oracle's detection of it counts; of the oracle's two bricks in image 0 the best (score 1.0, gt_id 0) is kept
    assert (rows[1]["n_gt"], rows[1]["n_matched"], rows[1]["n_fp"]) == (3, 2, 0)
    assert rows.get(2, {"n_gt": 0})["n_gt"] == 0 and report.results[0].num_ignored == 1
    kept = [r for r in report.results[0].rows if r.matched]
    assert [r.gt_id for r in kept] == [0]
    assert E.evaluate_dataset(Oracle(ds), ds, targets=targets, max_images=1, progress=False).results[0].im_id == 0
    with pytest.raises(InputError, match="no image of the dataset is listed in the targets"):
        E.evaluate_dataset(Oracle(ds), ds, targets={(1, 0): {1: 1}}, progress=False)


def test_keep_targets_takes_the_highest_scores_in_the_given_order():
    box = np.array([0.0, 0.0, 1.0, 1.0])
    dets = [Detection(o, "x", s, box, None, np.eye(3), np.zeros(3)) for o, s in [(1, 0.2), (2, 0.9), (1, 0.8), (1, 0.5)]]
    assert [(d.obj_id, d.score) for d in keep_targets(dets, {1: 2})] == [(1, 0.8), (1, 0.5)]
    assert [(d.obj_id, d.score) for d in keep_targets(dets, {1: 1, 2: 3, 5: 1})] == [(2, 0.9), (1, 0.8)]
    assert keep_targets(dets, {}) == []


@pytest.mark.parametrize("content, message", [
    ('{"im_id": 1}', "expected a JSON list of targets, got dict"),
    ('[{"scene_id": 1, "im_id": 2, "obj_id": 3}]', "entry 0: missing key 'inst_count'"),
    ('[{"scene_id": 1, "im_id": 2, "obj_id": 3, "inst_count": 1}, {"scene_id": 1, "im_id": "2", "obj_id": 3, '
     '"inst_count": 1}]', "entry 1: im_id must be an integer, got '2'"),
    ('[{"scene_id": 1, "im_id": 2, "obj_id": 3, "inst_count": 0}]', "entry 0: inst_count must be at least 1, got 0"),
    ('[{"scene_id": 1, "im_id": 2, "obj_id": 3, "inst_count": 1}, {"scene_id": 1, "im_id": 2, "obj_id": 3, '
     '"inst_count": 2}]', "entry 1: scene_id 1, im_id 2, obj_id 3 is listed twice"),
    ("[1]", "entry 0: expected an object, got int"),
])
def test_bad_targets_files_are_refused_naming_the_entry_and_field(tmp_path, content, message):
    path = tmp_path / "targets.json"
    path.write_text(content)
    with pytest.raises(BOPFormatError) as e:
        load_test_targets(path)
    assert str(path) in str(e.value) and message in str(e.value)
    with pytest.raises(BOPFormatError, match="file not found"):
        load_test_targets(tmp_path / "none.json")


@pytest.fixture
def oracle_cli(tiny_bop, tmp_path, monkeypatch):
    """``deep6dpose.cli.evaluate.main`` with the predictor loader replaced by the oracle: (dataset, checkpoint placeholder, list
    of the ``class_agnostic_nms`` values the loader was called with)."""
    ds = bop.BOPDataset(tiny_bop, split="test")
    ckpt = tmp_path / "model.safetensors"
    ckpt.write_bytes(b"not read: the predictor loader is replaced")
    seen: list = []
    monkeypatch.setattr(EC, "_load_predictor", lambda path, device, nms=None, pose_source=None, overrides=(): seen.append(nms) or Oracle(ds))
    return ds, ckpt, seen


def test_cli_writes_report_json_and_bop_csv(tiny_bop, tmp_path, oracle_cli, capsys):
    ds, ckpt, _ = oracle_cli
    out = tmp_path / "eval"
    rc = EC.main(["--checkpoint", str(ckpt), "--data", str(tiny_bop), "--split", "test", "--out", str(out), "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    md = (out / "report.md").read_text()
    assert printed == md
    assert "| brick (1) |" in md and "| can (2) * |" in md and "| **average** |" in md
    d = json.loads((out / "report.json").read_text())
    assert d["average"]["add_s"] == 100.0 and d["num_images"] == 3
    rows = load_bop_results(out / "results.csv")
    assert len(rows) == 6  # the oracle returns every visible instance (the ignored one too)
    assert {(r["scene_id"], r["im_id"]) for r in rows} == {(3, 0), (3, 1), (3, 2)}
    assert all(r["time"] >= 0 for r in rows)
    gt0 = ds.gt(0)[0]
    np.testing.assert_allclose(rows[0]["R"], gt0.R)
    np.testing.assert_allclose(rows[0]["t"], gt0.t)


@pytest.mark.parametrize("flag, expect", [(None, None), ("off", False), ("OFF", False), ("0.6", 0.6), ("1", 1.0)])
def test_cli_class_agnostic_nms_reaches_the_predictor(tiny_bop, tmp_path, oracle_cli, flag, expect):
    _, ckpt, seen = oracle_cli
    extra = [] if flag is None else ["--class-agnostic-nms", flag]
    argv = ["--checkpoint", str(ckpt), "--data", str(tiny_bop), "--split", "test", "--out", str(tmp_path / "e"),
            "--max-images", "1", "--no-progress", *extra]
    assert EC.main(argv) == 0
    assert seen == [expect] and type(seen[0]) is type(expect)


@pytest.mark.parametrize("bad", ["0", "-0.2", "1.5", "abc", ""])
def test_cli_class_agnostic_nms_refuses_values_outside_0_1(bad, capsys):
    with pytest.raises(SystemExit) as e:
        EC.build_parser().parse_args(["--checkpoint", "c", "--data", "d", "--class-agnostic-nms", bad])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--class-agnostic-nms" in err and "expected 'off' or an IoU in (0, 1]" in err


def test_cli_score_sweep_adds_the_table_from_the_run_threshold_up(tiny_bop, tmp_path, oracle_cli, capsys):
    _, ckpt, _ = oracle_cli
    out = tmp_path / "eval"
    argv = ["--checkpoint", str(ckpt), "--data", str(tiny_bop), "--split", "test", "--out", str(out), "--no-progress",
            "--score-threshold", "0.6", "--score-sweep"]
    assert EC.main(argv) == 0
    md = capsys.readouterr().out
    assert "By score threshold" in md and "| 0.60 |" in md and "| 0.50 |" not in md
    sweep = json.loads((out / "report.json").read_text())["score_sweep"]
    assert [r["score_threshold"] for r in sweep] == list(E.sweep_thresholds(0.6))
    # the oracle's detections are the GT, scored 1.0 - 0.01 * gt_id >= 0.97: every threshold keeps them all
    assert all(r["det_f1"] == pytest.approx(1.0) and r["fp"] == 0 and r["tp"] == r["n_gt"] for r in sweep)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deep6dpose.cli.evaluate", *args], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parents[2], timeout=120)


def test_cli_targets_evaluate_the_listed_images_and_refuse_a_second_protocol(tiny_bop, tmp_path, oracle_cli, capsys):
    _, ckpt, _ = oracle_cli
    targets = _write_targets(tmp_path / "t.json", [(3, 1, 2, 1)])
    base = ["--checkpoint", str(ckpt), "--data", str(tiny_bop), "--split", "test", "--no-progress", "--targets", str(targets)]
    assert EC.main([*base, "--out", str(tmp_path / "eval")]) == 0
    d = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert d["num_images"] == 1 and {(r["scene_id"], r["im_id"]) for r in d["gt_rows"]} == {(3, 1)}
    capsys.readouterr()
    assert EC.main([*base, "--best-per-object"]) == 2
    assert "--targets and --best-per-object are two protocols" in capsys.readouterr().err
    elsewhere = _write_targets(tmp_path / "other.json", [(7, 1, 2, 1)])
    assert EC.main([*base[:-1], str(elsewhere)]) == 2
    assert f"--targets {elsewhere}: lists none of the 3 images of --data {tiny_bop}" in capsys.readouterr().err


def test_cli_errors_exit_nonzero_with_one_line(tmp_path):
    r = _cli("--checkpoint", str(tmp_path / "missing.safetensors"), "--data", str(tmp_path))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "missing.safetensors" in r.stderr and "not found" in r.stderr
    ckpt = tmp_path / "c.safetensors"
    ckpt.write_bytes(b"x")
    (tmp_path / "notbop").mkdir()
    r = _cli("--checkpoint", str(ckpt), "--data", str(tmp_path / "notbop"))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "notbop" in r.stderr and r.stderr.startswith("error:")


@pytest.mark.skipif(not LMO.is_dir(), reason="needs ../shared/data/lmo")
def test_oracle_on_real_lmo_images():
    ds = bop.BOPDataset(LMO, split="test")
    n = 3
    report = E.evaluate_dataset(Oracle(ds, n=n), ds, max_images=n, progress=False)
    avg = report.average_row()
    assert avg["n_gt"] > 0
    assert avg["add_s"] == 100.0 and avg["pose2d"] == 100.0 and avg["cm5deg5"] == 100.0 and avg["proj5px"] == 100.0
    assert avg["det_f1_90"] == pytest.approx(1.0)
    assert avg["seg_f1_50"] is None  # LM-O has no GT masks
    md = report.to_markdown()
    assert "eggbox (10) *" in md or "glue (11) *" in md  # LM-O's symmetric objects are evaluated with ADD-S
    assert "n/a" in md
    assert "| ape (1) |" in md  # the dataset names its objects; the predictor's "brick" only fills placeholders


@pytest.mark.skipif(not LMO.is_dir(), reason="needs ../shared/data/lmo")
def test_lmo_targets_list_every_test_image():
    targets = load_test_targets(LMO / "test_targets_bop19.json")
    ds = bop.BOPDataset(LMO, split="test")
    assert set(targets) == {(int(s), int(i)) for s, i in ds.images}
    # every instance BOP asks for is a GT instance of that image
    for i in range(0, len(ds.images), 40):
        s, im = ds.images[i]
        gt_objs = [g.obj_id for g in ds.gt(i)]
        assert all(gt_objs.count(o) >= c for o, c in targets[int(s), int(im)].items())


@pytest.mark.skipif(not LMO.is_dir(), reason="needs ../shared/data/lmo")
def test_rendered_gt_masks_agree_with_bbox_visib_on_lmo():
    try:
        masks = E.RenderedMasks(bop.BOPDataset(LMO, split="test"))
        ds = masks.dataset
        gts = ds.gt(1)
        rendered = masks(1, gts)
    except RuntimeError as e:  # no EGL on this machine
        pytest.skip(f"no headless OpenGL: {e}")
    checked = 0
    for g, m in zip(gts, rendered):
        assert m.shape == ds.rgb(1).shape[:2] and m.dtype == bool
        if g.visib_fract > 0.9:
            # Unmodelled clutter is missing from the render, so agreement is close but not exact.
            box = bop.bbox_xywh_to_xyxy(bop.mask_to_bbox_xywh(m))
            assert float(box_iou(box, g.box)) > 0.85
            checked += 1
    assert checked >= 2


def test_set_changes_test_time_fields_only_and_checks_their_values(tmp_path, capsys):
    """``--set`` runs the checkpoint with other test-time values (fewer proposals give no more detections), and
    refuses fields the weights depend on and values outside a checkpoint's limits, by name."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    common = ["--checkpoint", str(root / "assets" / "checkpoints" / "objects.safetensors"), "--data",
              str(root / "assets" / "samples"), "--split", "test", "--max-images", "2", "--no-progress"]
    assert EC.main([*common, "--out", str(tmp_path / "a")]) == 0
    assert EC.main([*common, "--out", str(tmp_path / "b"), "--set", "rpn_post_nms_top_n_test=1",
                   "--set", "box_detections_per_img=1"]) == 0
    n_all = len((tmp_path / "a" / "results.csv").read_text().splitlines())
    n_one = len((tmp_path / "b" / "results.csv").read_text().splitlines())
    assert n_all > 3 and n_one <= 3  # the header and at most one detection per image
    assert EC.main([*common, "--out", str(tmp_path / "c"), "--set", "pose_fc=[8]"]) == 2  # the weights depend on it
    assert "'pose_fc=[8]': expected KEY=JSON with KEY one of rpn_pre_nms_top_n_test" in capsys.readouterr().err
    assert EC.main([*common, "--out", str(tmp_path / "c"), "--set", "box_detections_per_img=1000000"]) == 2
    assert "box_detections_per_img' must be between 1 and 1000" in capsys.readouterr().err
