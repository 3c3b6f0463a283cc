"""The inference API: Predictor on images of any size, K handling, input errors, thread safety."""

from __future__ import annotations

import io
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from deep6dpose.model.checkpoint import save_checkpoint
from deep6dpose.errors import InputError
from deep6dpose.inference.predictor import Detection, Predictor
from test_checkpoint import K, make_ckpt


@pytest.fixture(scope="module")
def predictor(tmp_path_factory) -> Predictor:
    path = tmp_path_factory.mktemp("ck") / "m.safetensors"
    save_checkpoint(path, make_ckpt(seed=1))
    p = Predictor.from_checkpoint(path, device="cpu")
    p.score_threshold = 0.0
    return p


def textured_image(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (h // 16, w // 16, 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(small).resize((w, h), Image.BILINEAR))


def test_detections_have_the_documented_types(predictor):
    img = textured_image(480, 640)
    dets = predictor(img, K=K, score_threshold=0.0)
    assert dets, "an untrained network with threshold 0 still returns boxes"
    assert all(isinstance(d, Detection) for d in dets)
    d = dets[0]
    assert d.box.shape == (4,) and d.mask.shape == (480, 640) and d.mask.dtype == bool
    assert d.R.shape == (3, 3) and d.t.shape == (3,) and d.obj_id in (1, 2) and d.name.startswith("thing")
    np.testing.assert_allclose(d.R @ d.R.T, np.eye(3), atol=1e-4)
    assert [x.score for x in dets] == sorted([x.score for x in dets], reverse=True)
    assert predictor.last_timing["total"] > 0


def test_large_images_are_resized_and_mapped_back(predictor):
    img = textured_image(480, 640, seed=3)
    big = np.asarray(Image.fromarray(img).resize((1280, 960), Image.NEAREST))
    K_big = K.copy()
    K_big[:2] *= 2
    K_big[:2, 2] = (K[:2, 2] + 0.5) * 2 - 0.5
    small_dets = predictor(img, K=K, score_threshold=0.0)
    big_dets = predictor(big, K=K_big, score_threshold=0.0)
    assert big_dets[0].mask.shape == (960, 1280)
    # the network sees (almost) the same 640x480 image: boxes scale by 2, poses (mm) stay
    np.testing.assert_allclose(big_dets[0].box, small_dets[0].box * 2, atol=8)
    np.testing.assert_allclose(big_dets[0].t, small_dets[0].t, rtol=0.05)


def test_default_K_is_scaled_to_the_image(predictor):
    np.testing.assert_allclose(predictor.intrinsics_for((480, 640)), K)
    K2 = predictor.intrinsics_for((240, 320))
    np.testing.assert_allclose(K2[0, 0], K[0, 0] / 2)


def test_a_camera_is_taken_as_it_is_and_must_be_of_the_image(predictor):
    from deep6dpose.geometry import Camera

    img = textured_image(480, 640, seed=5)
    raw = predictor(img, K=K, score_threshold=0.0)
    cam = predictor(img, K=Camera(K, (480, 640)), score_threshold=0.0)
    assert raw and len(cam) == len(raw)
    for a, b in zip(raw, cam):
        assert np.array_equal(a.box, b.box) and np.array_equal(a.t, b.t) and np.array_equal(a.mask, b.mask)
    assert predictor.camera_for((240, 320)).size == (240, 320)
    with pytest.raises(InputError, match="camera is of a 320x240 image, the image is 640x480"):
        predictor(img, K=Camera(K, (480, 640)).scaled_to((240, 320)))


def test_accepts_paths_bytes_and_pil(predictor, tmp_path: Path):
    img = textured_image(240, 320)
    path = tmp_path / "x.png"
    Image.fromarray(img).save(path)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    a = predictor(img, score_threshold=0.0)
    for src in (path, str(path), buf.getvalue(), Image.fromarray(img)):
        b = predictor(src, score_threshold=0.0)
        assert len(a) == len(b) and np.allclose(a[0].box, b[0].box)


@pytest.mark.parametrize(
    "image, match",
    [
        (np.zeros((480, 640, 3), np.float32), "uint8"),
        (np.zeros((480, 640, 2), np.uint8), "HxWx3"),
        (np.zeros((8, 8, 3), np.uint8), "too small"),
        (b"not an image at all", "not an image"),
        (b"", "empty"),
    ],
)
def test_bad_images_raise_input_error(predictor, image, match):
    with pytest.raises(InputError, match=match):
        predictor(image)


@pytest.mark.parametrize("bad_K", [np.zeros((3, 3)), np.eye(2), [[500, 0, 320], [0, np.nan, 240], [0, 0, 1]]])
def test_bad_intrinsics_raise_input_error(predictor, bad_K):
    with pytest.raises(InputError):
        predictor(textured_image(240, 320), K=bad_K)
    assert issubclass(InputError, ValueError)


def test_batch_and_threads_agree_with_single_calls(predictor):
    imgs = [textured_image(240, 320, seed=s) for s in range(3)]
    single = [predictor(im, score_threshold=0.0) for im in imgs]
    batch = predictor.predict_batch(imgs, score_threshold=0.0)
    for a, b in zip(single, batch):
        assert len(a) == len(b)
        np.testing.assert_allclose(a[0].box, b[0].box, atol=1e-2)
    results: dict[int, list] = {}

    def worker(i: int) -> None:
        results[i] = predictor(imgs[i % 3], score_threshold=0.0)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, dets in results.items():
        np.testing.assert_allclose(dets[0].box, single[i % 3][0].box, atol=1e-3)


def test_config_overrides_change_test_time_fields_and_refuse_the_rest():
    p = Predictor(make_ckpt(), device="cpu", config_overrides={"rpn_post_nms_top_n_test": 7,
                                                               "box_detections_per_img": 2})
    assert p.model.rpn._post_nms_top_n["testing"] == 7 and p.model.roi_heads.detections_per_img == 2
    assert p.config.rpn_post_nms_top_n_test == 7
    assert len(p(np.full((96, 128, 3), 128, np.uint8), score_threshold=0.0)) <= 2
    with pytest.raises(InputError, match="pose_fc cannot change at test time"):
        Predictor(make_ckpt(), device="cpu", config_overrides={"pose_fc": (8,)})
    with pytest.raises(InputError, match="'box_detections_per_img' must be between 1 and 1000"):
        Predictor(make_ckpt(), device="cpu", config_overrides={"box_detections_per_img": 10 ** 6})
