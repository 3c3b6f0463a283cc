"""End to end in a real browser: ``streamlit run app.py`` as a subprocess, Debian's chromium driven by Python
Playwright drops an image on the uploader, waits for the overlay, follows the 3D-viewer link, and saves
screenshots into ``docs/screenshots/`` (used by the README).

Skips when chromium is not installed (``apt-get install -y chromium``); ``playwright install`` is never used.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / "docs" / "screenshots"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install -y chromium)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _checkpoint_dir(tmp: Path) -> Path | None:
    """None when the repo bundles a checkpoint (the app then uses it); else a folder with a tiny untrained one."""
    if any((ROOT / "assets" / "checkpoints").glob("*.safetensors")):
        return None
    import torch

    from deep6dpose.checkpoint import Checkpoint, save_checkpoint
    from deep6dpose.config import fast_config
    from deep6dpose.model import build_model

    torch.manual_seed(0)
    cfg = fast_config()
    cube = {"min_x": -40.0, "min_y": -40.0, "min_z": -40.0, "size_x": 80.0, "size_y": 80.0, "size_z": 80.0,
            "diameter": 138.6}
    K = np.array([[572.4, 0, 320.0], [0, 573.6, 240.0], [0, 0, 1.0]])
    save_checkpoint(tmp / "untrained.safetensors",
                    Checkpoint(build_model(cfg, 1).state_dict(), cfg, [(1, "cube")], {1: cube}, K, (480, 640), {}))
    return tmp


def _test_image(tmp: Path) -> Path:
    """A bundled sample image when the repo has them, else a synthetic one."""
    samples = sorted(p for p in (ROOT / "assets" / "samples").glob("*/[0-9]*/rgb/*")
                     if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if samples:
        return samples[0]
    from PIL import Image

    p = tmp / "synthetic.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)).save(p)
    return p


@pytest.fixture(scope="module")
def app_url(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("browser")
    env = dict(os.environ, PYTHONPATH=str(ROOT), DEEP6DPOSE_VIEWER="1", DEEP6DPOSE_VIEWER_HOST="127.0.0.1",
               OMP_NUM_THREADS="1")
    ckpts = _checkpoint_dir(tmp)
    if ckpts is not None:
        env["DEEP6DPOSE_CHECKPOINTS"] = str(ckpts)
    port = _free_port()
    log = open(tmp / "streamlit.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "streamlit", "run", str(ROOT / "app.py"), "--server.headless", "true",
         "--server.address", "127.0.0.1", "--server.port", str(port), "--browser.gatherUsageStats", "false"],
        cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 120
        while True:
            try:
                with urllib.request.urlopen(url + "/_stcore/health", timeout=2) as r:
                    if r.read().strip() == b"ok":
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.time() > deadline:
                raise RuntimeError(f"streamlit did not start: {(tmp / 'streamlit.log').read_text()[-2000:]}")
            time.sleep(0.5)
        yield url, tmp
    finally:
        proc.terminate()  # the session's viser servers live in this process and end with it
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


def test_drop_image_overlay_and_viewer(app_url):
    from playwright.sync_api import sync_playwright

    url, tmp = app_url
    image = _test_image(tmp)
    SHOTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            # Tall viewport: Streamlit scrolls inside its own container, so a full-page shot is the viewport.
            page = browser.new_page(viewport={"width": 1400, "height": 2000})
            page.goto(url, timeout=60_000)
            dropzone = page.get_by_test_id("stFileUploaderDropzoneInput").first
            dropzone.wait_for(state="attached", timeout=90_000)
            dropzone.set_input_files(str(image))
            # The overlay is the first image of the result block; the summary line names the detection count.
            page.get_by_text("detection", exact=False).first.wait_for(timeout=180_000)
            page.get_by_test_id("stImage").first.wait_for(timeout=60_000)
            assert not page.get_by_test_id("stException").count()
            link = page.get_by_role("link", name="open in a new tab").first
            link.wait_for(timeout=60_000)
            viewer_url = link.get_attribute("href")
            assert viewer_url and viewer_url.startswith("http://127.0.0.1:")
            with urllib.request.urlopen(viewer_url, timeout=10) as r:
                assert r.status == 200
            page.wait_for_timeout(4000)  # let the embedded scene draw
            page.screenshot(path=str(SHOTS / "predict.png"), full_page=True)

            nav = page.get_by_test_id("stSidebarNav")
            if any((ROOT / "assets" / "samples").glob("*/[0-9]*/scene_gt.json")):
                nav.get_by_text("Ground truth").click()
                page.get_by_text("ground-truth instances matched", exact=False).first.wait_for(timeout=180_000)
                page.get_by_test_id("stDataFrame").first.wait_for(timeout=60_000)
                page.wait_for_timeout(4000)
                page.screenshot(path=str(SHOTS / "ground_truth.png"), full_page=True)
            # The Model page has no embedded viewer: the browser stops drawing WebGL there (software rendering
            # here is slow), while this session, and so its viewer scene, stays alive.
            nav.get_by_text("Model / About").click()
            page.get_by_text("The method", exact=False).first.wait_for(timeout=180_000)
            page.wait_for_timeout(1500)
            page.screenshot(path=str(SHOTS / "model.png"), full_page=True)

            viewer = browser.new_page(viewport={"width": 1200, "height": 800})
            viewer.goto(viewer_url, timeout=60_000)
            viewer.locator("canvas").first.wait_for(timeout=60_000)
            viewer.get_by_text("Predicted poses").first.wait_for(timeout=60_000)  # our GUI toggles arrived
            try:  # the "software WebGL" notice would cover the scene
                viewer.locator(".mantine-Notification-closeButton").first.click(timeout=5000)
            except Exception:
                pass
            viewer.wait_for_timeout(15000)  # software WebGL: meshes and the frustum image fade in slowly
            viewer.screenshot(path=str(SHOTS / "viewer3d.png"))
            viewer.close()
        finally:
            browser.close()
    assert (SHOTS / "predict.png").stat().st_size > 10_000
    assert (SHOTS / "viewer3d.png").stat().st_size > 10_000
