"""Smoke tests of the benchmark scripts: each runs one iteration with tiny settings and writes valid JSON + Markdown.

Not timed tests: nothing here asserts a speed. They assert what the documentation tables are built from (rows
per model, stage breakdowns that add up, the conditions record), so a broken benchmark is caught before anyone
runs it for real. Images come from ``assets/samples`` (bundled), so the tests need nothing outside the repo.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "benchmarks"
SAMPLES = ROOT / "assets" / "samples"


def _run(script: str, tmp_path: Path, *args: str, timeout: float = 300) -> tuple[dict, str, subprocess.CompletedProcess]:
    out_json, out_md = tmp_path / f"{script}.json", tmp_path / f"{script}.md"
    proc = subprocess.run([sys.executable, str(BENCH / f"{script}.py"), *args, "--out-json", str(out_json),
                           "--out-md", str(out_md)], capture_output=True, text=True, timeout=timeout, cwd=ROOT, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out_json.read_text()), out_md.read_text(), proc


@pytest.mark.parametrize("script", ["bench_inference", "bench_train", "bench_app", "bench_refine", "bench_region",
                                    "probe_int8", "bench_browse"])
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

    from deep6dpose.model.checkpoint import save_checkpoint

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


def test_bench_inference_variant_rows_apply_test_time_settings(tmp_path):
    from test_checkpoint import make_ckpt

    from deep6dpose.model.checkpoint import save_checkpoint

    ck = tmp_path / "m.safetensors"
    save_checkpoint(ck, make_ckpt(seed=2))
    rec, md, _ = _run("bench_inference", tmp_path, "--images", str(SAMPLES), "--size", "96", "128", "--num-images", "1",
                      "--threads", "1", "--warmup", "0", "--iterations", "1", "--presets", "--no-reference",
                      "--breakdown-iterations", "0", "--checkpoint", str(ck), "--test-proposals", "7",
                      "--variant", "max_size=64,rpn_post_nms_top_n_test=5")
    base, proposals, variant = rec["rows"]
    assert base["overrides"] == {} and proposals["rpn_post_nms_top_n_test"] == 7
    assert variant["overrides"] == {"max_size": 64, "rpn_post_nms_top_n_test": 5}
    assert variant["rpn_post_nms_top_n_test"] == 5 and "max_size=64" in variant["name"] and variant["name"] in md


def test_bench_inference_gives_each_checkpoint_its_rows(tmp_path):
    from test_checkpoint import make_ckpt

    from deep6dpose.model.checkpoint import save_checkpoint

    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    save_checkpoint(a, make_ckpt(seed=2))
    save_checkpoint(b, make_ckpt(seed=3))
    rec, md, _ = _run("bench_inference", tmp_path, "--images", str(SAMPLES), "--size", "96", "128", "--num-images", "1",
                      "--threads", "1", "--warmup", "0", "--iterations", "1", "--presets", "--no-reference",
                      "--breakdown-iterations", "0", "--checkpoint", str(a), "--checkpoint", str(b),
                      "--test-proposals", "7")
    assert [(r["checkpoint"], r["rpn_post_nms_top_n_test"]) for r in rec["rows"]] == [
        ("a.safetensors", rec["rows"][0]["rpn_post_nms_top_n_test"]), ("a.safetensors", 7),
        ("b.safetensors", rec["rows"][2]["rpn_post_nms_top_n_test"]), ("b.safetensors", 7)]
    assert all(r["quantization"] == "none" for r in rec["rows"]) and md.count("b.safetensors") >= 2


def test_bench_inference_variant_refuses_a_training_field(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    import bench_inference

    with pytest.raises(SystemExit, match="--variant fpn_channels=64"):
        bench_inference.variant_overrides("fpn_channels=64")


def test_bench_refine_rows_for_each_pose_source_with_and_without(tmp_path):
    rec, md, _ = _run("bench_refine", tmp_path, "--images", str(SAMPLES), "--size", "240", "320", "--num-images", "1",
                      "--warmup", "0", "--iterations", "1", "--threads", "1")
    rows = {(r["pose_source"], r["refine"]): r for r in rec["rows"]}
    assert set(rows) == {("regress", False), ("regress", True), ("pnp", False), ("pnp", True)}
    for (_src, refine), r in rows.items():
        assert r["n"] == 1 and r["median_ms"] > 0 and r["detections_per_image"] > 0
        assert (r["refine_median_ms"] > 0) == refine
        assert refine or r["refined_per_image"] == 0
    assert md.count("\n| regress |") == 2 and "of which refinement" in md


def test_bench_train_one_step(tmp_path):
    rec, md, _ = _run("bench_train", tmp_path, "--data", str(SAMPLES), "--presets", "fast", "--crop", "96", "128",
                      "--batch-size", "1", "--warmup", "0", "--iterations", "1", "--threads", "1")
    (row,) = rec["rows"]
    assert row["preset"] == "fast" and row["batch_size"] == 1 and row["images_per_s"] > 0
    assert row["step"]["n"] == 1 and row["trainable_params"] <= row["params"]
    assert rec["image_size"] == "128x96" and rec["crop"] == [96, 128]
    assert "| fast |" in md


def test_bench_synth_ratio_against_other_options(tmp_path):
    import numpy as np

    from deep6dpose.data import bop

    v = np.array([[x, y, z] for x in (-40, 40) for y in (-30, 30) for z in (-20, 20)], float)  # two boxes, mm
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    for obj_id in (1, 2):
        bop.save_ply(tmp_path / f"obj_{obj_id:06d}.ply", v * obj_id, f)
    bop.save_models_info(tmp_path / "models_info.json", {i: bop.model_info_from_vertices(v * i) for i in (1, 2)})
    proc = subprocess.run([sys.executable, str(BENCH / "bench_synth.py"), "--models", str(tmp_path),
                           "--ratio-only", "2", "--against", '{"lights": 3, "shadows": 1.0}'], capture_output=True,
                          text=True, timeout=300, cwd=ROOT, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rec = json.loads(proc.stdout)
    assert set(rec) >= {"default", "lights=3, shadows=1.0", "speed_ratio_default_vs_other", "conditions"}
    ratio = rec["lights=3, shadows=1.0"]["median_ms"] / rec["default"]["median_ms"]
    assert rec["speed_ratio_default_vs_other"] == pytest.approx(ratio) and rec["images"] == 2


def test_bench_app_one_upload(tmp_path):
    rec, md, _ = _run("bench_app", tmp_path, "--images", str(SAMPLES), "--size", "96", "128", "--warmup", "0",
                      "--iterations", "1", "--threads", "1")
    assert rec["uploads_timed"] == 1 and rec["upload_to_overlay"]["median_ms"] > 0
    assert rec["first_page_load_s"] > 0 and len(rec["detections"]) == 1 and rec["detections"][0] >= 0
    assert rec["predictor_ms_median"] >= 0
    assert rec["direct_call"]["n"] == 1 and rec["direct_call"]["median_ms"] > 0
    assert "upload to overlay" in md and "in-app call / direct call" in md
    # each upload paired with a direct call on the same image, right after it; the bar stated with its verdict
    assert len(rec["predictor_ms"]) == len(rec["direct_ms"]) == len(rec["ratio_per_image"]) == 1
    assert rec["ratio_per_image"][0] == pytest.approx(rec["predictor_ms"][0] / rec["direct_ms"][0])
    assert rec["bar"] == 1.2 and rec["within_bar"] == (rec["ratio_of_medians"] <= 1.2) and rec["viewer"] is False
    assert "bar: in-app model time within 1.20x of a direct call" in md
    # random weights have no object models: the page does not refine, nor does the direct call beside it
    assert rec["refine"] is None and "| refinement in both calls (the page's switch) | off |" in md


@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.skipif(not (shutil.which("chromium") or shutil.which("chromium-browser")), reason="needs chromium")
def test_bench_app_in_the_browser_states_its_ratio_and_bar(tmp_path):
    rec, md, _ = _run("bench_app", tmp_path, "--images", str(SAMPLES), "--size", "96", "128", "--warmup", "0",
                      "--iterations", "1", "--threads", "1", "--browser")
    b = rec["browser"]
    assert b["upload_to_overlay"]["n"] == 1 and b["predictor_ms_median"] > 0
    assert b["ratio_of_medians"] == pytest.approx(b["predictor_ms_median"] / rec["direct_call"]["median_ms"])
    assert b["bar"] == 1.5 and b["within_bar"] == (b["ratio_of_medians"] <= 1.5)
    assert "in chromium: its predictor call / the direct call (medians)" in md
    assert "bar: in-browser model time within 1.50x of a direct call" in md


def test_bench_browse_tiny_dataset(tmp_path):
    rec, md, _ = _run("bench_browse", tmp_path, "--scenes", "3", "--images", "4", "--instances", "2")
    assert rec["images"] == 12 and rec["eager"]["instances_shown"] == rec["lazy"]["instances_shown"] == 2
    assert rec["eager"]["seconds"] > 0 and rec["lazy"]["added_mib"] >= 0 and "lazy=True (the browser)" in md


def test_bench_app_fails_clearly_without_the_app(tmp_path, monkeypatch):
    sys.path.insert(0, str(BENCH))
    import bench_app

    monkeypatch.setattr(bench_app, "APP", tmp_path / "no_app.py")
    with pytest.raises(bench_app.AppMissing, match="no_app.py does not exist"):
        bench_app.run_app([], tmp_path, 0, 10.0)


def test_bench_app_direct_call_refines_as_the_page_does():
    sys.path.insert(0, str(BENCH))
    import bench_app

    from deep6dpose.model.checkpoint import read_metadata

    meta = read_metadata(ROOT / "assets" / "checkpoints" / "objects.safetensors")

    class Direct:  # the direct predictor's objects; set_models records the folder it is given
        names = {int(c["obj_id"]): c["name"] for c in meta["classes"]}
        models_info = {int(k): v for k, v in meta["models_info"].items()}
        folder = None

        def set_models(self, folder):
            self.folder = folder

    class Page:  # what bench_app reads of the AppTest: its session state
        def __init__(self, state):
            self.session_state = state

    d = Direct()
    assert bench_app.app_refine(Page({"refine": True}), d, "objects") == "region"
    assert Path(d.folder).resolve() == (ROOT / "assets" / "objects").resolve()  # the bundled models, as the app
    for state in ({"refine": False}, {}):  # the switch off, or not drawn (no models): neither call refines
        assert bench_app.app_refine(Page(state), Direct(), "objects") is None
    assert bench_app.app_refine(Page({"refine": True}), None, "objects") is None


def test_variant_specs_parse_into_config_changes():
    sys.path.insert(0, str(BENCH))
    import bench_inference

    base, changes = bench_inference.parse_variant("fast+fpn_channels=64+mask_layers=[64,64]")
    assert base == "fast" and changes == {"fpn_channels": 64, "mask_layers": (64, 64)}
    assert bench_inference.parse_variant("paper") == ("paper", {})
    with pytest.raises(SystemExit, match="no_such_field"):
        bench_inference.parse_variant("fast+no_such_field=1")


def _loop_alive(pid: int) -> bool:
    sys.path.insert(0, str(BENCH))
    import common

    try:
        return common.BUSY_MARKER.encode() in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="reads /proc")
def test_busy_processes_run_while_the_block_runs_and_are_reaped_after():
    sys.path.insert(0, str(BENCH))
    import common

    with common.busy_processes(2, seconds=120) as procs:
        assert len(procs) == 2 and all(p.poll() is None for p in procs)
        assert all(_loop_alive(p.pid) for p in procs)
    assert all(p.returncode is not None for p in procs)  # killed and waited for, long before their 120 s
    assert not any(_loop_alive(p.pid) for p in procs)
    with pytest.raises(RuntimeError, match="boom"), common.busy_processes(1, seconds=120) as procs:
        raise RuntimeError("boom")
    assert procs[0].returncode is not None and not _loop_alive(procs[0].pid)


def test_bench_inference_busy_mode_reports_both_policies_and_cleans_up(tmp_path):
    rec, md, _ = _run("bench_inference", tmp_path, "--busy", "1", "--policies", "old", "new+DEEP6DPOSE_THREADS=1",
                      "--threads", "1", "--images", str(SAMPLES), "--size", "96", "128", "--num-images", "1",
                      "--warmup", "0", "--iterations", "2", "--presets", "fast", "--busy-settle", "0.2")
    old, new = rec["rows"]
    assert (old["policy"], new["policy"]) == ("old", "new+DEEP6DPOSE_THREADS=1")
    # old: torch's own count and OpenMP's default wait policy; new: the library's policy with the spec's override
    assert old["thread_policy"]["policy"] == "off" and old["omp_wait_policy"] is None
    assert old["env"] == {"DEEP6DPOSE_THREAD_POLICY": "off"}
    assert new["thread_policy"]["policy"] == "adaptive" and new["thread_policy"]["max_threads"] == 1
    assert new["omp_wait_policy"] == "PASSIVE" and new["env"]["DEEP6DPOSE_THREADS"] == "1"
    for row in (old, new):
        assert row["quiet"]["n"] == row["busy"]["n"] == 2 and row["quiet"]["median_ms"] > 0
        assert row["busy_over_quiet"] == pytest.approx(row["busy"]["median_ms"] / row["quiet"]["median_ms"])
        assert row["quiet"]["threads_per_call"] == row["busy"]["threads_per_call"] == {"1": 2}
    pids = []
    for spec, (run,) in rec["runs"].items():
        b = run["busy"]
        assert b["loops"] == 1 and len(b["loop_pids"]) == 1 and b["loops_running_when_timed"] == [True]
        assert b["loop_returncodes"][0] is not None  # killed by the worker, not left to run out
        assert "OMP_NUM_THREADS" not in run["env"]  # a policy's process starts without the caller's thread variables
        pids += b["loop_pids"]
    assert rec["busy_pids_alive_after"] == [] and not any(_loop_alive(pid) for pid in pids)
    assert "| old | unset | 1 | 1 |" in md and "| new+DEEP6DPOSE_THREADS=1 | PASSIVE | 1 | 1 |" in md


def test_policy_specs_parse_into_environments(monkeypatch):
    sys.path.insert(0, str(BENCH))
    import bench_inference

    assert bench_inference.parse_policy("old") == ("old", {})
    assert bench_inference.parse_policy("new+DEEP6DPOSE_OMP_WAIT_POLICY=default+GOMP_SPINCOUNT=1000") == (
        "new", {"DEEP6DPOSE_OMP_WAIT_POLICY": "default", "GOMP_SPINCOUNT": "1000"})
    with pytest.raises(SystemExit, match="old or new"):
        bench_inference.parse_policy("fast")
    with pytest.raises(SystemExit, match="VAR=VALUE"):
        bench_inference.parse_policy("new+OMP_WAIT_POLICY")
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    monkeypatch.setenv("DEEP6DPOSE_THREADS", "3")
    env = bench_inference.policy_env("old", {"OMP_WAIT_POLICY": "PASSIVE"})
    assert env["OMP_WAIT_POLICY"] == "PASSIVE" and env["DEEP6DPOSE_THREAD_POLICY"] == "off"
    assert "DEEP6DPOSE_THREADS" not in env and env["PYTHONPATH"].split(os.pathsep)[0] == str(ROOT)
