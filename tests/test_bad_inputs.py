"""Every bad input of ``tests/data/bad/`` through the library, the CLIs and the app pages.

The corpus is written by ``tests/make_bad_inputs.py`` (a test checks the committed files equal its output).
What is asserted for each item:

* library: the documented exception type (``InputError``, ``BOPFormatError``, ``CheckpointError``) with a message
  naming the file and the problem; unusual but valid images are converted correctly (EXIF orientation applied);
* CLIs: exit status 2 and exactly one ``error: ...`` line on stderr, no traceback;
* app (``streamlit.testing.v1.AppTest``): one ``st.error`` naming the file, no exception, and a good input
  right after works;
* the malicious pickles never run (their marker file is never created), although they do run under
  ``torch.load(weights_only=False)``;
* property-based (hypothesis): random JSON-ish garbage makes the BOP parsers raise ``BOPFormatError`` and
  nothing else; ``check_intrinsics`` raises ``InputError`` or returns a valid K;
* no code path calls ``torch.load`` without ``weights_only=True`` (AST scan of the sources).
"""

from __future__ import annotations

import ast
import io
import json
import os
import re
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from conftest import write_untrained_checkpoint
from deep6dpose.app import support as sup
from deep6dpose.app import uploads
from deep6dpose.model.checkpoint import load_checkpoint
from deep6dpose.data.bop_targets import load_test_targets
from deep6dpose.data import bop
from deep6dpose.errors import BOPFormatError, CheckpointError, InputError
from deep6dpose.geometry import FOCAL_MAX_PX, FOCAL_MIN_PX, box3d_corners, check_intrinsics, project_points
from deep6dpose.images import read_image
from deep6dpose.structures import Detection

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_bad_inputs as mbi  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BAD = REPO / "tests" / "data" / "bad"
APP = str(REPO / "app.py")
PY = sys.executable
OBJECTS_INFO = bop.load_models_info(REPO / "assets" / "objects" / "models_info.json")
K_GOOD = np.asarray(mbi.K_GOOD).reshape(3, 3)
H_K, W_K = mbi.IMAGE_SIZE_FOR_K  # the intrinsics files describe a 640 x 480 camera

