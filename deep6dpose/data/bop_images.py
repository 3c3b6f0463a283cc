"""BOP images and masks: ``rgb/{im_id:06d}.png|jpg`` (or ``gray/``), ``mask/`` and ``mask_visib/``
``{im_id:06d}_{gt_id:06d}.png`` (0/255 uint8 PNG), their paths and their checks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deep6dpose.data.bop_json import PathLike, read_checked_bytes
from deep6dpose.fileio import atomic_write_bytes
from deep6dpose.errors import BOPFormatError
# ----------------------------------------------------------------------------------------------------------------
# Images and masks
# ----------------------------------------------------------------------------------------------------------------


def mask_path(scene_dir: PathLike, im_id: int, gt_id: int, visib: bool = True) -> Path:
    """``{scene_dir}/mask_visib/{im_id:06d}_{gt_id:06d}.png`` (or ``mask/`` when ``visib`` is False)."""
    return Path(scene_dir) / ("mask_visib" if visib else "mask") / f"{im_id:06d}_{gt_id:06d}.png"


def load_mask(path: PathLike) -> np.ndarray:
    """Load a BOP mask PNG (0 / 255; any non-zero counts) as an (H, W) bool array."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise BOPFormatError(f"{path}: mask file not found")
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise BOPFormatError(f"{path}: cannot decode mask image")
    if m.ndim == 3:
        m = m.max(axis=2)
    return m > 0


def save_mask(path: PathLike, mask: np.ndarray) -> None:
    """Save an (H, W) bool (or 0/1, 0/255) mask as a 0/255 uint8 PNG, atomically."""
    import cv2

    m = (np.asarray(mask) > 0).astype(np.uint8) * 255
    if m.ndim != 2:
        raise ValueError(f"save_mask: expected an (H, W) mask, got shape {m.shape}")
    ok, buf = cv2.imencode(".png", m)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def image_path(scene_dir: PathLike, im_id: int) -> Path:
    """The image file of ``im_id``: ``rgb/{im_id:06d}.png`` or ``.jpg``, else ``gray/{im_id:06d}.png|.tif|.jpg``.

    Raises:
        BOPFormatError: no such file.
    """
    scene_dir = Path(scene_dir)
    for sub, exts in (("rgb", (".png", ".jpg", ".jpeg")), ("gray", (".png", ".tif", ".jpg"))):
        for ext in exts:
            p = scene_dir / sub / f"{im_id:06d}{ext}"
            if p.is_file():
                return p
    raise BOPFormatError(f"{scene_dir}: image of im_id {im_id} not found (looked for rgb/{im_id:06d}.png|jpg, "
                         f"gray/{im_id:06d}.png|tif|jpg)")


def _check_image_bytes(path: Path, data: bytes) -> None:
    """Refuse, before decoding, what OpenCV would decode badly: empty files, images larger than
    :data:`deep6dpose.images.MAX_PIXELS` (a decompression bomb makes OpenCV allocate gigabytes) and truncated
    JPEGs (OpenCV fills their missing part with grey and only prints a warning)."""
    from deep6dpose.images import MAX_PIXELS, header_size, too_large_message

    if not data:
        raise BOPFormatError(f"{path}: the image file is empty")
    w, h = header_size(data) or (0, 0)  # the header only; not a format Pillow knows: OpenCV decides below
    if w * h > MAX_PIXELS:
        raise BOPFormatError(too_large_message(str(path), f"{w}x{h}"))
    # JPEG: the end-of-image marker must follow the last start-of-scan (stuffed scan data holds neither marker).
    if data[:2] == b"\xff\xd8" and data.rfind(b"\xff\xd9") < data.rfind(b"\xff\xda"):
        raise BOPFormatError(f"{path}: truncated JPEG (no end-of-image marker after the last scan)")


def load_image(path: PathLike) -> np.ndarray:
    """Load an image file as (H, W, 3) uint8 RGB (grayscale is repeated to 3 channels, 16-bit scaled to 8).

    Pixels are returned as stored: an EXIF orientation tag is not applied, because ``cam_K`` and the masks of
    a BOP scene refer to the stored pixel grid.

    Raises:
        BOPFormatError: missing, empty, undecodable or truncated files, images above ``images.MAX_PIXELS``.
    """
    import cv2

    from deep6dpose.images import to_uint8

    path = Path(path)
    data = read_checked_bytes(path, "MAX_IMAGE_BYTES", "image file")
    _check_image_bytes(path, data)
    im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise BOPFormatError(f"{path}: cannot decode image")
    if im.dtype == np.uint16:
        im = to_uint8(im, 65535.0)  # the uploads' rule (deep6dpose.images)
    if im.ndim == 2:
        im = np.repeat(im[:, :, None], 3, axis=2)
    elif im.shape[2] == 4:
        im = cv2.cvtColor(im, cv2.COLOR_BGRA2RGB)
    else:
        im = cv2.cvtColor(im, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(im)


def save_image(path: PathLike, rgb: np.ndarray, jpg_quality: int = 95) -> None:
    """Save an (H, W, 3) uint8 RGB image as PNG or JPEG (by the file extension), atomically."""
    import cv2

    path = Path(path)
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"save_image: expected (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    ext = path.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpg_quality)] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise OSError(f"{path}: image encoding failed")
    atomic_write_bytes(path, buf.tobytes())
