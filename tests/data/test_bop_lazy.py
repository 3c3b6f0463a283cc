"""A lazy :class:`deep6dpose.data.bop.BOPDataset` (the app's dataset browser): a scene's files are read when
one of its images is asked for, at most ``LAZY_SCENES`` scenes are kept, and what it returns is what the eager
dataset returns."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deep6dpose.data import bop
from deep6dpose.data.bop import LAZY_SCENES, BOPDataset
from deep6dpose.errors import BOPFormatError

K = np.array([[50.0, 0.0, 16.0], [0.0, 50.0, 12.0], [0.0, 0.0, 1.0]])
CUBE = {"diameter": 138.6, "min_x": -40.0, "min_y": -40.0, "min_z": -40.0, "size_x": 80.0, "size_y": 80.0,
        "size_z": 80.0}


def make_dataset(root: Path, scenes: int = 10, images: int = 3) -> Path:
    """``scenes`` scenes of ``images`` 32x24 images each, one cube per image (im_id + scene_id in its t_x)."""
    bop.save_models_info(root / "models" / "models_info.json", {1: {**CUBE, "name": "cube"}})
    for s in range(scenes):
        d = root / "test" / f"{s:06d}"
        bop.save_scene_gt(d / "scene_gt.json", {im: [{"obj_id": 1, "cam_R_m2c": np.eye(3),
                                                       "cam_t_m2c": [10.0 * s + im, 0.0, 500.0]}]
                                               for im in range(images)})
        bop.save_scene_camera(d / "scene_camera.json", {im: {"cam_K": K} for im in range(images)})
        for im in range(images):
            bop.save_image(d / "rgb" / f"{im:06d}.png", np.full((24, 32, 3), 10 * s + im, np.uint8))
    return root


@pytest.fixture
def scene_reads(monkeypatch):
    """The scene folders whose scene_gt.json was read, in order."""
    reads: list[int] = []
    real = bop.load_scene_gt

    def counted(path, *a, **k):
        reads.append(int(Path(path).parent.name))
        return real(path, *a, **k)

    monkeypatch.setattr(bop, "load_scene_gt", counted)
    return reads


def test_a_lazy_dataset_reads_the_scenes_it_is_asked_for(tmp_path, scene_reads):
    root = make_dataset(tmp_path / "ds")
    ds = BOPDataset(root, lazy=True)
    assert scene_reads == [] and ds.scene_ids == list(range(10)) and ds.obj_ids == [1]
    assert ds.image_ids(3) == [0, 1, 2] and scene_reads == [3]
    assert ds.rgb((3, 2))[0, 0, 0] == 32 and ds.gt((3, 2))[0].t[0] == pytest.approx(32.0)
    assert np.allclose(ds.K((3, 1)), K) and scene_reads == [3]  # the same scene: not read again
    for s in range(10):
        ds.image_ids(s)
    assert len(ds._scenes) == LAZY_SCENES  # bounded: the least recently used scenes went
    assert ds.gt((0, 1))[0].t[0] == pytest.approx(1.0) and scene_reads.count(0) == 2  # read again when needed
    eager = BOPDataset(root)
    assert ds.images == eager.images and len(ds) == len(eager) == 30
    for i in (0, 13, 29):
        key = eager.images[i]
        assert np.array_equal(ds.rgb(key), eager.rgb(i)) and np.allclose(ds.gt(key)[0].t, eager.gt(i)[0].t)
    with pytest.raises(KeyError, match="no im_id 7"):
        ds.rgb((3, 7))


def test_a_broken_scene_fails_only_when_it_is_shown(tmp_path):
    root = make_dataset(tmp_path / "ds")
    broken = root / "test" / "000007" / "scene_gt.json"
    broken.write_text('{"0": [{"obj_id": 1, "cam_R_m2c": "no"}]}')
    with pytest.raises(BOPFormatError, match="000007"):
        BOPDataset(root)  # eager: the whole dataset is checked up front
    ds = BOPDataset(root, lazy=True)
    assert ds.rgb((0, 0)).shape == (24, 32, 3) and ds.image_ids(8) == [0, 1, 2]
    with pytest.raises(BOPFormatError, match=str(broken)):
        ds.image_ids(7)


def test_without_known_models_a_lazy_dataset_reads_everything(tmp_path, scene_reads):
    root = make_dataset(tmp_path / "ds", scenes=3)
    (root / "models" / "models_info.json").unlink()
    ds = BOPDataset(root, lazy=True)  # obj_ids come from the ground truth: every scene is read
    assert sorted(scene_reads) == [0, 1, 2] and ds.obj_ids == [1]


def test_a_dataset_pickles_for_worker_processes(tmp_path):
    import pickle

    for lazy in (False, True):
        ds = pickle.loads(pickle.dumps(BOPDataset(make_dataset(tmp_path / f"ds{lazy}", scenes=2), lazy=lazy)))
        assert ds.images == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)] and ds.rgb((1, 2))[0, 0, 0] == 12
