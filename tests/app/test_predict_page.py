"""The Predict page with ``streamlit.testing.v1.AppTest``: uploads give overlays, tables and downloads; bad files
give one clear message, never a traceback; the detections table, its JSON and CSV.
"""

from __future__ import annotations

import io
import json
import urllib.request

import numpy as np
import pytest
from PIL import Image

from deep6dpose.app import support as sup
from deep6dpose.app import tables
from deep6dpose.app import uploads
from deep6dpose.structures import Detection
from deep6dpose.app import sidebar, viewer_panel
from app_testing import (BUNDLED_CHECKPOINT, BUNDLED_SAMPLES, FakePredictor, H, K, T1, T2, W, _app,
                         _bundled_app_on_first_sample, _images, _png, _quick_viewpoints, _rgb_png, _sidebar_captions,
                         _texts, _under,
                         _upload, fake, lmo_data, ply_reads, sample_dataset, two_checkpoints)


def test_predict_page_shows_overlay_table_downloads(fake):
    at = _app()
    assert at.file_uploader(key="images") is not None  # uploader is in view on the default page
    _upload(at, "scene.png", _rgb_png())
    assert not at.error, _texts(at.error)
    assert len(_images(at)) == 1
    (table,) = at.dataframe
    df = table.value
    assert list(df["object"]) == ["cube"] and df["score"].iloc[0] == pytest.approx(0.93)
    assert df["t_z (mm)"].iloc[0] == pytest.approx(600.0) and df["rotation angle (deg)"].iloc[0] == 0.0
    assert df["distance (mm)"].iloc[0] == pytest.approx(600.0)
    labels = [b.proto.label for b in at.get("download_button")]
    assert labels == ["Overlay PNG", "Detections JSON", "BOP results CSV"]
    assert any("1 detection** in" in t for t in _texts(at.markdown))
    # Toggling an overlay option re-draws without running the network again.
    calls = fake.calls
    at.checkbox(key="ov_masks").uncheck().run()
    assert fake.calls == calls and len(_images(at)) == 1


def test_predict_batch_with_progress_and_any_size(fake):
    at = _app()
    at.file_uploader(key="images").upload("a.png", _rgb_png(), "image/png")
    at.file_uploader(key="images").upload("big.png", _rgb_png(600, 900, seed=1), "image/png").run()
    assert not at.exception and not at.error
    assert len(at.dataframe) == 2 and len(_images(at)) == 2
    (bar,) = at.get("progress")
    assert bar.proto.value == 100
    # K of the 900x600 image is the checkpoint's scaled by 900/320.
    assert any("fx 843.8" in t for t in _texts(at.markdown))
    # 3 downloads per image, and one zip of the whole batch
    labels = [b.proto.label for b in at.get("download_button")]
    assert len(labels) == 7 and sum("(zip)" in x for x in labels) == 1 and "All 2 images" in labels[-1]


def test_one_detection_per_object_switch_keeps_each_objects_best(fake, monkeypatch):
    one = FakePredictor.__call__

    def three(self, image, K=None, score_threshold=None):  # object 1 twice (0.93 and 0.6), object 2 once
        (d,) = one(self, image, K, score_threshold)
        return [d, Detection(1, "cube", 0.6, d.box + 5, d.mask, d.R, d.t * 1.2),
                Detection(2, "block", 0.8, d.box + 9, d.mask, d.R, d.t * 1.3)]

    monkeypatch.setattr(FakePredictor, "__call__", three)
    at = _upload(_app(), "a.png", _rgb_png())
    assert len(at.dataframe[0].value) == 3
    at.checkbox(key="one_per_object").check().run()
    df = at.dataframe[0].value
    assert not at.exception and list(df["object"]) == ["cube", "block"] and list(df["score"]) == [0.93, 0.8]
    assert fake.calls == 1  # the same cached prediction, filtered
    at.switch_page("pages/ground_truth.py").run()
    assert at.checkbox(key="one_per_object").value is True


