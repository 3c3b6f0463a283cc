"""Reading user images safely: any common file becomes an (H, W, 3) uint8 RGB array, or a clear InputError.

Handles grayscale, palette, RGBA (alpha dropped), CMYK, 16-bit and float images, EXIF orientation, and refuses
empty, corrupt, truncated and oversized files (Pillow's decompression-bomb guard, with a project limit).

The rules shared with the dataset reader (:func:`deep6dpose.data.bop.load_image`, OpenCV): more than 8 bits per
channel are mapped by :func:`to_uint8`; the size limits are :data:`MAX_PIXELS`. The one difference is EXIF
orientation: an upload is turned upright, a dataset image is not (its ``cam_K`` and masks refer to the stored
pixel grid).
"""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from deep6dpose import limits
from deep6dpose.errors import InputError

MAX_PIXELS = 50_000_000  # ~8660 x 5770; larger images are refused before they are decoded
MIN_SIDE = 32  # smaller images cannot hold an object the network can see
MAX_ASPECT = 20.0  # long side / short side; a 20000x32 strip is no camera image


def _describe(source: Any, name: str | None) -> str:
    if name:
        return name
    if isinstance(source, (str, os.PathLike)):
        return str(source)
    return "the image"


def to_uint8(a: np.ndarray, full_scale: float) -> np.ndarray:
    """Pixel values of ``[0, full_scale]`` (65535 for 16-bit images) mapped to uint8, ``round(v / full_scale * 255)``:
    the one rule for images of more than 8 bits, for uploads (:func:`read_image`) and dataset images
    (:func:`deep6dpose.data.bop.load_image`) alike.

    >>> to_uint8(np.array([0, 128, 32767, 65535], np.uint16), 65535.0).tolist()
    [0, 0, 127, 255]
    """
    return np.clip(np.asarray(a, np.float64) / full_scale * 255.0 + 0.5, 0, 255).astype(np.uint8)


def too_large_message(what: str, pixels: str) -> str:
    """The one message for every image above :data:`MAX_PIXELS` (header sizes and Pillow's decompression-bomb
    guard alike): ``"{what}: the image is too large ({pixels} pixels; at most 50 megapixels)"``."""
    return f"{what}: the image is too large ({pixels} pixels; at most {MAX_PIXELS / 1e6:.0f} megapixels)"


def header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from an image file's header, read by Pillow's format plugins without its
    decompression-bomb guard (nothing is decoded); None when no plugin knows the file."""
    Image.init()
    for fmt in Image.ID:
        factory, accept = Image.OPEN[fmt]
        try:
            if accept is not None and not accept(data[:16]):
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return tuple(factory(io.BytesIO(data), "").size)  # type: ignore[return-value]
        except Exception:  # noqa: BLE001 - not this format
            continue
    return None


def _bomb_message(what: str, data: bytes) -> str:
    """:func:`too_large_message` for an image Pillow's decompression-bomb guard refused, with its size."""
    size = header_size(data)
    return too_large_message(what, "more than 89 million" if size is None else f"{size[0]}x{size[1]}")


def _chunk_error(what: str, e: Exception) -> InputError | None:
    """The message for Pillow's refusal of a PNG whose text or ICC chunks decompress to too much (a text-chunk
    bomb), or None for any other error."""
    text = str(e)
    if "MAX_TEXT" in text or "text chunk" in text.lower() or "Decompressed data too large" in text:
        return InputError(f"{what}: refused: its text or metadata chunks (tEXt, zTXt, iTXt, iCCP) decompress to "
                          "too much (Pillow's limit against text-chunk bombs)")
    return None


def _to_rgb8(img: Image.Image) -> np.ndarray:
    if img.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(img, dtype=np.float64)
        finite = np.isfinite(a)
        top = float(a[finite].max()) if finite.any() else 0.0
        full = 65535.0 if img.mode.startswith("I;16") or top > 255 else 255.0
        if not finite.all():  # NaN and -inf are black, +inf the brightest: one pixel must not black out the rest
            a = np.where(np.isnan(a) | (a == -np.inf), 0.0, np.where(a == np.inf, full, a))
        a = to_uint8(a, full)
        return np.repeat(a[:, :, None], 3, axis=2)
    if img.mode != "RGB":
        img = img.convert("RGB")
    return np.asarray(img, dtype=np.uint8).copy()


