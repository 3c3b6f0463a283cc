"""The Model page and the sidebar with ``streamlit.testing.v1.AppTest``: a checkpoint's metadata and training
history, bad checkpoints, and settings (checkpoint, threshold, camera) that persist across pages.
"""

from __future__ import annotations


import pytest

from conftest import write_untrained_checkpoint
from deep6dpose.app import support as sup
from deep6dpose.app import sidebar, viewer_panel
from app_testing import (CUBE, H, K, W, _app, _images, _rgb_png, _sidebar_captions, _texts, _upload, fake,
                         sample_dataset, two_checkpoints)


def test_model_page_bad_checkpoint_message(fake):
    at = _app()
    at.switch_page("pages/model.py").run()
    assert not at.exception
    (err,) = _texts(at.error)
    assert "fake.safetensors" in err


@pytest.fixture(scope="module")
def real_checkpoint(tmp_path_factory):
    """A real (untrained, fast preset) checkpoint written by the library, with a loss history."""
    summary = {"iterations": 3, "train_hours": 0.5, "loss_history": {"iteration": [1, 2, 3], "loss": [3.0, 2.5, 2.0]},
               "pose_stage": {"epochs": 2, "seconds": 1800.0, "val_median_re_deg": 21.25},
               "init": {"iterations": 7, "train_hours": 1.0}}
    path = tmp_path_factory.mktemp("real_ckpt") / "tiny.safetensors"
    return write_untrained_checkpoint(path, [(1, "cube"), (2, "block")], {1: dict(CUBE), 2: dict(CUBE)}, K, (H, W),
                                      summary, imagenet=True)


def test_model_page_and_predict_with_real_checkpoint(real_checkpoint, monkeypatch):
    import torch

    torch.set_num_threads(1)
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(real_checkpoint.parent))
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    at = _app()
    _upload(at, "photo.png", _rgb_png(300, 400))
    assert not at.error, _texts(at.error)
    assert len(_images(at)) == 1 and any("detection" in t and " ms " in t for t in _texts(at.markdown))
    at.switch_page("pages/model.py").run()
    assert not at.exception and not at.error
    assert [m.value for m in at.metric][:2] == ["2", f"{W}x{H}"]
    assert at.get("arrow_line_chart") or at.get("arrow_vega_lite_chart") or at.get("vega_lite_chart")
    assert list(at.dataframe[0].value["name"]) == ["cube", "block"]
    history = at.dataframe[1].value
    assert list(history["stage"]) == ["end to end", "end to end", "pose stage"]
    assert list(history["steps"]) == ["7 iterations", "3 iterations", "2 epochs"]
    assert list(history["hours"]) == ["1.0", "0.5", "0.5"] and list(history["lr"]) == ["", "", ""]  # blank, not None
    assert any("Training history" in t and "2.0 h" in t for t in _texts(at.markdown))


def test_training_rounds_walk_the_init_chain_oldest_first():
    first = {"iterations": 1399, "train_hours": 1.534, "lr": 3e-4, "seed": 0, "data": "/runs/data/objects_train",
             "last_losses": {"loss": 10.11}}
    second = {"iterations": 1000, "train_hours": 0.75, "lr": 2e-4, "seed": 9, "data": ["/a/train4", "/a/train5"],
              "init": first, "last_losses": {"loss": 5.08},
              "pose_stage": {"epochs": 3, "seconds": 1015.0, "lr": 5e-4, "data": ["/a/train5"],
                             "val_median_re_deg": 14.545, "previous": {"epochs": 6, "val_median_re_deg": 40.4}},
              "score_threshold": {"value": 0.8, "objective": "det_f1", "previous": 0.5, "data": "/a/objects_val",
                                  "num_images": 200}}
    rows = sup.training_rounds(second)
    assert [(r["run"], r["stage"], r["steps"]) for r in rows] == [
        (1, "end to end", "1399 iterations"), (2, "end to end", "1000 iterations"), (2, "pose stage", "6 epochs"),
        (2, "pose stage", "3 epochs"), (2, "score threshold", "200 images")]
    assert rows[0]["hours"] == 1.53 and rows[0]["data"] == "objects_train"
    assert rows[0]["result"] == "loss 10.110" and rows[1]["data"] == "train4, train5"
    assert rows[2]["hours"] is None and rows[2]["result"] == "validation median re 40.4 deg"
    assert rows[3]["hours"] == 0.28 and rows[3]["result"] == "validation median re 14.5 deg"
    assert rows[4]["result"] == "0.8 (best det_f1; was 0.5)" and rows[4]["data"] == "objects_val"
    assert sup.training_rounds({}) == [] and sup.training_rounds(None) == []
    fresh = {**second, "pose_stage": {"epochs": 3, "fresh_pose_branch": True, "set": ['rotation="so3"', "depth=focal"]}}
    assert [r["stage"] for r in sup.training_rounds(fresh)][2:] == [
        'pose stage, fresh (rotation="so3", depth=focal)', "score threshold"]
    warm = {**second, "pose_stage": {"epochs": 3, "set": ["beta=6"]}}
    assert [r["stage"] for r in sup.training_rounds(warm)][2] == "pose stage (beta=6)"