def test_results_zip_holds_what_it_lists():
    import io
    import zipfile

    from PIL import Image

    d1 = Detection(1, "cube", 0.9, np.array([1.0, 2, 30, 40]), np.zeros((H, W), bool), np.eye(3), T1)
    d2 = Detection(2, "ball", 0.7, np.array([5.0, 6, 50, 60]), np.zeros((H, W), bool), np.eye(3), T1 * 1.1)
    over = np.zeros((H, W, 3), np.uint8)
    over[3, 4] = (10, 20, 30)
    items = [tables.BatchImage("000003.png", over, [d1, d2], K, 0.25, 2, 3),
             tables.BatchImage("photo.jpg", over, [], K, None, 0, 1),
             tables.BatchImage("000003.png", over, [d1], K, 0.5, 5, 3)]  # same name from another scene
    z = zipfile.ZipFile(io.BytesIO(tables.results_zip(items)))
    listed = [line.split("\t")[0] for line in z.read("MANIFEST.txt").decode().splitlines()]
    assert sorted(z.namelist()) == sorted([*listed, "MANIFEST.txt"])
    assert {"000003_overlay.png", "000003_2_overlay.png", "photo_detections.json", "bop_results.csv"} <= set(listed)
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(z.read("000003_overlay.png")))), over)
    assert [x["obj_id"] for x in json.loads(z.read("000003_detections.json"))["detections"]] == [1, 2]
    rows = z.read("bop_results.csv").decode().splitlines()
    assert rows[0].startswith("scene_id,im_id,obj_id") and len(rows) == 4
    assert [r.split(",")[:3] for r in rows[1:]] == [["2", "3", "1"], ["2", "3", "2"], ["5", "3", "1"]]


@pytest.mark.parametrize("name,data,expected", [
    ("notes.png", b"this is not an image", "notes.png: not an image file"),
    ("cut.png", _rgb_png()[:400], "cut.png: corrupt or truncated image"),
    ("empty.png", b"", "empty.png: the file is empty"),
])
def test_predict_bad_files_give_clear_errors(fake, name, data, expected):
    at = _app()
    _upload(at, name, data)
    errors = _texts(at.error)
    assert len(errors) == 1 and errors[0].startswith(expected), errors
    assert "Traceback" not in errors[0]
    # The app keeps working: a good file afterwards is predicted.
    _upload(at, "good.png", _rgb_png())
    assert len(at.dataframe) == 1


def test_predict_refuses_decompression_bomb(fake):
    at = _app()
    _upload(at, "huge.png", _png(np.zeros((7100, 7100), np.uint8)))
    (err,) = _texts(at.error)
    assert err.startswith("huge.png:") and "too large" in err


@pytest.mark.parametrize("array,mode,note", [
    (np.full((H, W), 128, np.uint8), None, "grayscale image converted"),
    (np.full((H, W, 4), 200, np.uint8), None, "alpha channel) ignored"),
    (np.full((H, W), 40000, np.uint16), None, "16-bit grayscale image converted"),
])
def test_predict_converts_grayscale_rgba_16bit_with_a_note(fake, array, mode, note):
    at = _app()
    _upload(at, "odd.png", _png(array))
    assert not at.error, _texts(at.error)
    assert any(note in w for w in _texts(at.warning)), _texts(at.warning)
    assert len(_images(at)) == 1 and len(at.dataframe) == 1


def test_predict_bad_intrinsics_and_camera_file(fake):
    at = _app()
    at.radio(key="k_mode").set_value("edit fx fy cx cy").run()
    at.number_input(key="k_fx").set_value(0.0).run()
    _upload(at, "a.png", _rgb_png())
    (err,) = _texts(at.error)
    assert err.startswith("a.png:") and "positive focal lengths" in err
    at.radio(key="k_mode").set_value("camera file").run()
    _upload(at, "scene_camera.json", b"{not json", mime="application/json", key="k_file")
    (err,) = _texts(at.error)
    assert "scene_camera.json: not valid JSON" in err
    cam = json.dumps({"0": {"cam_K": [310.0, 0, 160, 0, 310.0, 120, 0, 0, 1]}}).encode()
    _upload(at, "scene_camera.json", cam, mime="application/json", key="k_file")
    assert not at.error and any("fx 310.0" in t for t in _texts(at.markdown))


