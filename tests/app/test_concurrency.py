"""One Predictor shared by many app sessions at once: each session gets its own results and its own 3D scene.

Eight Streamlit sessions (``AppTest`` instances, one per thread) upload eight different images at the same time
to the Predict page of one process. The checkpoint is loaded once (``st.cache_resource``) and the single
:class:`deep6dpose.inference.predictor.Predictor` is shared; its lock serialises the network. Checked: no session errors,
each session's detections table equals a single-threaded run of the same predictor on the same image, the
sessions' tables differ from one another (no cross-talk), and every session has its own viser server (distinct
port and URL, each answering). The per-session latency under this load is printed (p50 / p95); the test asserts
correctness, not speed. Reproduce the figures with::

    .venv/bin/pytest tests/app/test_concurrency.py -q -s    (with nothing else running on the machine)
"""

from __future__ import annotations

import io
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import write_untrained_checkpoint
from deep6dpose.app import tables
from deep6dpose.geometry import Camera

APP = str(Path(__file__).resolve().parents[2] / "app.py")
N_SESSIONS = 8
THRESHOLD = 0.05  # an untrained network scores every class about equally: a low threshold gives many detections
K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """An untrained fast-preset checkpoint (2 objects): deterministic weights, many low-score detections."""
    info = {"diameter": 100.0, "min_x": -30.0, "min_y": -30.0, "min_z": -40.0, "size_x": 60.0, "size_y": 60.0,
            "size_z": 80.0}
    path = tmp_path_factory.mktemp("concurrency_ckpt") / "shared.safetensors"
    return write_untrained_checkpoint(path, [(1, "mug"), (2, "can")], {1: dict(info), 2: dict(info)}, K,
                                      (240, 320), float32=True)


def _same_rows(got: list, expected: list) -> bool:
    """Rows (object, score, t_x, t_y, t_z, angle) equal up to the rounding of their last shown digit: the
    adaptive thread count changes the last float bits from run to run, and a value on a rounding boundary may
    then show one digit apart."""
    if len(got) != len(expected):
        return False
    for g, e in zip(got, expected):
        if g[0] != e[0] or abs(g[1] - e[1]) > 2e-3 or any(abs(a - b) > 0.2 for a, b in zip(g[2:], e[2:])):
            return False
    return True


def _image(i: int) -> np.ndarray:
    """Eight different pictures, two sizes (so the per-image K scaling is exercised too)."""
    h, w = (240, 320) if i % 2 == 0 else (300, 400)
    rng = np.random.default_rng(100 + i)
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([127 + 90 * np.sin(x / (7.0 + i) + y / (11.0 + 2 * i) + p) for p in rng.uniform(0, 6, 3)], -1)
    return np.clip(base + rng.normal(0, 12, (h, w, 3)), 0, 255).astype(np.uint8)


def _png(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


def _rows(df) -> list[tuple]:
    cols = ["object", "score", "t_x (mm)", "t_y (mm)", "t_z (mm)", "rotation angle (deg)"]
    return [tuple(r) for r in df[cols].itertuples(index=False)]


@pytest.fixture
def distinct_session_ids(monkeypatch):
    """AppTest names every session "test session id"; a real server gives each browser tab its own id. Give each
    AppTest instance its own (stable across its reruns: keyed by its session state), as the server would, so
    per-session resources such as the 3D viewer are really per session."""
    from streamlit.runtime.scriptrunner import ScriptRunner

    orig = ScriptRunner.__init__

    def init(self, session_id, *args, session_state=None, **kwargs):
        if session_id == "test session id":
            session_id = f"apptest-{id(session_state):x}"
        orig(self, session_id, *args, session_state=session_state, **kwargs)

    monkeypatch.setattr(ScriptRunner, "__init__", init)


def test_eight_sessions_share_one_predictor(checkpoint, monkeypatch, distinct_session_ids):
    import torch
    from streamlit.testing.v1 import AppTest

    from deep6dpose.inference.predictor import Predictor
    from deep6dpose.app import sidebar, viewer_panel
    from deep6dpose.app.viewers import registry

    torch.set_num_threads(1)
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(checkpoint.parent))
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "1")
    sidebar.load_predictor.clear()

    images = [_image(i) for i in range(N_SESSIONS)]
    # Reference: the same checkpoint, single-threaded, one image at a time, K as the page computes it.
    ref = Predictor.from_checkpoint(checkpoint, device="cpu")
    expected = []
    for a in images:
        Ki = Camera(ref.default_K, ref.image_size).scaled_to(a.shape[:2]).K
        dets = ref(a, K=Ki, score_threshold=THRESHOLD)
        expected.append([(r["object"], r["score"], r["t_x (mm)"], r["t_y (mm)"], r["t_z (mm)"],
                          r["rotation angle (deg)"]) for r in tables.detection_rows(dets)])
    assert all(expected) and len({tuple(e) for e in expected}) == N_SESSIONS  # non-trivial, distinct answers

    sessions = []
    for _ in range(N_SESSIONS):  # open the sessions and set the threshold (loads the shared checkpoint once)
        at = AppTest.from_file(APP, default_timeout=300)
        at.run()
        at.slider(key="score_threshold").set_value(THRESHOLD).run()
        assert not at.exception, at.exception
        sessions.append(at)

    latencies: list[float] = [0.0] * N_SESSIONS
    failures: list[str] = []
    start = threading.Barrier(N_SESSIONS)

    def session(i: int) -> None:
        try:
            at = sessions[i]
            at.file_uploader(key="images").upload(f"image_{i}.png", _png(images[i]), "image/png")
            start.wait()
            t0 = time.perf_counter()
            at.run()
            latencies[i] = time.perf_counter() - t0
        except Exception as e:  # noqa: BLE001 - reported by the main thread
            failures.append(f"session {i}: {type(e).__name__}: {e}")

    threads = [threading.Thread(target=session, args=(i,)) for i in range(N_SESSIONS)]
    try:
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
        wall = time.perf_counter() - t0
        assert not failures, failures

        urls = []
        for i, at in enumerate(sessions):
            assert not at.exception, (i, at.exception)
            assert not at.error, (i, [e.value for e in at.error])
            (table,) = at.dataframe
            got = _rows(table.value)
            assert _same_rows(got, expected[i]), f"session {i} got another image's (or a corrupted) result"
            (frame,) = at.get("iframe")
            urls.append(frame.proto.src)
        assert len(set(urls)) == N_SESSIONS, urls  # one viser server per session
        assert all(u.startswith("http://127.0.0.1:") for u in urls)
        for u in urls:
            with urllib.request.urlopen(u, timeout=10) as r:
                assert r.status == 200
        assert len(registry().sessions()) == N_SESSIONS
        assert len({id(sidebar.load_predictor(str(checkpoint), checkpoint.stat().st_mtime_ns))}) == 1
    finally:
        registry().stop_all()
        sidebar.load_predictor.clear()
    lat = np.array(latencies)
    print(f"\n{N_SESSIONS} concurrent sessions, one shared Predictor (CPU, torch threads 1): per-session latency "
          f"p50 {np.percentile(lat, 50):.2f} s, p95 {np.percentile(lat, 95):.2f} s, max {lat.max():.2f} s; "
          f"all {N_SESSIONS} done in {wall:.2f} s")
