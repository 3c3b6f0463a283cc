"""The bundled samples (``assets/samples``) are renders of today's generator: their recorded options are the defaults."""

from __future__ import annotations

import json
from pathlib import Path

from deep6dpose.synth.generator import SynthOptions

SAMPLES = Path(__file__).resolve().parents[2] / "assets" / "samples"


def test_the_bundled_samples_were_made_with_todays_generator_defaults():
    record = json.loads((SAMPLES / "synth_test.json").read_text(encoding="utf-8"))
    # every option the samples were made with is today's default: no option set by hand, none dropped since
    assert record["options"] == SynthOptions().to_json()
    assert record["models"] == sorted(p.name for p in (SAMPLES / "models").glob("obj_*.ply"))


def test_the_bundled_samples_hold_the_images_the_record_names():
    scene = SAMPLES / "test" / "000000"
    gt = json.loads((scene / "scene_gt.json").read_text(encoding="utf-8"))
    assert len(gt) == len(list((scene / "rgb").iterdir())) == 8
