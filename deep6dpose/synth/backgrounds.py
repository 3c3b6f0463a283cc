"""Backgrounds: scikit-image's bundled photos, the user's photo folders (scanned once, read on demand) and
procedural backgrounds (noise, gradients, random shapes).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from deep6dpose.errors import InputError

# scikit-image's wheel ships these photos (no download); the gray ones are tinted at random.
_PHOTOS_RGB = ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry", "retina",
               "stereo_motorcycle", "cat")
_PHOTOS_GRAY = ("camera", "brick", "grass", "gravel", "moon", "coins", "cell", "clock")
_PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp")

def _load_photos() -> list[tuple[str, np.ndarray]]:
    """(name, (h, w, 3) uint8 RGB) of scikit-image's bundled photos."""
    import skimage.data

    photos = []
    for name in _PHOTOS_RGB + _PHOTOS_GRAY:
        try:
            im = getattr(skimage.data, name)()
        except Exception:  # an image that would need a download in this scikit-image version: skip it
            continue
        if isinstance(im, tuple):  # stereo pairs
            im = im[0]
        im = np.asarray(im)
        if im.dtype != np.uint8:
            im = (np.clip(im, 0, 1) * 255).astype(np.uint8) if im.dtype.kind == "f" else im.astype(np.uint8)
        if im.ndim == 2:
            im = np.repeat(im[:, :, None], 3, axis=2)
        photos.append((name, np.ascontiguousarray(im[:, :, :3])))
    return photos


def _is_photo_name(path: Path) -> bool:
    return path.suffix.lower() in _PHOTO_SUFFIXES and path.is_file()


@dataclass
class _PhotoFile:
    root: int  # index into SynthOptions.backgrounds
    rel: str  # POSIX path relative to that folder
    path: Path
    width: int  # pixels of the stored image (EXIF orientation ignored, as when decoding)
    height: int


def scan_backgrounds(folders: Sequence[str | os.PathLike]) -> list[_PhotoFile]:
    """The photos of background folders, read recursively, in a fixed order (folder order, then path).

    Each file's header is read (not its pixels); files that are not readable images are skipped with a
    :class:`UserWarning` naming them.

    Args:
        folders: folders of ``.jpg`` / ``.jpeg`` / ``.png`` / ``.webp`` files (any case), searched recursively.
    Returns:
        one entry per readable photo.
    Raises:
        InputError: a folder is missing or holds no readable photo (named).
    """
    import warnings

    from PIL import Image

    out = []
    for i, folder in enumerate(folders):
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError(f"--backgrounds {folder}: not a folder")
        files = sorted((q for q in folder.rglob("*") if _is_photo_name(q)), key=lambda q: q.relative_to(folder).as_posix())
        n_before = len(out)
        for q in files:
            try:
                with Image.open(q) as im:
                    w, h = im.size
                if w < 1 or h < 1:
                    raise ValueError(f"size {w}x{h}")
            except Exception as e:  # noqa: BLE001 - PIL raises many kinds for broken files
                warnings.warn(f"--backgrounds: skipped {q}: not a readable image ({type(e).__name__}: {e})", stacklevel=2)
                continue
            out.append(_PhotoFile(i, q.relative_to(folder).as_posix(), q, int(w), int(h)))
        if len(out) == n_before:
            raise InputError(f"--backgrounds {folder}: no readable photos (expected {', '.join(_PHOTO_SUFFIXES)} "
                             "files, searched recursively)")
    return out


