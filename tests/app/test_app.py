"""The Streamlit app, page by page, with ``streamlit.testing.v1.AppTest``: uploads give overlays, tables and
downloads; the ground-truth page shows per-object metrics; bad files give one clear message, never a traceback.

Most tests use a fake predictor (deterministic detections, no network) patched into the app's cached loader;
one test runs a real (untrained) checkpoint end to end, and the Model page reads a real checkpoint's metadata.
"""

from __future__ import annotations

import io
import json
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import write_untrained_checkpoint
from deep6dpose.app import support as sup
from deep6dpose.app import evaluation
from deep6dpose.app import tables
from deep6dpose.app import uploads
from deep6dpose.geometry import Camera, box3d_corners, project_points
from deep6dpose.structures import Detection
from deep6dpose.app import sidebar, viewer_panel

APP = str(Path(__file__).resolve().parents[2] / "app.py")
H, W = 240, 320
K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
CUBE = {"min_x": -40.0, "min_y": -40.0, "min_z": -40.0, "size_x": 80.0, "size_y": 80.0, "size_z": 80.0,
        "diameter": 138.6}
T1 = np.array([0.0, 0.0, 600.0])  # the cube the fake predictor finds (and the GT of the sample dataset)
T2 = np.array([150.0, 50.0, 700.0])  # a second GT object it misses


class FakePredictor:
    """Stands in for :class:`deep6dpose.inference.predictor.Predictor`: finds object 1 at pose (I, T1) in any image."""

    def __init__(self, classes=None, models_info=None, score_threshold=0.5, R=None):
        self.classes = list(classes or [(1, "cube"), (2, "block")])
        self.models_info = dict(models_info or {1: dict(CUBE), 2: dict(CUBE)})
        self.default_K = K.copy()
        self.image_size = (H, W)
        self.score_threshold = score_threshold
        self.summary = {}
        self.calls = 0
        self.R = np.eye(3) if R is None else np.asarray(R, float)  # the rotation of what it finds

    @property
    def names(self):
        return dict(self.classes)

    def __call__(self, image, K=None, score_threshold=None):
        self.calls += 1
        image = np.asarray(image)
        h, w = image.shape[:2]
        K = Camera(self.default_K, self.image_size).scaled_to((h, w)).K if K is None else np.asarray(K)
        uv = project_points(box3d_corners(CUBE), np.eye(3), T1, K)
        box = np.concatenate([uv.min(0), uv.max(0)])
        mask = np.zeros((h, w), bool)
        x1, y1, x2, y2 = np.round(box).astype(int)
        mask[max(0, y1):y2, max(0, x1):x2] = True
        return [Detection(1, self.names[1], 0.93, box, mask, self.R.copy(), T1.copy())]


def _png(a: np.ndarray, **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a, **kw).save(buf, format="PNG")
    return buf.getvalue()


def _rgb_png(h=H, w=W, seed=0) -> bytes:
    return _png(np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8))


@pytest.fixture
def sample_dataset(tmp_path):
    """A tiny BOP dataset: models (two cubes), camera.json, one scene with two images and GT."""
    from deep6dpose.data import bop

    root = tmp_path / "bop_sample"
    models = root / "models"
    models.mkdir(parents=True)
    bop.save_models_info(models / "models_info.json", {1: {**CUBE, "name": "cube"}, 2: {**CUBE, "name": "block"}})
    v = box3d_corners(CUBE).astype(np.float32)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    for o in (1, 2):
        bop.save_ply(models / f"obj_{o:06d}.ply", v, faces)
    bop.save_camera(root / "camera.json", K, W, H)
    scene = root / "test" / "000000"
    (scene / "rgb").mkdir(parents=True)
    gt = {im: [{"obj_id": 1, "cam_R_m2c": np.eye(3), "cam_t_m2c": T1},
               {"obj_id": 2, "cam_R_m2c": np.eye(3), "cam_t_m2c": T2}] for im in (0, 1)}
    bop.save_scene_gt(scene / "scene_gt.json", gt)
    bop.save_scene_camera(scene / "scene_camera.json", {im: {"cam_K": K} for im in (0, 1)})
    for im in (0, 1):
        bop.save_image(scene / "rgb" / f"{im:06d}.png",
                       np.random.default_rng(im).integers(0, 255, (H, W, 3), dtype=np.uint8))
    return root


