"""scripts/figures.py compare: the average rows of evaluate reports drawn side by side."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def _report(path: Path, add_s: float) -> str:
    path.write_text(json.dumps({"average": {"add_s": add_s, "pose2d": 80.0, "proj5px": 10.0, "cm5deg5": 1.0,
                                            "median_re_deg": 20.0, "median_te_z_mm": 40.0}}))
    return str(path)


def _compare(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "figures.py"), "compare", *args],
                          capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)


def test_compare_draws_one_colour_per_report_and_names_a_bad_item(tmp_path):
    a, b = _report(tmp_path / "a.json", 15.0), _report(tmp_path / "b.json", 3.0)
    out = tmp_path / "cmp.png"
    proc = _compare("--report", f"ours={a}", "--report", f"paper={b}", "--title", "t", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    bgr = cv2.imread(str(out))
    assert bgr is not None, f"{out} is not a readable image"
    img = bgr[:, :, ::-1]
    assert img.shape[1] > 1000
    for colour in ((31, 119, 180), (255, 127, 14)):  # matplotlib's C0 and C1: one bar colour per report
        assert (np.abs(img.astype(int) - colour).sum(axis=2) < 10).sum() > 500
    bad = _compare("--report", a, "--out", str(tmp_path / "x.png"))
    assert bad.returncode != 0 and "expected LABEL=PATH/report.json" in bad.stderr


def test_refine_figure_shows_a_network_pose_beside_its_refined_one(tmp_path):
    out = tmp_path / "refine.png"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "figures.py"), "refine", "--checkpoint",
                           str(ROOT / "assets" / "checkpoints" / "objects.safetensors"), "--data",
                           str(ROOT / "assets" / "samples"), "--split", "test", "--n", "1", "--out", str(out)],
                          capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)
    assert proc.returncode == 0, proc.stderr
    img = cv2.imread(str(out))
    assert img is not None and img.shape[:2] == (240, 2 * 240)  # one detection: its network pose, then refined
    left, right = img[:, :240].astype(int), img[:, 240:].astype(int)
    assert np.abs(left - right).sum(axis=2).astype(bool).mean() > 0.001  # its box and outline moved
