"""Videos are streamed: one frame decoded, predicted and encoded at a time; a whole clip is bounded by
width x height x frames (the setting DEEP6DPOSE_MAX_VIDEO_PIXELS); the predictor's lock is handed on between
frames, first come first served."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from deep6dpose.errors import InputError

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
from test_video import _clip  # noqa: E402  the one synthetic clip of the video tests


def test_a_clip_above_the_pixel_frame_bound_is_refused_naming_the_setting(monkeypatch):
    from deep6dpose.video import VideoReader, read_video

    monkeypatch.setenv("DEEP6DPOSE_MAX_VIDEO_PIXELS", str(5 * 96 * 128))
    data = _clip(10)
    with pytest.raises(InputError, match=r"^clip\.mp4: .*DEEP6DPOSE_MAX_VIDEO_PIXELS"):
        read_video(data, "clip.mp4")
    # The header's frame count refuses it before a frame is decoded.
    with pytest.raises(InputError, match="DEEP6DPOSE_MAX_VIDEO_PIXELS"):
        with VideoReader(data, "clip.mp4"):
            pass
    monkeypatch.setenv("DEEP6DPOSE_MAX_VIDEO_PIXELS", str(10 * 96 * 128))
    frames, fps = read_video(data, "clip.mp4")
    assert len(frames) == 10 and fps == pytest.approx(12.0)


def test_map_video_streams_frames_through_a_function_into_webm():
    from deep6dpose.video import VideoReader, map_video

    seen = []

    def invert(k: int, frame: np.ndarray) -> np.ndarray:
        seen.append((k, frame.shape))
        return 255 - frame

    webm, fps, n = map_video(_clip(6), "clip.mp4", invert)
    assert n == 6 and fps == pytest.approx(12.0) and seen == [(k, (96, 128, 3)) for k in range(6)]
    assert webm[:4] == b"\x1a\x45\xdf\xa3"
    with VideoReader(webm, "out.webm") as v:
        back = list(v)
    assert len(back) == 6
    assert np.median(back[0][70:, :, 0]) == pytest.approx(255, abs=8)  # frame 0 was black, inverted


_PEAK = textwrap.dedent("""
    import sys
    import numpy as np
    def peak_kb():  # this process's own peak RSS (VmHWM); ru_maxrss keeps a vfork parent's peak across exec
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    sys.path.insert(0, {tests!r})
    from test_video_limits import _clip
    from deep6dpose.video import VideoReader
    data = _clip(n={n}, h=2160, w=3840)
    base = peak_kb()
    count = 0
    with VideoReader(data, "4k.mp4") as v:
        for frame in v:
            assert frame.shape == (2160, 3840, 3)
            count += 1
    peak = peak_kb()
    print(count, (peak - base) // 1024)
""")


@pytest.mark.slow
def test_a_4k_clip_is_decoded_in_bounded_memory():
    n = 12  # 12 frames of 3840x2160 RGB hold 299 MB; streamed, one frame (25 MB) and the decoder's buffers
    code = _PEAK.format(tests=str(Path(__file__).parent), n=n)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    count, grew_mb = map(int, out.stdout.split())
    assert count == n
    assert grew_mb < 150, f"decoding {n} 4K frames grew the peak RSS by {grew_mb} MB"


@pytest.mark.slow
def test_a_150_frame_4k_clip_is_refused_by_the_bound_before_decoding(tmp_path):
    clip = tmp_path / "4k.mp4"
    clip.write_bytes(_clip(n=150, h=2160, w=3840))  # made here: the process below only reads it
    code = textwrap.dedent(f"""
        from pathlib import Path
        from deep6dpose.errors import InputError
        from deep6dpose.video import read_video
        data = Path({str(clip)!r}).read_bytes()
        try:
            read_video(data, "4k.mp4")
        except InputError as e:
            print(e)
        for line in open("/proc/self/status"):  # this process's own peak (ru_maxrss keeps a vfork parent's)
            if line.startswith("VmHWM:"):
                print(int(line.split()[1]) // 1024)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    message, peak_mb = out.stdout.strip().splitlines()
    assert message.startswith("4k.mp4: ") and "DEEP6DPOSE_MAX_VIDEO_PIXELS" in message, message
    assert int(peak_mb) < 1500


def test_the_fair_lock_hands_over_first_come_first_served():
    """A video takes the predictor's lock once per frame; sessions that asked meanwhile go first, in order."""
    import time

    from deep6dpose.threads import FairLock

    lock = FairLock()
    order: list[str] = []
    lock.acquire()  # the video's frame k
    threads = []
    for i, name in enumerate("abc"):
        def session(name=name) -> None:
            with lock:
                order.append(name)
        t = threading.Thread(target=session)
        t.start()
        threads.append(t)
        deadline = time.monotonic() + 30
        while lock.waiting < i + 1:  # each session queued before the next starts
            assert time.monotonic() < deadline
            time.sleep(0.001)
    lock.release()
    with lock:  # the video's frame k + 1: after the three sessions
        order.append("video")
    for t in threads:
        t.join()
    assert order == ["a", "b", "c", "video"]
    assert lock.waiting == 0 and lock.acquire(blocking=False)
    lock.release()
