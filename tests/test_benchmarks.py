"""Smoke tests of the benchmark scripts: each runs one iteration with tiny settings and writes valid JSON + Markdown.

Not timed tests: nothing here asserts a speed. They assert what the documentation tables are built from (rows
per model, stage breakdowns that add up, the conditions record), so a broken benchmark is caught before anyone
runs it for real. Images come from ``assets/samples`` (bundled), so the tests need nothing outside the repo.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
SAMPLES = ROOT / "assets" / "samples"


def _run(script: str, tmp_path: Path, *args: str, timeout: float = 300) -> tuple[dict, str, subprocess.CompletedProcess]:
    out_json, out_md = tmp_path / f"{script}.json", tmp_path / f"{script}.md"
    proc = subprocess.run([sys.executable, str(BENCH / f"{script}.py"), *args, "--out-json", str(out_json),
                           "--out-md", str(out_md)], capture_output=True, text=True, timeout=timeout, cwd=ROOT, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out_json.read_text()), out_md.read_text(), proc


@pytest.mark.parametrize("script", ["bench_inference", "bench_train", "bench_app"])
def test_scripts_have_help(script):
    proc = subprocess.run([sys.executable, str(BENCH / f"{script}.py"), "--help"], capture_output=True, text=True, check=False,
                          timeout=120, cwd=ROOT)
    assert proc.returncode == 0 and "--out-json" in proc.stdout


def test_bench_inference_one_iteration(tmp_path):
    rec, md, _ = _run("bench_inference", tmp_path, "--images", str(SAMPLES), "--size", "96", "128", "--num-images", "1",
                      "--threads", "1", "--warmup", "0", "--iterations", "1", "--slow-iterations", "1",
                      "--presets", "fast", "--random-score-threshold", "0.0", "--reference-size", "96", "128")
    names = [r["name"] for r in rec["rows"]]
    assert names == ["fast, random weights", "torchvision maskrcnn_resnet50_fpn (resize 96/128)"]
    fast, ref = rec["rows"]
    assert fast["n"] == 1 and fast["median_ms"] > 0 and fast["speedup_vs_stock"] == pytest.approx(
        ref["median_ms"] / fast["median_ms"])
    # threshold 0: the network returns detections, and the pose branch is part of the breakdown
    assert fast["detections_per_image"] > 0
    stages = fast["stages_ms"]
    assert {"backbone", "rpn", "box_heads", "mask", "pose", "postprocess", "other"} <= set(stages)
    assert "pose" not in ref["stages_ms"]
    assert sum(stages.values()) == pytest.approx(fast["stages_total_ms"], rel=1e-6)
    c = rec["conditions"]
    assert c["torch_threads"] == 1 and c["cpu_model"] and c["cpus_usable"] >= 1
    assert rec["image_size"] == "128x96"
    assert "| fast, random weights |" in md and "Stage breakdown" in md


def test_bench_inference_checkpoint_row_and_profile(tmp_path):
    from test_checkpoint import make_ckpt

    from deep6dpose.checkpoint import save_checkpoint

    ck = tmp_path / "m.safetensors"
    save_checkpoint(ck, make_ckpt(seed=2))
    prof = tmp_path / "prof.txt"
    rec, _md, _ = _run("bench_inference", tmp_path, "--images", str(SAMPLES), "--size", "96", "128", "--num-images", "1",
                      "--threads", "1", "--warmup", "0", "--iterations", "1", "--presets", "--no-reference",
                      "--breakdown-iterations", "0", "--checkpoint", str(ck), "--profile-out", str(prof))
    (row,) = rec["rows"]
    assert row["weights"] == "trained" and "stages_ms" not in row and "speedup_vs_stock" not in row
    assert rec["profile"]["row"] == row["name"] and rec["profile"]["top_ops"]
    assert "Self CPU" in prof.read_text()


def test_bench_train_one_step(tmp_path):
    rec, md, _ = _run("bench_train", tmp_path, "--data", str(SAMPLES), "--presets", "fast", "--crop", "96", "128",
                      "--batch-size", "1", "--warmup", "0", "--iterations", "1", "--threads", "1")
    (row,) = rec["rows"]
    assert row["preset"] == "fast" and row["batch_size"] == 1 and row["images_per_s"] > 0
    assert row["step"]["n"] == 1 and row["trainable_params"] <= row["params"]
    assert rec["image_size"] == "128x96" and rec["crop"] == [96, 128]
    assert "| fast |" in md


def test_bench_app_one_upload(tmp_path):
    rec, md, _ = _run("bench_app", tmp_path, "--images", str(SAMPLES), "--size", "96", "128", "--warmup", "0",
                      "--iterations", "1", "--threads", "1")
    assert rec["uploads_timed"] == 1 and rec["upload_to_overlay"]["median_ms"] > 0
    assert rec["first_page_load_s"] > 0 and len(rec["detections"]) == 1 and rec["detections"][0] >= 0
    assert rec["predictor_ms_median"] >= 0
    assert "upload to overlay" in md


def test_bench_app_fails_clearly_without_the_app(tmp_path, monkeypatch):
    sys.path.insert(0, str(BENCH))
    import bench_app

    monkeypatch.setattr(bench_app, "APP", tmp_path / "no_app.py")
    with pytest.raises(bench_app.AppMissing, match="no_app.py does not exist"):
        bench_app.run_app([], tmp_path, 0, 10.0)


def test_variant_specs_parse_into_config_changes():
    sys.path.insert(0, str(BENCH))
    import bench_inference

    base, changes = bench_inference.parse_variant("fast+fpn_channels=64+mask_layers=[64,64]")
    assert base == "fast" and changes == {"fpn_channels": 64, "mask_layers": (64, 64)}
    assert bench_inference.parse_variant("paper") == ("paper", {})
    with pytest.raises(SystemExit, match="no_such_field"):
        bench_inference.parse_variant("fast+no_such_field=1")
