"""Killed processes leave consistent files: the synthetic generator and the evaluation report.

* ``deep6dpose.synth.generator``'s writer killed with SIGKILL halfway (no ``finally``, no flush) leaves a dataset that
  :class:`~deep6dpose.data.bop.BOPDataset` reads consistently: every listed image has its image and mask files
  and decodes; a re-run completes it, and the result equals an uninterrupted run's ground truth.
* The evaluation report is written atomically: after a SIGKILL at any moment, ``report.json`` is either the
  previous file, intact, or a complete new one, never a partial file.

(Training's SIGKILL resume is tested in ``tests/training/test_train.py``.)
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from deep6dpose.data import bop

REPO = Path(__file__).resolve().parents[2]
PY = sys.executable
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
N_IMAGES = 24
SYNTH = """
import sys
from deep6dpose.synth.generator import SynthOptions, generate_dataset
opts = SynthOptions(width=96, height=72, K=(90.0, 90.0, 47.5, 35.5), objects_per_image=(1, 2),
                    distance=(250.0, 400.0), distractors=(0, 1), images_per_scene=5)
generate_dataset(sys.argv[1], sys.argv[2], int(sys.argv[3]), seed=3, options=opts, workers=1, progress=False,
                 flush_every_s=float(sys.argv[4]))
"""


def _synth(models: Path, out: Path, n: int, flush_every_s: float = 0.0) -> subprocess.Popen:
    return subprocess.Popen([PY, "-c", SYNTH, str(models), str(out), str(n), str(flush_every_s)], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _listed(out: Path) -> int:
    """Images listed so far in the split's scene_gt.json files (read by the parent, racing the writer)."""
    n = 0
    for p in (out / "train_synth").glob("*/scene_gt.json"):
        try:
            n += len(json.loads(p.read_text()))
        except (OSError, ValueError):  # a reader must never see this: writes are atomic
            raise AssertionError(f"{p}: partial JSON seen while the generator runs")
    return n


def _check_consistent(out: Path) -> bop.BOPDataset:
    ds = bop.BOPDataset(out, split="train_synth")  # validates that every listed image has its files
    for i in range(len(ds)):
        rgb = ds.rgb(i)
        assert rgb.shape == (72, 96, 3)
        gts = ds.gt(i)
        info = ds.gt_info(i)
        assert info is not None and len(info) == len(gts)
        for g in gts:
            assert g.mask_visib is not None and g.mask_visib.shape == (72, 96)
            assert ds.mask(i, g.gt_id).shape == (72, 96)
    return ds


def _gt_by_image(ds: bop.BOPDataset) -> dict:
    return {key: [(g.obj_id, np.round(g.R, 6).tolist(), np.round(g.t, 4).tolist()) for g in ds.gt(i, load_masks=False)]
            for i, key in enumerate(ds.images)}


def test_synth_killed_halfway_is_consistent_and_resumes(tiny_bop, tmp_path):
    models = tiny_bop.root / "models"
    out = tmp_path / "killed"
    proc = _synth(models, out, N_IMAGES)
    try:
        deadline = time.monotonic() + 240
        while _listed(out) < N_IMAGES // 3:  # wait until a few images are on disk, then kill mid-run
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "generator too slow"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    partial = _check_consistent(out)
    assert 0 < len(partial) < N_IMAGES, len(partial)

    r = _synth(models, out, N_IMAGES, flush_every_s=20.0)  # the re-run completes the split
    assert r.wait(timeout=600) == 0, r.stderr.read().decode()[-2000:]
    done = _check_consistent(out)
    assert len(done) == N_IMAGES
    assert {k: v for k, v in _gt_by_image(done).items() if k in set(partial.images)} == _gt_by_image(partial)

    clean = tmp_path / "clean"  # the same split without interruption: identical ground truth
    r = _synth(models, clean, N_IMAGES, flush_every_s=20.0)
    assert r.wait(timeout=600) == 0
    assert _gt_by_image(bop.BOPDataset(clean, split="train_synth")) == _gt_by_image(done)


WRITER = """
import sys, json
from deep6dpose.evaluation.evaluate import write_report

class Report:  # what write_report needs of a DatasetReport, with a large JSON body
    def __init__(self, version):
        self.version = version
    def to_markdown(self):
        return f"| version | {self.version} |\\n"
    def to_json(self):
        return json.dumps({"version": self.version, "rows": [[self.version, i] for i in range(300000)]})
    def bop_rows(self):
        return []

v = 1
while True:
    write_report(Report(v), sys.argv[1])
    print(v, flush=True)
    v += 1
"""


def test_report_is_atomic_under_sigkill(tmp_path):
    out = tmp_path / "eval"
    rng = np.random.default_rng(0)
    seen = set()
    for trial in range(4):
        proc = subprocess.Popen([PY, "-c", WRITER, str(out)], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            proc.stdout.readline()  # one complete report exists
            time.sleep(float(rng.uniform(0.05, 1.0)))  # then kill at a random point of a later write
            proc.send_signal(signal.SIGKILL)
        finally:
            proc.kill()
            proc.wait()
        report = json.loads((out / "report.json").read_text())  # complete: parses, every row there
        assert len(report["rows"]) == 300000 and report["rows"][-1] == [report["version"], 299999]
        seen.add(report["version"])
        assert (out / "report.md").read_text().startswith("| version |")
    assert seen  # each kill left one complete version behind


def test_evaluate_killed_keeps_the_previous_report(tiny_bop, tmp_path):
    """The real CLI killed before it finishes: the report of the previous run is untouched."""
    import torch

    from deep6dpose.model.checkpoint import Checkpoint, save_checkpoint
    from deep6dpose.model.config import fast_config
    from deep6dpose.model.network import build_model

    torch.manual_seed(0)
    cfg = fast_config().replace(backbone_weights=None)
    ckpt = tmp_path / "m.safetensors"
    save_checkpoint(ckpt, Checkpoint(build_model(cfg, 3).state_dict(), cfg, [(1, "a"), (2, "b"), (3, "c")],
                                     dict(tiny_bop.models_info), tiny_bop.images[0]["K"], (120, 160)))
    out = tmp_path / "eval"
    out.mkdir()
    previous = json.dumps({"previous": True}, indent=1)
    (out / "report.json").write_text(previous)
    proc = subprocess.Popen([PY, "-m", "deep6dpose.cli.evaluate", "--checkpoint", str(ckpt), "--data",
                             str(tiny_bop.root), "--out", str(out), "--no-progress"], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.5)  # importing torch and loading the checkpoint: well before the report is written
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (out / "report.json").read_text() == previous
    # and an uninterrupted run replaces it with a complete report
    r = subprocess.run([PY, "-m", "deep6dpose.cli.evaluate", "--checkpoint", str(ckpt), "--data", str(tiny_bop.root),
                        "--out", str(out), "--no-progress"], env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "previous" not in json.loads((out / "report.json").read_text())