def test_edited_intrinsics_are_prefilled_for_the_uploaded_image_size(fake):
    at = _app()
    _upload(at, "big.png", _rgb_png(2 * H, 2 * W, seed=2))
    at.radio(key="k_mode").set_value("edit fx fy cx cy").run()
    assert at.number_input(key="k_fx").value == pytest.approx(2 * K[0, 0], abs=0.01)
    assert at.number_input(key="k_cx").value == pytest.approx((K[0, 2] + 0.5) * 2 - 0.5, abs=0.01)


def test_predict_bundled_sample_picker(fake):
    at = _app()
    options = at.multiselect(key="sample_images").options
    assert options == ["test/000000/000000.png", "test/000000/000001.png"]
    at.multiselect(key="sample_images").select("test/000000/000001.png").run()
    assert not at.exception and len(at.dataframe) == 1


def test_predict_with_viewer_embeds_session_scene(fake, monkeypatch):
    from deep6dpose.app.viewers import registry

    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "1")
    at = _app()
    try:
        _upload(at, "a.png", _rgb_png())
        (frame,) = at.get("iframe")
        url = frame.proto.src
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=5) as r:
            assert r.status == 200
        assert any(url in t for t in _texts(at.markdown))  # the "open in a new tab" link
        assert len(registry().sessions()) == 1
    finally:
        registry().stop_all()
    assert registry().sessions() == []


def test_detection_rows_axis_angle_and_distance():
    Rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    d = Detection(3, "mug", 0.8, np.zeros(4), np.zeros((4, 4), bool), Rz90, np.array([30.0, 40.0, 1200.0]))
    (row,) = tables.detection_rows([d])
    assert row["rotation angle (deg)"] == pytest.approx(90.0) and row["rotation axis"] == "(+0.00, +0.00, +1.00)"
    assert row["distance (mm)"] == pytest.approx(np.linalg.norm([30, 40, 1200]), abs=0.05)
    assert (row["object"], row["obj_id"], row["t_z (mm)"]) == ("mug", 3, 1200.0)


def test_detections_json_and_bop_csv_round_trip(tmp_path):
    from deep6dpose.data.bop_results import load_bop_results

    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    d = Detection(3, "mug", 0.8, np.array([1, 2, 3, 4.0]), np.ones((4, 4), bool), R, np.array([1.0, 2.0, 900.0]))
    content = json.loads(tables.detections_json([d], K, "a.png", (H, W), 0.25))
    (e,) = content["detections"]
    assert np.allclose(np.reshape(e["cam_R_m2c"], (3, 3)), R) and e["cam_t_m2c"] == [1.0, 2.0, 900.0]
    assert e["mask_area_px"] == 16 and content["cam_K"] == K.reshape(9).tolist()
    p = tmp_path / "r.csv"
    p.write_text(tables.bop_results_csv([d], scene_id=2, im_id=7, time_s=0.25))
    (r,) = load_bop_results(p)
    assert (r["scene_id"], r["im_id"], r["obj_id"]) == (2, 7, 3) and np.allclose(np.reshape(r["R"], (3, 3)), R)


def test_camera_files_are_parsed_and_scaled():
    cam = json.dumps({"fx": 600.0, "fy": 600.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}).encode()
    K2, note = uploads.parse_camera_file(cam, "camera.json", image_size=(240, 320))
    assert np.allclose(K2, [[300, 0, 159.5], [0, 300, 119.5], [0, 0, 1]]) and "scaled" in note
    sc = json.dumps({"4": {"cam_K": [500.0, 0, 160, 0, 500.0, 120, 0, 0, 1]}}).encode()
    K4, _ = uploads.parse_camera_file(sc, "scene_camera.json", im_id=4)
    assert K4[0, 0] == 500.0
    from deep6dpose.errors import BOPFormatError, InputError

    with pytest.raises(BOPFormatError, match="scene_camera.json: no camera for im_id 5"):
        uploads.parse_camera_file(sc, "scene_camera.json", im_id=5)
    bad = json.dumps({"0": {"cam_K": [0.0, 0, 160, 0, 500.0, 120, 0, 0, 1]}}).encode()
    with pytest.raises((BOPFormatError, InputError), match="scene_camera.json"):
        uploads.parse_camera_file(bad, "scene_camera.json")


@pytest.mark.skipif(not BUNDLED_CHECKPOINT.is_file() or not any(BUNDLED_SAMPLES.glob("*/[0-9]*/scene_gt.json")),
                    reason="bundled checkpoint or samples not built yet")
