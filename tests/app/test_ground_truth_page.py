"""The Ground-truth page with ``streamlit.testing.v1.AppTest``: prediction beside ground truth with per-object
metrics, for a bundled sample, uploaded BOP files or a local BOP folder, scored as the evaluation scores.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from deep6dpose.app import support as sup
from deep6dpose.app import tables
from deep6dpose.app import uploads
from deep6dpose.geometry import box3d_corners, project_points
from deep6dpose.structures import Detection
from deep6dpose.app import sidebar, viewer_panel
from app_testing import (BUNDLED_SAMPLES, CUBE, FakePredictor, H, K, LMO_CLASSES, LMO_INFO, T1, W, _app, _images,
                         _texts, _under, _upload, _write_models, fake, lmo_data, ply_reads, sample_dataset,
                         two_checkpoints)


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


def test_scene_gt_upload_checks_objects_and_builds_boxes():
    from deep6dpose.errors import BOPFormatError

    gt = {"3": [{"obj_id": 1, "cam_R_m2c": np.eye(3).reshape(9).tolist(), "cam_t_m2c": T1.tolist()}]}
    gts, im_id = uploads.parse_scene_gt_file(json.dumps(gt).encode(), "scene_gt.json", {1: CUBE}, K, (H, W))
    assert im_id == 3 and len(gts) == 1 and gts[0].obj_id == 1
    uv = project_points(box3d_corners(CUBE), np.eye(3), T1, K)
    assert np.allclose(gts[0].box, np.concatenate([uv.min(0), uv.max(0)]))
    with pytest.raises(BOPFormatError, match=r"scene_gt.json: .*obj_id 1 is not in models_info"):
        uploads.parse_scene_gt_file(json.dumps(gt).encode(), "scene_gt.json", {2: CUBE}, K, (H, W))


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
