"""Bad BOP files (intrinsics, ground truth, JSON, folder names) through the library, the CLIs, the app pages and property-based garbage.

Moved from tests/test_bad_inputs.py; the shared corpus tables and helpers are in ``bad_common.py``."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bad_common import (  # noqa: F401 - names and fixtures shared by the bad-input tests
    BAD, BAD_GT, BAD_INTRINSICS, BOPFormatError, FAR_PP, FOCAL_MAX_PX, FOCAL_MIN_PX, GOOD_GT, H_K,
    HealthCheck, InputError, OBJECTS_INFO, RAW_K, REPO, W_K, _Ks, _PARSERS, _app, _app_camera_cases, _docs,
    _errors, _gt_upload_case, _one_error_line, _png, _raw_cam_K, _run, _upload, bop, check_intrinsics,
    fake_app, garbage_dir, given, good_checkpoint, json, load_checkpoint, mbi, np, project_points, pytest, re,
    settings, shutil, st, uploads,
)


@pytest.mark.parametrize("name", sorted(BAD_INTRINSICS))
def test_bad_intrinsics_are_refused(name):
    path = BAD / "intrinsics" / name
    loader = bop.load_camera if name.startswith("camera") else bop.load_scene_camera
    with pytest.raises(BOPFormatError, match=re.escape(BAD_INTRINSICS[name])) as e:
        loader(path)
    assert str(e.value).startswith(str(path))
    if RAW_K[name] is not None:  # the one check of K says the same of the bare matrix
        with pytest.raises(InputError, match=RAW_K[name]) as e:
            check_intrinsics(_raw_cam_K(name), (H_K, W_K), name="cam_K")
        assert str(e.value).startswith("cam_K")


def test_deeply_nested_json_at_every_boundary(tmp_path):
    """100 000 levels (the corpus files have 30 000): scene_gt.json, scene_camera.json, camera.json and checkpoint
    metadata give one Deep6DPoseError naming the file, never RecursionError."""
    from deep6dpose.errors import Deep6DPoseError
    from safetensors.numpy import save_file

    deep = mbi.deep_json(100_000)
    cases = {"scene_gt.json": bop.load_scene_gt, "scene_camera.json": bop.load_scene_camera,
             "camera.json": bop.load_camera, "models_info.json": bop.load_models_info,
             "scene_gt_info.json": bop.load_scene_gt_info}
    for name, loader in cases.items():
        path = tmp_path / name
        path.write_text(deep)
        with pytest.raises(BOPFormatError, match="JSON nested too deeply") as e:
            loader(path)
        assert str(e.value).startswith(str(path))
    ckpt = tmp_path / "deep.safetensors"
    save_file({"w": np.zeros(3, np.float32)}, str(ckpt), metadata={"deep6dpose": deep})
    with pytest.raises(Deep6DPoseError, match="metadata: JSON nested too deeply") as e:
        load_checkpoint(ckpt)
    assert str(e.value).startswith(str(ckpt))


def test_unusable_folder_names_give_messages(tmp_path):
    """``~nosuchuser/data`` raised RuntimeError and a 300-character name OSError where BOP folders are opened."""
    for path, text in [("~nosuchuser_d6d/data", "cannot expand '~nosuchuser_d6d': no such user"),
                       (str(tmp_path / ("f" * 300)), "a file or folder name of 300 bytes is too long")]:
        with pytest.raises(BOPFormatError, match=re.escape(text)):
            bop.BOPDataset(path)
        with pytest.raises(BOPFormatError, match=re.escape(text)):
            bop.BOPDataset(REPO / "assets" / "samples", models=path)


def test_far_principal_point_is_refused_for_its_image():
    path = BAD / "intrinsics" / FAR_PP
    K = bop.load_scene_camera(path)[0]["cam_K"]  # a valid matrix on its own ...
    with pytest.raises(InputError, match=r"principal point \(5000.0, 242.0\) is far outside the 640x480 image"):
        check_intrinsics(K, (H_K, W_K))  # ... but not for a 640 x 480 image
    with pytest.raises(InputError, match="far outside"):
        uploads.parse_camera_file(path.read_bytes(), FAR_PP, image_size=(H_K, W_K))


@pytest.mark.parametrize("name", sorted(BAD_GT))
def test_bad_ground_truth_is_refused(name):
    path = BAD / "gt" / name
    with pytest.raises(BOPFormatError, match=BAD_GT[name]) as e:
        bop.load_scene_gt(path, OBJECTS_INFO)
    assert str(e.value).startswith(str(path))


@pytest.mark.parametrize("name", sorted(BAD_GT))
def test_bad_ground_truth_in_a_dataset_fails_at_construction(name, tiny_bop):
    scene = tiny_bop.split_dir / "000000"
    shutil.copyfile(BAD / "gt" / name, scene / "scene_gt.json")
    with pytest.raises(BOPFormatError, match=BAD_GT[name]) as e:
        bop.BOPDataset(tiny_bop.root)
    assert str(scene / "scene_gt.json") in str(e.value)


@pytest.mark.parametrize("kind,name", [("gt", n) for n in sorted(BAD_GT)]
                         + [("intrinsics", n) for n in sorted(BAD_INTRINSICS) if n.startswith("K_")]
                         + [("images", n) for n in ("empty.png", "truncated.png", "random_bytes.png")])
def test_evaluate_cli_refuses_bad_dataset_files(kind, name, tiny_bop, good_checkpoint, tmp_path, capsys):
    from deep6dpose.cli.evaluate import main

    scene = tiny_bop.split_dir / "000000"
    target = {"gt": scene / "scene_gt.json", "intrinsics": scene / "scene_camera.json",
              "images": scene / "rgb" / "000000.png"}[kind]
    shutil.copyfile(BAD / kind / name, target)
    expected = {"gt": BAD_GT, "intrinsics": BAD_INTRINSICS}.get(kind, {}).get(name, "")
    assert main(["--checkpoint", str(good_checkpoint), "--data", str(tiny_bop.root), "--out", str(tmp_path / "ev"),
                 "--no-progress"]) == 2
    _one_error_line(capsys.readouterr().err, str(target), expected)


@pytest.mark.parametrize("name", _app_camera_cases())
def test_predict_page_bad_camera_file_message_then_good_one(name, fake_app):
    at = _app()
    at.radio(key="k_mode").set_value("camera file")
    _run(at)
    _upload(at, "images", "photo.png", _png())
    _upload(at, "k_file", name, (BAD / "intrinsics" / name).read_bytes(), "application/json")
    errors = _errors(at)
    expected = "far outside the 640x480 image" if name == FAR_PP else BAD_INTRINSICS[name]
    assert len(errors) == 1 and errors[0].startswith("photo.png:") and name in errors[0] and expected in errors[0], errors
    good = json.dumps({"0": {"cam_K": mbi.K_GOOD}}).encode()
    _upload(at, "k_file", "scene_camera.json", good, "application/json")
    assert not at.error and len(at.dataframe) == 1


@pytest.mark.parametrize("name", sorted(BAD_GT))
def test_ground_truth_page_bad_gt_file_message_then_good_one(name, fake_app):
    at = _app()
    at.switch_page("pages/ground_truth.py")
    _run(at)
    _gt_upload_case(at, (BAD / "gt" / name).read_bytes(), name)
    errors = _errors(at)
    assert len(errors) == 1 and errors[0].startswith(f"{name}:") and BAD_GT[name] in errors[0], errors
    _gt_upload_case(at, GOOD_GT)
    assert not at.error, _errors(at)
    assert bool(at.dataframe[0].value["matched"].iloc[0])


@pytest.mark.parametrize("name", _app_camera_cases())
def test_ground_truth_page_bad_camera_file(name, fake_app):
    at = _app()
    at.switch_page("pages/ground_truth.py")
    _run(at)
    _gt_upload_case(at, GOOD_GT, cam=(BAD / "intrinsics" / name).read_bytes(), cam_name=name)
    errors = _errors(at)
    expected = "far outside the 640x480 image" if name == FAR_PP else BAD_INTRINSICS[name]
    assert len(errors) == 1 and errors[0].startswith(f"{name}") and expected in errors[0], errors


@pytest.mark.parametrize("name", ["not_rotation.json", "t_in_metres.json", "unparsable.json"])
def test_evaluate_page_bad_dataset_message(name, fake_app, tiny_bop):
    at = _app()
    at.switch_page("pages/evaluate.py")
    _run(at)
    shutil.copyfile(BAD / "gt" / name, tiny_bop.split_dir / "000000" / "scene_gt.json")
    at.text_input(key="eval_path").input(str(tiny_bop.root))
    at.button(key="eval_run").click()
    _run(at)
    errors = _errors(at)
    assert len(errors) == 1 and "scene_gt.json" in errors[0] and BAD_GT[name] in errors[0], errors


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(content=_docs, as_text=st.sampled_from(["json", "json", "json", "cut", "bytes"]), raw=st.binary(max_size=64))
def test_bop_parsers_raise_only_bop_format_error(content, as_text, raw, garbage_dir):
    text = json.dumps(content, allow_nan=True).encode()
    data = {"json": text, "cut": text[: max(1, len(text) // 2)], "bytes": raw + text}[as_text]
    path = garbage_dir / "file.json"
    path.write_bytes(data)
    for name, parse in _PARSERS.items():
        try:
            parse(path)
        except BOPFormatError as e:
            assert str(path) in str(e), (name, str(e))


@settings(max_examples=400, deadline=None)
@given(K=_Ks, size=st.none() | st.tuples(st.integers(1, 5000), st.integers(1, 5000)))
def test_check_intrinsics_raises_input_error_or_returns_valid_K(K, size):
    try:
        out = check_intrinsics(K, size)
    except InputError:
        return
    assert out.shape == (3, 3) and out.dtype == np.float64 and np.all(np.isfinite(out))
    assert out[0, 0] > 0 and out[1, 1] > 0 and np.allclose(out[2], [0, 0, 1]) and out[1, 0] == 0
    assert FOCAL_MIN_PX <= out[0, 0] <= FOCAL_MAX_PX and FOCAL_MIN_PX <= out[1, 1] <= FOCAL_MAX_PX
    if size is not None:
        h, w = size
        assert -w <= out[0, 2] <= 2 * w and -h <= out[1, 2] <= 2 * h
    # an accepted K projects a point in front of the camera to finite pixels
    uv = project_points(np.array([[0.0, 0.0, 0.0]]), np.eye(3), np.array([1.0, -2.0, 500.0]), out)
    assert np.all(np.isfinite(uv))