def test_bundled_checkpoint_on_bundled_sample_end_to_end(monkeypatch):
    """The shipped checkpoint (default choice) and sample through the Predict and Ground-truth pages."""
    import torch

    from deep6dpose.data.bop import BOPDataset

    torch.set_num_threads(1)
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.delenv(sidebar.CHECKPOINTS_ENV, raising=False)
    _quick_viewpoints(monkeypatch)
    at = _app()
    assert at.selectbox(key="ckpt_choice").value == sidebar.DEFAULT_CHECKPOINT
    first = at.multiselect(key="sample_images").options[0]
    at.multiselect(key="sample_images").select(first).run()
    assert not at.exception and not at.error, _texts(at.error)
    assert len(_images(at)) == 1 and len(at.get("download_button")) == 3
    at.switch_page("pages/ground_truth.py").run()
    assert not at.exception and not at.error, _texts(at.error)
    df = at.dataframe[0].value
    assert len(df) == len(BOPDataset(BUNDLED_SAMPLES).gt(0))
    assert {"matched", "box IoU", "mask IoU", "re (deg)", "te (mm)", "ADD(-S) (mm)", "threshold (mm)",
            "ADD(-S) pass", "2D-pose pass", "5cm5deg pass"} <= set(df.columns)


@pytest.mark.skipif(not BUNDLED_CHECKPOINT.is_file() or not any(BUNDLED_SAMPLES.glob("*/[0-9]*/scene_gt.json")),
                    reason="bundled checkpoint or samples not built yet")
def test_model_outlines_layer_draws_the_meshes_on_both_pages(monkeypatch):
    """The 'Model outlines' switch changes the Predict overlay (the bundled meshes rendered at the poses) and, kept
    across pages, the Ground-truth page's comparison image; off again gives the plain overlay."""
    pytest.importorskip("moderngl")
    at = _bundled_app_on_first_sample(monkeypatch)

    def overlay_url() -> str:  # the media file's URL names its content's hash
        return _images(at)[0].value[0]

    plain = overlay_url()
    at.checkbox(key="ov_models").check().run()
    assert not at.exception and not at.error, _texts(at.error)
    assert overlay_url() != plain
    at.checkbox(key="ov_models").uncheck().run()
    assert overlay_url() == plain
    at.checkbox(key="ov_models").check().run()
    at.switch_page("pages/ground_truth.py").run()
    assert not at.exception and not at.error, _texts(at.error)
    assert at.checkbox(key="ov_models").value is True and len(_images(at)) == 2


def test_lmo_viewer_uses_lmo_meshes_never_the_bundled_objects(lmo_data, ply_reads, monkeypatch):
    from deep6dpose.app.viewers import registry

    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "1")
    at = _app()
    try:
        at.selectbox(key="ckpt_choice").set_value("lmo.safetensors").run()
        _upload(at, "photo.png", _rgb_png())
        assert not at.error, _texts(at.error)
        (sid,) = registry().sessions()
        assert list(registry().get(sid).objects["pred"].values()) == ["mesh"]
        assert not _under(ply_reads, sup.OBJECTS_DIR)
        assert _under(ply_reads, lmo_data / "models") == [(lmo_data / "models" / "obj_000001.ply").resolve()]
        assert any("Object models: " in t and "lmo/models (found automatically)" in t for t in _sidebar_captions(at))
        # Without the LM-O models (no ../shared), the viewer draws the checkpoint's 3D boxes and says why.
        ply_reads.clear()
        monkeypatch.setattr(sup, "SHARED_DATA_DIR", lmo_data.parent / "elsewhere")
        at.run()
        assert any("3D boxes" in t for t in _sidebar_captions(at)), _sidebar_captions(at)
        assert list(registry().get(sid).objects["pred"].values()) == ["box3d"] and not ply_reads
        # A folder of another object set is refused, by names and diameters although the ids exist there.
        key = next(w.key for w in at.sidebar.text_input if w.key.startswith("models_dir_"))
        at.sidebar.text_input(key=key).input(str(sup.OBJECTS_DIR)).run()
        (warning,) = _texts(at.sidebar.warning)
        assert "does not hold this checkpoint's objects" in warning
        assert any("'mug'" in t and "'ape'" in t for t in _sidebar_captions(at)), _sidebar_captions(at)
        assert list(registry().get(sid).objects["pred"].values()) == ["box3d"] and not ply_reads
    finally:
        registry().stop_all()