@pytest.fixture
def fake(monkeypatch, tmp_path, sample_dataset):
    """App wired to the fake predictor, a bundled-checkpoint folder with one file, the tmp sample dataset."""
    ckpts = tmp_path / "ckpts"
    ckpts.mkdir()
    (ckpts / "fake.safetensors").write_bytes(b"fake")
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(ckpts))
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.setattr(sup, "SAMPLES_DIR", sample_dataset)
    predictor = FakePredictor()
    monkeypatch.setattr(sidebar, "load_predictor", lambda path, mtime: predictor)
    return predictor


def _app():
    from streamlit.testing.v1 import AppTest

    at = AppTest.from_file(APP, default_timeout=120)
    at.run()
    assert not at.exception, at.exception
    return at


def _texts(elements) -> list[str]:
    return [str(e.value) for e in elements]


def _upload(at, name, data, mime="image/png", key="images"):
    at.file_uploader(key=key).upload(name, data, mime).run()
    assert not at.exception, at.exception
    return at


def _images(at) -> list:
    """The page's images, without the dataset browser's thumbnails (captioned ``scene/im``)."""
    import re

    return [i for i in at.get("image")
            if not (i.proto.imgs and re.fullmatch(r"(> )?\d{6}/\d{6}", i.proto.imgs[0].caption or ""))]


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


def test_ground_truth_page_bundled_sample_metrics(fake):
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    assert not at.exception and not at.error, _texts(at.error)
    assert len(_images(at)) == 2  # prediction | GT vs prediction
    (table,) = at.dataframe
    df = table.value.set_index("object")
    assert bool(df.loc["cube", "matched"]) and bool(df.loc["cube", "ADD(-S) pass"])
    assert df.loc["cube", "re (deg)"] == pytest.approx(0.0, abs=1e-3)
    assert df.loc["cube", "te (mm)"] == pytest.approx(0.0, abs=1e-3)
    assert bool(df.loc["cube", "5cm5deg pass"]) and bool(df.loc["cube", "2D-pose pass"])
    assert not bool(df.loc["block", "matched"]) and not bool(df.loc["block", "ADD(-S) pass"])
    assert df.loc["cube", "threshold (mm)"] == pytest.approx(13.9, abs=0.05)  # 10 % of the diameter
    assert any("1 / 2" in t for t in _texts(at.markdown))
    # Browse to the other image of the scene.
    at.selectbox(key="sample_im").set_value(1).run()
    assert not at.exception and len(at.dataframe) == 1


def test_ground_truth_page_uploaded_files_and_errors(fake, sample_dataset):
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    at.radio(key="gt_source").set_value("Upload image + BOP files").run()
    scene = sample_dataset / "test" / "000000"
    at.file_uploader(key="gt_image").upload("000001.png", (scene / "rgb" / "000001.png").read_bytes(), "image/png")
    at.file_uploader(key="gt_scene_camera").upload("scene_camera.json", (scene / "scene_camera.json").read_bytes(),
                                                   "application/json")
    at.file_uploader(key="gt_scene_gt").upload("scene_gt.json", b"[1, 2", "application/json").run()
    (err,) = _texts(at.error)
    assert err.startswith("scene_gt.json:") and "JSON" in err
    bad = json.loads((scene / "scene_gt.json").read_text())
    bad["1"][1]["obj_id"] = 42
    at.file_uploader(key="gt_scene_gt").upload("scene_gt.json", json.dumps(bad).encode(), "application/json").run()
    (err,) = _texts(at.error)
    assert err.startswith("scene_gt.json:") and "obj_id 42" in err
    at.file_uploader(key="gt_scene_gt").upload("scene_gt.json", (scene / "scene_gt.json").read_bytes(),
                                               "application/json").run()
    assert not at.error, _texts(at.error)
    assert at.number_input(key="gt_im_id").value == 1  # read from the file name
    df = at.dataframe[0].value.set_index("object")
    assert bool(df.loc["cube", "matched"]) and not bool(df.loc["block", "matched"])


def test_ground_truth_page_local_folder(fake, sample_dataset, tmp_path):
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    at.radio(key="gt_source").set_value("Local BOP folder").run()
    at.text_input(key="gt_path").input(str(tmp_path / "nowhere")).run()
    (err,) = _texts(at.error)
    assert "nowhere" in err and "not found" in err
    at.text_input(key="gt_path").input(str(sample_dataset)).run()
    assert not at.error and len(at.dataframe) == 1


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


