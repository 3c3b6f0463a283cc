"""The network's transform: it shrinks images over ``max_size`` with their K, and maps boxes and masks back."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from deep6dpose import geometry as G
from deep6dpose.model.config import fast_config
from deep6dpose.model.network import build_model
from deep6dpose.model.transform import CameraTransform, network_size, resize_area, scale_K

MEAN, STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def test_network_size_shrinks_only_the_images_over_max_size():
    assert network_size((480, 640), 640) == (480, 640)
    assert network_size((100, 120), 640) == (100, 120)  # never enlarged
    assert network_size((960, 1280), 640) == (480, 640)
    assert network_size((1280, 960), 640) == (640, 480)
    assert network_size((733, 977), 640) == (480, 640)
    assert network_size((3, 5000), 640) == (1, 640)  # at least one pixel


@pytest.mark.parametrize("hw", [(480, 640), (240, 320), (173, 251)])
def test_resize_area_is_opencvs_area_average(hw):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (733, 977, 3), dtype=np.uint8)
    want = cv2.resize(rgb, hw[::-1], interpolation=cv2.INTER_AREA)
    got = resize_area(torch.from_numpy(rgb).permute(2, 0, 1), hw)
    assert got.dtype == torch.uint8 and np.array_equal(got.permute(1, 2, 0).numpy(), want)
    # the matrix form (other devices and dtypes) is the same average, without OpenCV's rounding to uint8
    f64 = resize_area(torch.from_numpy(rgb).permute(2, 0, 1).double(), hw)
    ref = cv2.resize(rgb.astype(np.float32), hw[::-1], interpolation=cv2.INTER_AREA)
    assert f64.dtype == torch.float64 and np.allclose(f64.permute(1, 2, 0).numpy(), ref, atol=1e-3)
    with pytest.raises(ValueError, match="shrinks only"):
        resize_area(torch.zeros(3, 10, 10), (20, 10))


def test_scale_K_is_the_geometry_scaling():
    K2 = scale_K(torch.from_numpy(K), 0.5, 0.25)
    assert K2.dtype == torch.float64 and np.allclose(K2.numpy(), G.scale_intrinsics(K, 0.5, 0.25), atol=1e-12)


def test_forward_scales_the_image_its_boxes_masks_and_K_and_leaves_the_callers_targets():
    tr = CameraTransform(640, MEAN, STD).eval()
    rng = np.random.default_rng(1)
    small = torch.from_numpy(rng.integers(0, 256, (3, 480, 640), dtype=np.uint8))
    big = torch.from_numpy(rng.integers(0, 256, (3, 960, 1280), dtype=np.uint8))
    masks = torch.zeros(1, 960, 1280, dtype=torch.uint8)
    masks[0, 100:300, 200:600] = 1
    Kt = torch.from_numpy(K * [[2, 1, 2], [1, 2, 2], [1, 1, 1]] + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    targets = [{"K": torch.from_numpy(K)},
               {"K": Kt, "boxes": torch.tensor([[200.0, 100.0, 600.0, 300.0]]), "masks": masks, "labels": torch.ones(1)}]
    images, out = tr([small, big], targets)
    assert images.image_sizes == [(480, 640), (480, 640)]
    mean, std = torch.tensor(MEAN)[:, None, None], torch.tensor(STD)[:, None, None]
    assert torch.allclose(images.tensors[0], (small.float() / 255 - mean) / std, atol=1e-6)
    shrunk = cv2.resize(big.permute(1, 2, 0).numpy(), (640, 480), interpolation=cv2.INTER_AREA)
    assert torch.allclose(images.tensors[1], (torch.from_numpy(shrunk).permute(2, 0, 1).float() / 255 - mean) / std,
                          atol=1e-6)
    assert torch.equal(out[0]["K"], targets[0]["K"])
    # a 2x image of the same view: its K comes back to the 640x480 camera, boxes and masks halve
    assert np.allclose(out[1]["K"].numpy(), K, atol=1e-9)
    assert torch.allclose(out[1]["boxes"], torch.tensor([[100.0, 50.0, 300.0, 150.0]]))
    assert out[1]["masks"].shape == (1, 480, 640) and out[1]["masks"].dtype == torch.uint8
    assert int(out[1]["masks"].sum()) == 200 * 100 and torch.equal(out[1]["labels"], torch.ones(1))
    assert targets[1]["boxes"][0, 0] == 200.0 and targets[1]["K"] is Kt and targets[1]["masks"].shape[-1] == 1280


def test_postprocess_maps_boxes_and_masks_to_the_callers_pixels():
    tr = CameraTransform(640, MEAN, STD).eval()
    boxes = torch.tensor([[100.0, 50.0, 300.0, 150.0]])
    prob = torch.zeros(1, 1, 28, 28)
    prob[..., 4:24, 4:24] = 1.0

    def result():
        return [{"boxes": boxes.clone(), "masks": prob.clone(), "labels": torch.ones(1, dtype=torch.int64)}]

    soft = tr.postprocess(result(), [(480, 640)], [(960, 1280)])[0]
    assert torch.allclose(soft["boxes"], 2 * boxes) and torch.equal(soft["net_boxes"], boxes)
    assert soft["masks"].shape == (1, 1, 960, 1280) and soft["masks"].dtype == torch.float32
    hard = tr.postprocess(result(), [(480, 640)], [(960, 1280)], mask_threshold=0.5)[0]
    assert hard["masks"].dtype == torch.bool and torch.equal(hard["masks"], soft["masks"] >= 0.5)
    ys, xs = np.nonzero(hard["masks"][0, 0].numpy())
    assert 200 <= xs.min() and xs.max() < 600 and 100 <= ys.min() and ys.max() < 300
    same = tr.postprocess(result(), [(480, 640)], [(480, 640)], mask_threshold=0.5)[0]
    assert torch.equal(same["boxes"], boxes) and same["masks"].shape == (1, 1, 480, 640)


def test_predict_on_a_large_image_is_predict_on_the_shrunk_image_with_its_K():
    torch.manual_seed(0)
    model = build_model(fast_config().replace(backbone_weights=None, max_size=320), num_classes=3).eval()
    model.roi_heads.score_thresh = 0.0
    rng = np.random.default_rng(2)
    big = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    small = cv2.resize(big, (320, 240), interpolation=cv2.INTER_AREA)
    K_small = G.scale_intrinsics(K, 0.5, 0.5)
    with torch.inference_mode():
        a = model.predict([torch.from_numpy(big).permute(2, 0, 1)], [torch.from_numpy(K)])[0]
        b = model.predict([torch.from_numpy(small).permute(2, 0, 1).float() / 255], [torch.from_numpy(K_small)])[0]
    assert len(a["boxes"]) > 0 and len(a["boxes"]) == len(b["boxes"])
    assert a["net_K"].dtype == torch.float32 and np.allclose(a["net_K"].numpy(), K_small, rtol=1e-6, atol=0)
    assert torch.allclose(a["net_boxes"], b["boxes"], atol=1e-3)
    assert torch.allclose(a["boxes"], 2 * b["boxes"], atol=2e-3)
    assert torch.allclose(a["R"], b["R"], atol=1e-5) and torch.allclose(a["t"], b["t"], rtol=1e-5, atol=1e-3)
    assert a["masks"].shape[-2:] == (480, 640) and b["masks"].shape[-2:] == (240, 320)
