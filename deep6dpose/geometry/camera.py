"""The camera: intrinsics ``K`` and image size checked once (:func:`check_intrinsics`, :func:`check_image_size`,
:class:`Camera`), and ``K`` scaled with the image.

A :class:`Camera` is made where a camera enters the library (an upload, a dataset reader, a CLI, the Predictor)
and travels down to the overlays, the viewer and the renderer, which take it through :func:`as_camera` without
checking it again; they still take a raw ``K``, checked there.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from deep6dpose.errors import InputError
from deep6dpose.geometry.arrays import _is_number


# Physical range of a camera, in pixels: a focal length below 1 px or above 1e6 px (a 0.5 deg field of view on
# an 8k sensor) is a unit mistake or hostile input, and breaks the geometry downstream (SVD of 1e300 values).
FOCAL_MIN_PX = 1.0
FOCAL_MAX_PX = 1e6
# Largest principal point coordinate and skew magnitude (px) accepted without an image size.
PRINCIPAL_MAX_PX = 1e6
# Largest image side (px) a camera may describe (``camera.json`` width / height, checkpoint ``image_size``).
MAX_IMAGE_SIDE = 65536


def check_image_size(size: Any, name: str = "image_size") -> tuple[int, int]:
    """Validate an image size ``(height, width)`` in pixels: two integers in ``[1, MAX_IMAGE_SIDE]``.

    Args:
        size: ``(height, width)``; integral floats (``480.0``) are accepted, bools and strings are not.
        name: the field name to use in error messages.
    Returns:
        ``(height, width)`` as ints.
    Raises:
        InputError: not two numbers, not integers, or outside ``[1, MAX_IMAGE_SIDE]``.
    """
    if isinstance(size, (str, bytes)) or not hasattr(size, "__len__") or len(size) != 2:
        raise InputError(f"{name} must be (height, width) in pixels, got {size!r:.80}")
    out = []
    for what, v in zip(("height", "width"), size):
        if not _is_number(v) or not math.isfinite(float(v)) or float(v) != int(v):
            raise InputError(f"{name} {what} must be an integer number of pixels, got {v!r:.40}")
        if not 1 <= int(v) <= MAX_IMAGE_SIDE:
            raise InputError(f"{name} {what} must be between 1 and {MAX_IMAGE_SIDE} px, got {int(v)}")
        out.append(int(v))
    return out[0], out[1]


def _holds_non_numbers(a: Any, depth: int = 0) -> bool:
    """Whether ``a`` (an array, a tensor or nested lists) holds booleans, strings or other non-numbers."""
    dtype = getattr(a, "dtype", None)
    if dtype is not None and not isinstance(a, (np.generic,)):
        kind = getattr(np.dtype(dtype), "kind", "O") if isinstance(dtype, np.dtype) else (
            "b" if "bool" in str(dtype) else "f")
        return kind not in "iuf"
    if isinstance(a, (list, tuple)):
        return depth > 3 or any(_holds_non_numbers(v, depth + 1) for v in a)
    return not _is_number(a)


def check_intrinsics(K: Any, image_size: tuple[int, int] | None = None, name: str = "K") -> np.ndarray:
    """Validate a camera intrinsic matrix and return it as a (3, 3) float64 array.

    The one place where intrinsics are checked: every reader of ``cam_K``, ``camera.json``, checkpoint ``K`` and
    user input goes through it.

    Args:
        K: 3x3 matrix or 9 values (row-major, as BOP's ``cam_K``).
        image_size: optional (height, width); the principal point must then lie within one image size of it.
        name: the field name to use in error messages.
    Raises:
        InputError: non-finite values, non-positive focal lengths or ones outside ``[FOCAL_MIN_PX,
            FOCAL_MAX_PX]``, a principal point or skew beyond ``PRINCIPAL_MAX_PX``, a non-zero skew row, or a
            principal point far from the image.
    """
    if _holds_non_numbers(K):  # numpy turns True and "572.4" into numbers without a word
        raise InputError(f"{name} must be a 3x3 intrinsic matrix (or 9 values) of numbers, not booleans or "
                         f"strings, got {K!r:.80}")
    try:
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    except (ValueError, TypeError, OverflowError):
        raise InputError(f"{name} must be a 3x3 intrinsic matrix (or 9 values), got {np.shape(K)}") from None
    if not np.all(np.isfinite(K)):
        raise InputError(f"{name} has non-finite values (NaN or inf): {K.tolist()}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise InputError(f"{name} must have positive focal lengths, got fx={fx}, fy={fy}")
    if not (FOCAL_MIN_PX <= fx <= FOCAL_MAX_PX and FOCAL_MIN_PX <= fy <= FOCAL_MAX_PX):
        raise InputError(f"{name} focal lengths must be between {FOCAL_MIN_PX:g} and {FOCAL_MAX_PX:g} px, got "
                         f"fx={fx:g}, fy={fy:g}")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputError(f"{name} must look like [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if max(abs(cx), abs(cy), abs(K[0, 1])) > PRINCIPAL_MAX_PX:
        raise InputError(f"{name} principal point ({cx:g}, {cy:g}) and skew {K[0, 1]:g} must be within "
                         f"{PRINCIPAL_MAX_PX:g} px")
    if image_size is not None:
        h, w = image_size
        if not (-w <= cx <= 2 * w and -h <= cy <= 2 * h):
            raise InputError(f"{name} principal point ({cx:.1f}, {cy:.1f}) is far outside the {w}x{h} image")
    return K


class Camera:
    """A pinhole camera: the intrinsics ``K`` (3, 3) in pixels of an image of ``size`` = (height, width), checked
    once when made (:func:`check_intrinsics`, :func:`check_image_size`), as kornia's ``PinholeCamera``. The one
    place where K is scaled to another image size or cropped with the image.

    >>> cam = Camera([[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]], (480, 640))
    >>> cam.scaled_to((240, 320)).K[0].tolist(), cam.cropped(100, 50, (240, 320)).K[:2, 2].tolist()
    ([250.0, 0.0, 159.5], [219.5, 189.5])
    """

    __slots__ = ("K", "size")

    def __init__(self, K: Any, size: Any, name: str = "K") -> None:
        self.size: tuple[int, int] = check_image_size(size, f"{name} image size")
        self.K: np.ndarray = check_intrinsics(K, self.size, name=name)
        self.K.setflags(write=False)

    @property
    def height(self) -> int:
        return self.size[0]

    @property
    def width(self) -> int:
        return self.size[1]

    def scaled_to(self, size: tuple[int, int]) -> Camera:
        """The camera of the same view resized to ``size`` = (h, w) (pixel centres kept aligned)."""
        h, w = check_image_size(size)
        return Camera(scale_intrinsics(self.K, w / self.width, h / self.height), (h, w))

    def cropped(self, x0: int, y0: int, size: tuple[int, int]) -> Camera:
        """The camera of the ``size`` = (h, w) window whose top-left pixel is (x0, y0): K's principal point moves,
        nothing else (it may then lie far outside a small window of a large image, which is not an error here)."""
        K = np.array(self.K)
        K[0, 2] -= x0
        K[1, 2] -= y0
        cam = Camera.__new__(Camera)
        cam.size = check_image_size(size, "crop size")
        cam.K = check_intrinsics(K)
        cam.K.setflags(write=False)
        return cam

    def __repr__(self) -> str:
        return f"Camera(fx={self.K[0, 0]:g}, fy={self.K[1, 1]:g}, cx={self.K[0, 2]:g}, cy={self.K[1, 2]:g}, " \
               f"size={self.size})"


def as_camera(camera: Camera | Any, image_size: tuple[int, int], name: str = "K") -> Camera:
    """The checked :class:`Camera` of an image of ``image_size`` = (height, width), from a caller's camera.

    The one conversion at the library's doors (overlays, viewer, renderer, Predictor): a :class:`Camera` was
    checked when it was made and is passed on as it is, once its size is seen to be the image's; anything else is
    a raw ``K`` (3x3 or 9 values) checked here, as ``Camera(K, image_size)``.

    Raises:
        InputError: a Camera of another image size, or a raw K that :func:`check_intrinsics` refuses.

    >>> cam = Camera([[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]], (480, 640))
    >>> as_camera(cam, (480, 640)) is cam, as_camera(cam.K, (480, 640)).size
    (True, (480, 640))
    """
    if isinstance(camera, Camera):
        if camera.size != tuple(int(v) for v in image_size):
            raise InputError(f"{name}: the camera is of a {camera.width}x{camera.height} image, the image is "
                             f"{int(image_size[1])}x{int(image_size[0])}")
        return camera
    return Camera(camera, image_size, name=name)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy), with pixel centres kept aligned (``c' = (c + 0.5) s - 0.5``).

    Args:
        K: (3, 3) intrinsics of the original image. sx, sy: new width / old width, new height / old height.
    Returns:
        (3, 3) float64 intrinsics of the resized image.
    """
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0] *= sx
    K2[0, 1] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2