def test_store_upload_is_content_addressed(tmp_path):
    a = sup.store_upload(b"abc", "m.safetensors", tmp_path)
    assert a == sup.store_upload(b"abc", "other.safetensors", tmp_path) and a.read_bytes() == b"abc"
    assert a != sup.store_upload(b"abd", "m.safetensors", tmp_path) and a.suffix == ".safetensors"


def test_uploaded_bad_checkpoint_gives_message_and_page_lives(monkeypatch, tmp_path):
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(tmp_path))  # no bundled checkpoint: the upload is the only option
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    at = _app()
    assert at.selectbox(key="ckpt_choice").options == ["Upload a checkpoint ..."]
    assert any("Choose or upload a checkpoint" in t for t in _texts(at.info))
    at.file_uploader(key="ckpt_upload").upload("mine.safetensors", b"\x00garbage" * 10, "application/octet-stream")
    at.run()
    assert not at.exception
    errors = _texts(at.sidebar.error)
    assert len(errors) == 1 and errors[0].startswith("mine.safetensors") and "Traceback" not in errors[0], errors
    assert "deep6dpose_uploads" not in errors[0] and "/" not in errors[0], errors  # no internal temporary path
    assert at.file_uploader(key="images") is not None
    at.switch_page("pages/model.py").run()  # the upload is kept, and named as the user named it there too
    assert not at.exception and at.selectbox(key="ckpt_choice").value == "Upload a checkpoint ..."
    errors = _texts(at.error)  # the sidebar's and the Model page's own
    assert errors and all(e.startswith("mine.safetensors") and "deep6dpose_uploads" not in e for e in errors), errors


def test_checkpoint_threshold_and_camera_persist_across_pages(two_checkpoints):
    at = _app()
    at.selectbox(key="ckpt_choice").set_value("lmo.safetensors").run()
    at.slider(key="score_threshold").set_value(0.6).run()
    at.radio(key="k_mode").set_value("edit fx fy cx cy").run()
    at.number_input(key="k_fx").set_value(412.5).run()
    at.checkbox(key="ov_masks").uncheck().run()
    for page in ("pages/ground_truth.py", "pages/evaluate.py", "pages/model.py", "pages/predict.py"):
        at.switch_page(page).run()
        assert not at.exception, (page, at.exception)
        assert at.selectbox(key="ckpt_choice").value == "lmo.safetensors", page
        if page != "pages/model.py":  # the Model page has no threshold
            assert at.slider(key="score_threshold").value == pytest.approx(0.6), page
    # Back on Predict: the camera and the overlay options are as they were left.
    assert at.radio(key="k_mode").value == "edit fx fy cx cy"
    assert at.number_input(key="k_fx").value == pytest.approx(412.5)
    assert at.checkbox(key="ov_masks").value is False
    _upload(at, "a.png", _rgb_png())
    assert any("fx 412.5" in t and "score >= 0.60" in t for t in _texts(at.markdown))


def test_switching_checkpoint_sets_its_calibrated_threshold(two_checkpoints):
    at = _app()
    assert at.slider(key="score_threshold").value == pytest.approx(0.5)
    at.selectbox(key="ckpt_choice").set_value("lmo.safetensors").run()
    assert at.slider(key="score_threshold").value == pytest.approx(0.75)
    assert any("Set to lmo's calibrated threshold (0.75)" in t for t in _sidebar_captions(at))
    # Switching on another page, then coming back, gives the same.
    at.selectbox(key="ckpt_choice").set_value("cubes.safetensors").run()
    at.switch_page("pages/model.py").run()
    at.selectbox(key="ckpt_choice").set_value("lmo.safetensors").run()
    at.switch_page("pages/ground_truth.py").run()
    assert at.slider(key="score_threshold").value == pytest.approx(0.75)
    # A threshold the user set is kept when the checkpoint changes; the caption names the calibrated one.
    at.slider(key="score_threshold").set_value(0.6).run()
    at.selectbox(key="ckpt_choice").set_value("cubes.safetensors").run()
    assert at.slider(key="score_threshold").value == pytest.approx(0.6)
    assert any("cubes' calibrated one is 0.50" in t for t in _sidebar_captions(at))
    at.button(key="thr_calibrated").click().run()
    assert at.slider(key="score_threshold").value == pytest.approx(0.5)
    at.selectbox(key="ckpt_choice").set_value("lmo.safetensors").run()
    assert at.slider(key="score_threshold").value == pytest.approx(0.75)
