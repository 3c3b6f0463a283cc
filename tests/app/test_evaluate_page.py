"""The Evaluate page with ``streamlit.testing.v1.AppTest``: a run over a BOP folder, its report, the worst images,
progress and cancel, results kept across reloads.
"""

from __future__ import annotations

import json
import threading

from deep6dpose.app import evaluation
from app_testing import FakePredictor, _app, _texts, fake, sample_dataset


def _objects(at):
    """The per-object table (a dataframe, the "average" row last), or None."""
    tables = [d.value for d in at.dataframe if "ADD(-S) %" in d.value.columns and "object" in d.value.columns
              and "GT" in d.value.columns and "matched" in d.value.columns]
    return tables[0] if tables else None


def _evaluate(at, timeout: float = 120.0):
    """Click Run, wait for the background run to end, then rerun the page to show its result."""
    at.button(key="eval_run").click().run()
    assert not at.exception, at.exception
    if "_eval_job" in at.session_state:
        assert at.session_state["_eval_job"].wait(timeout)
        at.run()
    assert not at.exception, at.exception
    return at


class _Gate:
    """Holds the fake predictor's first call until released, and says when it has begun."""

    def __init__(self, fake, monkeypatch):
        self.entered, self.release = threading.Event(), threading.Event()
        one = FakePredictor.__call__

        def gated(predictor, image, K=None, score_threshold=None):
            if predictor.calls == 0:
                self.entered.set()
                assert self.release.wait(60), "the test never released the predictor"
            return one(predictor, image, K, score_threshold)

        monkeypatch.setattr(FakePredictor, "__call__", gated)


def test_a_widget_change_during_an_evaluation_does_not_cancel_it(fake, monkeypatch):
    gate = _Gate(fake, monkeypatch)
    at = _app()
    at.switch_page("pages/evaluate.py").run()
    at.button(key="eval_run").click().run()
    assert gate.entered.wait(30)
    assert any("Evaluating: 0 / 2 images" in p.proto.text for p in at.get("progress"))
    at.radio(key="eval_protocol").set_value("the best per object").run()  # what used to cancel the run
    at.number_input(key="eval_max").set_value(5).run()
    assert not at.exception and not [t for t in _texts(at.warning) if "cancelled" in t]
    job = at.session_state["_eval_job"]
    assert not job.finished() and not job.cancelled
    gate.release.set()
    assert job.wait(60)
    at.run()
    assert not at.exception and not at.error, _texts(at.error)
    assert fake.calls == 2 and any(t.endswith(": 2 images, " + t.rsplit(", ", 1)[1]) for t in _texts(at.subheader))
    assert list(_objects(at)["object"])[:2] == ["cube (1)", "block (2)"]


def test_cancel_keeps_the_images_scored_as_a_partial_result_with_its_count(fake, monkeypatch, sample_dataset):
    gate = _Gate(fake, monkeypatch)
    at = _app()
    at.switch_page("pages/evaluate.py").run()
    at.button(key="eval_run").click().run()
    assert gate.entered.wait(30)
    at.button(key="eval_cancel").click().run()  # while image 1 of 2 is in progress
    job = at.session_state["_eval_job"]
    assert job.cancelled
    gate.release.set()
    assert job.wait(60)
    at.run()
    assert not at.exception and not at.error, _texts(at.error)
    (w,) = [t for t in _texts(at.warning) if "cancelled" in t]
    assert w.startswith("Evaluation cancelled after 1 of 2 images")
    assert any("partial result, 1 of 2 images" in t for t in _texts(at.subheader)), _texts(at.subheader)
    (worst,) = [d for d in at.dataframe if "false pos." in d.value.columns]
    assert list(worst.value["im_id"]) == [0] and fake.calls == 1
    # A new run clears the partial result while it goes on.
    gate2 = _Gate(fake, monkeypatch)
    fake.calls = 0
    at.button(key="eval_run").click().run()
    assert gate2.entered.wait(30)
    assert not [t for t in _texts(at.subheader) if "images" in t] and not at.dataframe
    gate2.release.set()
    assert at.session_state["_eval_job"].wait(60)
    at.run()
    assert any(t.startswith(f"{sample_dataset.name}: 2 images") for t in _texts(at.subheader))