# corpus file -> (exception type, text the message must contain); the message must also name the file.
REFUSED_IMAGES = {
    "empty.png": (InputError, "the file is empty"),
    "random_bytes.png": (InputError, "not an image file"),
    "truncated.png": (InputError, "corrupt or truncated"),
    "truncated.jpg": (InputError, "corrupt or truncated"),
    "tiny_1x1.png": (InputError, "1x1 pixels is too small"),
    "strip_20000x32.png": (InputError, "20000x32 pixels is too elongated for a camera image"),
    "strip_1500000x32.png": (InputError, "1500000x32 pixels is too elongated for a camera image"),
    "bomb_30000x30000.png": (InputError, "the image is too large"),
}
CONVERTED_IMAGES = {  # name -> the note the app shows
    "gray.png": "grayscale image converted to RGB",
    "rgba.png": "transparency (alpha channel) ignored",
    "gray16.png": "16-bit grayscale image converted to 8-bit RGB",
    "cmyk.jpg": "CMYK image converted to RGB",
    "exif_rotated.jpg": None,
}
BAD_INTRINSICS = {
    "K_zero_focal.json": "cam_K must have positive focal lengths",
    "K_negative_focal.json": "cam_K must have positive focal lengths",
    "K_nan_focal.json": "cam_K must be finite numbers",
    "K_inf_focal.json": "cam_K must be finite numbers",
    "K_huge_focal.json": "cam_K focal lengths must be between 1 and 1e+06 px, got fx=1e+30",
    "K_tiny_focal.json": "cam_K focal lengths must be between 1 and 1e+06 px, got fx=1e-30",
    "K_absurd_focal.json": "cam_K focal lengths must be between 1 and 1e+06 px, got fx=1e+300, fy=1e+300",
    "camera_zero_fx.json": "fx must be > 0",
    "camera_huge_width.json": "width must be an integer number of pixels in [1, 65536], got 1e+30",
    "camera_deeply_nested.json": "JSON nested too deeply",
}
# What check_intrinsics says of each file's K on its own (None: the K is valid, another field is at fault).
RAW_K = {
    "K_zero_focal.json": "positive focal lengths", "K_negative_focal.json": "positive focal lengths",
    "K_nan_focal.json": "non-finite", "K_inf_focal.json": "non-finite", "camera_zero_fx.json": "positive focal lengths",
    "K_huge_focal.json": "focal lengths must be between", "K_tiny_focal.json": "focal lengths must be between",
    "K_absurd_focal.json": "focal lengths must be between", "camera_huge_width.json": None,
    "camera_deeply_nested.json": None,
}
# Camera files the app's upload (support.parse_camera_file) does not yet refuse with the expected message.
APP_CAMERA_XFAIL: set[str] = set()
FAR_PP = "K_far_principal_point.json"
BAD_GT = {
    "unparsable.json": "not valid JSON",
    "missing_keys.json": "missing key 'cam_t_m2c'",
    "not_rotation.json": "cam_R_m2c is not a rotation matrix",
    "reflection.json": "cam_R_m2c is not a rotation matrix",
    "unknown_obj_id.json": "obj_id 99 is not in models_info",
    "t_in_metres.json": "cam_t_m2c looks like metres",
    "deeply_nested.json": "JSON nested too deeply",
    "too_many_instances.json": "im_id 0: 1001 instances, more than any real image holds",
}
BAD_CHECKPOINTS = {
    "random_bytes.safetensors": "not a safetensors file",
    "truncated.safetensors": "truncated",
    "wrong_classes.safetensors": "they are for 5 classes, the metadata lists 2",
    "foreign.safetensors": "not a deep6dpose checkpoint",
    "malicious_pickle.pt": "PyTorch pickle file",
    "malicious_pickle.pkl": "PyTorch pickle file",
    "detections_1e6.safetensors": "config field 'box_detections_per_img' must be between 1 and 1000, got 1000000",
    "mask_roi_1024.safetensors": "config field 'mask_roi_size' must be between 1 and 64, got 1024",
    "pose_roi_1024.safetensors": "config field 'pose_roi_size' must be between 1 and 64, got 1024",
    "max_size_string.safetensors": "config field 'max_size' must be an integer, got '640'",
    "image_size_zero.safetensors": "metadata 'image_size' height must be between 1 and 65536 px, got 0",
    "heads_over_budget.safetensors": "more than the budget of 2048 MiB",
    "header_list.safetensors": "malformed safetensors header: expected a JSON object of tensors, got list",
    "header_no_offsets.safetensors": "malformed safetensors header: tensor 'w' lacks 'data_offsets'",
    "header_metadata_int.safetensors": "malformed safetensors header: '__metadata__' must be an object of strings",
    "header_offsets_int.safetensors": "malformed safetensors header: tensor 'w': data_offsets must be [begin, end]",
    "metadata_deeply_nested.safetensors": "metadata: JSON nested too deeply",
}


def test_every_corpus_file_is_covered_here():
    covered = ({f"images/{n}" for n in {**REFUSED_IMAGES, **CONVERTED_IMAGES}}
               | {f"intrinsics/{n}" for n in [*BAD_INTRINSICS, FAR_PP]}
               | {f"gt/{n}" for n in BAD_GT} | {f"checkpoints/{n}" for n in BAD_CHECKPOINTS})
    assert covered == set(mbi.MANIFEST)


def test_committed_corpus_equals_generator_output():
    assert mbi.differences(BAD) == [], "run: python tests/make_bad_inputs.py"
    assert all((BAD / rel).stat().st_size < 100_000 for rel in mbi.MANIFEST)
    assert (BAD / "images/bomb_30000x30000.png").stat().st_size < 1000
    head = (BAD / "images/bomb_30000x30000.png").read_bytes()[:24]  # the size is declared in IHDR, not stored
    assert head[12:16] == b"IHDR" and struct.unpack(">II", head[16:24]) == (30000, 30000)


# ----------------------------------------------------------------------------------------------------------------
# Library
# ----------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(REFUSED_IMAGES))
def test_read_image_refuses_bad_files(name):
    exc, text = REFUSED_IMAGES[name]
    path = BAD / "images" / name
    with pytest.raises(exc, match=text) as e:
        read_image(path)
    assert str(path) in str(e.value)
    with pytest.raises(exc, match=text) as e:  # uploads arrive as bytes with a name
        read_image(path.read_bytes(), name=f"upload/{name}")
    assert str(e.value).startswith(f"upload/{name}:")


@pytest.mark.parametrize("name", ["empty.png", "random_bytes.png", "truncated.png", "truncated.jpg",
                                  "bomb_30000x30000.png"])
