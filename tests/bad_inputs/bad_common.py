"""What the bad-input tests share (``tests/bad_inputs/test_bad_*.py``): every bad input of
``tests/data/bad/`` through the library, the CLIs and the app pages.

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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: make_bad_inputs, conftest
import make_bad_inputs as mbi  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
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


def _raw_cam_K(name: str) -> np.ndarray:
    content = json.loads((BAD / "intrinsics" / name).read_text())
    if "fx" in content:
        return np.array([[content["fx"], 0, content["cx"]], [0, content["fy"], content["cy"]], [0, 0, 1]], float)
    return np.asarray(content["0"]["cam_K"], float).reshape(3, 3)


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


def _app_camera_cases() -> list:
    return [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason="the app parses the upload's JSON itself"))
            if n in APP_CAMERA_XFAIL else n for n in sorted(BAD_INTRINSICS) + [FAR_PP]]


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


def _as_upload(name: str) -> str:
    """The name a checkpoint upload can have: the uploader only takes ``.safetensors`` (Streamlit refuses other
    extensions, in the browser and on the server), so a pickle arrives renamed, as an attacker would send it."""
    return name if name.endswith(".safetensors") else name.replace(".", "_") + ".safetensors"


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


_finite = st.floats(-1e6, 1e6, allow_nan=False)
_anyfloat = st.floats(allow_nan=True, allow_infinity=True) | _finite
_Ks = (st.lists(_anyfloat, min_size=0, max_size=12)
       | st.tuples(_finite, _finite, _finite, _finite).map(lambda v: [v[0], 0, v[2], 0, v[1], v[3], 0, 0, 1])
       | st.lists(st.lists(_anyfloat, min_size=3, max_size=3), min_size=3, max_size=3)
       | st.text(max_size=5) | st.none())


# ----------------------------------------------------------------------------------------------------------------
# Source scan: torch.load only with weights_only=True, no unpickling in the library
# ----------------------------------------------------------------------------------------------------------------


def _python_sources() -> list[Path]:
    roots = [REPO / "deep6dpose", REPO / "pages", REPO / "tests", REPO / "benchmarks", REPO / "scripts"]
    files = [REPO / "app.py"] + [p for r in roots if r.is_dir() for p in r.rglob("*.py")]
    return [p for p in files if p.is_file()]