def read_image(source: str | os.PathLike | bytes | Image.Image | np.ndarray, name: str | None = None) -> np.ndarray:
    """Decode an image into an (H, W, 3) uint8 RGB array.

    Args:
        source: a file path, the file's bytes, a PIL image, or an array: (H, W, 3) uint8 is returned as is;
            (H, W) uint8 grayscale and (H, W, 4) uint8 RGBA are converted.
        name: what to call the image in error messages (e.g. the uploaded file's name).
    Raises:
        InputError: empty, not an image, corrupt or truncated, more than ``MAX_PIXELS`` pixels, smaller than
            ``MIN_SIDE`` on a side, longer than ``MAX_ASPECT`` times its short side, or an array of the wrong dtype
            or shape.
    """
    what = _describe(source, name)
    if not isinstance(source, (str, os.PathLike, bytes, bytearray, memoryview, Image.Image, np.ndarray)):
        raise InputError(f"{what}: expected an image (a file path, the file's bytes, a PIL image or an HxWx3 uint8 "
                         f"array), got {type(source).__name__}")
    if isinstance(source, np.ndarray):
        a = source
        if a.dtype != np.uint8:
            raise InputError(f"{what}: expected a uint8 RGB array, got dtype {a.dtype}")
        if a.ndim == 2:
            a = np.repeat(a[:, :, None], 3, axis=2)
        elif a.ndim == 3 and a.shape[2] == 4:
            a = a[:, :, :3]
        if a.ndim != 3 or a.shape[2] != 3:
            raise InputError(f"{what}: expected an HxWx3 RGB array, got shape {source.shape}")
        rgb = np.ascontiguousarray(a)
        _check_size(what, rgb.shape[1], rgb.shape[0])
    else:
        if isinstance(source, Image.Image):
            img = source
        else:
            if isinstance(source, (bytes, bytearray, memoryview)):
                data = bytes(source)
                if len(data) > limits.get("MAX_IMAGE_BYTES"):
                    raise InputError(f"{what}: the file is too large ({len(data):,} bytes; "
                                     f"{limits.at_most('MAX_IMAGE_BYTES')})")
            else:
                p = Path(source)
                if not p.is_file():
                    raise InputError(f"{what}: no such file")
                limits.check_file_size(p, "MAX_IMAGE_BYTES")  # stat before reading
                try:
                    data = p.read_bytes()
                except OSError as e:
                    raise InputError(f"{what}: cannot read the file ({e.strerror or e})") from None
            if not data:
                raise InputError(f"{what}: the file is empty")
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("error", Image.DecompressionBombWarning)
                    img = Image.open(io.BytesIO(data))
            except (UnidentifiedImageError, Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
                if isinstance(e, UnidentifiedImageError):
                    raise InputError(f"{what}: not an image file Pillow can read (PNG, JPEG, BMP, TIFF, WebP ...)") from None
                raise InputError(_bomb_message(what, data)) from None
            except (ValueError, OSError, SyntaxError) as e:  # e.g. a PNG text-chunk bomb, raised while opening
                raise (_chunk_error(what, e) or InputError(f"{what}: corrupt or truncated image ({e})")) from None
        _check_size(what, *img.size)  # from the header, before anything is decoded
        try:
            img.load()
            img = ImageOps.exif_transpose(img)
            rgb = _to_rgb8(img)
        except (OSError, SyntaxError, ValueError) as e:
            raise (_chunk_error(what, e) or InputError(f"{what}: corrupt or truncated image ({e})")) from None
    return rgb


def _check_size(what: str, w: int, h: int) -> None:
    """Refuse ``w`` x ``h`` images outside ``MIN_SIDE``, ``MAX_ASPECT`` and ``MAX_PIXELS``, naming ``what``."""
    if w * h > MAX_PIXELS:
        raise InputError(too_large_message(what, f"{w}x{h}"))
    if min(h, w) < MIN_SIDE:
        raise InputError(f"{what}: {w}x{h} pixels is too small (at least {MIN_SIDE} pixels on each side)")
    if max(h, w) > MAX_ASPECT * min(h, w):
        raise InputError(f"{what}: {w}x{h} pixels is too elongated for a camera image (long side at most "
                         f"{MAX_ASPECT:g}x the short one)")