def test_bop_load_image_refuses_bad_dataset_images(name):
    path = BAD / "images" / name
    with pytest.raises(BOPFormatError, match=str(path).replace(".", r"\.")):
        bop.load_image(path)


def test_unusual_images_are_converted():
    gray = np.asarray(Image.open(BAD / "images/gray.png"))
    a = read_image(BAD / "images/gray.png")
    assert a.shape == gray.shape + (3,) and all(np.array_equal(a[..., c], gray) for c in range(3))

    rgba = np.asarray(Image.open(BAD / "images/rgba.png"))
    assert rgba.shape[2] == 4 and np.array_equal(read_image(BAD / "images/rgba.png"), rgba[..., :3])

    g16 = np.asarray(Image.open(BAD / "images/gray16.png")).astype(np.float64)
    assert g16.max() > 255  # really 16-bit data
    a = read_image(BAD / "images/gray16.png")
    assert a.dtype == np.uint8 and np.abs(a[..., 0].astype(float) - g16 / 65535 * 255).max() <= 0.5 + 1e-9

    with Image.open(BAD / "images/cmyk.jpg") as im:
        assert im.mode == "CMYK"
        want = np.asarray(im.convert("RGB"))
    assert np.array_equal(read_image(BAD / "images/cmyk.jpg"), want)
    assert np.array_equal(bop.load_image(BAD / "images/gray.png")[..., 1], gray)


def test_exif_orientation_is_applied():
    a = read_image(BAD / "images/exif_rotated.jpg")
    m = mbi.EXIF_MARKER
    assert a.shape == (mbi.EXIF_STORED_W, mbi.EXIF_STORED_H, 3)  # rotated: stored width became the height
    top_right = a[2:m - 2, -m + 2:-2].reshape(-1, 3).mean(0)
    assert top_right[0] > 200 and top_right[1] < 60 and top_right[2] < 60, top_right  # the red marker
    for corner in (a[2:m - 2, 2:m - 2], a[-m + 2:-2, 2:m - 2], a[-m + 2:-2, -m + 2:-2]):
        assert np.abs(corner.reshape(-1, 3).mean(0) - 128).max() < 20  # grey everywhere else
    # Dataset images keep the stored pixel grid (cam_K and masks refer to it).
    assert bop.load_image(BAD / "images/exif_rotated.jpg").shape == (mbi.EXIF_STORED_H, mbi.EXIF_STORED_W, 3)


def _raw_cam_K(name: str) -> np.ndarray:
    content = json.loads((BAD / "intrinsics" / name).read_text())
    if "fx" in content:
        return np.array([[content["fx"], 0, content["cx"]], [0, content["fy"], content["cy"]], [0, 0, 1]], float)
    return np.asarray(content["0"]["cam_K"], float).reshape(3, 3)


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


@pytest.mark.parametrize("name", sorted(BAD_CHECKPOINTS))
def test_bad_checkpoints_are_refused(name, tmp_path, monkeypatch):
    from deep6dpose.inference.predictor import Predictor

    monkeypatch.chdir(tmp_path)  # where the malicious pickles would create their marker
    path = BAD / "checkpoints" / name
    for load in (load_checkpoint, Predictor.from_checkpoint):
        with pytest.raises(CheckpointError, match=re.escape(BAD_CHECKPOINTS[name])) as e:
            load(path)
        assert str(path) in str(e.value)
    assert not (tmp_path / mbi.PICKLE_MARKER).exists()


