"""Short videos: decoded frame by frame, annotated frames encoded as WebM, and the Predict page's video route."""

from __future__ import annotations

import os
import tempfile

import numpy as np
import pytest

from deep6dpose.errors import InputError
from deep6dpose.video import read_video, write_webm


def _clip(n: int = 10, h: int = 96, w: int = 128, fps: float = 12.0) -> bytes:
    """An MP4 (MPEG-4 Part 2) of ``n`` frames, frame k a flat grey of level 20 k with a white square at x = 8 k."""
    import cv2

    fd, path = tempfile.mkstemp(suffix=".mp4")
    os.close(fd)
    try:
        out = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        assert out.isOpened()
        for k in range(n):
            f = np.full((h, w, 3), 20 * k % 256, np.uint8)
            f[30:50, 8 * k:8 * k + 20] = 255
            out.write(f)
        out.release()
        with open(path, "rb") as fh:
            return fh.read()
    finally:
        os.unlink(path)


def test_a_ten_frame_clip_round_trips():
    frames, fps = read_video(_clip(), "clip.mp4")
    assert len(frames) == 10 and fps == pytest.approx(12.0)
    assert all(f.shape == (96, 128, 3) and f.dtype == np.uint8 for f in frames)
    levels = [float(np.median(f[70:, :, 0])) for f in frames]  # lossy codec: the grey levels, not bytes
    assert np.allclose(levels, [20 * k for k in range(10)], atol=6)
    square = [int(np.argmax(f[40, :, 0] > 200)) for f in frames]
    assert np.allclose(square, [8 * k for k in range(10)], atol=2)
    webm = write_webm(frames, fps)
    assert webm[:4] == b"\x1a\x45\xdf\xa3"  # EBML: a WebM / Matroska file
    again, fps2 = read_video(webm, "annotated.webm")
    assert len(again) == 10 and fps2 == pytest.approx(12.0, rel=0.01)
    assert np.allclose([float(np.median(f[70:, :, 0])) for f in again], levels, atol=8)


def test_bad_videos_get_messages_that_name_the_file():
    with pytest.raises(InputError, match=r"^v\.mp4: the file is empty"):
        read_video(b"", "v.mp4")
    with pytest.raises(InputError, match=r"^v\.mp4: (not a video file|no frame could be decoded)"):
        read_video(b"not a video at all" * 100, "v.mp4")
    with pytest.raises(InputError, match=r"^clip\.mp4: more than 5 frames \(at most 5, deep6dpose\.video\.MAX_FRAMES\)"):
        read_video(_clip(), "clip.mp4", max_frames=5)
    with pytest.raises(InputError, match="too small"):
        read_video(_clip(h=16, w=16), "tiny.mp4")
    with pytest.raises(InputError, match="same size"):
        write_webm([np.zeros((32, 32, 3), np.uint8), np.zeros((40, 32, 3), np.uint8)], 10)


def test_predict_page_runs_a_video_frame_by_frame(monkeypatch, tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent / "app"))
    from app_testing import FakePredictor, _app, _texts

    from deep6dpose.app import tables
    from deep6dpose.app import sidebar, viewer_panel

    ckpts = tmp_path / "ckpts"
    ckpts.mkdir()
    (ckpts / "fake.safetensors").write_bytes(b"fake")
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(ckpts))
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    fake = FakePredictor()
    monkeypatch.setattr(sidebar, "load_predictor", lambda path, mtime: fake)
    at = _app()
    at.file_uploader(key="video").upload("clip.mp4", _clip(h=240, w=320), "video/mp4").run()
    assert not at.exception and not at.error, (at.exception, _texts(at.error))
    assert fake.calls == 10
    assert any("clip.mp4**: 10 frames at 12.0 fps, 10 detections" in t for t in _texts(at.markdown))
    assert len(at.get("video")) == 1
    downloads = {b.proto.label: b for b in at.get("download_button")}
    assert set(downloads) >= {"Annotated video (WebM)", "BOP results CSV (im_id = frame)"}
    # The per-frame CSV: one row per frame (the fake finds one cube), im_id = frame index.
    run = next(iter(at.session_state["_video_cache"].values()))
    rows = [line.split(",") for line in run.csv.strip().splitlines()[1:]]
    assert [int(r[1]) for r in rows] == list(range(10)) and {r[2] for r in rows} == {"1"}
    tracks = tables.pose_tracks(run.detections, fake.names)
    assert [t["frame"] for t in tracks] == list(range(10)) and {t["t_z (mm)"] for t in tracks} == {600.0}
    # A rerun (a toggle) does not run the network again.
    at.checkbox(key="ov_masks").uncheck().run()
    assert fake.calls == 10 and not at.exception
    # A bad video gets one message naming it, and the page keeps serving.
    at.file_uploader(key="video").upload("broken.mp4", b"\x00" * 4096, "video/mp4").run()
    errs = _texts(at.error)
    assert len(errs) == 1 and errs[0].startswith("broken.mp4:"), errs
