"""Tests of deep6dpose.data.dataset: PoseDetectionDataset targets, filtering, crops, augmentation, collate."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deep6dpose.data import bop
from deep6dpose.data.dataset import PhotometricAugment, PoseDetectionDataset, collate_fn
from deep6dpose.errors import BOPFormatError, InputError
from bop_writer import SceneWriter

torch.set_num_threads(1)


def _project(t: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(N, 3) camera points (mm) -> (N, 2) pixels."""
    return (t[:, :2] / t[:, 2:]) * torch.stack([K[0, 0], K[1, 1]]) + torch.stack([K[0, 2], K[1, 2]])


def test_shapes_dtypes_labels_and_invisible_skipped(tiny_bop):
    ds_bop = bop.BOPDataset(tiny_bop.root)
    ds = PoseDetectionDataset(ds_bop, classes=[2, 1, 3])
    assert len(ds) == 3
    image, tgt = ds[0]
    assert image.shape == (3, 120, 160) and image.dtype == torch.float32
    assert 0.0 <= image.min() and image.max() <= 1.0
    np.testing.assert_allclose(image.permute(1, 2, 0).numpy() * 255, tiny_bop.images[0]["rgb"], atol=1e-3)
    # im 0: obj 1, obj 2 visible; obj 3 completely hidden -> skipped
    assert tgt["obj_ids"].tolist() == [1, 2]
    assert tgt["labels"].tolist() == [2, 1]  # 1 + index in classes [2, 1, 3]
    n = 2
    expected = {"boxes": ((n, 4), torch.float32), "labels": ((n,), torch.int64), "masks": ((n, 120, 160), torch.uint8),
                "R": ((n, 3, 3), torch.float32), "t": ((n, 3), torch.float32), "K": ((3, 3), torch.float32),
                "obj_ids": ((n,), torch.int64), "visib_fract": ((n,), torch.float32), "image_id": ((), torch.int64)}
    for k, (shape, dtype) in expected.items():
        assert tuple(tgt[k].shape) == shape and tgt[k].dtype == dtype, k
    assert tgt["image_id"].item() == 0
    ref = tiny_bop.images[0]
    for j, gt_id in enumerate([0, 1]):
        m = ref["masks_visib"][gt_id]
        np.testing.assert_array_equal(tgt["masks"][j].numpy(), m.astype(np.uint8))
        ys, xs = np.nonzero(m)
        assert tgt["boxes"][j].tolist() == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]  # tight on the mask
        np.testing.assert_allclose(tgt["R"][j].numpy(), ref["instances"][gt_id]["cam_R_m2c"], atol=1e-6)
        np.testing.assert_allclose(tgt["t"][j].numpy(), ref["instances"][gt_id]["cam_t_m2c"], rtol=1e-6)
    np.testing.assert_allclose(tgt["K"].numpy(), ref["K"], rtol=1e-6)


def test_visibility_thresholds(tiny_bop):
    ds_bop = bop.BOPDataset(tiny_bop.root)
    # im 7: obj 1 fully visible, obj 3 with 2 visible pixels (visib_fract ~0.06)
    assert PoseDetectionDataset(ds_bop, [1, 2, 3])[2][1]["obj_ids"].tolist() == [1, 3]
    assert PoseDetectionDataset(ds_bop, [1, 2, 3], min_visib_fract=0.5)[2][1]["obj_ids"].tolist() == [1]
    assert PoseDetectionDataset(ds_bop, [1, 2, 3], min_px_visib=3)[2][1]["obj_ids"].tolist() == [1]
    total = sum(len(PoseDetectionDataset(ds_bop, [1, 2, 3])[i][1]["labels"]) for i in range(3))
    assert total == ds_bop.num_instances - 2  # the two completely hidden instances


def test_unknown_obj_id(tiny_bop):
    ds_bop = bop.BOPDataset(tiny_bop.root)
    with pytest.raises(BOPFormatError, match=r"obj_id 2 is not in classes \[1, 3\].*ignore_unknown=True"):
        PoseDetectionDataset(ds_bop, [1, 3])[0]
    _, tgt = PoseDetectionDataset(ds_bop, [1, 3], ignore_unknown=True)[0]
    assert tgt["obj_ids"].tolist() == [1] and tgt["labels"].tolist() == [1]
    with pytest.raises(InputError, match="distinct"):
        PoseDetectionDataset(ds_bop, [1, 1])


