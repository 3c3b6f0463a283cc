"""deep6dpose.evaluation.error_budget: swapping the ground truth into one pose component gives the known recalls.

A predictor with one known error per instance (depth along the ray, a rotation, a symmetry rotation, a miss) is
evaluated on test_evaluate's tiny BOP dataset with the real ``evaluate`` CLI; the budget is read back from its files.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import rot
from deep6dpose.evaluation import error_budget as B
from deep6dpose.cli import error_budget as BC
from deep6dpose.cli import evaluate as E
from deep6dpose.data import bop
from deep6dpose.structures import Detection
import test_evaluate


tiny_bop = test_evaluate.tiny_bop  # the fixture: test_evaluate's tiny BOP dataset


class KnownErrors:
    """Ground truth with one error per instance: (image, gt_id) -> "depth" | "rotation" | "symmetry" | "miss"."""

    classes = [(1, "brick"), (2, "can")]
    ERRORS = {(0, 0): "depth", (0, 1): "rotation", (0, 2): "symmetry", (1, 0): "miss"}

    def __init__(self, dataset):
        self.dataset = dataset
        self.index = {self.dataset.rgb(i).tobytes(): i for i in range(len(dataset.images))}

    def __call__(self, image, K=None, score_threshold=None):
        i, dets = self.index[image.tobytes()], []
        for g in self.dataset.gt(i):
            err = self.ERRORS.get((i, g.gt_id))
            if err == "miss" or g.box[2] <= g.box[0]:
                continue
            R, t = g.R.copy(), g.t.copy()
            if err == "depth":
                t = t * 1.2  # 20 % too far, on the true viewing ray
            elif err == "rotation":
                R = R @ rot("x", 90.0)
            elif err == "symmetry":
                R = R @ rot("z", 90.0)  # the can is symmetric about its z axis: ADI is 0
            dets.append(Detection(g.obj_id, "x", 1.0 - 0.01 * g.gt_id, g.box.copy(), g.mask_visib, R, t))
        return dets


def run_eval(tiny_bop, tmp_path, monkeypatch):
    ds = bop.BOPDataset(tiny_bop, split="test")
    monkeypatch.setattr(E, "_load_predictor", lambda path, device, nms=None, pose_source=None, overrides=(): KnownErrors(ds))
    ckpt = tmp_path / "model.safetensors"
    ckpt.write_bytes(b"not read")
    out = tmp_path / "eval"
    assert E.main(["--checkpoint", str(ckpt), "--data", str(tiny_bop), "--split", "test", "--out", str(out),
                   "--no-progress"]) == 0
    return out


def test_each_swap_repairs_exactly_its_own_error(tiny_bop, tmp_path, monkeypatch, capsys):
    out = run_eval(tiny_bop, tmp_path, monkeypatch)
    capsys.readouterr()
    assert BC.main(["--eval", str(out), "--data", str(tiny_bop), "--split", "test", "--out", str(tmp_path / "b.json")]) == 0
    printed = capsys.readouterr().out
    budget = json.loads((tmp_path / "b.json").read_text())
    assert budget["n_gt"] == 5 and budget["n_matched"] == 4  # the 5 %-visible brick is ignored, the can missed
    brick, can = budget["per_object"]["1"], budget["per_object"]["2"]
    third = 100 / 3
    # bricks: one 20 % too far, one rotated by 90 deg, one exact
    assert brick == pytest.approx({"predicted": third, "gt_rotation": 2 * third, "gt_translation": 2 * third,
                                   "gt_depth": 2 * third, "gt_rotation_and_depth": 100.0})
    # cans: one rotated about its symmetry axis (ADI 0: passes as predicted), one missed (fails whatever is swapped)
    assert can == {k: 50.0 for k in B.SWAPS}
    report = json.loads((out / "report.json").read_text())
    assert budget["recall"]["predicted"] == pytest.approx(report["average"]["add_s"])
    assert budget["recall"]["gt_depth"] == pytest.approx((2 * third + 50) / 2)
    assert "| gt_depth | 66.7 | 50.0 | 58.3 |" in printed and "| pose used | brick | can | average |" in printed


def test_a_report_of_another_run_or_dataset_is_refused_by_name(tiny_bop, tmp_path, monkeypatch, capsys):
    out = run_eval(tiny_bop, tmp_path, monkeypatch)
    capsys.readouterr()
    report = json.loads((out / "report.json").read_text())
    row = next(r for r in report["gt_rows"] if r["det_index"] is not None)
    row["add_s"] += 5.0
    (out / "report.json").write_text(json.dumps(report))
    assert BC.main(["--eval", str(out), "--data", str(tiny_bop), "--split", "test"]) == 2
    assert "in the report: --data is not the evaluated dataset" in capsys.readouterr().err
    (out / "report.json").unlink()
    assert BC.main(["--eval", str(out), "--data", str(tiny_bop), "--split", "test"]) == 2
    assert f"--eval {out}: cannot read report.json" in capsys.readouterr().err


def test_swapped_poses_keep_the_viewing_ray():
    R, t = rot("y", 10.0), np.array([30.0, -20.0, 500.0])
    R_gt, t_gt = np.eye(3), np.array([33.0, -21.0, 550.0])
    s = B.swapped_poses(R, t, R_gt, t_gt)
    assert set(s) == set(B.SWAPS)
    Rd, td = s["gt_depth"]
    assert Rd is R and td[2] == pytest.approx(550.0) and np.allclose(td[:2] / td[2], t[:2] / t[2])
    assert s["gt_rotation_and_depth"][0] is R_gt and np.allclose(s["gt_rotation_and_depth"][1], td)


def test_an_empty_report_gives_an_empty_budget():
    budget = B.error_budget([], [], {}, {})
    assert budget["n_gt"] == 0 and budget["recall"] == dict.fromkeys(B.SWAPS)
    assert "| predicted | n/a |" in B.budget_markdown(budget)