def test_predict_table_pose_first_csv_ids_and_blank_cells(fake, monkeypatch):
    at = _app()
    at.number_input(key="upload_scene_id").set_value(7).run()
    _upload(at, "000003.png", _rgb_png())
    (table,) = at.dataframe
    cols = list(table.value.columns)
    assert cols[:6] == ["#", "object", "score", "t_x (mm)", "t_y (mm)", "t_z (mm)"]  # in view without scrolling
    (csv_button,) = [b for b in at.get("download_button") if b.proto.label == "BOP results CSV"]
    assert csv_button.proto.help == "scene_id 7, im_id 3"
    # A bundled sample's CSV has its own scene (from its name), whatever the uploads' scene_id.
    assert uploads.scene_id_from_name("test/000002/000005.png") == 2 and uploads.scene_id_from_name("photo.png") is None
    # The ground-truth table's unmatched row has blank cells, not "None", and keeps its numbers.
    at.switch_page("pages/ground_truth.py").run()
    (table,) = at.dataframe
    df = table.value.set_index("object")
    assert np.isnan(df.loc["block", "re (deg)"]) and df.loc["cube", "re (deg)"] == pytest.approx(0.0, abs=1e-3)
    assert table.proto.HasField("placeholder") and table.proto.placeholder == ""  # a missing value: blank, not "None"


def test_detection_rows_pose_source_columns():
    from dataclasses import dataclass

    R, t, z = np.eye(3), np.array([0.0, 0.0, 500.0]), np.zeros(4)
    dets = [Detection(1, "a", 0.9, z, None, R, t, pose_source="pnp", inliers=42),
            Detection(2, "b", 0.8, z, None, R, t, pose_source="regress", inliers=3)]
    rows = tables.detection_rows(dets)
    assert [(r["pose"], r["inliers"]) for r in rows] == [("pnp", 42), ("regress", None)]  # inliers: PnP's only

    @dataclass
    class Bare:  # a detection of a library without pose_source / inliers: no such columns
        obj_id: int
        name: str
        score: float
        R: np.ndarray
        t: np.ndarray

    assert "pose" not in tables.detection_rows([Bare(1, "a", 0.9, R, t)])[0]


def test_highlighted_detection_stands_out_and_the_others_fade():
    from deep6dpose.viz.overlay import draw_detections, instance_color

    img = np.full((H, W, 3), 100, np.uint8)
    masks = [np.zeros((H, W), bool) for _ in range(2)]
    masks[0][20:60, 20:60] = True
    masks[1][120:160, 200:240] = True
    dets = [Detection(1, "cube", 0.9, np.array([20, 20, 60, 60.0]), masks[0], np.eye(3), T1.copy()),
            Detection(2, "block", 0.8, np.array([200, 120, 240, 160.0]), masks[1], np.eye(3), T2.copy())]
    plain = draw_detections(img, dets, K, None)
    hi = draw_detections(img, dets, K, None, highlight=1)
    inner1 = (slice(130, 150), slice(210, 230))  # inside detection 1's mask, away from its lines
    inner0 = (slice(30, 50), slice(30, 50))
    assert np.array_equal(hi[inner1], plain[inner1])  # the highlighted one as always
    faded = (0.3 * plain[inner0].astype(float) + 0.7 * 100).round()
    assert np.abs(hi[inner0].astype(float) - faded).max() <= 1  # the other at 30 % over the image
    assert not np.array_equal(plain[inner0][0, 0], img[0, 0])
    assert np.array_equal(draw_detections(img, dets, K, None, highlight=5), plain)  # out of range: all alike
    assert instance_color(1) != instance_color(0)


