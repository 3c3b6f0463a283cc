"""The network's input and output transform: resize to the network's size with each camera ``K``, and back.

:class:`CameraTransform` is torchvision's :class:`~torchvision.models.detection.transform.GeneralizedRCNNTransform`
with two differences. Its resize never enlarges an image: one whose long side exceeds ``max_size`` is shrunk by
area averaging (OpenCV's ``INTER_AREA``) to that long side, any other is left as it is, so the network works in
the caller's pixels whenever it can. And it owns the camera: a target's ``K`` (3, 3) is scaled with its image
(pixel centres kept, :func:`deep6dpose.geometry.scale_intrinsics`), so the pose branch always decodes with the
intrinsics of the pixels it sees. :meth:`CameraTransform.postprocess` maps boxes and masks back to the caller's
pixels; poses are physical (``cam_R_m2c``, ``cam_t_m2c`` in mm) and need no mapping.

Images may be float in [0, 1] (torchvision's convention) or uint8 in [0, 255]; a uint8 image on the CPU is
shrunk before it is converted to float, as OpenCV would shrink the photo itself.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as Fn
from torch import Tensor
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.roi_heads import paste_masks_in_image
from torchvision.models.detection.transform import GeneralizedRCNNTransform, resize_boxes

__all__ = ["CameraTransform", "network_size", "resize_area", "scale_K"]


def network_size(image_hw: tuple[int, int], max_size: int) -> tuple[int, int]:
    """The (height, width) the network sees an image of ``image_hw`` at: the same, or shrunk to a long side of
    ``max_size`` (each side rounded, at least 1 px).

    Example:
        >>> network_size((480, 640), 640), network_size((960, 1280), 640), network_size((733, 977), 640)
        ((480, 640), (480, 640), (480, 640))
    """
    h, w = int(image_hw[0]), int(image_hw[1])
    s = min(1.0, max_size / max(h, w))
    if s >= 1.0:
        return h, w
    return max(1, round(h * s)), max(1, round(w * s))


def scale_K(K: Tensor, sx: float, sy: float) -> Tensor:
    """(3, 3) intrinsics of an image resized by (sx, sy), pixel centres kept: the tensor form of
    :func:`deep6dpose.geometry.scale_intrinsics` (same dtype and device as ``K``)."""
    K2 = K.clone()
    K2[0, 0] = K[0, 0] * sx
    K2[0, 1] = K[0, 1] * sx
    K2[1, 1] = K[1, 1] * sy
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K2


def _area_weights(n_in: int, n_out: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """(n_out, n_in) weights of a 1D area average: output pixel i is the mean of input span [i s, (i + 1) s),
    s = n_in / n_out, each input pixel weighted by its overlap with that span."""
    s = n_in / n_out
    lo = torch.arange(n_out, dtype=torch.float64, device=device)[:, None] * s
    src = torch.arange(n_in, dtype=torch.float64, device=device)[None]
    overlap = (torch.minimum(lo + s, src + 1) - torch.maximum(lo, src)).clamp_min(0.0)
    return (overlap / s).to(dtype)


def resize_area(image: Tensor, size: tuple[int, int]) -> Tensor:
    """Shrink a (C, H, W) image to ``size`` = (h, w) <= (H, W) by area averaging (OpenCV's ``INTER_AREA``).

    On the CPU a uint8 or float32 image is resized by OpenCV itself (its dtype kept); any other image (another
    device or dtype) by the same average as two matrix products (a uint8 image comes back as float32 in [0, 255]).

    Raises:
        ValueError: ``size`` is larger than the image on a side, or not positive.
    """
    C, H, W = image.shape
    h, w = int(size[0]), int(size[1])
    if not (0 < h <= H and 0 < w <= W):
        raise ValueError(f"resize_area shrinks only: {(H, W)} -> {(h, w)}")
    if (h, w) == (H, W):
        return image
    if image.device.type == "cpu" and image.dtype in (torch.uint8, torch.float32) and C <= 4:
        arr = np.ascontiguousarray(image.permute(1, 2, 0).numpy())
        out = cv2.resize(arr, (w, h), interpolation=cv2.INTER_AREA)
        return torch.from_numpy(out.reshape(h, w, C)).permute(2, 0, 1)
    x = image if image.is_floating_point() else image.float()
    ay = _area_weights(H, h, x.dtype, x.device)
    ax = _area_weights(W, w, x.dtype, x.device)
    return ay @ x @ ax.T


class CameraTransform(GeneralizedRCNNTransform):
    """Shrinks images to ``max_size`` on their long side (never enlarges), scales each ``K`` with its image,
    normalises and batches; maps boxes and masks back in :meth:`postprocess`.

    ``forward(images, targets)``: images a list of (3, H, W) float in [0, 1] or uint8; targets (optional, in
    training or at inference) per image a dict of which ``boxes`` (N, 4) x1, y1, x2, y2 px, ``masks`` (N, H, W)
    and ``K`` (3, 3) are resized with the image, everything else (``R``, ``t`` mm, labels) passed on. Returns
    torchvision's ``(ImageList, targets)``: the batch in the network's pixels and the targets in those pixels.
    """

    def __init__(self, max_size: int, image_mean: list[float], image_std: list[float],
                 size_divisible: int = 32) -> None:
        super().__init__(min_size=max_size, max_size=max_size, image_mean=image_mean, image_std=image_std,
                         size_divisible=size_divisible)

    def forward(self, images: list[Tensor], targets: list[dict[str, Tensor]] | None = None
                ) -> tuple[ImageList, list[dict[str, Tensor]] | None]:
        out_images, out_targets = [], None if targets is None else []
        for i, image in enumerate(images):
            if image.dim() != 3:
                raise ValueError(f"images is expected to be a list of 3d tensors of shape [C, H, W], got {image.shape}")
            target = None if targets is None else dict(targets[i])  # the caller's dicts stay as they are
            was_uint8 = image.dtype == torch.uint8
            image, target = self.resize(image, target)
            if was_uint8:
                image = image.float().div_(255.0)
            out_images.append(self.normalize(image))
            if out_targets is not None:
                out_targets.append(target)
        image_sizes = [(int(im.shape[-2]), int(im.shape[-1])) for im in out_images]
        batch = self.batch_images(out_images, size_divisible=self.size_divisible)
        return ImageList(batch, image_sizes), out_targets

    def resize(self, image: Tensor, target: dict[str, Tensor] | None = None
               ) -> tuple[Tensor, dict[str, Tensor] | None]:  # type: ignore[override]
        """The image shrunk to :func:`network_size` (unchanged when it fits), and the target's ``boxes``,
        ``masks`` (nearest) and ``K`` with it."""
        H, W = int(image.shape[-2]), int(image.shape[-1])
        h, w = network_size((H, W), self.max_size)
        if (h, w) == (H, W):
            return image, target
        image = resize_area(image, (h, w))
        if target is not None:
            if "boxes" in target:
                target["boxes"] = resize_boxes(target["boxes"], [H, W], [h, w])
            if "masks" in target:
                m = target["masks"]
                target["masks"] = Fn.interpolate(m[:, None].float(), size=(h, w))[:, 0].to(m.dtype)
            if "K" in target:
                target["K"] = scale_K(target["K"], w / W, h / H)
        return image, target

    def postprocess(self, result: list[dict[str, Tensor]], image_shapes: list[tuple[int, int]],
                    original_image_sizes: list[tuple[int, int]], mask_threshold: float | None = None
                    ) -> list[dict[str, Tensor]]:  # type: ignore[override]
        """Each image's detections in the caller's pixels.

        Args:
            result: per image the RoI heads' dict: ``boxes`` (N, 4) in the network's pixels, ``masks`` (N, 1, M, M)
                probabilities over each box, and any other field (passed on).
            image_shapes: (h, w) the network saw; original_image_sizes: (H, W) of the caller's images.
            mask_threshold: None gives torchvision's masks, (N, 1, H, W) probabilities; a number gives
                (N, 1, H, W) bool, probability >= it (one mask at a time at the caller's size: a photo of many
                megapixels costs one byte per pixel and detection, not four).
        Returns:
            ``result`` with ``boxes`` (N, 4) and ``masks`` in the caller's pixels, plus ``net_boxes`` (N, 4): the
            boxes in the network's pixels (where the box-relative outputs, ``coords``, were predicted).
        """
        if self.training:
            return result
        for pred, net_hw, hw in zip(result, image_shapes, original_image_sizes):
            net_hw, hw = (int(net_hw[0]), int(net_hw[1])), (int(hw[0]), int(hw[1]))
            net_boxes = pred["boxes"]
            pred["net_boxes"] = net_boxes
            if net_hw != hw:
                pred["boxes"] = resize_boxes(net_boxes, list(net_hw), list(hw))
            if "masks" not in pred:
                continue
            masks = paste_masks_in_image(pred["masks"], net_boxes, net_hw)
            if net_hw == hw:
                pred["masks"] = masks if mask_threshold is None else masks >= mask_threshold
                continue
            if mask_threshold is None:
                pred["masks"] = Fn.interpolate(masks, size=hw, mode="bilinear", align_corners=False)
                continue
            out = torch.zeros((len(masks), 1, *hw), dtype=torch.bool, device=masks.device)
            for j in range(len(masks)):
                out[j] = Fn.interpolate(masks[j:j + 1], size=hw, mode="bilinear", align_corners=False)[0] \
                    >= mask_threshold
            pred["masks"] = out
        return result

    def __repr__(self) -> str:
        return (f"{self.__class__.__name__}(Normalize(mean={self.image_mean}, std={self.image_std}), "
                f"ShrinkArea(max_size={self.max_size}), K scaled with the image)")
