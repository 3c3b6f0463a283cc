"""Torch Dataset over BOP scenes yielding ``(image, target)`` in torchvision's detection format plus 6D poses.

Used for training (synthetic splits, with random crops and photometric augmentation) and evaluation (full images).
Each item is one camera image with every visible instance of a known class:

* ``image``: (3, H, W) float32 RGB in [0, 1];
* ``target``: ``boxes`` (N, 4) float32 x1, y1, x2, y2 pixels, tight around the visible mask (``x2 = x_max + 1``,
  the right pixel edge, as BOP's ``x + w``); ``labels`` (N,) int64 in 1..C (1 + index of ``obj_id`` in
  ``classes``; 0 is background); ``masks`` (N, H, W) uint8 {0, 1} visible masks; ``R`` (N, 3, 3) float32
  ``cam_R_m2c``; ``t`` (N, 3) float32 ``cam_t_m2c`` in mm; ``K`` (3, 3) float32 intrinsics of the returned image;
  ``obj_ids`` (N,) int64; ``visib_fract`` (N,) float32; ``image_id`` int64 scalar (index into the dataset).

Geometric augmentations are deliberately absent: a flip or rotation of the image changes the pose (and a flip
turns it into a reflection, not a rotation). A crop only translates the principal point, so it is kept.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from deep6dpose.errors import BOPFormatError, InputError
from deep6dpose.geometry import Camera
from deep6dpose.data.bop import BOPDataset


class PhotometricAugment:
    """Small photometric augmentation of an RGB uint8 image: colour jitter, Gaussian blur and pixel noise.

    Only pixel values change, never geometry, so poses, masks and K stay valid.

    Args:
        brightness: brightness factor drawn from [1 - b, 1 + b].
        contrast: contrast factor drawn from [1 - c, 1 + c] (about the image mean).
        saturation: saturation factor drawn from [1 - s, 1 + s] (blend with the gray image).
        hue: hue shift drawn from [-h, h] in fractions of the colour circle.
        blur_prob: probability of a Gaussian blur with sigma in ``blur_sigma``.
        blur_sigma: (min, max) blur sigma in pixels.
        noise_std: (min, max) standard deviation of additive Gaussian noise in 0..255 units.

    Call: ``aug(rgb, rng) -> rgb`` with ``rgb`` (H, W, 3) uint8 and ``rng`` a ``numpy.random.Generator``.
    """

    def __init__(self, brightness: float = 0.3, contrast: float = 0.3, saturation: float = 0.3, hue: float = 0.03,
                 blur_prob: float = 0.3, blur_sigma: tuple[float, float] = (0.3, 1.5),
                 noise_std: tuple[float, float] = (0.0, 6.0)) -> None:
        self.brightness, self.contrast, self.saturation, self.hue = brightness, contrast, saturation, hue
        self.blur_prob, self.blur_sigma, self.noise_std = blur_prob, blur_sigma, noise_std

    def __call__(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        import cv2

        img = rgb.astype(np.float32)
        if self.hue > 0:
            hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV_FULL).astype(np.float32)  # hue in 0..255
            hsv[..., 0] = (hsv[..., 0] + rng.uniform(-self.hue, self.hue) * 256.0) % 256.0
            img = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB_FULL).astype(np.float32)
        img *= rng.uniform(1 - self.brightness, 1 + self.brightness)
        mean = img.mean()
        img = (img - mean) * rng.uniform(1 - self.contrast, 1 + self.contrast) + mean
        gray = img @ np.array([0.299, 0.587, 0.114], np.float32)
        s = rng.uniform(1 - self.saturation, 1 + self.saturation)
        img = gray[..., None] + (img - gray[..., None]) * s
        if rng.random() < self.blur_prob:
            img = cv2.GaussianBlur(img, (0, 0), sigmaX=float(rng.uniform(*self.blur_sigma)))
        std = rng.uniform(*self.noise_std)
        if std > 0:
            img = img + rng.normal(0.0, std, img.shape).astype(np.float32)
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)


class PoseDetectionDataset(Dataset):
    """(image, target) pairs over one or several :class:`BOPDataset` for Mask R-CNN + pose training/evaluation.

    Args:
        bop: one dataset or a list (their images are concatenated in order).
        classes: the ``obj_id`` of each class; label ``1 + classes.index(obj_id)``.
        min_visib_fract: instances with ``visib_fract`` below this are skipped.
        min_px_visib: instances with fewer visible pixels (in the returned, possibly cropped, image) are skipped.
        crop_size: optional ``(h, w)`` window size in pixels. Each item is then a random ``h x w`` window of the
            camera image (the window is placed so that it contains the visible-box centre of a randomly chosen
            instance, when there is one), with ``K``'s principal point shifted by the window origin so objects
            keep their scale and projection: ``K'[0, 2] = cx - x0``, ``K'[1, 2] = cy - y0``. Instances whose
            visible part inside the window is below ``min_px_visib`` are dropped; boxes are recomputed from the
            cropped masks (clipped to the window when the dataset has no masks).
        augment: optional photometric augmentation ``f(rgb uint8 (H, W, 3), rng) -> rgb``, e.g.
            :class:`PhotometricAugment`.
        seed: random seed; the crop and augmentation of item ``i`` are a function of ``(seed, epoch, i)`` only (see
            :meth:`set_epoch`), so results do not depend on DataLoader worker assignment.
        ignore_unknown: skip instances whose ``obj_id`` is not in ``classes``; when False (default) they raise.

    Instances are skipped when not visible: ``visib_fract == 0``, ``bbox_visib`` of -1s, an empty mask, or below
    the thresholds above. Without ``mask_visib`` files the visible box (``bbox_visib``) is used as the box and a
    filled rectangle as the mask (documented limitation: such datasets, e.g. LM-O test, are for evaluating boxes
    and poses, not for training masks).
    """

    def __init__(self, bop: BOPDataset | Sequence[BOPDataset], classes: Sequence[int], min_visib_fract: float = 0.0,
                 min_px_visib: int = 1, crop_size: tuple[int, int] | None = None,
                 augment: Callable[[np.ndarray, np.random.Generator], np.ndarray] | None = None, seed: int = 0,
                 ignore_unknown: bool = False) -> None:
        self.bops: list[BOPDataset] = [bop] if isinstance(bop, BOPDataset) else list(bop)
        self.classes = [int(c) for c in classes]
        if len(set(self.classes)) != len(self.classes) or not self.classes:
            raise InputError(f"classes must be a non-empty list of distinct obj_ids, got {self.classes}")
        self._label = {c: i + 1 for i, c in enumerate(self.classes)}
        if crop_size is not None:
            if len(crop_size) != 2 or min(crop_size) <= 0:
                raise InputError(f"crop_size must be (h, w) with positive ints, got {crop_size}")
            crop_size = (int(crop_size[0]), int(crop_size[1]))
        self.crop_size = crop_size
        self.min_visib_fract, self.min_px_visib = float(min_visib_fract), int(min_px_visib)
        self.augment, self.seed, self.ignore_unknown = augment, int(seed), ignore_unknown
        self.epoch = 0
        self._index = [(b, i) for b, ds in enumerate(self.bops) for i in range(len(ds))]

    def set_epoch(self, epoch: int) -> None:
        """Change the random crops and augmentations (call once per epoch, before iterating)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, idx: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        b, i = self._index[idx]
        ds = self.bops[b]
        rng = np.random.default_rng([self.seed, self.epoch, idx])
        rgb = ds.rgb(i)
        H, W = rgb.shape[:2]
        K = ds.K(i)

        kept = []
        for g in ds.gt(i, load_masks=False):
            if g.obj_id not in self._label:
                if self.ignore_unknown:
                    continue
                raise BOPFormatError(f"{ds.split_dir}: scene {ds.images[i][0]}, im_id {ds.images[i][1]}, gt "
                                     f"{g.gt_id}: obj_id {g.obj_id} is not in classes {self.classes} "
                                     f"(pass ignore_unknown=True to skip it)")
            if g.visib_fract <= 0 or g.visib_fract < self.min_visib_fract or not np.all(g.box[2:] > g.box[:2]):
                continue
            kept.append(g)
        masks = []
        for g in kept:
            m = ds.mask_visib(i, g.gt_id)
            if m is None:  # no mask files: the visible box as a filled rectangle
                m = np.zeros((H, W), bool)
                x1, y1, x2, y2 = np.round(g.box).astype(int)
                m[max(y1, 0):max(y2, 0), max(x1, 0):max(x2, 0)] = True
            elif m.shape != (H, W):
                raise BOPFormatError(f"{ds.split_dir}: scene {ds.images[i][0]}, im_id {ds.images[i][1]}, gt "
                                     f"{g.gt_id}: mask_visib is {m.shape}, image is {(H, W)}")
            masks.append(m)

        if self.crop_size is not None:
            ch, cw = self.crop_size
            if ch > H or cw > W:
                raise InputError(f"crop_size {self.crop_size} is larger than the {H}x{W} image")
            x0, y0 = self._window(rng, H, W, ch, cw, kept)
            rgb = rgb[y0:y0 + ch, x0:x0 + cw]
            masks = [m[y0:y0 + ch, x0:x0 + cw] for m in masks]
            K = np.array(Camera(K, (H, W)).cropped(x0, y0, (ch, cw)).K)
            H, W = ch, cw

        boxes, keep_masks, keep_g = [], [], []
        for g, m in zip(kept, masks):
            if int(m.sum()) < self.min_px_visib:
                continue
            ys, xs = np.nonzero(m)
            boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
            keep_masks.append(m)
            keep_g.append(g)

        if self.augment is not None:
            rgb = self.augment(np.ascontiguousarray(rgb), rng)
        image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)
        n = len(keep_g)
        target = {
            "boxes": torch.tensor(np.asarray(boxes, np.float32).reshape(n, 4)),
            "labels": torch.tensor([self._label[g.obj_id] for g in keep_g], dtype=torch.int64),
            "masks": torch.from_numpy(np.stack(keep_masks).astype(np.uint8) if n else np.zeros((0, H, W), np.uint8)),
            "R": torch.tensor(np.asarray([g.R for g in keep_g], np.float32).reshape(n, 3, 3)),
            "t": torch.tensor(np.asarray([g.t for g in keep_g], np.float32).reshape(n, 3)),
            "K": torch.tensor(K, dtype=torch.float32),
            "obj_ids": torch.tensor([g.obj_id for g in keep_g], dtype=torch.int64),
            "visib_fract": torch.tensor([g.visib_fract for g in keep_g], dtype=torch.float32),
            "image_id": torch.tensor(idx, dtype=torch.int64),
        }
        return image, target

    @staticmethod
    def _window(rng: np.random.Generator, H: int, W: int, ch: int, cw: int, instances: list) -> tuple[int, int]:
        """Origin (x0, y0) of a ch x cw window; it contains the visible-box centre of a random instance if any."""
        if instances:
            g = instances[int(rng.integers(len(instances)))]
            cx, cy = (g.box[0] + g.box[2]) / 2, (g.box[1] + g.box[3]) / 2
            # x0 in [cx - cw, cx] keeps the centre inside; intersect with the valid range [0, W - cw].
            lo_x, hi_x = int(np.clip(np.ceil(cx - cw + 1), 0, W - cw)), int(np.clip(np.floor(cx), 0, W - cw))
            lo_y, hi_y = int(np.clip(np.ceil(cy - ch + 1), 0, H - ch)), int(np.clip(np.floor(cy), 0, H - ch))
            return int(rng.integers(lo_x, hi_x + 1)), int(rng.integers(lo_y, hi_y + 1))
        return int(rng.integers(0, W - cw + 1)), int(rng.integers(0, H - ch + 1))


def collate_fn(batch: Sequence[tuple[torch.Tensor, dict]]) -> tuple[list[torch.Tensor], list[dict]]:
    """DataLoader collate for detection: ``[(image, target), ...] -> ([image, ...], [target, ...])``."""
    images, targets = zip(*batch) if batch else ((), ())
    return list(images), list(targets)
