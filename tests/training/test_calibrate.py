"""Choosing the score threshold on validation data: the sweep it rests on is exact (a run at a threshold reports
what the sweep of a low-threshold run says), the choice follows the objective, and the calibrated checkpoint
differs from its source only in the threshold and the record of how it was chosen."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import K_TINY, H, W, make_tiny_bop, write_untrained_checkpoint
from deep6dpose.cli import calibrate as CC
from deep6dpose.training import calibrate as C
from deep6dpose.model.checkpoint import load_checkpoint
from deep6dpose.data.bop import BOPDataset
from deep6dpose.errors import InputError
from deep6dpose.evaluation.evaluate import evaluate_dataset, sweep_thresholds
from deep6dpose.model.provenance import portable_summary
from deep6dpose.geometry import so3_exp
from deep6dpose.inference.predictor import Predictor
from deep6dpose.structures import Detection


class NoisyPredictor:
    """Ground truth with seeded random scores, some poses perturbed, some instances missed and extra false
    positives (shifted boxes), honouring ``score_threshold`` as a network would."""

    def __init__(self, dataset):
        self.dataset = dataset
        self.index = {hashlib.sha1(dataset.rgb(i).tobytes()).hexdigest(): i for i in range(len(dataset.images))}

    def __call__(self, image, K=None, score_threshold=None):
        i = self.index[hashlib.sha1(image.tobytes()).hexdigest()]
        rng = np.random.default_rng(i)
        dets = []
        for g in self.dataset.gt(i):
            if g.box[2] <= g.box[0] or rng.random() < 0.15:
                continue
            R = g.R @ so3_exp(rng.normal(scale=0.3, size=3)) if rng.random() < 0.5 else g.R
            dets.append(Detection(g.obj_id, "x", float(rng.random()), g.box.copy(), None, R, g.t.copy()))
            for _ in range(rng.integers(0, 3)):  # false positives: the box moved well off the object
                box = g.box + np.array([1, 0, 1, 0]) * (g.box[2] - g.box[0]) * 1.5
                dets.append(Detection(g.obj_id, "x", float(rng.random()), box, None, g.R, g.t))
        thr = 0.0 if score_threshold is None else score_threshold
        return sorted((d for d in dets if d.score >= thr), key=lambda d: -d.score)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_bop(tmp_path_factory.mktemp("calibrate") / "tiny")


def test_the_sweep_of_a_low_threshold_run_equals_runs_at_each_threshold(tiny):
    ds = BOPDataset(tiny.root)
    pred = NoisyPredictor(ds)
    low = evaluate_dataset(pred, ds, score_threshold=0.05, min_visib_fract=0.0, progress=False)
    taus = sweep_thresholds(0.05)
    sweep = low.score_sweep(taus)
    assert [r["score_threshold"] for r in sweep] == list(taus)
    assert len({r["tp"] for r in sweep}) > 2 and len({r["fp"] for r in sweep}) > 2  # the data exercise the sweep
    for row in sweep:
        direct = evaluate_dataset(pred, ds, score_threshold=row["score_threshold"], min_visib_fract=0.0, progress=False)
        avg = direct.average_row()
        assert row["det_f1"] == pytest.approx(avg["det_f1_50"])
        assert row["pose2d"] == pytest.approx(avg["pose2d"]) and row["add_s"] == pytest.approx(avg["add_s"])
        assert row["tp"] == sum(o["tp_fp_fn"]["box@0.5"][0] for o in direct.object_rows())
        assert row["fp"] == avg["n_fp"] and row["n_gt"] == avg["n_gt"]


def test_the_report_carries_the_sweep_when_asked(tiny):
    ds = BOPDataset(tiny.root)
    report = evaluate_dataset(NoisyPredictor(ds), ds, score_threshold=0.3, min_visib_fract=0.0, progress=False)
    assert "By score threshold" not in report.to_markdown() and "score_sweep" not in report.to_dict()
    report.sweep_thresholds = sweep_thresholds(0.3)
    assert report.sweep_thresholds[0] == 0.3 and min(report.sweep_thresholds[1:]) > 0.3
    md = report.to_markdown()
    assert "By score threshold" in md and "| 0.30 |" in md and "| 0.95 |" in md and "| 0.20 |" not in md
    assert report.to_dict()["score_sweep"] == report.score_sweep(report.sweep_thresholds)


def test_choose_threshold_takes_the_best_objective_and_the_lower_threshold_on_ties():
    sweep = [{"score_threshold": t, "det_f1": f, "add_s": a}
             for t, f, a in [(0.05, 0.2, 30.0), (0.5, 0.6, 28.0), (0.7, 0.6, 20.0), (0.9, 0.4, None)]]
    assert C.choose_threshold(sweep)["score_threshold"] == 0.5
    assert C.choose_threshold(sweep, "add_s")["score_threshold"] == 0.05
    with pytest.raises(InputError, match="objective"):
        C.choose_threshold(sweep, "f1")
    with pytest.raises(InputError, match="no ground truth"):
        C.choose_threshold([{"score_threshold": 0.5, "det_f1": None, "add_s": None}])


def test_calibrated_checkpoint_changes_only_the_threshold(tiny, tmp_path, monkeypatch):
    ds = BOPDataset(tiny.root)
    src = write_untrained_checkpoint(tmp_path / "in.safetensors", [(o, f"cube{o}") for o in ds.obj_ids],
                                     ds.models_info, K_TINY, (H, W), summary={"iterations": 7})
    # The network is untrained; the noisy predictor stands in for it so that the sweep has a clear optimum.
    monkeypatch.setattr(C, "_predictor", lambda ckpt, device: NoisyPredictor(ds))
    out = tmp_path / "out.safetensors"
    record = C.calibrate(src, tiny.root, out, progress=False)
    best = max(r["det_f1"] for r in record["sweep"])
    assert record["value"] == min(r["score_threshold"] for r in record["sweep"] if r["det_f1"] == best)
    assert record["value"] > 0.05 and record["previous"] == 0.5 and record["num_images"] == len(ds.images)
    a, b = load_checkpoint(src), load_checkpoint(out)
    assert b.config == a.config.replace(box_score_thresh=record["value"])
    # the stored record is the returned one with its paths made portable (deep6dpose.model.provenance)
    assert b.summary == portable_summary({**a.summary, "score_threshold": record})
    assert a.state_dict.keys() == b.state_dict.keys()
    assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)
    assert Predictor(b).score_threshold == record["value"]


def test_calibrate_runs_the_real_network_end_to_end(tiny, tmp_path):
    ds = BOPDataset(tiny.root)
    src = write_untrained_checkpoint(tmp_path / "in.safetensors", [(o, f"cube{o}") for o in ds.obj_ids],
                                     ds.models_info, K_TINY, (H, W))
    r = subprocess.run([sys.executable, "-m", "deep6dpose.cli.calibrate", "--checkpoint", str(src), "--data",
                        str(tiny.root), "--out", str(tmp_path / "out.safetensors"), "--no-progress"],
                       capture_output=True, text=True, cwd=Path(__file__).resolve().parents[2], timeout=300)
    assert r.returncode == 0, r.stderr
    assert "| score threshold |" in r.stdout and "score threshold 0.5 ->" in r.stdout
    record = load_checkpoint(tmp_path / "out.safetensors").summary["score_threshold"]
    assert [row["score_threshold"] for row in record["sweep"]] == list(sweep_thresholds(C.LOW))
    marked = [line for line in r.stdout.splitlines() if "**<-**" in line]
    assert len(marked) == 1 and marked[0].startswith(f"| {record['value']:.2f} **<-** |")


def test_cli_errors_name_the_argument(tmp_path, capsys):
    assert CC.main(["--checkpoint", str(tmp_path / "none.safetensors"), "--data", str(tmp_path), "--out", "x"]) == 2
    assert "none.safetensors" in capsys.readouterr().err
    (tmp_path / "c.safetensors").write_bytes(b"x")
    assert CC.main(["--checkpoint", str(tmp_path / "c.safetensors"), "--data", str(tmp_path / "nodir"), "--out", "x"]) == 2
    assert "--data" in capsys.readouterr().err
    assert CC.main(["--checkpoint", str(tmp_path / "c.safetensors"), "--data", str(tmp_path), "--out", "x",
                   "--max-images", "0"]) == 2
    assert "--max-images" in capsys.readouterr().err
