"""What the app's tests share: a fake predictor (deterministic detections, no network) patched into the app's
cached loader, tiny BOP datasets, and helpers that drive ``streamlit.testing.v1.AppTest``.

The fixtures are imported by name into each test module (``from app_testing import fake, ...``).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from deep6dpose.app import support as sup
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


def plant_object_name(dataset: Path, name: str, obj_id: int = 2) -> None:
    """Give object ``obj_id`` of ``dataset``'s models_info.json the name ``name`` and twice its diameter (so the
    pages warn that the models differ from the checkpoint's, a route that shows the name)."""
    import json

    info_path = dataset / "models" / "models_info.json"
    info = json.loads(info_path.read_text())
    info[str(obj_id)]["name"] = name
    info[str(obj_id)]["diameter"] = 2 * info[str(obj_id)]["diameter"]
    info_path.write_text(json.dumps(info))


def plant_checkpoint(folder: Path, recipe_name: str, note: str | None = None) -> Path:
    """A folder ``folder`` holding one small checkpoint whose summary names its recipe ``recipe_name`` (and
    carries ``note``), for the pages' untrusted-text tests; returns the folder (the app's checkpoints folder)."""
    from test_checkpoint import make_ckpt

    from deep6dpose.model.checkpoint import save_checkpoint

    ckpt = make_ckpt()
    ckpt.summary["recipe"] = {"name": recipe_name, "commands": ["deep6dpose-train ..."]}
    if note is not None:
        ckpt.summary["note"] = note
    folder.mkdir(parents=True, exist_ok=True)
    save_checkpoint(folder / "planted.safetensors", ckpt)
    return folder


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


BUNDLED_SAMPLES = Path(__file__).resolve().parents[2] / "assets" / "samples"
BUNDLED_CHECKPOINT = Path(__file__).resolve().parents[2] / "assets" / "checkpoints" / sidebar.DEFAULT_CHECKPOINT


_VIEWPOINT_CACHE: list[Path] = []


def _quick_viewpoints(monkeypatch) -> None:
    """The region refiner's viewpoint models (on by default in the app when the models are found) built from 42
    views, not 642, in a cache folder of this test process: seconds per object instead of about 20 s."""
    import tempfile

    from deep6dpose.inference import viewpoints

    if not _VIEWPOINT_CACHE:
        _VIEWPOINT_CACHE.append(Path(tempfile.mkdtemp(prefix="deep6dpose_app_viewpoints_")))
    monkeypatch.setattr(viewpoints, "DEFAULT_VIEWS", 42)
    monkeypatch.setenv("DEEP6DPOSE_CACHE", str(_VIEWPOINT_CACHE[0]))


def _bundled_app_on_first_sample(monkeypatch):
    """The app on the bundled default checkpoint (one thread, no viewer, quick viewpoint models) with the first
    bundled sample picked."""
    import torch

    torch.set_num_threads(1)
    _quick_viewpoints(monkeypatch)
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.delenv(sidebar.CHECKPOINTS_ENV, raising=False)
    at = _app()
    first = at.multiselect(key="sample_images").options[0]
    at.multiselect(key="sample_images").select(first).run()
    return at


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