def test_selecting_a_detection_row_highlights_it_in_the_overlay(fake):
    at = _app()
    _upload(at, "scene.png", _rgb_png())
    (img,) = _images(at)
    before = img.proto.imgs[0].url if hasattr(img.proto, "imgs") else None
    # What the browser sends when the row is clicked (AppTest has no click for dataframe rows).
    at.session_state["table_0"] = {"selection": {"rows": [0], "columns": [], "cells": []}}
    at.run()
    assert not at.exception, at.exception
    (img,) = _images(at)
    assert "detection #0 highlighted" in img.proto.imgs[0].caption
    at.session_state["table_0"] = {"selection": {"rows": [], "columns": [], "cells": []}}
    at.run()
    (img,) = _images(at)
    assert "highlighted" not in img.proto.imgs[0].caption and before is not None


def test_an_unexpected_model_failure_shows_one_line_with_a_reference_and_no_server_path(fake, monkeypatch, caplog):
    def broken(*a, **k):
        raise RuntimeError("/srv/deep6dpose/secret/path/model.py: tensor mismatch")

    monkeypatch.setattr(FakePredictor, "__call__", lambda self, *a, **k: broken())
    at = _app()
    with caplog.at_level("ERROR"):
        _upload(at, "scene.png", _rgb_png())
    (err,) = _texts(at.error)
    assert err.startswith("scene.png: prediction: failed unexpectedly (RuntimeError); reference ")
    assert "/srv" not in err and "secret" not in err
    ref = err.rsplit("reference ", 1)[1].split()[0]
    logged = [r for r in caplog.records if ref in r.getMessage()]
    assert logged and logged[0].exc_info is not None  # the traceback is in the server log under that reference


class _PnPPredictor(FakePredictor):
    """A checkpoint with a coordinate head whose poses come from PnP (``pose_source`` "pnp"), its head forced to
    fail: the coordinates are noise, so the library's own PnP (:func:`deep6dpose.inference.pnp.solve_pose`) finds
    too few inliers and the regressed pose stays, as the real predictor does."""

    def __init__(self):
        from types import SimpleNamespace

        super().__init__()
        self.config = SimpleNamespace(coords_head=True, pnp_min_inliers=12, pnp_min_inlier_ratio=0.1,
                                      pnp_reprojection_px=3.0)
        self.pose_source = "pnp"

    def __call__(self, image, K=None, score_threshold=None):
        from deep6dpose.inference.pnp import solve_pose

        (d,) = super().__call__(image, K, score_threshold)
        out = []
        for k, cells in enumerate((28 * 28, 4)):  # a full mask of noise; a mask of 4 cells (too few points)
            rng = np.random.default_rng(k)
            coords = rng.uniform(-40, 40, (28, 28, 3))
            mask = np.zeros((28, 28))
            mask.flat[:cells] = 1.0
            res = solve_pose(coords, mask, d.box, self.default_K, 12, 3.0, min_inlier_ratio=0.1)
            assert not res.ok
            out.append(Detection(1, "cube", 0.9 - 0.1 * k, d.box, d.mask, d.R, d.t, pose_source="regress",
                                 inliers=res.inliers, coords=coords, coords_mask=mask))
        return out


def test_pnp_caption_and_table_report_the_fallbacks_and_why(fake, monkeypatch):
    pnp = _PnPPredictor()
    monkeypatch.setattr(sidebar, "load_predictor", lambda path, mtime, *a: pnp)
    at = _upload(_app(), "scene.png", _rgb_png())
    assert not at.exception and not at.error, _texts(at.error)
    (summary,) = [t for t in _texts(at.markdown) if "detections** in" in t]
    assert "Poses: 0 of 2 from PnP; 2 fell back to the regressed pose" in summary, summary
    assert ("1 too few inliers" in summary or "1 inlier ratio" in summary) and "1 too few mask cells" in summary
    df = at.dataframe[0].value
    assert list(df["pose"]) == ["regress (PnP failed)", "regress (PnP failed)"]
    assert df["PnP"].iloc[0].startswith("too few inliers") or df["PnP"].iloc[0].startswith("inlier ratio")
    assert df["PnP"].iloc[1].startswith("too few mask cells (4 < 12)"), list(df["PnP"])
    assert list(df.columns).index("pose") < list(df.columns).index("rotation axis")  # in view at 1400 px
    # next to the switch (from the next rerun on): PnP, as trained, rarely gives the pose
    at.run()
    assert any("PnP gave 0 of 2 poses" in t for t in _sidebar_captions(at)), _sidebar_captions(at)