BUNDLED_SAMPLES = Path(__file__).resolve().parents[2] / "assets" / "samples"


@pytest.mark.skipif(not any(BUNDLED_SAMPLES.glob("*/[0-9]*/scene_gt.json")), reason="assets/samples not built yet")
def test_ground_truth_page_on_the_bundled_samples(monkeypatch, tmp_path):
    """The real bundled sample dataset through the page, with an oracle predictor (GT poses shifted by 5 mm)."""
    from deep6dpose.data.bop import BOPDataset

    ds = BOPDataset(BUNDLED_SAMPLES)

    class Oracle(FakePredictor):
        def __init__(self):
            super().__init__()
            self.classes = [(o, ds.names[o]) for o in ds.obj_ids]
            self.models_info = dict(ds.models_info)

        def __call__(self, image, K=None, score_threshold=None):
            i = next(k for k in range(len(ds.images)) if np.array_equal(ds.rgb(k), image))
            return [Detection(g.obj_id, ds.names[g.obj_id], 0.9, g.box, np.zeros(image.shape[:2], bool), g.R,
                              g.t + np.array([5.0, 0.0, 0.0])) for g in ds.gt(i)]

    oracle = Oracle()
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.setattr(sidebar, "load_predictor", lambda path, mtime: oracle)
    ckpts = tmp_path
    (ckpts / "oracle.safetensors").write_bytes(b"x")
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(ckpts))
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    assert not at.exception and not at.error, _texts(at.error)
    df = at.dataframe[0].value
    gts = ds.gt(0)
    assert len(df) == len(gts) and df["matched"].all()
    assert np.allclose(df["te (mm)"], 5.0, atol=0.05) and np.allclose(df["re (deg)"], 0.0, atol=0.05)
    assert np.allclose(df["dz (mm)"], 0.0, atol=0.05)  # the 5 mm offset is along x, none of it in depth
    assert df["5cm5deg pass"].all()


# ---------------------------------------------------------------------------------------------------------------
# The page logic without Streamlit (deep6dpose.app.support)
# ---------------------------------------------------------------------------------------------------------------


def test_detection_rows_axis_angle_and_distance():
    Rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    d = Detection(3, "mug", 0.8, np.zeros(4), np.zeros((4, 4), bool), Rz90, np.array([30.0, 40.0, 1200.0]))
    (row,) = tables.detection_rows([d])
    assert row["rotation angle (deg)"] == pytest.approx(90.0) and row["rotation axis"] == "(+0.00, +0.00, +1.00)"
    assert row["distance (mm)"] == pytest.approx(np.linalg.norm([30, 40, 1200]), abs=0.05)
    assert (row["object"], row["obj_id"], row["t_z (mm)"]) == ("mug", 3, 1200.0)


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


def test_scene_gt_upload_checks_objects_and_builds_boxes():
    from deep6dpose.errors import BOPFormatError

    gt = {"3": [{"obj_id": 1, "cam_R_m2c": np.eye(3).reshape(9).tolist(), "cam_t_m2c": T1.tolist()}]}
    gts, im_id = uploads.parse_scene_gt_file(json.dumps(gt).encode(), "scene_gt.json", {1: CUBE}, K, (H, W))
    assert im_id == 3 and len(gts) == 1 and gts[0].obj_id == 1
    uv = project_points(box3d_corners(CUBE), np.eye(3), T1, K)
    assert np.allclose(gts[0].box, np.concatenate([uv.min(0), uv.max(0)]))
    with pytest.raises(BOPFormatError, match=r"scene_gt.json: .*obj_id 1 is not in models_info"):
        uploads.parse_scene_gt_file(json.dumps(gt).encode(), "scene_gt.json", {2: CUBE}, K, (H, W))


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


BUNDLED_CHECKPOINT = Path(__file__).resolve().parents[2] / "assets" / "checkpoints" / sidebar.DEFAULT_CHECKPOINT


@pytest.mark.skipif(not BUNDLED_CHECKPOINT.is_file() or not any(BUNDLED_SAMPLES.glob("*/[0-9]*/scene_gt.json")),
                    reason="bundled checkpoint or samples not built yet")
def test_bundled_checkpoint_on_bundled_sample_end_to_end(monkeypatch):
    """The shipped checkpoint (default choice) and sample through the Predict and Ground-truth pages."""
    import torch

    from deep6dpose.data.bop import BOPDataset

    torch.set_num_threads(1)
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.delenv(sidebar.CHECKPOINTS_ENV, raising=False)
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


