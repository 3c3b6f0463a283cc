"""scripts/refine_table.sh on the bundled samples: two images, the network and the mask fit (the region variants
need the viewpoint models, whose build is tested in tests/test_region.py), a table row per variant, each variant's
report, and the command that made them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CKPT = REPO / "assets" / "checkpoints" / "objects.safetensors"
SAMPLES = REPO / "assets" / "samples"

pytestmark = pytest.mark.slow


@pytest.mark.skipif(not CKPT.is_file(), reason="the bundled objects checkpoint is not in this checkout")
def test_refine_table_writes_the_table_the_reports_and_the_command(tmp_path):
    out = tmp_path / "table"
    env = {**os.environ, "PYTHON": sys.executable}
    proc = subprocess.run(["bash", str(REPO / "scripts" / "refine_table.sh"), str(CKPT), str(SAMPLES), "test", str(out),
                           "--max-images", "2", "--variants", "network", "mask", "--write-every", "1"],
                          capture_output=True, text=True, timeout=600, cwd=REPO, env=env, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:] + (out / "progress.log").read_text()[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["images"] == 2 and [r["variant"] for r in summary["rows"]] == ["network", "mask"]
    net, mask = summary["rows"]
    assert net["det_f1_50"] is not None and net["det_f1_50"] == pytest.approx(mask["det_f1_50"], abs=1e-9)
    assert net["ms_per_image"] > 0 and mask["refine_ms_per_detection"] > 0
    md = (out / "summary.md").read_text()
    assert "| network |" in md and "| mask |" in md and "2 images" in md
    assert "| network |" in proc.stdout  # the table is printed too
    for v in ("network", "mask"):
        assert (out / v / "report.md").is_file() and (out / v / "results.csv").is_file()
    cmd = (out / "command.txt").read_text()
    assert "compare_refinement.py" in cmd and "--max-images 2" in cmd and "OMP_NUM_THREADS=1" in cmd
    assert (out / "progress.log").read_text().strip().splitlines()[-1] == "2/2"


def test_refine_table_without_its_arguments_says_how_to_call_it():
    proc = subprocess.run(["bash", str(REPO / "scripts" / "refine_table.sh"), "only-one"], capture_output=True,
                          text=True, timeout=60, check=False)
    assert proc.returncode == 2 and "usage: bash scripts/refine_table.sh CHECKPOINT DATA SPLIT OUT" in proc.stderr