def test_an_upload_named_by_its_bop_path_gets_its_scene_and_image_ids(fake):
    at = _app()
    at.number_input(key="upload_scene_id").set_value(7).run()  # the sidebar's value: for names without a scene
    for name, seed in (("lmo/test/000002/rgb/000005.png", 1), ("train_pbr\\000003\\rgb\\000011.jpg", 2),
                       ("photo.png", 3)):
        at.file_uploader(key="images").upload(name, _rgb_png(seed=seed), "image/png")
    at.run()
    assert not at.exception and not at.error, _texts(at.error)
    helps = [b.proto.help for b in at.get("download_button") if b.proto.label == "BOP results CSV"]
    assert helps == ["scene_id 2, im_id 5", "scene_id 3, im_id 11", "scene_id 7, im_id 2"], helps


def test_a_repeated_upload_is_shown_once_with_one_set_of_csv_rows(fake):
    at = _app()
    for name, data in (("a.png", _rgb_png()), ("b.png", _rgb_png(seed=4)), ("a.png", _rgb_png()),
                       ("copy_of_a.png", _rgb_png())):
        at.file_uploader(key="images").upload(name, data, "image/png")
    at.run()
    assert not at.exception and not at.error, _texts(at.error)
    assert _texts(at.subheader) == ["a.png", "b.png"]  # one section per image, not per upload
    assert len(at.dataframe) == 2 and fake.calls == 2
    assert any("a.png, copy_of_a.png: the same image as a.png, shown once" in t for t in _texts(at.caption)), \
        _texts(at.caption)
    (zip_button,) = [b for b in at.get("download_button") if "(zip)" in b.proto.label]
    assert "All 2 images" in zip_button.proto.label  # its CSV: one row per (file, detection)
    # the CSV of a file without a scene in its name says where the scene_id comes from
    (csv_button,) = [b for b in at.get("download_button") if b.key == "dl_csv_0"]
    assert csv_button.proto.help.startswith("scene_id 0 (the sidebar's Downloads -> scene_id")


def test_a_bop_path_gives_the_scene_and_image_ids():
    assert uploads.scene_id_from_name("lmo/test/000002/rgb/000005.png") == 2
    assert uploads.im_id_from_name("lmo/test/000002/rgb/000005.png") == 5
    assert uploads.scene_id_from_name("000002_000005.png") is None and uploads.im_id_from_name("photo.png") is None
    # the files the BOP writers make (rgb/<im_id>.jpg, gray/), and Windows paths
    assert uploads.scene_id_from_name("out/train_synth/000004/rgb/000017.jpg") == 4
    assert uploads.im_id_from_name("out/train_synth/000004/rgb/000017.jpg") == 17
    assert uploads.scene_id_from_name("itodd\\test\\000001\\gray\\000009.tif") == 1
    assert uploads.im_id_from_name("itodd\\test\\000001\\gray\\000009.tif") == 9
    assert uploads.scene_id_from_name("000002/mask/000005.png") is None  # not an image folder
    assert uploads.scene_id_from_name("rgb/000005.png") is None and uploads.scene_id_from_name("000005.png") is None
    kept, repeats = uploads.unique_files([("a.png", b"x"), ("b.png", b"y"), ("c.png", b"x")])
    assert [n for n, _ in kept] == ["a.png", "b.png"] and repeats == {"a.png": ["c.png"]}


def test_predict_warns_when_a_bundled_sample_holds_other_objects_than_the_checkpoints(two_checkpoints):
    at = _app()  # the cubes checkpoint: the sample's own objects, no warning
    at.multiselect(key="sample_images").select("test/000000/000000.png").run()
    assert not at.exception and not [t for t in _texts(at.warning) if "bundled sample" in t]
    at.selectbox(key="ckpt_choice").set_value("lmo.safetensors").run()
    (w,) = [t for t in _texts(at.warning) if "bundled sample" in t]
    assert w.startswith("test/000000/000000.png: this bundled sample's ground truth names other objects than "
                        "lmo's"), w
    assert "obj_id 1: 'cube', 138.6 mm in the sample's ground truth; 'ape', 102.1 mm in the checkpoint" in w, w
    assert len(at.dataframe) == 1  # it still runs, with the warning above it