def _bundled_app_on_first_sample(monkeypatch):
    """The app on the bundled default checkpoint (one thread, no viewer) with the first bundled sample picked."""
    import torch

    torch.set_num_threads(1)
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.delenv(sidebar.CHECKPOINTS_ENV, raising=False)
    at = _app()
    first = at.multiselect(key="sample_images").options[0]
    at.multiselect(key="sample_images").select(first).run()
    return at


@pytest.mark.skipif(not BUNDLED_CHECKPOINT.is_file() or not any(BUNDLED_SAMPLES.glob("*/[0-9]*/scene_gt.json")),
                    reason="bundled checkpoint or samples not built yet")
def test_refine_switch_refines_the_bundled_checkpoints_poses_on_both_pages(monkeypatch):
    """The sidebar switch (the bundled objects' meshes are found) adds the refinement's columns to the detections
    table and moves some poses; it stays on across pages and off again gives the network's poses."""
    at = _bundled_app_on_first_sample(monkeypatch)
    plain = at.dataframe[0].value
    assert "refined" not in plain.columns and not at.checkbox(key="refine").disabled
    at.checkbox(key="refine").check().run()
    assert not at.exception and not at.error, _texts(at.error)
    refined = at.dataframe[0].value
    assert {"refined", "silhouette px"} <= set(refined.columns) and len(refined) == len(plain)
    assert set(refined["refined"]) <= {"yes", "no"} and (refined["refined"] == "yes").any()
    # two network calls agree up to float rounding, which can flip the table's last digit (0.1 mm)
    moved = (refined["t_z (mm)"] - plain["t_z (mm)"]).abs() > 0.15
    assert (moved == (refined["refined"] == "yes")).all()
    at.checkbox(key="refine").uncheck().run()
    again = at.dataframe[0].value
    assert "refined" not in again.columns and (again["t_z (mm)"] == plain["t_z (mm)"]).all()
    at.checkbox(key="refine").check().run()
    at.switch_page("pages/ground_truth.py").run()
    assert not at.exception and not at.error, _texts(at.error)
    assert at.checkbox(key="refine").value is True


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


# ---------------------------------------------------------------------------------------------------------------
# Settings that persist across pages; each checkpoint's own threshold and objects
# ---------------------------------------------------------------------------------------------------------------

LMO_INFO = {1: {**CUBE, "diameter": 102.1}, 5: {**CUBE, "diameter": 201.4}}  # ids and diameters of LM-O objects
LMO_CLASSES = [(1, "ape"), (5, "can")]


@pytest.fixture
def two_checkpoints(monkeypatch, tmp_path, sample_dataset):
    """Two bundled 'checkpoints' with their own objects and calibrated thresholds: ``cubes`` (the sample
    dataset's cube and block, 0.5) and ``lmo`` (LM-O's ape and can, 0.75)."""
    ckpts = tmp_path / "ckpts"
    ckpts.mkdir()
    predictors = {"cubes.safetensors": FakePredictor(score_threshold=0.5),
                  "lmo.safetensors": FakePredictor(LMO_CLASSES, LMO_INFO, score_threshold=0.75)}
    for name in predictors:
        (ckpts / name).write_bytes(b"fake")
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(ckpts))
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.setattr(sup, "SAMPLES_DIR", sample_dataset)
    monkeypatch.setattr(sup, "SHARED_DATA_DIR", tmp_path / "no_shared", raising=False)  # (absent in old versions)
    monkeypatch.setattr(sidebar, "DEFAULT_CHECKPOINT", "cubes.safetensors")
    monkeypatch.setattr(sidebar, "load_predictor", lambda path, mtime: predictors[Path(path).name])
    return predictors


def _sidebar_captions(at) -> list[str]:
    return _texts(at.sidebar.caption)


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
    assert any("cubes's calibrated one is 0.50" in t for t in _sidebar_captions(at))
    at.button(key="thr_calibrated").click().run()
    assert at.slider(key="score_threshold").value == pytest.approx(0.5)
    at.selectbox(key="ckpt_choice").set_value("lmo.safetensors").run()
    assert at.slider(key="score_threshold").value == pytest.approx(0.75)