@pytest.mark.parametrize("name", ["malicious_pickle.pt", "malicious_pickle.pkl"])
def test_malicious_pickles_are_live_but_never_run(name, tmp_path):
    """The payload is real: ``torch.load(weights_only=False)`` creates the marker; the safe paths do not."""
    path = BAD / "checkpoints" / name
    safe, unsafe = tmp_path / "safe", tmp_path / "unsafe"
    safe.mkdir(), unsafe.mkdir()
    code = ("import sys, torch\n"
            "try:\n    torch.load(sys.argv[1], weights_only=True)\nexcept Exception as e:\n    print('refused', e)\n")
    r = subprocess.run([PY, "-c", code, str(path)], cwd=safe, capture_output=True, text=True, timeout=120)
    assert "refused" in r.stdout and not (safe / mbi.PICKLE_MARKER).exists()
    loader = "torch.load(sys.argv[1], weights_only=False)" if name.endswith(".pt") else \
        "pickle.loads(open(sys.argv[1], 'rb').read())"
    subprocess.run([PY, "-c", f"import sys, pickle, torch\n{loader}\n", str(path)], cwd=unsafe,
                   capture_output=True, timeout=120)
    assert (unsafe / mbi.PICKLE_MARKER).exists()
    r = subprocess.run([PY, "-m", "deep6dpose.cli.evaluate", "--checkpoint", str(path), "--data", str(REPO / "assets" / "samples")],
                       cwd=safe, capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2 and not (safe / mbi.PICKLE_MARKER).exists()


# ----------------------------------------------------------------------------------------------------------------
# CLIs
# ----------------------------------------------------------------------------------------------------------------


def _one_error_line(text: str, *must: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, text
    assert lines[0].startswith("error: ") and "Traceback" not in text, text
    for m in must:
        assert m in lines[0], (m, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def good_checkpoint(tmp_path_factory) -> Path:
    """A real, untrained fast-preset checkpoint for the cube objects 1..3 of ``tiny_bop`` (module-wide)."""
    info = {"diameter": 69.3, "min_x": -20.0, "min_y": -20.0, "min_z": -20.0, "size_x": 40.0, "size_y": 40.0,
            "size_z": 40.0}
    path = tmp_path_factory.mktemp("good_ckpt") / "good.safetensors"
    return write_untrained_checkpoint(path, [(1, "a"), (2, "b"), (3, "c")], {o: dict(info) for o in (1, 2, 3)},
                                      K_GOOD, (H_K, W_K))


@pytest.mark.parametrize("name", sorted(BAD_CHECKPOINTS))
def test_evaluate_cli_refuses_bad_checkpoints(name, tiny_bop, tmp_path, capsys, monkeypatch):
    from deep6dpose.cli.evaluate import main

    monkeypatch.chdir(tmp_path)
    path = BAD / "checkpoints" / name
    assert main(["--checkpoint", str(path), "--data", str(tiny_bop.root), "--out", str(tmp_path / "ev"),
                 "--no-progress"]) == 2
    _one_error_line(capsys.readouterr().err, str(path), BAD_CHECKPOINTS[name])
    assert not (tmp_path / "ev").exists() and not (tmp_path / mbi.PICKLE_MARKER).exists()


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


def test_cli_processes_exit_2_with_one_line(tmp_path, tiny_bop):
    """The real processes (python -m ...): status 2, one stderr line, no traceback."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    broken = tmp_path / "broken"
    shutil.copytree(tiny_bop.root, broken)
    shutil.copyfile(BAD / "gt" / "not_rotation.json", broken / "train" / "000000" / "scene_gt.json")
    cases = [
        (["deep6dpose.cli.synth", "--models", "/nonexistent", "--out", str(tmp_path / "s"), "--num-images", "2"],
         "/nonexistent"),
        (["deep6dpose.cli.synth", "--models", str(BAD / "gt"), "--out", str(tmp_path / "s"), "--num-images", "2"],
         "no BOP models"),
        (["deep6dpose.cli.evaluate", "--checkpoint", str(BAD / "checkpoints/truncated.safetensors"), "--data",
          str(tiny_bop.root)], "truncated"),
        (["deep6dpose.cli.evaluate", "--checkpoint", str(BAD / "checkpoints/random_bytes.safetensors"), "--data",
          str(broken)], "not a rotation matrix"),  # the dataset is read first
        (["deep6dpose.cli.evaluate", "--checkpoint", "/nonexistent.safetensors", "--data", str(tiny_bop.root)],
         "file not found"),
    ]
    for args, text in cases:
        r = subprocess.run([PY, "-m", *args], cwd=tmp_path, capture_output=True, text=True, timeout=180, env=env)
        assert r.returncode == 2, (args, r.stderr)
        _one_error_line(r.stderr, text)


# ----------------------------------------------------------------------------------------------------------------
# App pages (AppTest)
# ----------------------------------------------------------------------------------------------------------------

CUBE40 = {"diameter": 69.3, "min_x": -20.0, "min_y": -20.0, "min_z": -20.0, "size_x": 40.0, "size_y": 40.0,
          "size_z": 40.0}


class FakePredictor:
    """Stands in for the network: one detection of object 1 at (I, [0, 0, 600] mm); records what it was given."""

    def __init__(self):
        self.classes = [(1, "one"), (2, "two"), (3, "three")]
        self.models_info = {o: dict(CUBE40) for o in (1, 2, 3)}
        self.default_K = K_GOOD.copy()
        self.image_size = (H_K, W_K)
        self.score_threshold = 0.5
        self.summary = {}
        self.shapes: list[tuple[int, ...]] = []

    @property
    def names(self):
        return dict(self.classes)

    def __call__(self, image, K=None, score_threshold=None):
        image = np.asarray(image)
        self.shapes.append(image.shape)
        t = np.array([0.0, 0.0, 600.0])
        uv = project_points(box3d_corners(CUBE40), np.eye(3), t, np.asarray(K))
        mask = np.zeros(image.shape[:2], bool)
        return [Detection(1, "one", 0.9, np.concatenate([uv.min(0), uv.max(0)]), mask, np.eye(3), t)]


def _png(h: int = H_K, w: int = W_K, seed: int = 0) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)).save(buf, "PNG")
    return buf.getvalue()


@pytest.fixture
def fake_app(monkeypatch, tmp_path):
    """The app wired to the fake predictor (one bundled 'checkpoint'), viewer off, cwd in a temporary folder."""
    from deep6dpose.app import sidebar, viewer_panel

    ckpts = tmp_path / "ckpts"
    ckpts.mkdir()
    (ckpts / "fake.safetensors").write_bytes(b"fake")
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(ckpts))
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.chdir(tmp_path)
    predictor = FakePredictor()
    monkeypatch.setattr(sidebar, "load_predictor", lambda path, mtime: predictor)
    return predictor


def _run(at):
    at.run()
    assert not at.exception, at.exception
    return at


def _app():
    from streamlit.testing.v1 import AppTest

    return _run(AppTest.from_file(APP, default_timeout=120))


def _errors(at) -> list[str]:
    return [str(e.value) for e in at.error]


def _upload(at, key, name, data, mime="image/png"):
    at.file_uploader(key=key).upload(name, data, mime)
    return _run(at)


@pytest.mark.parametrize("name", sorted(REFUSED_IMAGES))
def test_predict_page_bad_image_message_then_good_image(name, fake_app):
    at = _app()
    _upload(at, "images", name, (BAD / "images" / name).read_bytes())
    errors = _errors(at)
    assert len(errors) == 1 and errors[0].startswith(f"{name}:") and REFUSED_IMAGES[name][1] in errors[0], errors
    assert "Traceback" not in errors[0] and not at.dataframe
    _upload(at, "images", "good.png", _png())
    assert len(at.dataframe) == 1 and not at.error, _errors(at)  # the good image is predicted


@pytest.mark.parametrize("name", sorted(CONVERTED_IMAGES))
def test_predict_page_converts_unusual_images(name, fake_app):
    at = _app()
    _upload(at, "images", name, (BAD / "images" / name).read_bytes(), "image/jpeg" if name.endswith(".jpg") else "image/png")
    assert not at.error, _errors(at)
    note = CONVERTED_IMAGES[name]
    if note:
        assert any(note in str(w.value) for w in at.warning), [str(w.value) for w in at.warning]
    assert len(at.dataframe) == 1
    if name == "exif_rotated.jpg":  # the network saw the image the right way up
        assert fake_app.shapes[-1] == (mbi.EXIF_STORED_W, mbi.EXIF_STORED_H, 3)


def _app_camera_cases() -> list:
    return [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason="the app parses the upload's JSON itself"))
            if n in APP_CAMERA_XFAIL else n for n in sorted(BAD_INTRINSICS) + [FAR_PP]]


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


def _gt_upload_case(at, gt: bytes, gt_name: str = "scene_gt.json", cam: bytes | None = None,
                    cam_name: str = "scene_camera.json"):
    at.radio(key="gt_source").set_value("Upload image + BOP files")
    _run(at)
    at.file_uploader(key="gt_image").upload("000000.png", _png(), "image/png")
    at.file_uploader(key="gt_scene_camera").upload(
        cam_name, cam if cam is not None else json.dumps({"0": {"cam_K": mbi.K_GOOD}}).encode(), "application/json")
    at.file_uploader(key="gt_scene_gt").upload(gt_name, gt, "application/json")
    return _run(at)


GOOD_GT = json.dumps({"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                             "cam_t_m2c": [0.0, 0.0, 600.0]}]}).encode()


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


@pytest.mark.parametrize("name", ["empty.png", "truncated.jpg", "bomb_30000x30000.png"])
def test_ground_truth_page_bad_image(name, fake_app):
    at = _app()
    at.switch_page("pages/ground_truth.py")
    _run(at)
    at.radio(key="gt_source").set_value("Upload image + BOP files")
    _run(at)
    at.file_uploader(key="gt_image").upload(name, (BAD / "images" / name).read_bytes(), "image/png")
    at.file_uploader(key="gt_scene_camera").upload("c.json", json.dumps({"0": {"cam_K": mbi.K_GOOD}}).encode(),
                                                   "application/json")
    at.file_uploader(key="gt_scene_gt").upload("scene_gt.json", GOOD_GT, "application/json")
    _run(at)
    errors = _errors(at)
    assert len(errors) == 1 and errors[0].startswith(f"{name}:") and REFUSED_IMAGES[name][1] in errors[0], errors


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


def _as_upload(name: str) -> str:
    """The name a checkpoint upload can have: the uploader only takes ``.safetensors`` (Streamlit refuses other
    extensions, in the browser and on the server), so a pickle arrives renamed, as an attacker would send it."""
    return name if name.endswith(".safetensors") else name.replace(".", "_") + ".safetensors"


@pytest.mark.parametrize("name", sorted(BAD_CHECKPOINTS))
def test_uploaded_bad_checkpoint_message(name, monkeypatch, tmp_path):
    from deep6dpose.app import sidebar, viewer_panel

    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(tmp_path / "none"))  # no bundled checkpoint
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.chdir(tmp_path)
    at = _app()
    _upload(at, "ckpt_upload", _as_upload(name), (BAD / "checkpoints" / name).read_bytes(), "application/octet-stream")
    errors = [str(e.value) for e in at.sidebar.error]
    assert len(errors) == 1 and errors[0].startswith(_as_upload(name)) and BAD_CHECKPOINTS[name] in errors[0], errors
    assert "Traceback" not in errors[0]
    assert any("Choose or upload a checkpoint" in str(i.value) for i in at.info)
    assert not (tmp_path / mbi.PICKLE_MARKER).exists() and not (REPO / mbi.PICKLE_MARKER).exists()


def test_bad_checkpoints_then_a_good_one_predicts(monkeypatch, tmp_path, good_checkpoint):
    """One session: every bad checkpoint in turn (a message each), then a real one predicts a good image."""
    import torch

    from deep6dpose.app import sidebar, viewer_panel

    torch.set_num_threads(1)
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(tmp_path / "none"))
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.chdir(tmp_path)
    at = _app()
    for name in sorted(BAD_CHECKPOINTS):
        _upload(at, "ckpt_upload", _as_upload(name), (BAD / "checkpoints" / name).read_bytes(), "application/octet-stream")
        assert [str(e.value).startswith(_as_upload(name)) for e in at.sidebar.error] == [True]
    _upload(at, "ckpt_upload", "good.safetensors", good_checkpoint.read_bytes(), "application/octet-stream")
    assert not at.sidebar.error
    _upload(at, "images", "photo.png", _png(240, 320))
    assert not at.error, _errors(at)
    assert any(" ms " in str(m.value) and "detection" in str(m.value) for m in at.markdown)
    assert not (tmp_path / mbi.PICKLE_MARKER).exists()


# ----------------------------------------------------------------------------------------------------------------
# Property-based: parsers and geometry
# ----------------------------------------------------------------------------------------------------------------

_FIELDS = ["obj_id", "cam_R_m2c", "cam_t_m2c", "cam_K", "depth_scale", "bbox_obj", "bbox_visib", "visib_fract",
           "px_count_all", "px_count_visib", "diameter", "min_x", "size_x", "name", "symmetries_discrete",
           "symmetries_continuous", "axis", "offset", "fx", "fy", "cx", "cy", "width", "height", "cam_R_w2c"]
_scalars = (st.none() | st.booleans() | st.integers(min_value=-(10 ** 400), max_value=10 ** 400)
            | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=4))
_vectors = st.integers(1, 17).flatmap(lambda n: st.lists(st.floats(-1e3, 1e3) | st.integers(-5, 5) | _scalars,
                                                          min_size=n, max_size=n))
_eye = st.just([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
_json = st.recursive(
    _scalars | _vectors | _eye,
    lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.sampled_from(_FIELDS) | st.sampled_from(["0", "1", "-2", "x", "1.5"]) | st.text(max_size=3),
                      inner, max_size=6),
    max_leaves=25,
)
_keys = st.sampled_from(["0", "1", "-2", "x", "1.5", ""]) | st.text(max_size=3)
_values = _scalars | _vectors | _eye | st.lists(_scalars, max_size=3) | st.dictionaries(st.sampled_from(_FIELDS), _scalars | _vectors, max_size=3)
_entries = st.dictionaries(st.sampled_from(_FIELDS), _values, max_size=8)
# Valid entries of each format, to be mutated one field at a time: reaches the checks behind the first ones.
_VALID = [
    {"obj_id": 1, "cam_R_m2c": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "cam_t_m2c": [1.0, 2.0, 600.0]},
    {"cam_K": list(mbi.K_GOOD), "depth_scale": 1.0, "cam_R_w2c": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "cam_t_w2c": [0, 0, 0]},
    {"bbox_obj": [1, 2, 3, 4], "bbox_visib": [1, 2, 3, 4], "px_count_all": 10, "px_count_visib": 5, "visib_fract": 0.5},
    {"diameter": 100.0, "min_x": -1.0, "size_x": 2.0, "name": "x",
     "symmetries_discrete": [[1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0]],
     "symmetries_continuous": [{"axis": [0, 0, 1.0], "offset": [0, 0, 0]}]},
    {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480, "depth_scale": 1.0},
]


@st.composite
def _mutated(draw):
    e = dict(draw(st.sampled_from(_VALID)))
    for _ in range(draw(st.integers(1, 2))):
        k = draw(st.sampled_from(sorted(e) + _FIELDS))
        if draw(st.booleans()) and k in e:
            del e[k]
        else:
            e[k] = draw(_values)
    return e


_docs = (st.dictionaries(_keys, st.lists(_mutated() | _entries, max_size=3) | _values, max_size=3)
         | st.dictionaries(_keys, _mutated() | _entries | _values, max_size=3)
         | _mutated() | _entries | _json)
_PARSERS = {
    "scene_gt": lambda p: bop.load_scene_gt(p),
    "scene_gt+models": lambda p: bop.load_scene_gt(p, OBJECTS_INFO),
    "scene_camera": bop.load_scene_camera,
    "scene_gt_info": bop.load_scene_gt_info,
    "models_info": bop.load_models_info,
    "camera": bop.load_camera,
    "test_targets": load_test_targets,
}


@pytest.fixture(scope="module")
def garbage_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("garbage")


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


_finite = st.floats(-1e6, 1e6, allow_nan=False)
_anyfloat = st.floats(allow_nan=True, allow_infinity=True) | _finite
_Ks = (st.lists(_anyfloat, min_size=0, max_size=12)
       | st.tuples(_finite, _finite, _finite, _finite).map(lambda v: [v[0], 0, v[2], 0, v[1], v[3], 0, 0, 1])
       | st.lists(st.lists(_anyfloat, min_size=3, max_size=3), min_size=3, max_size=3)
       | st.text(max_size=5) | st.none())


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


# ----------------------------------------------------------------------------------------------------------------
# Source scan: torch.load only with weights_only=True, no unpickling in the library
# ----------------------------------------------------------------------------------------------------------------


def _python_sources() -> list[Path]:
    roots = [REPO / "deep6dpose", REPO / "pages", REPO / "tests", REPO / "benchmarks", REPO / "scripts"]
    files = [REPO / "app.py"] + [p for r in roots if r.is_dir() for p in r.rglob("*.py")]
    return [p for p in files if p.is_file()]


def test_no_torch_load_without_weights_only_true():
    offenders, seen = [], 0
    for path in _python_sources():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            name = (f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else "")
            owner = f.value.id if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) else ""
            if name == "load" and owner == "torch":
                seen += 1
                kw = {k.arg: k.value for k in node.keywords}
                ok = isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True
                if not ok:
                    offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
            if path.is_relative_to(REPO / "deep6dpose") and owner in ("pickle", "dill", "joblib") and name in ("load", "loads"):
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno} ({owner}.{name})")
    assert seen >= 2  # the scan does find the known (safe) calls in model.py and train.py
    assert not offenders, offenders


# ----------------------------------------------------------------------------------------------------------------
# Upload byte limits per kind
# ----------------------------------------------------------------------------------------------------------------


def test_upload_byte_limits_refuse_before_parsing(monkeypatch):
    """Each kind's limit (``deep6dpose.app.uploads.MAX_UPLOAD_BYTES``) is checked before the file is read, and the message
    names the file, its size and the setting: a 17 MB scene_gt.json is refused at once instead of parsed."""
    big_json = b" " * (17 * 2**20) + GOOD_GT  # valid JSON, 17 MB
    K = np.asarray(mbi.K_GOOD, np.float64).reshape(3, 3)
    with pytest.raises(InputError, match=r"^scene_gt\.json: 17\.0 MB is more than the 16 MB allowed for an uploaded "
                                         r"json file \(deep6dpose\.app\.uploads\.MAX_UPLOAD_BYTES\['json'\]\)"):
        uploads.parse_scene_gt_file(big_json, "scene_gt.json", OBJECTS_INFO, K, (480, 640))
    with pytest.raises(InputError, match=r"^scene_gt_info\.json: 17\.0 MB is more than"):
        uploads.parse_scene_gt_file(GOOD_GT, "scene_gt.json", OBJECTS_INFO, K, (480, 640), info_data=big_json)
    with pytest.raises(InputError, match=r"^cam\.json: 17\.0 MB is more than"):
        uploads.parse_camera_file(big_json, "cam.json")
    # The same files under the limit are parsed (so the limit, not the content, refused them above).
    gts, _ = uploads.parse_scene_gt_file(b" " * (15 * 2**20) + GOOD_GT, "scene_gt.json", OBJECTS_INFO, K, (480, 640))
    assert len(gts) == 1

    png = (BAD / "images" / "gray.png").read_bytes()
    assert uploads.decode_image(png, "photo.png")[0].shape == (64, 96, 3)  # fine under the default limit
    monkeypatch.setitem(uploads.MAX_UPLOAD_BYTES, "image", 500)
    assert len(png) > 500
    with pytest.raises(InputError, match=r"^photo\.png: 0\.0 MB is more than the 0 MB allowed for an uploaded image"):
        uploads.decode_image(png, "photo.png")
    monkeypatch.setitem(uploads.MAX_UPLOAD_BYTES, "checkpoint", 10)
    with pytest.raises(InputError, match=r"^m\.safetensors: .* allowed for an uploaded checkpoint file"):
        sup.store_upload(b"x" * 11, "m.safetensors")


def test_app_routes_show_the_byte_limit_message(fake_app, monkeypatch):
    """The upload routes of the Ground-truth page and the checkpoint uploader show the limit's message."""
    monkeypatch.setitem(uploads.MAX_UPLOAD_BYTES, "json", 100)
    at = _app()
    at.switch_page("pages/ground_truth.py")
    _run(at)
    _gt_upload_case(at, b" " * 200 + GOOD_GT, "scene_gt.json")
    errors = _errors(at)
    assert len(errors) == 1 and errors[0].startswith("scene_gt.json:") and "allowed for an uploaded json" in errors[0]
    monkeypatch.setitem(uploads.MAX_UPLOAD_BYTES, "json", 16 * 2**20)
    _gt_upload_case(at, GOOD_GT)
    assert not at.error, _errors(at)


def test_uploaded_checkpoint_over_the_limit(monkeypatch, tmp_path, good_checkpoint):
    from deep6dpose.app import sidebar, viewer_panel

    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(tmp_path / "none"))
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.setitem(uploads.MAX_UPLOAD_BYTES, "checkpoint", 1000)
    at = _app()
    _upload(at, "ckpt_upload", "big.safetensors", Path(good_checkpoint).read_bytes(), "application/octet-stream")
    errors = [str(e.value) for e in at.sidebar.error]
    assert len(errors) == 1 and errors[0].startswith("big.safetensors:") and "allowed for an uploaded checkpoint" in \
        errors[0], errors


def test_uploads_and_dataset_images_share_the_16_bit_rule():
    """The app's reader (Pillow) and the dataset reader (OpenCV) map a 16-bit image to the same 8-bit pixels."""
    path = BAD / "images" / "gray16.png"
    up = read_image(path)
    ds = bop.load_image(path)
    assert up.dtype == ds.dtype == np.uint8 and np.array_equal(up, ds)
    raw = np.asarray(Image.open(path), np.float64)
    assert np.array_equal(ds[:, :, 0], np.clip(raw / 65535 * 255 + 0.5, 0, 255).astype(np.uint8))