def test_video_colours_of_one_object_are_the_same_in_every_frame():
    from deep6dpose.app.panels.predict import outline_colors
    from deep6dpose.viz.overlay import draw_detections, object_color

    img = np.zeros((H, W, 3), np.uint8)
    no_mask = np.zeros((H, W), bool)
    domino = lambda: Detection(2, "domino", 0.9, np.array([20.0, 20, 100, 100]), no_mask, np.eye(3), T1.copy())
    mug = lambda: Detection(5, "mug", 0.8, np.array([200.0, 120, 300, 220]), no_mask, np.eye(3), T2.copy())
    frames = [[domino(), mug()], [mug(), domino()]]  # frame 0, frame 5: the domino first, then second
    layers = dict(show_masks=False, show_box3d=False, show_axes=False, show_labels=False)
    edge = (60, 20)  # (row, column) on the domino's box's left edge
    colours = [tuple(draw_detections(img, dets, K, None, **layers)[edge]) for dets in frames]
    assert colours[0] == colours[1] == object_color(2) != object_color(5)
    assert outline_colors(frames[0])[0] == outline_colors(frames[1])[1] == object_color(2)
    # the depth chart: each object's line in its overlay colour, the legend's names whole (not "power dri...")
    from deep6dpose.app.panels.predict import depth_chart

    spec = depth_chart(tables.pose_tracks(frames, {2: "domino", 5: "large power drill"}), frames,
                       {2: "domino", 5: "large power drill"}).to_dict()
    color = spec["encoding"]["color"]
    assert color["scale"] == {"domain": ["domino", "large power drill"],
                              "range": ["#%02x%02x%02x" % object_color(2), "#%02x%02x%02x" % object_color(5)]}
    assert color["legend"]["labelLimit"] == 0 and color["legend"]["orient"] == "bottom"


def _png_header_only(w: int, h: int) -> bytes:
    """A PNG whose header says ``w`` x ``h`` (8-bit grayscale), with no pixel data."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)) + chunk(b"IEND", b"")


def test_a_too_large_image_gets_the_projects_limit_not_pillows(fake):
    at = _app()
    _upload(at, "huge.png", _png_header_only(10000, 10000))
    (err,) = _texts(at.error)
    assert err == "huge.png: the image is too large (10000x10000 pixels; at most 50 megapixels)", err
    assert uploads.header_size(_png_header_only(321, 123)) == (123, 321)
    assert uploads.header_size(b"not an image") is None


def test_the_predict_page_offers_a_webcam_photo(fake):
    at = _app()
    assert not at.get("camera_input")  # off by default: the browser does not ask for the camera unasked
    at.toggle(key="use_camera").set_value(True).run()
    assert not at.exception
    (cam,) = at.get("camera_input")
    assert cam.proto.label == "Webcam photo"


def test_model_outlines_are_drawn_once_per_image_and_setting(monkeypatch):
    """The outline layer (seconds of rendering on a CPU) is kept per image, poses and meshes: a rerun, or the
    layer toggled off and on again, does not render it again; another pose does."""
    from streamlit.testing.v1 import AppTest

    import deep6dpose.viz.mesh_overlay as mesh_overlay

    drawn = []

    def fake_draw(image, poses, K, meshes, colors):
        drawn.append(len(poses))
        return image + 1

    monkeypatch.setattr(mesh_overlay, "draw_model_outlines", fake_draw)

    def page():
        import numpy as np
        import streamlit as st

        from deep6dpose.app.widgets import with_outlines

        img = np.zeros((8, 8, 3), np.uint8)
        t = np.array([0.0, 0.0, 500.0 + st.session_state.get("dz", 0.0)])
        meshes = st.session_state.setdefault("meshes", {1: "mesh"})
        out = with_outlines(img, [(1, np.eye(3), t)], np.eye(3), meshes, [(1, 2, 3)])
        st.write(int(out.sum()))

    at = AppTest.from_function(page)
    at.run()
    at.run()
    assert not at.exception and drawn == [1]
    at.session_state["dz"] = 5.0
    at.run()
    assert drawn == [1, 1]
    at.session_state["dz"] = 0.0
    at.run()
    assert drawn == [1, 1]