def _write_models(folder: Path, infos: dict, size: float, n_extra: int = 0, seed: int = 0) -> None:
    """A BOP models folder: models_info.json (without names) and one cube mesh per object, with ``n_extra``
    random vertices on the cube's faces (so two folders give different model points)."""
    from deep6dpose.data import bop

    folder.mkdir(parents=True)
    bop.save_models_info(folder / "models_info.json", infos)
    v = box3d_corners({"min_x": -size / 2, "min_y": -size / 2, "min_z": -size / 2,
                       "size_x": size, "size_y": size, "size_z": size})
    rng = np.random.default_rng(seed)
    extra = rng.uniform(-size / 2, size / 2, (n_extra, 3))
    extra[np.arange(n_extra), rng.integers(0, 3, n_extra)] = size / 2
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    for o in infos:
        bop.save_ply(folder / f"obj_{o:06d}.ply", np.vstack([v, extra]).astype(np.float32), faces)


@pytest.fixture
def lmo_data(two_checkpoints, tmp_path, monkeypatch):
    """``<shared>/data/lmo`` next to the repository, as LM-O lays it out: models/ (no names in models_info, so
    they are LINEMOD's by the folder's name), models_eval/ (other points), camera.json and one test scene whose
    image 3 has the ape (obj 1) at the pose the fake predictor finds, rotated by 30 degrees about z."""
    from deep6dpose.data import bop

    shared = tmp_path / "shared" / "data"
    root = shared / "lmo"
    _write_models(root / "models", LMO_INFO, 80.0, n_extra=300, seed=1)
    _write_models(root / "models_eval", LMO_INFO, 80.0, n_extra=40, seed=2)
    bop.save_camera(root / "camera.json", K, W, H)
    scene = root / "test" / "000002"
    (scene / "rgb").mkdir(parents=True)
    c, s_ = np.cos(np.radians(30)), np.sin(np.radians(30))
    Rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    bop.save_scene_gt(scene / "scene_gt.json", {3: [{"obj_id": 1, "cam_R_m2c": Rz, "cam_t_m2c": T1}]})
    bop.save_scene_camera(scene / "scene_camera.json", {3: {"cam_K": K}})
    bop.save_image(scene / "rgb" / "000003.png", np.random.default_rng(3).integers(0, 255, (H, W, 3), np.uint8))
    monkeypatch.setattr(sup, "SHARED_DATA_DIR", shared, raising=False)
    return root


@pytest.fixture
def ply_reads(monkeypatch):
    """Every model file read (the viewer's meshes, the metrics' points), resolved."""
    from deep6dpose.data import bop

    seen: list[Path] = []
    real = bop.load_ply

    def spy(path):
        seen.append(Path(path).resolve())
        return real(path)

    monkeypatch.setattr(bop, "load_ply", spy)
    return seen


def _under(paths, folder: Path) -> list[Path]:
    return [p for p in paths if p.is_relative_to(folder.resolve())]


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


def _gt_table_add(at) -> float:
    df = at.dataframe[0].value.set_index("object")
    return float(df.loc["ape", "ADD(-S) (mm)"])


def test_lmo_metrics_use_lmo_models_eval_as_evaluate_does(lmo_data, ply_reads):
    """On every ground-truth route, ADD(-S) of the lmo checkpoint is computed on LM-O's models_eval points, as
    ``deep6dpose.evaluation.evaluate`` takes them, never on the bundled objects' meshes that share the ids."""
    from deep6dpose.data.bop import BOPDataset
    from deep6dpose.evaluation.evaluate import evaluate_dataset

    expected = evaluate_dataset(two_lmo := FakePredictor(LMO_CLASSES, LMO_INFO, 0.75), BOPDataset(lmo_data),
                                progress=False).results[0].rows[0].add_s
    assert two_lmo.calls == 1 and expected > 1.0
    at = _app()
    at.selectbox(key="ckpt_choice").set_value("lmo.safetensors").run()
    at.switch_page("pages/ground_truth.py").run()
    at.radio(key="gt_source").set_value("Local BOP folder").run()
    at.text_input(key="gt_path").input(str(lmo_data)).run()
    assert not at.error and not at.warning, (_texts(at.error), _texts(at.warning))
    assert _gt_table_add(at) == pytest.approx(expected, abs=0.05)
    # The upload route: the image and its BOP files, the objects the checkpoint's (found in ../shared).
    at.radio(key="gt_source").set_value("Upload image + BOP files").run()
    scene = lmo_data / "test" / "000002"
    at.file_uploader(key="gt_image").upload("000003.png", (scene / "rgb" / "000003.png").read_bytes(), "image/png")
    at.file_uploader(key="gt_scene_camera").upload("scene_camera.json", (scene / "scene_camera.json").read_bytes(),
                                                   "application/json")
    at.file_uploader(key="gt_scene_gt").upload("scene_gt.json", (scene / "scene_gt.json").read_bytes(),
                                               "application/json").run()
    assert not at.error, _texts(at.error)
    assert _gt_table_add(at) == pytest.approx(expected, abs=0.05)
    assert _under(ply_reads, lmo_data / "models_eval") and not _under(ply_reads, sup.OBJECTS_DIR)