def test_the_background_run_scores_as_one_evaluate_dataset_call(sample_dataset):
    from deep6dpose.data.bop import BOPDataset
    from deep6dpose.evaluation.evaluate import evaluate_dataset

    ds = BOPDataset(sample_dataset)
    whole = evaluate_dataset(FakePredictor(), ds, progress=False)
    job = evaluation.EvaluationJob(FakePredictor(), ds, 2, ("k",), {"path": "x", "split": None}).start()
    assert job.wait(60) and job.error is None and job.done == 2
    got = job.snapshot()
    assert got.to_markdown() == whole.to_markdown()


def test_evaluate_page_runs_and_offers_report(fake, sample_dataset):
    at = _app()
    at.switch_page("pages/evaluate.py").run()
    assert at.text_input(key="eval_path").value == str(sample_dataset)
    _evaluate(at)
    assert not at.exception and not at.error, _texts(at.error)
    table = _objects(at)
    assert list(table["object"]) == ["cube (1)", "block (2)", "average"]  # the table's order: obj_id
    assert list(table.columns[:4]) == ["object", "GT", "matched", "FP"]  # the key columns first
    assert not [t for t in _texts(at.markdown) if "|---|" in t]  # no Markdown table for data
    assert fake.calls == 2  # both images
    labels = [b.proto.label for b in at.get("download_button")]
    assert labels == ["Report (Markdown)", "Report (JSON)", "BOP results CSV"]
    (chart,) = at.get("arrow_vega_lite_chart") or at.get("vega_lite_chart")  # the per-object bar chart
    # ... its bars in the table's order (obj_id), not sorted by name ("block" < "cube"), labelled as the table.
    spec = json.loads(chart.proto.spec)
    assert spec["encoding"]["x"].get("sort", "default") is None, spec["encoding"]["x"]
    from streamlit.dataframe_util import convert_arrow_bytes_to_pandas_df

    data = convert_arrow_bytes_to_pandas_df(chart.proto.datasets[0].data.data if chart.proto.datasets
                                            else chart.proto.data.data)
    labels = list(dict.fromkeys(str(v) for v in data.iloc[:, 0]))
    assert labels == ["cube (1)", "block (2)"], data.head()


def test_evaluate_page_bop_targets_score_only_the_listed_images_and_objects(fake, sample_dataset):
    at = _app()
    at.switch_page("pages/evaluate.py").run()
    at.radio(key="eval_protocol").set_value("BOP targets").run()
    _evaluate(at)
    (err,) = _texts(at.error)
    assert str(sample_dataset / "test_targets_bop19.json") in err and "not found" in err
    (sample_dataset / "test_targets_bop19.json").write_text(json.dumps(
        [{"scene_id": 5, "im_id": 0, "obj_id": 1, "inst_count": 1}]))
    _evaluate(at)
    (err,) = _texts(at.error)
    assert "test_targets_bop19.json: lists none of the 2 images" in err
    assert fake.calls == 0
    # image 0 asks for the cube; image 1 only for the block, so neither the cube the fake finds there nor that
    # image's cube counts
    (sample_dataset / "test_targets_bop19.json").write_text(json.dumps(
        [{"scene_id": 0, "im_id": 0, "obj_id": 1, "inst_count": 1},
         {"scene_id": 0, "im_id": 1, "obj_id": 2, "inst_count": 1}]))
    _evaluate(at)
    assert not at.exception and not at.error, _texts(at.error)
    assert fake.calls == 2
    cube = _objects(at).set_index("object").loc["cube (1)"]
    assert (cube["GT"], cube["matched"], cube["FP"]) == (1, 1, 0)  # without targets: 2, 2, 0
    # with only image 1 listed, only image 1 is read
    (sample_dataset / "test_targets_bop19.json").write_text(json.dumps(
        [{"scene_id": 0, "im_id": 1, "obj_id": 1, "inst_count": 1}]))
    _evaluate(at)
    assert fake.calls == 3 and any(t.endswith(": 1 images, " + t.rsplit(", ", 1)[1]) for t in _texts(at.subheader))


