"""The region refiner's class hypotheses and the network's low-score pass they need: with them off
(``class_score=0``, ``--no-class-hypotheses``) the heads run at the caller's threshold only, and the detections
refined are the ones ``refine=False`` returns; with them on the heads run down to ``class_score``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deep6dpose.inference import viewpoints
from deep6dpose.inference.verify import VerifyOptions

pytest.importorskip("moderngl")

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "assets" / "checkpoints" / "objects.safetensors"
SAMPLE = ROOT / "assets" / "samples" / "test" / "000000" / "rgb" / "000000.jpg"

pytestmark = pytest.mark.skipif(not BUNDLED.is_file() or not SAMPLE.is_file(),
                                reason="bundled checkpoint or sample not built yet")


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    """The bundled objects checkpoint with viewpoint models of 42 views (quick to build) in a private cache."""
    from deep6dpose.inference.predictor import Predictor

    mp = pytest.MonkeyPatch()
    mp.setattr(viewpoints, "DEFAULT_VIEWS", 42)
    try:
        return Predictor.from_checkpoint(BUNDLED, device="cpu", models=ROOT / "assets" / "objects",
                                         viewpoint_cache=tmp_path_factory.mktemp("viewpoints"))
    finally:
        mp.undo()


@pytest.fixture
def asked(predictor, monkeypatch):
    """The score thresholds the network is asked for, call by call."""
    seen: list[float] = []
    real = type(predictor).detect

    def spy(self, images, Ks, thr):
        seen.append(float(thr))
        return real(self, images, Ks, thr)

    monkeypatch.setattr(type(predictor), "detect", spy)
    return seen


def test_the_options_say_whether_class_hypotheses_are_on():
    assert VerifyOptions().class_hypotheses
    assert not VerifyOptions(class_score=0.0).class_hypotheses
    assert not VerifyOptions(max_classes=0).class_hypotheses


def test_without_class_hypotheses_the_network_runs_at_the_callers_threshold(predictor, asked, monkeypatch):
    thr = predictor.score_threshold
    plain = predictor(SAMPLE)
    assert asked == [pytest.approx(thr)]
    monkeypatch.setattr(predictor, "verify_options", VerifyOptions(class_score=0.0))
    refined = predictor(SAMPLE, refine=True)
    assert asked[-1] == pytest.approx(thr) and predictor.network_threshold(thr, True) == pytest.approx(thr)
    # the same detections, in the same order, only their poses refined (no label can change)
    assert [d.obj_id for d in refined] == [d.obj_id for d in plain]
    for p, r in zip(plain, refined):
        assert r.score == pytest.approx(p.score, abs=1e-5) and np.allclose(r.box, p.box, atol=0.05)
        assert r.hypothesis in ("regress", "pnp")
    again = predictor(SAMPLE)  # and the default path is as it was
    assert asked[-1] == pytest.approx(thr)
    assert [d.obj_id for d in again] == [d.obj_id for d in plain]
    assert all(np.allclose(a.t, p.t, atol=0.01) and np.allclose(a.R, p.R, atol=1e-5) for a, p in zip(again, plain))


def test_with_class_hypotheses_the_heads_run_down_to_their_score(predictor, asked, monkeypatch):
    monkeypatch.setattr(predictor, "verify_options", VerifyOptions(class_score=0.1))
    predictor(SAMPLE, refine=True)
    assert asked[-1] == pytest.approx(min(0.1, predictor.score_threshold))
    assert predictor.network_threshold(0.5, False) == 0.5
    assert predictor.network_threshold(0.5, "mask") == 0.5


def test_the_cli_flag_turns_the_class_hypotheses_off():
    from deep6dpose.cli.evaluate import build_parser, verify_options_of

    parse = build_parser().parse_args
    assert verify_options_of(parse(["--checkpoint", "c", "--data", "d", "--refine"])).class_hypotheses
    off = verify_options_of(parse(["--checkpoint", "c", "--data", "d", "--refine", "--no-class-hypotheses",
                                   "--region-option", "iterations=6"]))
    assert not off.class_hypotheses and off.region.iterations == 6