def test_ground_truth_of_another_object_set_is_named_by_names_and_diameters(lmo_data):
    """The cubes checkpoint shares obj_id 1 with LM-O: the warning says that the objects differ."""
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    at.radio(key="gt_source").set_value("Local BOP folder").run()
    at.text_input(key="gt_path").input(str(lmo_data)).run()
    (warning,) = _texts(at.warning)
    assert "obj_id 1: 'ape', 102.1 mm in the ground truth; 'cube', 138.6 mm in the checkpoint" in warning


@pytest.mark.skipif(not any(BUNDLED_SAMPLES.glob("*/[0-9]*/scene_gt.json")), reason="assets/samples not built yet")
def test_ground_truth_page_scores_as_evaluate_does(monkeypatch, tmp_path):
    """The page's ADD(-S) of a bundled sample equals ``evaluate_dataset``'s on the same image and poses (the same
    model points, all of them), for poses off by 10 degrees."""
    from deep6dpose.data.bop import BOPDataset
    from deep6dpose.evaluation.evaluate import evaluate_dataset

    ds = BOPDataset(BUNDLED_SAMPLES)
    c, s_ = np.cos(np.radians(10)), np.sin(np.radians(10))
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s_], [0.0, s_, c]])

    class Oracle(FakePredictor):
        def __init__(self):
            super().__init__([(o, ds.names[o]) for o in ds.obj_ids], dict(ds.models_info))

        def __call__(self, image, K=None, score_threshold=None):
            i = next(k for k in range(len(ds.images)) if np.array_equal(ds.rgb(k), image))
            return [Detection(g.obj_id, ds.names[g.obj_id], 0.9, g.box, np.zeros(image.shape[:2], bool),
                              g.R @ tilt, g.t) for g in ds.gt(i)]

    oracle = Oracle()
    report = evaluate_dataset(oracle, ds, max_images=1, progress=False)
    expected = {r.gt_id: r.add_s for r in report.results[0].rows}
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.setattr(sidebar, "load_predictor", lambda path, mtime: oracle)
    (tmp_path / "oracle.safetensors").write_bytes(b"x")
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(tmp_path))
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    assert not at.exception and not at.error and not at.warning, (_texts(at.error), _texts(at.warning))
    df = at.dataframe[0].value.set_index("gt")
    got = {int(g): float(v) for g, v in df["ADD(-S) (mm)"].items() if g in expected}
    assert got.keys() == expected.keys()
    assert all(got[g] == pytest.approx(expected[g], abs=0.051) for g in expected), (got, expected)
    # the same image uploaded with its BOP files (scene_gt_info.json included) scores the same
    at.radio(key="gt_source").set_value("Upload image + BOP files").run()
    scene = BUNDLED_SAMPLES / "test" / "000000"
    name = sorted((scene / "rgb").iterdir())[0].name
    for key, path, mime in (("gt_image", scene / "rgb" / name, "image/jpeg"),
                            ("gt_scene_gt", scene / "scene_gt.json", "application/json"),
                            ("gt_scene_camera", scene / "scene_camera.json", "application/json"),
                            ("gt_scene_gt_info", scene / "scene_gt_info.json", "application/json")):
        _upload(at, path.name, path.read_bytes(), mime, key=key)
    assert not at.exception and not at.error, _texts(at.error)
    up = at.dataframe[0].value.set_index("gt")
    same = [c for c in ("matched", "box IoU", "re (deg)", "te (mm)", "ADD(-S) (mm)", "ADD(-S) pass", "2D-pose pass")
            if c in df.columns]
    assert len(same) >= 6 and up.index.equals(df.index) and up[same].equals(df[same])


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


