"""The pose-branch stage on cached features: the cache is what the head sees, only the pose branch changes,
and an interrupted run resumes to the same weights as an uninterrupted one."""

from __future__ import annotations

import csv
import math
import os
import re
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import K_TINY, H, W, make_tiny_bop, rot, write_untrained_checkpoint
from deep6dpose.cli import pose_stage as pose_stage_cli
from deep6dpose.training import feature_cache, pose_stage
from deep6dpose.model.checkpoint import load_checkpoint, model_from_checkpoint
from deep6dpose.model.provenance import portable_path
from deep6dpose.data.bop import BOPDataset

POSE_PREFIXES = pose_stage.POSE_PREFIXES


@pytest.fixture(scope="module")
def setup(tmp_path_factory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("pose_stage")
    tiny = make_tiny_bop(tmp / "tiny")
    ds = BOPDataset(tiny.root)
    classes = [(o, f"cube{o}") for o in ds.obj_ids]
    ckpt = write_untrained_checkpoint(tmp / "base.safetensors", classes, ds.models_info, K_TINY, (H, W),
                                      summary={"iterations": 7})  # fp16, as shipped
    return tiny.root, ckpt


def cli(data: Path, ckpt: Path, out: Path, *extra: str) -> list[str]:
    return ["--checkpoint", str(ckpt), "--data", str(data), "--out", str(out), "--shard-images", "1",
            "--val-shards", "1", "--jitter", "8", "--batch-size", "4", "--epochs", "2", "--threads", "1",
            "--workers", "0", "--log-every", "1", "--warmup", "2", "--min-visib-fract", "0", "--no-progress",
            *extra]


def test_jittered_boxes_stay_near_their_source_and_inside_the_image():
    boxes = np.array([[10, 20, 50, 80], [100, 0, 160, 30]], np.float32)
    out = pose_stage.jitter_boxes(boxes, 50, np.random.default_rng(0), 0.05, 0.07, (H, W))
    assert out.shape == (100, 4) and out.dtype == np.float32
    assert (out[:, [0, 2]] >= 0).all() and (out[:, [0, 2]] <= W + 2).all() and (out[:, [1, 3]] >= 0).all()
    assert (out[:, 2:] - out[:, :2] >= 2 - 1e-4).all()
    centres = 0.5 * (out[:, :2] + out[:, 2:])
    assert np.abs(centres[:50] - [30, 50]).max() < 0.25 * 60  # copies of box 0 first, then of box 1
    assert np.abs(centres[50:, 0] - 130).max() < 0.25 * 60
    same = pose_stage.jitter_boxes(boxes, 50, np.random.default_rng(0), 0.05, 0.07, (H, W))
    np.testing.assert_array_equal(out, same)
    exact = pose_stage.jitter_boxes(boxes[:1], 3, np.random.default_rng(0), 0.0, 0.0, (H, W))
    np.testing.assert_allclose(exact, np.repeat(boxes[:1], 3, axis=0))


def test_cached_features_are_what_the_pose_head_receives_at_inference(setup):
    data, ckpt = setup
    model = model_from_checkpoint(load_checkpoint(ckpt)).eval()
    model.roi_heads.score_thresh = 0.0  # an untrained network: keep its boxes whatever their score
    seen = []
    hook = model.roi_heads.pose_head.register_forward_pre_hook(lambda m, a: seen.append(a[0].clone()))
    image = torch.rand(3, H, W, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        (res,) = model([image])
    hook.remove()
    assert len(res["boxes"]) > 0
    cached = pose_stage.pooled_pose_features(model, [image], [res["boxes"]])
    torch.testing.assert_close(cached, seen[0])


def test_rotation_error_knows_angles_and_symmetries():
    Rz30 = torch.tensor(rot("z", 30), dtype=torch.float32)
    R_pred = torch.stack([torch.eye(3), Rz30, Rz30])
    R_gt = torch.eye(3).expand(3, 3, 3)
    labels = torch.tensor([1, 1, 2])
    assert pose_stage.rotation_errors_deg(R_pred, R_gt, labels, None).tolist() == pytest.approx([0, 30, 30], abs=1e-3)
    sym = torch.eye(3).expand(3, 2, 3, 3).clone()
    sym[2, 1] = Rz30  # class 2 is symmetric under a 30 deg turn about z
    assert pose_stage.rotation_errors_deg(R_pred, R_gt, labels, sym).tolist() == pytest.approx([0, 30, 0], abs=1e-3)


def test_only_the_pose_branch_is_trained_and_written_with_a_summary(setup, tmp_path):
    data, ckpt = setup
    out = tmp_path / "run"
    assert pose_stage_cli.main(cli(data, ckpt, out)) == 0
    shards = sorted((out / "cache").glob("shard_*.npz"))
    assert len(shards) == 3  # one per image (3 images), the last held out
    base, new = load_checkpoint(ckpt), load_checkpoint(out / "model.safetensors")
    changed = {k for k in base.state_dict if not torch.equal(base.state_dict[k], new.state_dict[k])}
    assert changed and all(k.startswith(POSE_PREFIXES) for k in changed)
    assert any(k.startswith("roi_heads.pose_predictor.") for k in changed)
    assert new.classes == base.classes and new.summary["iterations"] == 7
    ps = new.summary["pose_stage"]
    assert ps["finished"] and ps["epochs"] == 2 and ps["train_samples"] > 0 and ps["val_samples"] > 0
    assert ps["options"]["epochs"] == 2 and ps["options"]["checkpoint"] == portable_path(str(ckpt))  # the typed options, stored
    assert math.isfinite(ps["val_median_re_deg"])
    rows = list(csv.DictReader(open(out / "history.csv")))
    assert int(rows[-1]["iteration"]) == ps["steps"] and {"loss_pose", "pose_rot", "pose_depth"} <= set(rows[0])
    assert (out / "loss_curves.png").is_file()
    # a second run reuses the finished shards instead of recomputing them
    mtimes = [s.stat().st_mtime_ns for s in shards]
    assert pose_stage_cli.main(cli(data, ckpt, out)) == 0
    assert [s.stat().st_mtime_ns for s in shards] == mtimes
    # a stage started from a pose-stage checkpoint keeps the earlier stage's record
    again = tmp_path / "again"
    assert pose_stage_cli.main(cli(data, out / "model.safetensors", again, "--set", "beta=4")) == 0
    chained_ckpt = load_checkpoint(again / "model.safetensors")
    chained = chained_ckpt.summary["pose_stage"]
    assert chained["from"] == portable_path(str(out / "model.safetensors")) and chained["previous"]["steps"] == ps["steps"]
    # a warm start may change a loss weight: it is recorded, and stored in the config
    assert chained["set"] == ["beta=4"] and chained_ckpt.config.beta == 4 and "set" not in ps


def test_a_stopped_run_resumes_to_the_same_weights(setup, tmp_path, monkeypatch):
    data, ckpt = setup
    assert pose_stage_cli.main(cli(data, ckpt, tmp_path / "straight")) == 0

    calls = {"n": 0}
    real_loss = pose_stage.pose_loss

    def loss_then_signal(*a, **k):  # SIGTERM arrives during the third step
        calls["n"] += 1
        if calls["n"] == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return real_loss(*a, **k)

    handler = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(pose_stage, "pose_loss", loss_then_signal)
    out = tmp_path / "stopped"
    assert pose_stage_cli.main(cli(data, ckpt, out)) == 0
    assert signal.getsignal(signal.SIGTERM) is handler  # the stage's handler is removed again
    partial = load_checkpoint(out / "model.safetensors").summary["pose_stage"]
    assert not partial["finished"] and partial["steps"] == 3
    monkeypatch.setattr(pose_stage, "pose_loss", real_loss)
    assert pose_stage_cli.main(cli(data, ckpt, out, "--resume")) == 0
    a = load_checkpoint(tmp_path / "straight" / "model.safetensors").state_dict
    b = load_checkpoint(out / "model.safetensors").state_dict
    for k in a:
        if k.startswith(POSE_PREFIXES):
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)


def test_unknown_objects_and_a_missing_state_are_refused_by_name(setup, tmp_path, capsys):
    data, ckpt = setup
    ds = BOPDataset(data)
    two = write_untrained_checkpoint(tmp_path / "two.safetensors", [(1, "a"), (2, "b")], ds.models_info, K_TINY,
                                     (H, W))
    assert pose_stage_cli.main(cli(data, two, tmp_path / "run")) == 2
    assert "obj_ids [3]" in capsys.readouterr().err
    assert pose_stage_cli.main(cli(data, ckpt, tmp_path / "none", "--resume")) == 2
    assert "pose_stage_state.pt does not exist" in capsys.readouterr().err


def test_shards_of_other_weights_are_rebuilt_and_a_longer_data_list_reuses_them(setup, tmp_path):
    data, ckpt = setup
    out = tmp_path / "run"
    assert pose_stage_cli.main(cli(data, ckpt, out, "--epochs", "1")) == 0
    shards = sorted((out / "cache").glob("shard_*.npz"))
    mtimes = [s.stat().st_mtime_ns for s in shards]
    ds = BOPDataset(data)
    other = write_untrained_checkpoint(tmp_path / "other.safetensors", [(o, f"cube{o}") for o in ds.obj_ids],
                                       ds.models_info, K_TINY, (H, W), seed=1)
    assert pose_stage_cli.main(cli(data, other, out, "--epochs", "1")) == 0
    assert all(s.stat().st_mtime_ns != m for s, m in zip(shards, mtimes))  # other weights: every shard rebuilt
    mtimes = [s.stat().st_mtime_ns for s in shards]
    assert pose_stage_cli.main(cli(data, other, out, "--epochs", "1", "--data", str(data))) == 0  # data twice
    assert len(list((out / "cache").glob("shard_*.npz"))) == 6
    assert [s.stat().st_mtime_ns for s in shards] == mtimes  # the first three images' shards are kept


def test_a_cache_larger_than_the_free_memory_is_noted_and_still_trains(setup, tmp_path, monkeypatch, capsys):
    data, ckpt = setup
    out = tmp_path / "run"
    monkeypatch.setattr(pose_stage, "available_memory_bytes", lambda: 1024)  # 1 kB free
    assert pose_stage_cli.main(cli(data, ckpt, out)) == 0
    err = capsys.readouterr().err
    assert "note: the feature cache (3 shards in" in err and "read from disk (memory-mapped)" in err
    assert load_checkpoint(out / "model.safetensors").summary["pose_stage"]["finished"]
    shards = sorted((out / "cache").glob("shard_*.npz"))
    need = sum(p.stat().st_size + feature_cache.feats_path(p).stat().st_size for p in shards)
    assert feature_cache.memory_note(shards, None) is None  # unknown free memory: no note
    assert feature_cache.memory_note(shards, 2 * need) is None
    assert "GiB of memory are available" in feature_cache.memory_note(shards, need)
    free = feature_cache.available_memory_bytes()  # the real /proc/meminfo on Linux
    assert free is None or free > 0


def test_features_are_memory_mapped_and_gathered_in_index_order(setup, tmp_path):
    data, ckpt = setup
    out = tmp_path / "run"
    assert pose_stage_cli.main(cli(data, ckpt, out, "--epochs", "1")) == 0
    shards = sorted((out / "cache").glob("shard_*.npz"))
    loaded = pose_stage.load_shards(shards)
    rows = loaded["feats"]
    assert isinstance(rows, pose_stage.MappedRows)
    assert all(isinstance(a, np.memmap) for a in rows.arrays)
    whole = np.concatenate([np.load(feature_cache.feats_path(p)) for p in shards])
    assert rows.shape == whole.shape and len(rows) == len(loaded["labels"]) == len(whole)
    idx = torch.randperm(len(whole), generator=torch.Generator().manual_seed(0))  # across shard borders
    got = rows[idx]
    assert got.dtype == torch.float16
    np.testing.assert_array_equal(got.numpy(), whole[idx.numpy()])
    np.testing.assert_array_equal(rows[torch.tensor([2, 2, 0])].numpy(), whole[[2, 2, 0]])  # repeats keep order
    with pytest.raises(IndexError):
        rows[torch.tensor([len(whole)])]


def test_shards_without_their_features_file_are_rebuilt(setup, tmp_path, capsys):
    data, ckpt = setup
    out = tmp_path / "run"
    assert pose_stage_cli.main(cli(data, ckpt, out, "--epochs", "1")) == 0
    shards = sorted((out / "cache").glob("shard_*.npz"))
    # an older version kept the features inside the .npz; a lost or truncated features file is the same case
    with np.load(shards[0]) as z:
        old = {k: z[k] for k in z.files}
    np.savez(shards[0], feats=np.load(feature_cache.feats_path(shards[0])), **old)
    feature_cache.feats_path(shards[0]).unlink()
    np.save(feature_cache.feats_path(shards[1]), np.load(feature_cache.feats_path(shards[1]))[:1])
    mtime = shards[2].stat().st_mtime_ns
    capsys.readouterr()
    assert pose_stage_cli.main(cli(data, ckpt, out, "--epochs", "1")) == 0
    assert capsys.readouterr().err.count("rebuilding it") == 2
    assert shards[2].stat().st_mtime_ns == mtime
    for p in shards:
        with np.load(p) as z:
            assert "feats" not in z.files
            assert len(np.load(feature_cache.feats_path(p), mmap_mode="r")) == len(z["labels"])


def test_a_fresh_pose_branch_with_other_outputs_shares_the_cache_and_keeps_the_detector(setup, tmp_path, capsys):
    data, ckpt = setup
    cache = tmp_path / "cache"
    assert pose_stage_cli.main(cli(data, ckpt, tmp_path / "ours", "--cache", str(cache), "--epochs", "1")) == 0
    assert not (tmp_path / "ours" / "cache").exists()
    shards = sorted(cache.glob("shard_*.npz"))
    mtimes = [s.stat().st_mtime_ns for s in shards]
    paper_head = ["--set", 'rotation="so3"', "--set", "rotation_frame=egocentric", "--set", "centre=box_centre",
                  "--set", "depth=focal", "--set", "pose_class_specific=false", "--set", "symmetry=none"]
    out = tmp_path / "paper_head"
    assert pose_stage_cli.main(cli(data, tmp_path / "ours" / "model.safetensors", out, "--cache", str(cache),
                               "--fresh-pose-branch", *paper_head)) == 0
    assert [s.stat().st_mtime_ns for s in shards] == mtimes  # the same features: nothing recomputed
    base, new = load_checkpoint(ckpt), load_checkpoint(out / "model.safetensors")
    cfg = new.config
    assert (cfg.rotation, cfg.rotation_frame, cfg.centre, cfg.depth, cfg.pose_class_specific, cfg.symmetry) == (
        "so3", "egocentric", "box_centre", "focal", False, "none")
    assert cfg.backbone_weights == base.config.backbone_weights and cfg.pose_fc == base.config.pose_fc
    for k, v in base.state_dict.items():
        if not k.startswith(POSE_PREFIXES):
            torch.testing.assert_close(new.state_dict[k], v, rtol=0, atol=0, msg=k)
    model = model_from_checkpoint(new)  # the written file loads strictly into its own config
    assert model.roi_heads.pose_predictor.fc.out_features == 3 + 1  # one shared so(3) + depth row
    ps = new.summary["pose_stage"]
    assert ps["fresh_pose_branch"] and ps["set"] == paper_head[1::2] and ps["finished"]
    assert "previous" not in ps  # none of the earlier stage's pose weights remain
    # a repeat with another branch seed: the same cache, another initialisation and order
    again = tmp_path / "paper_head_seed1"
    assert pose_stage_cli.main(cli(data, tmp_path / "ours" / "model.safetensors", again, "--cache", str(cache),
                               "--fresh-pose-branch", "--branch-seed", "1", *paper_head)) == 0
    assert [s.stat().st_mtime_ns for s in shards] == mtimes
    repeat = load_checkpoint(again / "model.safetensors")
    assert repeat.summary["pose_stage"]["branch_seed"] == 1 and ps["branch_seed"] == 0
    assert not all(torch.equal(repeat.state_dict[k], new.state_dict[k]) for k in new.state_dict
                   if k.startswith(POSE_PREFIXES))
    # resuming needs the same branch options: the saved state records them
    assert pose_stage_cli.main(cli(data, tmp_path / "ours" / "model.safetensors", again, "--cache", str(cache),
                               "--resume")) == 2
    assert "resume with the same" in capsys.readouterr().err
    assert pose_stage_cli.main(cli(data, tmp_path / "ours" / "model.safetensors", again, "--cache", str(cache),
                               "--fresh-pose-branch", "--branch-seed", "1", "--resume", *paper_head)) == 0


def test_a_fresh_pose_branch_is_seeded_and_set_is_checked_by_name(setup, tmp_path, capsys):
    data, ckpt = setup
    base = load_checkpoint(ckpt)
    a, b, c = (pose_stage.pose_stage_network(base, fresh=True, seed=s).state_dict() for s in (0, 0, 1))
    pose_keys = [k for k in a if k.startswith(POSE_PREFIXES)]
    assert pose_keys and all(torch.equal(a[k], b[k]) for k in pose_keys)
    assert not all(torch.equal(a[k], c[k]) for k in pose_keys)
    assert not all(torch.equal(a[k], base.state_dict[k].float()) for k in pose_keys)
    assert pose_stage_cli.main(cli(data, ckpt, tmp_path / "r", "--set", "beta=6", "--set", "rotation=so3")) == 2
    assert "'rotation=so3'" in (err := capsys.readouterr().err) and "needs --fresh-pose-branch" in err
    assert pose_stage_cli.main(cli(data, ckpt, tmp_path / "r", "--set", "fpn_channels=64")) == 2
    assert "KEY one of pose_convs" in capsys.readouterr().err  # not a pose field at all: named as such
    warm = pose_stage.pose_stage_network(base, overrides=["beta=6", "symmetry=none", "pose_dropout=0.3"])
    assert (warm.cfg.beta, warm.cfg.symmetry, warm.roi_heads.cfg.beta) == (6, "none", 6)
    assert warm.roi_heads.pose_head.dropout == 0.3 and warm.cfg.pose_dropout == 0.3  # built into the head
    assert pose_stage_cli.main(cli(data, ckpt, tmp_path / "r", "--set", "pose_dropout=1.5")) == 2
    assert re.search(r"pose_dropout'? must be (in \[0, 1\)|between 0 and 0\.99), got 1\.5", capsys.readouterr().err)
    assert all(torch.equal(warm.state_dict()[k], base.state_dict[k].float()) for k in pose_keys)
    assert pose_stage_cli.main(cli(data, ckpt, tmp_path / "r", "--fresh-pose-branch", "--set", "fpn_channels=64")) == 2
    assert "'fpn_channels=64'" in (err := capsys.readouterr().err) and "rotation_frame" in err
    assert pose_stage_cli.main(cli(data, ckpt, tmp_path / "r", "--fresh-pose-branch", "--set", "depth=metric")) == 2
    assert "depth must be one of 'focal', 'box'" in capsys.readouterr().err


def test_validation_error_is_symmetry_aware_whatever_the_loss(setup):
    data, ckpt = setup
    base = load_checkpoint(ckpt)
    model = pose_stage.pose_stage_network(base)
    C, S = model.cfg.fpn_channels, model.cfg.pose_roi_size
    g = torch.Generator().manual_seed(0)
    n = 64
    R = torch.stack([torch.tensor(rot("x", a), dtype=torch.float32) for a in torch.linspace(0, 170, n).tolist()])
    box = torch.tensor([[10.0, 10.0, 60.0, 70.0]])
    batch = {"feats": torch.randn(n, C, S, S, generator=g), "boxes": box.repeat(n, 1),
             "labels": torch.full((n,), 1), "R": R, "t": torch.tensor([0.0, 0.0, 800.0]).repeat(n, 1),
             "K": torch.from_numpy(K_TINY).float().expand(n, 3, 3)}
    every_turn = [torch.tensor(rot(ax, a), dtype=torch.float32) for ax in "xyz" for a in range(0, 360, 30)]
    plain = pose_stage.validate(model, batch, 16)["val_median_re_deg"]
    model.roi_heads.set_symmetries({1: every_turn}, len(base.classes) + 1)
    measured = {}
    for loss in ("min", "none"):
        model.cfg = model.cfg.replace(symmetry=loss)
        measured[loss] = pose_stage.validate(model, batch, 16)["val_median_re_deg"]
    assert measured["min"] == pytest.approx(measured["none"]) and measured["none"] < plain
