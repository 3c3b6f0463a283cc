"""The sensitivity table: renders per rendering change, the bundled checkpoint on each, one row per change."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deep6dpose.errors import InputError
from deep6dpose.evaluation.sensitivity import (CHANGES, FINDING_DROP, RenderingChange, SensitivityRow,
                                               run_sensitivity, sensitivity_markdown)

ROOT = Path(__file__).resolve().parents[2]
OBJECTS = ROOT / "assets" / "objects"
CKPT = ROOT / "assets" / "checkpoints" / "objects.safetensors"


def test_every_change_names_real_generator_options():
    from deep6dpose.synth.generator import SynthOptions

    assert CHANGES[0].options == {}  # the reference row is today's defaults
    assert len({c.key for c in CHANGES}) == len(CHANGES)
    for c in CHANGES[1:]:
        opts = SynthOptions(**dict(c.options))
        assert any(getattr(opts, k) != getattr(SynthOptions(), k) for k in c.options), c.key


@pytest.mark.slow
def test_the_cli_writes_the_table_on_two_images_per_row(tmp_path, capsys):
    pytest.importorskip("moderngl")
    from deep6dpose.cli.sensitivity import main

    rc = main(["--pair", str(CKPT), str(OBJECTS), "--out", str(tmp_path), "--num-images", "2",
               "--changes", "coarse_meshes", "--no-progress"])
    assert rc == 0
    records = json.loads((tmp_path / "sensitivity.json").read_text())
    assert [r["change"] for r in records] == ["defaults", "coarse_meshes"]
    assert all(r["n_images"] == 2 and r["n_gt"] > 0 for r in records)
    # the renders of each change are really made with its options
    rec = json.loads((tmp_path / "renders" / "objects" / "coarse_meshes" / "synth_test.json").read_text())
    assert rec["options"]["max_faces"] == 4000 and rec["options"].get("decimation_iou", 0.0) == 0.0
    table = (tmp_path / "sensitivity.md").read_text()
    assert table.count("\n| `objects` |") == 2 and "mesh detail" in table
    assert capsys.readouterr().out == table


def test_a_drop_beyond_the_bar_is_marked_as_a_finding():
    base = RenderingChange("defaults", "ref")
    worse = RenderingChange("x", "worse")
    same = RenderingChange("y", "about the same")
    rows = [SensitivityRow("c", base, 2, 10, 90.0, 80.0, 20.0),
            SensitivityRow("c", worse, 2, 10, 90.0 - FINDING_DROP - 0.5, 70.0, 15.0),
            SensitivityRow("c", same, 2, 10, 90.0 - FINDING_DROP + 0.5, 79.0, 19.0)]
    lines = sensitivity_markdown(rows).splitlines()
    assert "**finding**" in lines[3] and "(-2.5)" in lines[3] and "**finding**" not in lines[4]


def test_bad_arguments_are_refused_by_name(tmp_path):
    with pytest.raises(InputError, match="not found"):
        run_sensitivity([(tmp_path / "missing.safetensors", OBJECTS)], tmp_path, 2)
    with pytest.raises(InputError, match="num-images"):
        run_sensitivity([(CKPT, OBJECTS)], tmp_path, 0)
    with pytest.raises(InputError, match="no SynthOptions field"):
        run_sensitivity([(CKPT, OBJECTS)], tmp_path, 1, changes=[RenderingChange("bad", "bad", {"nope": 1})],
                        predictor_factory=lambda p: None)