class _PhotoFolder:
    """Decoded background photos on demand, downscaled at decode time, kept in a memory-bounded LRU cache.

    Decoding a large photo costs far more than rendering an image (0.3-1.5 s for a 4K JPEG or PNG on a loaded
    CPU), so the cache (1 GiB by default) is sized to hold a few hundred wallpapers and textures: each is decoded
    once per process. A photo whose pixels cannot be decoded (a truncated file whose header was fine) is skipped
    with a warning and replaced by the next readable one, so the choice stays a function of the index and the
    files.
    """

    def __init__(self, files: list[_PhotoFile], min_side: int, cache_bytes: int = 1 << 30) -> None:
        from collections import OrderedDict

        self.files = files
        roots = sorted({f.root for f in files})
        self.starts = [next(i for i, f in enumerate(files) if f.root == r) for r in roots]  # files are in root order
        self.counts = [sum(f.root == r for f in files) for r in roots]
        self.min_side = int(min_side)
        self.cache_bytes = int(cache_bytes)
        self._cache: "OrderedDict[int, np.ndarray]" = OrderedDict()
        self._bytes = 0
        self._bad: set[int] = set()

    def _decode(self, k: int) -> np.ndarray | None:
        """(h, w, 3) uint8 RGB of photo ``k``, reduced at decode time by the power of two (at most 8) that keeps
        its shorter side >= ``min_side``; None when it cannot be decoded."""
        import cv2

        f = self.files[k]
        factor = 1
        while factor < 8 and min(f.width, f.height) // (2 * factor) >= self.min_side:
            factor *= 2
        flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}[factor] | cv2.IMREAD_IGNORE_ORIENTATION
        try:
            bgr = cv2.imread(str(f.path), flags)
        except cv2.error:
            bgr = None
        if bgr is None or bgr.ndim != 3 or bgr.shape[0] < 1 or bgr.shape[1] < 1:
            return None
        return np.ascontiguousarray(bgr[:, :, ::-1])

    def get(self, k: int) -> tuple[int, np.ndarray]:
        """(index actually used, (h, w, 3) uint8 RGB) for photo ``k``.

        Raises:
            InputError: no photo of the folders can be decoded.
        """
        import warnings

        for step in range(len(self.files)):
            j = (k + step) % len(self.files)
            if j in self._bad:
                continue
            if j in self._cache:
                self._cache.move_to_end(j)
                return j, self._cache[j]
            img = self._decode(j)
            if img is None:
                self._bad.add(j)
                warnings.warn(f"--backgrounds: skipped {self.files[j].path}: its pixels cannot be decoded", stacklevel=2)
                continue
            self._cache[j] = img
            self._bytes += img.nbytes
            while self._bytes > self.cache_bytes and len(self._cache) > 1:
                self._bytes -= self._cache.popitem(last=False)[1].nbytes
            return j, img
        raise InputError("--backgrounds: none of the photos can be decoded")


def _procedural_background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8: smooth noise, a gradient or a flat colour, often with random shapes on top."""
    import cv2

    kind = rng.integers(3)
    if kind == 0:  # smooth coloured noise at a random scale
        gh, gw = int(rng.integers(2, 40)), int(rng.integers(2, 40))
        img = cv2.resize(rng.integers(0, 256, (gh, gw, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    elif kind == 1:  # linear gradient between two colours
        a = rng.uniform(0, 2 * np.pi)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        s = xx * math.cos(a) / w + yy * math.sin(a) / h
        s = (s - s.min()) / max(s.max() - s.min(), 1e-6)
        c1, c2 = rng.uniform(0, 255, 3).astype(np.float32), rng.uniform(0, 255, 3).astype(np.float32)
        img = (c1 + s[..., None] * (c2 - c1)).astype(np.uint8)
    else:
        img = np.empty((h, w, 3), np.uint8)
        img[:] = rng.integers(0, 256, 3)
    if kind == 2 or rng.random() < 0.6:
        for _ in range(int(rng.integers(5, 40))):
            color = tuple(int(c) for c in rng.integers(0, 256, 3))
            shape = rng.integers(4)
            p = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            r = int(rng.integers(3, max(4, w // 4)))
            if shape == 0:
                cv2.circle(img, p, r, color, -1 if rng.random() < 0.7 else int(rng.integers(1, 6)))
            elif shape == 1:
                cv2.rectangle(img, p, (p[0] + int(rng.integers(-r, r)), p[1] + int(rng.integers(-r, r))), color, -1)
            elif shape == 2:
                pts = (np.array(p) + rng.integers(-r, r + 1, (int(rng.integers(3, 7)), 2))).astype(np.int32)
                cv2.fillPoly(img, [pts], color)
            else:
                q = (int(rng.integers(0, w)), int(rng.integers(0, h)))
                cv2.line(img, p, q, color, int(rng.integers(1, 8)))
    return img