def test_progress_dataset_reports_each_image():
    class DS:
        def __init__(self):
            self.images = [(0, 0), (0, 1), (0, 2)]
            self.names = {1: "x"}

        def rgb(self, i):
            return i

    seen = []
    wrapped = evaluation.ProgressDataset(DS(), lambda i, n: seen.append((i, n)))
    assert [wrapped.rgb(i) for i in range(3)] == [0, 1, 2] and seen == [(0, 3), (1, 3), (2, 3)]
    assert wrapped.names == {1: "x"} and len(wrapped) == 3


def test_evaluate_worst_images_open_in_the_ground_truth_page_and_results_survive_a_reload(fake, sample_dataset):
    at = _app()
    at.switch_page("pages/evaluate.py").run()
    _evaluate(at)
    assert not at.exception and not at.error, _texts(at.error)
    (worst,) = [d for d in at.dataframe if "false pos." in d.value.columns]
    assert list(worst.value["im_id"]) == [0, 1] and list(worst.value["missed"]) == [1, 1]  # T2 is never found
    assert list(worst.value["found"]) == [1, 1]
    pick = at.selectbox(key="eval_worst_pick")
    pick.set_value(1).run()
    at.button(key="eval_open").click().run()
    assert not at.exception, at.exception
    # Now on the Ground-truth page, the evaluated folder's image 1 beside its ground truth.
    assert at.radio(key="gt_source").value == "Local BOP folder"
    assert at.text_input(key="gt_path").value == str(sample_dataset)
    assert at.selectbox(key="local_im").value == 1
    (summary,) = [t for t in _texts(at.markdown) if "ground-truth instances matched" in t]
    assert summary.startswith("**test/000000/000001**"), summary

    # A new session (a reloaded page) with the same inputs finds the last result without running again.
    calls = fake.calls
    again = _app()
    again.switch_page("pages/evaluate.py").run()
    assert fake.calls == calls
    assert any("kept across page reloads" in t for t in _texts(again.caption))
    assert _objects(again) is not None
    # Other inputs: no stale result.
    again.number_input(key="eval_max").set_value(1).run()
    assert not any("kept across page reloads" in t for t in _texts(again.caption))
    assert _objects(again) is None


def test_eta_text_and_image_rows_worst_first():
    from deep6dpose.metrics import DatasetReport, FPRow, GTRow, ImageResult

    assert evaluation.eta_text(0, 10, 0.0) == "0 / 10 images"
    assert evaluation.eta_text(2, 10, 4.0) == "2 / 10 images, 16 s left"
    assert evaluation.eta_text(1, 100, 10.0) == "1 / 100 images, 16.5 min left"
    assert evaluation.eta_text(10, 10, 9.0) == "10 / 10 images"

    def row(im, matched, ok, te=10.0):
        return GTRow(0, im, 1, 0, 1.0, 10.0, "add", det_index=0 if matched else None, te=te if matched else None,
                     add_pass=ok)

    report = DatasetReport(names={1: "a"})
    report.add_image(ImageResult(0, 0, [row(0, True, True)], [], {}))  # perfect
    report.add_image(ImageResult(0, 1, [row(1, True, False, te=90.0)], [], {}))  # found, pose off
    report.add_image(ImageResult(0, 2, [row(2, False, False)], [FPRow(0, 2, 1, 0, 0.9, 0.1)], {}))  # 2 errors
    report.add_image(ImageResult(0, 3, [row(3, True, False, te=20.0)], [], {}))  # found, smaller te than 1
    rows = evaluation.image_rows(report)
    assert [r["im_id"] for r in rows] == [2, 1, 3, 0]
    assert rows[0] | {} == {**rows[0], "missed": 1, "false pos.": 1, "found": 0, "median te (mm)": None}
    assert rows[-1]["ADD(-S) %"] == 100.0
