"""The Evaluate page with ``streamlit.testing.v1.AppTest``: a run over a BOP folder, its report, the worst images,
progress and cancel, results kept across reloads.
"""

from __future__ import annotations

import json


from deep6dpose.app import evaluation
from app_testing import (_app, _texts, fake, sample_dataset)


def test_evaluate_page_runs_and_offers_report(fake, sample_dataset):
    at = _app()
    at.switch_page("pages/evaluate.py").run()
    assert at.text_input(key="eval_path").value == str(sample_dataset)
    at.button(key="eval_run").click().run()
    assert not at.exception and not at.error, _texts(at.error)
    md = "\n".join(_texts(at.markdown))
    assert "average" in md and "cube" in md and "block" in md
    assert fake.calls == 2  # both images
    labels = [b.proto.label for b in at.get("download_button")]
    assert labels == ["Report (Markdown)", "Report (JSON)", "BOP results CSV"]
    (chart,) = at.get("arrow_vega_lite_chart") or at.get("vega_lite_chart")  # the per-object bar chart
    # ... its bars in the table's order (obj_id), not sorted by name ("block" < "cube"), labelled as the table.
    spec = json.loads(chart.proto.spec)
    assert spec["encoding"]["x"].get("sort", "default") is None, spec["encoding"]["x"]
    assert md.index("cube (1)") < md.index("block (2)")
    from streamlit.dataframe_util import convert_arrow_bytes_to_pandas_df

    data = convert_arrow_bytes_to_pandas_df(chart.proto.datasets[0].data.data if chart.proto.datasets
                                            else chart.proto.data.data)
    labels = list(dict.fromkeys(str(v) for v in data.iloc[:, 0]))
    assert labels == ["cube (1)", "block (2)"], data.head()


def test_evaluate_page_bop_targets_score_only_the_listed_images_and_objects(fake, sample_dataset):
    at = _app()
    at.switch_page("pages/evaluate.py").run()
    at.radio(key="eval_protocol").set_value("BOP targets").run()
    at.button(key="eval_run").click().run()
    (err,) = _texts(at.error)
    assert str(sample_dataset / "test_targets_bop19.json") in err and "not found" in err
    (sample_dataset / "test_targets_bop19.json").write_text(json.dumps(
        [{"scene_id": 5, "im_id": 0, "obj_id": 1, "inst_count": 1}]))
    at.button(key="eval_run").click().run()
    (err,) = _texts(at.error)
    assert "test_targets_bop19.json: lists none of the 2 images" in err
    assert fake.calls == 0
    # image 0 asks for the cube; image 1 only for the block, so neither the cube the fake finds there nor that
    # image's cube counts
    (sample_dataset / "test_targets_bop19.json").write_text(json.dumps(
        [{"scene_id": 0, "im_id": 0, "obj_id": 1, "inst_count": 1},
         {"scene_id": 0, "im_id": 1, "obj_id": 2, "inst_count": 1}]))
    at.button(key="eval_run").click().run()
    assert not at.exception and not at.error, _texts(at.error)
    assert fake.calls == 2
    cube = next(line for line in "\n".join(_texts(at.markdown)).splitlines() if line.startswith("| cube (1) |"))
    assert cube.endswith("| 1 | 1 | 0 |"), cube  # GT, matched, false positives (without targets: 2, 2, 0)
    # with only image 1 listed, only image 1 is read
    (sample_dataset / "test_targets_bop19.json").write_text(json.dumps(
        [{"scene_id": 0, "im_id": 1, "obj_id": 1, "inst_count": 1}]))
    at.button(key="eval_run").click().run()
    assert fake.calls == 3 and "1 images." in "\n".join(_texts(at.markdown))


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
    at.button(key="eval_run").click().run()
    assert not at.exception and not at.error, _texts(at.error)
    (worst,) = [d for d in at.dataframe if "missed" in d.value.columns]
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
    assert "average" in "\n".join(_texts(again.markdown))
    # Other inputs: no stale result.
    again.number_input(key="eval_max").set_value(1).run()
    assert not any("kept across page reloads" in t for t in _texts(again.caption))
    assert "average" not in "\n".join(_texts(again.markdown))


def test_evaluate_cancel_says_how_far_it_got(fake, sample_dataset):
    """Any click during a run ends Streamlit's script at its next call; the next run says where it stopped.
    (AppTest runs a script to its end, so the interrupted run is simulated by its progress record.)"""
    at = _app()
    at.switch_page("pages/evaluate.py").run()
    at.session_state["_eval_running"] = (1, 2)
    at.run()
    (w,) = [t for t in _texts(at.warning) if "cancelled" in t]
    assert w.startswith("Evaluation cancelled after 1 of 2 images")
    at.run()
    assert not [t for t in _texts(at.warning) if "cancelled" in t]  # said once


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