def test_object_sets_compared_by_ids_names_and_diameters(tmp_path):
    from deep6dpose.data import bop

    names = {1: "ape", 5: "can"}
    assert sup.object_set_problems(names, LMO_INFO, {1: {**CUBE, "diameter": 102.2}, 5: LMO_INFO[5]},
                                   {1: "Ape", 5: "obj_000005"}) == []  # 0.1 % apart, case, a placeholder name
    problems = sup.object_set_problems(names, LMO_INFO, {1: {**CUBE, "diameter": 121.8}, 7: CUBE},
                                       {1: "mug"}, where="X")
    assert problems == ["obj_id 1: 'mug', 121.8 mm in X; 'ape', 102.1 mm in the checkpoint",
                        "obj_id 5 (can): not in X"]
    # Same ids and names, another size: not the same objects.
    assert sup.object_set_problems(names, LMO_INFO, {1: LMO_INFO[1], 5: {**CUBE, "diameter": 150.0}}, names)
    # resolve_object_models: the user's folder only when its objects are the checkpoint's.
    good = tmp_path / "shared" / "lmo" / "models"
    _write_models(good, LMO_INFO, 80.0)
    found = sup.resolve_object_models("lmo", names, LMO_INFO, shared_data=tmp_path / "shared")
    assert (found.folder, found.how) == (good, "found") and "found automatically" in found.note
    wrong = tmp_path / "other" / "models"
    _write_models(wrong, {1: {**CUBE, "name": "mug", "diameter": 121.8}, 5: LMO_INFO[5]}, 80.0)
    refused = sup.resolve_object_models("lmo", names, LMO_INFO, wrong, shared_data=tmp_path / "shared")
    assert refused.folder is None and refused.how == "boxes" and "'mug'" in refused.problems[0]
    none = sup.resolve_object_models("lmo", names, LMO_INFO, shared_data=tmp_path / "nothing")
    assert none.folder is None and "3D boxes" in none.note and "\n" not in none.note
    assert sup.resolve_object_models("x", names, LMO_INFO, tmp_path / "missing").folder is None
    bop.save_models_info(tmp_path / "shared" / "lmo" / "models" / "models_info.json", {1: LMO_INFO[1]})
    assert sup.resolve_object_models("lmo", names, LMO_INFO, shared_data=tmp_path / "shared").folder is None


def test_ground_truth_figure_labels_do_not_cover_one_another():
    from deep6dpose.structures import GTInstance

    img = np.zeros((H, W, 3), np.uint8)
    # Three GT boxes whose labels would sit on one another (bottom-left corners 6 px apart).
    gts = [GTInstance(o, np.eye(3), T1, np.array([40.0 + 4 * o, 60.0, 120.0, 100.0 + 6 * o]), gt_id=o)
           for o in (1, 2, 3)]
    labels = [(f"GT object {o}", (int(g.box[0]), int(g.box[3]))) for o, g in zip((1, 2, 3), gts)]
    anchors = tables.place_labels(img.shape, labels)
    rects = [tables._tag_rect(img.shape, t, a) for (t, _), a in zip(labels, anchors)]
    for i in range(3):
        for j in range(i):
            a, b = rects[i], rects[j]
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (rects, anchors)
    assert all(0 <= r[0] and r[2] <= W and 0 <= r[1] and r[3] <= H for r in rects)
    out = tables.gt_vs_pred_image(img, [], gts, K, {o: CUBE for o in (1, 2, 3)}, {}, {1: "a", 2: "b", 3: "c"})
    tag = np.all(out == (0, 140, 0), axis=2)
    assert tag.sum() > 3 * 200  # three tags drawn, each of its own area


# ---------------------------------------------------------------------------------------------------------------
# One scoring for every GT route: uploads score as their dataset folder does
# ---------------------------------------------------------------------------------------------------------------