def test_crop_shifts_K_and_keeps_projection(tiny_bop):
    ds_bop = bop.BOPDataset(tiny_bop.root)
    full = PoseDetectionDataset(ds_bop, [1, 2, 3])
    crop = PoseDetectionDataset(ds_bop, [1, 2, 3], crop_size=(60, 80), seed=3)
    origins = set()
    for epoch in range(4):
        crop.set_epoch(epoch)
        for i in range(len(crop)):
            (im_f, t_f), (im_c, t_c) = full[i], crop[i]
            assert im_c.shape == (3, 60, 80) and t_c["masks"].shape[1:] == (60, 80)
            x0, y0 = (t_f["K"][:2, 2] - t_c["K"][:2, 2]).round().int().tolist()
            origins.add((x0, y0))
            assert 0 <= x0 <= 160 - 80 and 0 <= y0 <= 120 - 60
            torch.testing.assert_close(t_c["K"][:2, :2], t_f["K"][:2, :2])
            torch.testing.assert_close(im_c, im_f[:, y0:y0 + 60, x0:x0 + 80])  # K's shift is the window origin
            # each kept instance: the crop's projection of t = full projection minus the window origin
            for j, gt_obj in enumerate(t_c["obj_ids"].tolist()):
                k = t_f["obj_ids"].tolist().index(gt_obj)
                torch.testing.assert_close(_project(t_c["t"][j:j + 1], t_c["K"]),
                                           _project(t_f["t"][k:k + 1], t_f["K"]) - torch.tensor([[x0, y0]]).float())
                torch.testing.assert_close(t_c["masks"][j], t_f["masks"][k, y0:y0 + 60, x0:x0 + 80])
                m = t_c["masks"][j].numpy()
                ys, xs = np.nonzero(m)
                assert t_c["boxes"][j].tolist() == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
            # instances cut out of the window are dropped
            for k, gt_obj in enumerate(t_f["obj_ids"].tolist()):
                if t_f["masks"][k, y0:y0 + 60, x0:x0 + 80].sum() == 0:
                    assert gt_obj not in t_c["obj_ids"].tolist()
            assert len(t_c["labels"]) >= 1  # the window holds the centre of a visible instance
    assert len(origins) > 3  # the windows are random
    crop.set_epoch(0)
    torch.testing.assert_close(crop[1][1]["K"], PoseDetectionDataset(ds_bop, [1, 2, 3], crop_size=(60, 80), seed=3)[1][1]["K"])
    with pytest.raises(InputError, match="larger than the 120x160 image"):
        PoseDetectionDataset(ds_bop, [1, 2, 3], crop_size=(200, 80))[0]


def test_photometric_augment_changes_pixels_only(tiny_bop):
    ds_bop = bop.BOPDataset(tiny_bop.root)
    plain = PoseDetectionDataset(ds_bop, [1, 2, 3])
    aug = PoseDetectionDataset(ds_bop, [1, 2, 3], augment=PhotometricAugment(blur_prob=1.0), seed=5)
    (im0, t0), (im1, t1) = plain[0], aug[0]
    assert im1.shape == im0.shape and im1.dtype == torch.float32 and 0 <= im1.min() and im1.max() <= 1
    assert (im1 - im0).abs().mean() > 0.01
    for k in ("boxes", "masks", "R", "t", "K", "labels"):
        torch.testing.assert_close(t1[k], t0[k])
    torch.testing.assert_close(aug[0][0], im1)  # deterministic for (seed, epoch, index)
    rgb = np.full((8, 8, 3), 128, np.uint8)
    out = PhotometricAugment(brightness=0, contrast=0, saturation=0, hue=0, blur_prob=0, noise_std=(0, 0))(
        rgb, np.random.default_rng(0))
    np.testing.assert_array_equal(out, rgb)  # the identity setting changes nothing


def test_collate_and_dataloader(tiny_bop):
    ds = PoseDetectionDataset([bop.BOPDataset(tiny_bop.root), bop.BOPDataset(tiny_bop.split_dir)], [1, 2, 3])
    assert len(ds) == 6
    loader = torch.utils.data.DataLoader(ds, batch_size=4, collate_fn=collate_fn)
    images, targets = next(iter(loader))
    assert isinstance(images, list) and len(images) == 4 and len(targets) == 4
    assert [t["image_id"].item() for t in targets] == [0, 1, 2, 3]
    torch.testing.assert_close(images[3], images[0])  # the second dataset starts again at its first image


def test_image_without_visible_instances(tmp_path, tiny_bop):
    ref = tiny_bop.images[0]
    with SceneWriter(tmp_path / "s" / "test", 1) as w:
        w.add_image(0, ref["rgb"], ref["K"], [], masks_visib=[])
    ds = PoseDetectionDataset(bop.BOPDataset(tmp_path / "s", models={1: {"diameter": 40.0}}), [1])
    _, tgt = ds[0]
    assert tgt["boxes"].shape == (0, 4) and tgt["masks"].shape == (0, 120, 160) and tgt["R"].shape == (0, 3, 3)


def test_lmo_items_without_masks_use_bbox_visib(lmo_dir):
    ds_bop = bop.BOPDataset(lmo_dir)
    ds = PoseDetectionDataset(ds_bop, ds_bop.obj_ids)
    image, tgt = ds[0]
    assert image.shape == (3, 480, 640)
    gts = [g for g in ds_bop.gt(0) if g.visib_fract > 0]
    assert tgt["obj_ids"].tolist() == [g.obj_id for g in gts]
    np.testing.assert_allclose(tgt["boxes"].numpy(), np.stack([g.box for g in gts]))
    assert int(tgt["masks"][0].sum()) == int((gts[0].box[2] - gts[0].box[0]) * (gts[0].box[3] - gts[0].box[1]))
