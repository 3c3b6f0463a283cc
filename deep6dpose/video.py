"""Short videos in and out, streamed: frames decoded one at a time from a video file's bytes, annotated frames
encoded one at a time for a browser.

Decoding goes through OpenCV's FFmpeg backend (MP4 / H.264, WebM, AVI, MOV, ... whatever it reads); writing
gives WebM with VP8, which browsers play and OpenCV's wheel can encode. Frames are RGB ``uint8`` arrays, as
everywhere in the project. A video is a batch of images, so it is bounded twice: its frame count
(``MAX_FRAMES``) and its pixels x frames (the setting ``DEEP6DPOSE_MAX_VIDEO_PIXELS``, :mod:`deep6dpose.limits`),
checked on the header's frame count before anything is decoded and again while decoding; each frame passes the
image checks of :func:`deep6dpose.images.read_image`. :func:`map_video` holds one frame at a time, whatever the
clip's length.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np

from deep6dpose import limits
from deep6dpose.errors import InputError
from deep6dpose.images import read_image

MAX_FRAMES = 300  # 10 s at 30 fps; every frame runs the network
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".webm", ".mkv")


class VideoReader:
    """The frames of a video file's bytes, decoded one at a time: ``with VideoReader(data, name) as v: for frame
    in v: ...`` (each (H, W, 3) uint8 RGB). ``v.fps`` (0.0 when the file does not say), ``v.size`` (W, H) and
    ``v.frame_count`` (the header's; 0 when unknown) are known on entering.

    Raises (on entering or while iterating):
        InputError: empty, not a video FFmpeg can decode, no frames, more than ``max_frames`` frames, more than
            ``DEEP6DPOSE_MAX_VIDEO_PIXELS`` pixels x frames (by the header's count, then by the frames decoded),
            or frames the image checks refuse (too small, too large, too elongated).
    """

    def __init__(self, data: bytes, name: str, max_frames: int = MAX_FRAMES) -> None:
        self.data, self.name, self.max_frames = data, name, max_frames
        self.fps, self.size, self.frame_count = 0.0, (0, 0), 0
        self._cap = None
        self._tmp: str | None = None

    def __enter__(self) -> "VideoReader":
        import cv2

        if not self.data:
            raise InputError(f"{self.name}: the file is empty")
        suffix = Path(self.name).suffix.lower()
        fd, self._tmp = tempfile.mkstemp(prefix="deep6dpose_video_", suffix=suffix if suffix in VIDEO_SUFFIXES else ".mp4")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(self.data)
            self._cap = cv2.VideoCapture(self._tmp, cv2.CAP_FFMPEG)
            if not self._cap.isOpened():
                raise InputError(f"{self.name}: not a video file OpenCV's FFmpeg can read (MP4, WebM, AVI, MOV ...)")
            fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
            self.fps = fps if np.isfinite(fps) and 0.0 < fps < 1000.0 else 0.0
            w, h = (int(self._cap.get(p) or 0) for p in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT))
            n = self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0
            self.size, self.frame_count = (w, h), int(n) if np.isfinite(n) and n > 0 else 0
            if self.frame_count > self.max_frames:
                raise self._too_many_frames()
            self._check_pixels(w * h, self.frame_count, "by its header")
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        if self._tmp is not None:
            os.unlink(self._tmp)
            self._tmp = None

    def _too_many_frames(self) -> InputError:
        return InputError(f"{self.name}: more than {self.max_frames} frames (at most {self.max_frames}, "
                          "deep6dpose.video.MAX_FRAMES); cut the clip shorter")

    def _check_pixels(self, frame_pixels: int, frames: int, how: str) -> None:
        total = frame_pixels * frames
        if total > limits.get("MAX_VIDEO_PIXELS"):
            w, h = self.size
            raise InputError(f"{self.name}: {frames} frames of {w}x{h} {how} is {total:,} pixels, too much for one "
                             f"clip ({limits.at_most('MAX_VIDEO_PIXELS')}); cut it shorter or scale it down")

    def __iter__(self) -> Iterator[np.ndarray]:
        if self._cap is None:
            raise RuntimeError("VideoReader: iterate inside its with block")
        k = 0
        while True:
            ok, bgr = self._cap.read()
            if not ok:
                break
            if k >= self.max_frames:
                raise self._too_many_frames()
            h, w = bgr.shape[:2]
            self.size = (w, h)
            self._check_pixels(w * h, k + 1, "decoded")
            frame = read_image(np.ascontiguousarray(bgr[:, :, ::-1]), name=f"{self.name} frame {k}")
            del bgr
            k += 1
            yield frame
        if k == 0:
            raise InputError(f"{self.name}: no frame could be decoded")


def read_video(data: bytes, name: str, max_frames: int = MAX_FRAMES) -> tuple[list[np.ndarray], float]:
    """Decode every frame of a video file into a list (bounded by ``max_frames`` and
    ``DEEP6DPOSE_MAX_VIDEO_PIXELS``; :func:`map_video` streams instead).

    Args:
        data: the file's bytes. name: its name, for messages (its suffix tells FFmpeg the container).
        max_frames: refuse videos with more frames than this.
    Returns:
        (frames: list of (H, W, 3) uint8 RGB, frames per second; 0.0 when the file does not say).
    Raises:
        InputError: as :class:`VideoReader`.
    """
    with VideoReader(data, name, max_frames) as v:
        return list(v), v.fps


class WebmWriter:
    """Encode RGB frames of one size as WebM (VP8), one at a time: ``w = WebmWriter(fps); w.write(frame) ...;
    data = w.finish()``. fps: frames per second (10 when unknown, i.e. <= 0)."""

    def __init__(self, fps: float) -> None:
        self.fps = float(fps) if fps > 0 else 10.0
        self.count = 0
        self._writer = None
        self._size: tuple[int, int] | None = None
        fd, self._tmp = tempfile.mkstemp(prefix="deep6dpose_video_", suffix=".webm")
        os.close(fd)

    def write(self, frame: np.ndarray) -> None:
        """Append one (H, W, 3) uint8 RGB frame. Raises InputError: a size other than the first frame's."""
        import cv2

        h, w = frame.shape[:2]
        if self._writer is None:
            self._size = (h, w)
            self._writer = cv2.VideoWriter(self._tmp, cv2.VideoWriter_fourcc(*"VP80"), self.fps, (w, h))
            if not self._writer.isOpened():
                self.close()
                raise RuntimeError("OpenCV cannot encode WebM (VP8) on this machine")
        elif (h, w) != self._size:
            raise InputError("all frames of a video must have the same size")
        self._writer.write(np.ascontiguousarray(np.asarray(frame, np.uint8)[:, :, ::-1]))
        self.count += 1

    def finish(self) -> bytes:
        """The file's bytes (the temporary file is removed). Raises InputError: no frame was written."""
        try:
            if self._writer is None:
                raise InputError("no frames to encode")
            self._writer.release()
            self._writer = None
            return Path(self._tmp).read_bytes()
        finally:
            self.close()

    def close(self) -> None:
        """Drop what was written (idempotent)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        if os.path.exists(self._tmp):
            os.unlink(self._tmp)


def write_webm(frames: Iterable[np.ndarray], fps: float) -> bytes:
    """Encode RGB frames of one size as WebM (VP8), the format browsers play.

    Args:
        frames: (H, W, 3) uint8 RGB, all the same size (any iterable: a generator is encoded as it goes).
        fps: frames per second (10 when unknown, i.e. <= 0).
    Returns:
        The file's bytes.
    Raises:
        InputError: no frames, or frames of different sizes. RuntimeError: OpenCV cannot encode VP8 here.
    """
    writer = WebmWriter(fps)
    try:
        for f in frames:
            writer.write(f)
        return writer.finish()
    finally:
        writer.close()


def map_video(data: bytes, name: str, fn: Callable[[int, np.ndarray], np.ndarray],
              max_frames: int = MAX_FRAMES, progress: Callable[[int, int], None] | None = None,
              ) -> tuple[bytes, float, int]:
    """Stream a video through ``fn``: decode frame k, encode ``fn(k, frame)`` (an (H', W', 3) uint8 RGB array
    of one size for every frame), drop both, go on; one frame in memory at a time. ``progress(done, total)``
    is called after each frame (``total``: the header's frame count, 0 when unknown).

    Returns:
        (the WebM's bytes, the clip's frames per second (0.0 when unknown), the number of frames).
    Raises:
        InputError: as :class:`VideoReader`, or what ``fn`` raises.
    """
    with VideoReader(data, name, max_frames) as v:
        writer = WebmWriter(v.fps)
        try:
            for k, frame in enumerate(v):
                writer.write(fn(k, frame))
                del frame
                if progress is not None:
                    progress(k + 1, v.frame_count)
            return writer.finish(), v.fps, writer.count
        finally:
            writer.close()