def _routes_agree(root: Path, i: int, with_info: bool = True) -> list:
    """The image's ground truth from its dataset folder and from its uploaded files: the same instances (boxes,
    visible fractions, poses); returns the folder's."""
    from deep6dpose.data.bop import BOPDataset

    ds = BOPDataset(root)
    scene_id, im_id = ds.images[i]
    scene = next(p for p in (root / "test", root) if (p / f"{scene_id:06d}").is_dir()) / f"{scene_id:06d}"
    K = np.asarray(ds.K(i))
    folder = ds.gt(i, load_masks=False)
    info = (scene / "scene_gt_info.json").read_bytes() if with_info else None
    up, got_id = uploads.parse_scene_gt_file((scene / "scene_gt.json").read_bytes(), "scene_gt.json", ds.models_info, K,
                                         ds.rgb(i).shape[:2], im_id=im_id, info_data=info)
    assert got_id == im_id and len(up) == len(folder)
    for a, b in zip(folder, up):
        assert (a.obj_id, a.gt_id) == (b.obj_id, b.gt_id)
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
        assert np.allclose(a.box, b.box) and a.visib_fract == b.visib_fract
    return folder


def test_uploaded_gt_files_give_the_folders_instances_on_a_bundled_sample():
    folder = _routes_agree(BUNDLED_SAMPLES, 0)
    assert any(g.visib_fract < 1.0 for g in folder)  # the sample has occluded instances: the file mattered


def test_uploaded_gt_files_give_the_folders_instances_on_an_lmo_photo(lmo_dir):
    folder = _routes_agree(lmo_dir, 0)
    assert len(folder) >= 5 and any(g.visib_fract < 0.9 for g in folder)


def test_without_gt_info_the_upload_boxes_are_the_folder_routes_projected_boxes(tmp_path):
    import shutil

    root = tmp_path / "no_info"
    shutil.copytree(BUNDLED_SAMPLES, root)
    for p in root.glob("*/*/scene_gt_info.json"):
        p.unlink()
    folder = _routes_agree(root, 0, with_info=False)
    assert all(g.visib_fract == 1.0 for g in folder)


def test_gt_info_of_another_image_or_length_is_refused_by_name():
    from deep6dpose.errors import BOPFormatError

    scene = BUNDLED_SAMPLES / "test" / "000000"
    gt, cam = (scene / "scene_gt.json").read_bytes(), np.array(json.loads((scene / "scene_camera.json").read_text())
                                                               ["0"]["cam_K"]).reshape(3, 3)
    info = json.loads((scene / "scene_gt_info.json").read_text())
    from deep6dpose.data.bop import load_models_info

    infos = load_models_info(BUNDLED_SAMPLES / "models" / "models_info.json")
    with pytest.raises(BOPFormatError, match=r"mine_info.json: no entry for im_id 0"):
        uploads.parse_scene_gt_file(gt, "scene_gt.json", infos, cam, (480, 640), im_id=0,
                                info_data=json.dumps({"7": info["0"]}).encode(), info_name="mine_info.json")
    with pytest.raises(BOPFormatError, match=r"mine_info.json: im_id 0: scene_gt_info has 1 entries for"):
        uploads.parse_scene_gt_file(gt, "scene_gt.json", infos, cam, (480, 640), im_id=0,
                                info_data=json.dumps({"0": info["0"][:1]}).encode(), info_name="mine_info.json")


# ------------------------------------------------------------------------------------------------------------
# Dataset browser, worst images, evaluation kept, row selection
# ------------------------------------------------------------------------------------------------------------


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


def test_dataset_browser_previous_next_and_thumbnails(fake, sample_dataset):
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    assert at.selectbox(key="sample_im").value == 0
    assert at.button(key="sample_prev").disabled and not at.button(key="sample_next").disabled
    thumbs = [b for b in at.button if b.key and b.key.startswith("sample_thumb_")]
    assert [b.key for b in thumbs] == ["sample_thumb_0", "sample_thumb_1"] and thumbs[0].disabled
    at.button(key="sample_next").click().run()
    assert not at.exception and at.selectbox(key="sample_im").value == 1
    assert at.button(key="sample_next").disabled
    at.button(key="sample_thumb_0").click().run()
    assert at.selectbox(key="sample_im").value == 0
    # The choice is kept across pages.
    at.button(key="sample_next").click().run()
    at.switch_page("pages/evaluate.py").run()
    at.switch_page("pages/ground_truth.py").run()
    assert at.selectbox(key="sample_im").value == 1


def test_gallery_window_and_thumbnail():
    assert sup.gallery_window(0, 0) == [] and sup.gallery_window(1, 0) == [0]
    assert sup.gallery_window(100, 50, 8) == list(range(46, 54))
    img = np.zeros((480, 640, 3), np.uint8)
    assert sup.thumbnail(img).shape == (120, 160, 3) and sup.thumbnail(img[:100, :100]).shape == (100, 100, 3)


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
