"""The sidebar's refinement switch with ``streamlit.testing.v1.AppTest``: on by default when the checkpoint's object
models are found, the region refiner (``refine=True``) on the Predict, Ground-truth and Evaluate pages, and off
again gives the network's poses; without models (or with a predictor that cannot refine) it is off and disabled."""

from __future__ import annotations

import pytest

from deep6dpose.app import evaluation
from app_testing import (BUNDLED_CHECKPOINT, BUNDLED_SAMPLES, FakePredictor, _app, _bundled_app_on_first_sample,
                         _texts, fake, sample_dataset)

BUNDLED = pytest.mark.skipif(not BUNDLED_CHECKPOINT.is_file()
                             or not any(BUNDLED_SAMPLES.glob("*/[0-9]*/scene_gt.json")),
                             reason="bundled checkpoint or samples not built yet")


@pytest.fixture
def refine_calls(monkeypatch):
    """The ``refine`` argument of every call of the real Predictor, in order."""
    from deep6dpose.inference.predictor import Predictor

    calls: list = []
    real = Predictor.__call__

    def spy(self, image, K=None, score_threshold=None, refine=None, object_points=None):
        calls.append(refine)
        return real(self, image, K, score_threshold, refine, object_points)

    monkeypatch.setattr(Predictor, "__call__", spy)
    return calls


@BUNDLED
def test_the_switch_is_on_by_default_with_the_bundled_models_and_off_gives_the_network_poses(monkeypatch,
                                                                                            refine_calls):
    at = _bundled_app_on_first_sample(monkeypatch)
    assert not at.exception and not at.error, _texts(at.error)
    box = at.checkbox(key="refine")
    assert box.value is True and not box.disabled
    refined = at.dataframe[0].value
    assert {"refined", "hypothesis", "verification"} <= set(refined.columns)
    assert refined["hypothesis"].notna().all() and (refined["refined"] == "yes").any()
    assert refine_calls and set(refine_calls) == {"region"}
    at.checkbox(key="refine").uncheck().run()
    assert not at.exception and not at.error, _texts(at.error)
    plain = at.dataframe[0].value
    assert not {"hypothesis", "verification", "refined"} & set(plain.columns)
    assert refine_calls[-1] is None
    # the refiner keeps the detections (the bundled sample's boxes are all of modelled objects) and moves poses
    assert len(plain) == len(refined)
    assert ((refined["t_z (mm)"] - plain["t_z (mm)"]).abs() > 0.15).any()
    # switched off, it stays off on the other pages; on again there, it refines there
    at.switch_page("pages/ground_truth.py").run()
    assert not at.exception and not at.error, _texts(at.error)
    assert at.checkbox(key="refine").value is False and refine_calls[-1] is None
    at.checkbox(key="refine").check().run()
    assert not at.exception and not at.error, _texts(at.error)
    assert refine_calls[-1] == "region"


def _run_evaluation(at) -> None:
    """Click Run on the Evaluate page and wait for its background job, which must end without an error."""
    at.button(key="eval_run").click().run()
    job = at.session_state["_eval_job"] if "_eval_job" in at.session_state else None
    if job is not None:
        assert job.wait(300)
        at.run()
    assert not at.exception and not at.error, _texts(at.error)


@BUNDLED
def test_the_evaluate_page_refines_while_the_switch_is_on(monkeypatch, refine_calls):
    at = _bundled_app_on_first_sample(monkeypatch)
    at.switch_page("pages/evaluate.py").run()
    assert at.checkbox(key="refine").value is True
    at.number_input(key="eval_max").set_value(1).run()
    n = len(refine_calls)
    _run_evaluation(at)
    assert refine_calls[n:] == ["region"]
    at.checkbox(key="refine").uncheck().run()
    _run_evaluation(at)
    assert refine_calls[-1] is None


def test_without_a_predictor_that_can_refine_the_switch_is_off_and_disabled(fake):
    at = _app()
    box = at.checkbox(key="refine_unavailable")
    assert box.value is False and box.disabled
    assert not [c for c in at.checkbox if c.key == "refine"]


def test_a_refining_predictor_passes_refine_and_is_the_predictor_otherwise():
    fp = FakePredictor()
    seen = []

    class Recording(FakePredictor):
        def __call__(self, image, K=None, score_threshold=None, refine=None):
            seen.append((refine, score_threshold))
            return []

    wrapped = evaluation.RefiningPredictor(Recording(), "region")
    assert wrapped(None, K=None, score_threshold=0.5) == [] and seen == [("region", 0.5)]
    assert wrapped.names == fp.names and wrapped.score_threshold == fp.score_threshold
