"""Short videos in and out: frames decoded from a video file's bytes, annotated frames encoded for a browser.

Decoding goes through OpenCV's FFmpeg backend (MP4 / H.264, WebM, AVI, MOV, ... whatever it reads); writing
gives WebM with VP8, which browsers play and OpenCV's wheel can encode. Frames are RGB ``uint8`` arrays, as
everywhere in the project. The limits are named settings: a video is a batch of images, so its frame count is
bounded (``MAX_FRAMES``) and each frame passes the image checks of :func:`deep6dpose.images.read_image`.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from deep6dpose.errors import InputError
from deep6dpose.images import read_image

MAX_FRAMES = 300  # 10 s at 30 fps; every frame runs the network
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".webm", ".mkv")


def read_video(data: bytes, name: str, max_frames: int = MAX_FRAMES) -> tuple[list[np.ndarray], float]:
    """Decode every frame of a video file.

    Args:
        data: the file's bytes. name: its name, for messages (its suffix tells FFmpeg the container).
        max_frames: refuse videos with more frames than this.
    Returns:
        (frames: list of (H, W, 3) uint8 RGB, frames per second; 0.0 when the file does not say).
    Raises:
        InputError: empty, not a video FFmpeg can decode, no frames, more than ``max_frames`` frames, or frames
            the image checks refuse (too small, too large, too elongated).
    """
    import cv2

    if not data:
        raise InputError(f"{name}: the file is empty")
    suffix = Path(name).suffix.lower() if Path(name).suffix.lower() in VIDEO_SUFFIXES else ".mp4"
    fd, tmp = tempfile.mkstemp(prefix="deep6dpose_video_", suffix=suffix)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        cap = cv2.VideoCapture(tmp, cv2.CAP_FFMPEG)
        try:
            if not cap.isOpened():
                raise InputError(f"{name}: not a video file OpenCV's FFmpeg can read (MP4, WebM, AVI, MOV ...)")
            fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            frames: list[np.ndarray] = []
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                if len(frames) >= max_frames:
                    raise InputError(f"{name}: more than {max_frames} frames (at most {max_frames}, "
                                     "deep6dpose.video.MAX_FRAMES); cut the clip shorter")
                frames.append(read_image(np.ascontiguousarray(bgr[:, :, ::-1]), name=f"{name} frame {len(frames)}"))
        finally:
            cap.release()
    finally:
        os.unlink(tmp)
    if not frames:
        raise InputError(f"{name}: no frame could be decoded")
    return frames, fps if np.isfinite(fps) and 0.0 < fps < 1000.0 else 0.0


def write_webm(frames: list[np.ndarray], fps: float) -> bytes:
    """Encode RGB frames of one size as WebM (VP8), the format browsers play.

    Args:
        frames: (H, W, 3) uint8 RGB, all the same size. fps: frames per second (10 when unknown, i.e. <= 0).
    Returns:
        The file's bytes.
    Raises:
        InputError: no frames, or frames of different sizes. RuntimeError: OpenCV cannot encode VP8 here.
    """
    import cv2

    if not frames:
        raise InputError("no frames to encode")
    h, w = frames[0].shape[:2]
    if any(f.shape[:2] != (h, w) for f in frames):
        raise InputError("all frames of a video must have the same size")
    fd, tmp = tempfile.mkstemp(prefix="deep6dpose_video_", suffix=".webm")
    os.close(fd)
    try:
        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"VP80"), float(fps) if fps > 0 else 10.0, (w, h))
        if not writer.isOpened():
            raise RuntimeError("OpenCV cannot encode WebM (VP8) on this machine")
        try:
            for f in frames:
                writer.write(np.ascontiguousarray(np.asarray(f, np.uint8)[:, :, ::-1]))
        finally:
            writer.release()
        return Path(tmp).read_bytes()
    finally:
        os.unlink(tmp)
