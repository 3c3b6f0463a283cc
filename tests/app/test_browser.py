"""End to end in a real browser: ``streamlit run app.py`` as a subprocess, Debian's chromium driven by Python
Playwright drops an image on the uploader, waits for the overlay, follows the 3D-viewer link, and saves
screenshots into tmp. The README's ``docs/screenshots/`` are refreshed only on request, from the bundled checkpoint:
``DEEP6DPOSE_SCREENSHOTS=docs/screenshots .venv/bin/python -m pytest tests/app/test_browser.py``.

Skips when chromium is not installed (``apt-get install -y chromium``); ``playwright install`` is never used.
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
import common  # noqa: E402 - benchmarks/common.py: streamlit_server, upload_when_ready, wait_idle
SHOTS_ENV = "DEEP6DPOSE_SCREENSHOTS"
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

    from deep6dpose.model.checkpoint import Checkpoint, save_checkpoint
    from deep6dpose.model.config import fast_config
    from deep6dpose.model.network import build_model

    torch.manual_seed(0)
    cfg = fast_config()
    cube = {"min_x": -40.0, "min_y": -40.0, "min_z": -40.0, "size_x": 80.0, "size_y": 80.0, "size_z": 80.0,
            "diameter": 138.6}
    K = np.array([[572.4, 0, 320.0], [0, 573.6, 240.0], [0, 0, 1.0]])
    save_checkpoint(tmp / "untrained.safetensors",
                    Checkpoint(build_model(cfg, 1).state_dict(), cfg, [(1, "cube")], {1: cube}, K, (480, 640), {}))
    return tmp


def _drop_iframes(page) -> None:
    """Remove embedded viewers before navigating: software WebGL in this headless chromium can keep the page too
    busy to take a click."""
    page.evaluate("document.querySelectorAll('iframe').forEach(f => f.remove())")


WIDE_TABLES_JS = """() => {
  const out = [];
  const check = (el, kind) => {
    const box = el.closest('[data-testid=stVerticalBlock]') || el.parentElement;
    const r = el.getBoundingClientRect(), c = box.getBoundingClientRect();
    if (r.width > 0 && (r.right > c.right + 1 || r.width > c.width + 1))
      out.push(kind + ' ' + Math.round(r.width) + ' px in ' + Math.round(c.width) + ' px');
  };
  document.querySelectorAll('[data-testid=stDataFrame]').forEach(e => check(e, 'dataframe'));
  document.querySelectorAll('[data-testid=stMarkdownContainer] table, [data-testid=stTable] table')
    .forEach(e => check(e, 'table'));
  return out;
}"""


def _wide_tables(page) -> list[str]:
    """The tables on the page wider than their container (none should be: dataframes scroll inside)."""
    return page.evaluate(WIDE_TABLES_JS)


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=3) as r:
            return r.status == 200
    except OSError:
        return False


def _stops_answering(url: str, within_s: float) -> bool:
    deadline = time.time() + within_s
    while time.time() < deadline:
        if not _answers(url):
            return True
        time.sleep(1.0)
    return False


def _for_docs(shots: Path) -> bool:
    """Whether the screenshots go to the checkout (the README's, ``DEEP6DPOSE_SCREENSHOTS``), not to a tmp folder."""
    return ROOT in Path(shots).resolve().parents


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
    # The session's viser servers live in the server process and end with it.
    with common.streamlit_server(_free_port(), env, ("--server.address", "127.0.0.1"), tmp / "streamlit.log") as url:
        # The checkout is written only when asked, and README screenshots come from the bundled checkpoint only.
        asked = os.environ.get(SHOTS_ENV)
        yield url, tmp, (ROOT / asked if asked and ckpts is None else tmp / "screenshots")


def test_drop_image_overlay_and_viewer(app_url):
    from playwright.sync_api import sync_playwright

    url, tmp, shots = app_url
    image = _test_image(tmp)
    shots.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            # Tall viewport: Streamlit scrolls inside its own container, so a full-page shot is the viewport.
            page = browser.new_page(viewport={"width": 1400, "height": 2000})
            page.goto(url, timeout=60_000)
            common.upload_when_ready(page, image)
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
            # Let the embedded scene draw: only the README's screenshots need it drawn in full.
            page.wait_for_timeout(4000 if _for_docs(shots) else 500)
            assert not _wide_tables(page), ("Predict", _wide_tables(page))
            page.screenshot(path=str(shots / "predict.png"), full_page=True, timeout=180_000)
            # The rest of this session runs without the embedded viewer: software WebGL in this headless chromium
            # takes a core while a scene is shown. The session's viewer server keeps running (opened below).
            _drop_iframes(page)
            sidebar = page.get_by_test_id("stSidebar")
            sidebar.get_by_text("3D viewer", exact=True).first.click()
            page.get_by_role("link", name="open in a new tab").wait_for(state="detached", timeout=180_000)
            # The model-outline layer: each mesh rendered at its pose (drawn on the overlay, same page).
            # Only the outlines: the other layers off (each click redraws the overlay).
            common.wait_idle(page)
            sidebar.get_by_text("Overlay", exact=True).first.click()  # the expander
            layers = ("Masks", "2D boxes", "3D boxes", "Object axes (x y z = R G B)")
            for label in ("Model outlines (meshes rendered at the poses)", *layers):
                common.wait_idle(page)
                before = page.get_by_test_id("stImage").first.locator("img").get_attribute("src")
                common.toggle_checkbox(sidebar, label, page)
                try:
                    page.wait_for_function(
                        "s => { const i = document.querySelector('[data-testid=stImage] img'); "
                        "return i && i.src !== s; }", arg=before, timeout=180_000)
                except Exception:  # noqa: BLE001 - playwright's TimeoutError, with what the page shows instead
                    raise AssertionError(f"the overlay was not redrawn after {label!r}: "
                                         f"{common.page_state(page)}") from None
            page.wait_for_timeout(1500)
            assert not page.get_by_test_id("stException").count()
            page.get_by_test_id("stImage").first.screenshot(path=str(shots / "predict_outlines.png"),
                                                           timeout=180_000)

            nav = page.get_by_test_id("stSidebarNav")
            if any((ROOT / "assets" / "samples").glob("*/[0-9]*/scene_gt.json")):
                _drop_iframes(page)
                nav.get_by_text("Ground truth").click()
                page.get_by_text("ground-truth instances matched", exact=False).first.wait_for(timeout=180_000)
                page.get_by_test_id("stDataFrame").first.wait_for(timeout=60_000)
                # The dataset browser: "Next" moves to the following image of the bundled sample.
                first = page.get_by_text("ground-truth instances matched", exact=False).first.inner_text()
                page.get_by_role("button", name="Next").first.click()
                page.wait_for_function("t => !document.body.innerText.includes(t)", arg=first.split(":")[0],
                                       timeout=180_000)
                page.get_by_text("ground-truth instances matched", exact=False).first.wait_for(timeout=180_000)
                page.wait_for_timeout(2000)
                assert not page.get_by_test_id("stException").count()
                page.screenshot(path=str(shots / "ground_truth.png"), full_page=True, timeout=180_000)
                assert not _wide_tables(page), ("Ground truth", _wide_tables(page))

                # Evaluate the bundled sample: the worst images, one of which opens on the Ground-truth page.
                _drop_iframes(page)
                nav.get_by_text("Evaluate").click()
                page.get_by_role("button", name="Run evaluation").first.click()
                worst = page.get_by_text("Images, worst first", exact=False).first
                worst.wait_for(timeout=300_000)
                page.wait_for_timeout(2000)
                assert not page.get_by_test_id("stException").count()
                page.get_by_role("button", name="Open in Ground truth").first.scroll_into_view_if_needed()
                page.wait_for_timeout(1000)
                page.screenshot(path=str(shots / "evaluate.png"), timeout=180_000)
                assert not _wide_tables(page), ("Evaluate", _wide_tables(page))
                page.get_by_role("button", name="Open in Ground truth").first.click()
                page.get_by_text("ground-truth instances matched", exact=False).first.wait_for(timeout=180_000)
                assert not page.get_by_test_id("stException").count()
            # The Model page has no embedded viewer: the browser stops drawing WebGL there (software rendering
            # here is slow), while this session, and so its viewer scene, stays alive.
            _drop_iframes(page)
            nav.get_by_text("Model / About").click()
            page.get_by_text("The method", exact=False).first.wait_for(timeout=180_000)
            page.wait_for_timeout(1500)
            page.screenshot(path=str(shots / "model.png"), full_page=True, timeout=180_000)
            assert not _wide_tables(page), ("Model", _wide_tables(page))

            viewer = browser.new_page(viewport={"width": 1200, "height": 800})
            viewer.goto(viewer_url, timeout=60_000)
            viewer.locator("canvas").first.wait_for(timeout=60_000)
            viewer.get_by_text("Predicted poses").first.wait_for(timeout=60_000)  # our GUI toggles arrived
            # software WebGL: meshes and the frustum image fade in slowly (the README's screenshot waits for them)
            viewer.wait_for_timeout(15000 if _for_docs(shots) else 2000)
            # The "software WebGL rendering" notice would cover part of the scene in the screenshot.
            viewer.evaluate("document.querySelectorAll('[class*=Notification]').forEach(e => e.remove())")
            viewer.screenshot(path=str(shots / "viewer3d.png"), timeout=180_000)
            viewer.close()

            # A second browser session gets its own viewer server, stopped once that session ends.
            other = browser.new_context(viewport={"width": 1200, "height": 900})
            page2 = other.new_page()
            page2.goto(url, timeout=60_000)
            common.upload_when_ready(page2, image)
            link2 = page2.get_by_role("link", name="open in a new tab").first
            try:
                link2.wait_for(timeout=300_000)
            except Exception:  # noqa: BLE001 - playwright's TimeoutError, with what the page shows instead
                raise AssertionError(f"no viewer link in the second session: {common.page_state(page2)}") from None
            other_url = link2.get_attribute("href")
            assert other_url != viewer_url
            other.close()
            assert _stops_answering(other_url, within_s=90), "the ended session's viewer is still running"
            assert _answers(viewer_url), "the live session's viewer must keep running"
        finally:
            browser.close()
    assert (shots / "predict.png").stat().st_size > 10_000
    assert (shots / "predict_outlines.png").stat().st_size > 10_000
    assert (shots / "viewer3d.png").stat().st_size > 10_000


def test_checkpoint_and_threshold_survive_a_visit_to_another_page(app_url):
    from playwright.sync_api import sync_playwright

    url, tmp, shots = app_url
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1200})
            page.goto(url, timeout=60_000)
            sidebar = page.get_by_test_id("stSidebar")
            slider = sidebar.get_by_role("slider").first
            slider.wait_for(timeout=180_000)
            checkpoint = sidebar.get_by_test_id("stSelectbox").first.inner_text()
            before = slider.input_value()  # an <input type=range>
            slider.press("ArrowLeft")  # one step (0.05) down
            page.wait_for_function("v => { const s = document.querySelector('[data-testid=stSidebar] "
                                   "input[type=range]'); return s && s.value !== v; }", arg=before,
                                   timeout=60_000)
            chosen = slider.input_value()
            common.wait_idle(page)
            nav = page.get_by_test_id("stSidebarNav")
            nav.get_by_text("Evaluate").click()
            page.get_by_role("button", name="Run evaluation").first.wait_for(timeout=180_000)
            common.wait_idle(page)
            nav.get_by_text("Predict").click()
            page.get_by_test_id("stFileUploader").first.wait_for(timeout=180_000)
            common.wait_idle(page)
            slider = page.get_by_test_id("stSidebar").get_by_role("slider").first
            assert slider.input_value() == chosen != before
            assert page.get_by_test_id("stSidebar").get_by_test_id("stSelectbox").first.inner_text() == checkpoint
            assert not page.get_by_test_id("stException").count()
        finally:
            browser.close()


LMO = ROOT.parent / "shared" / "data" / "lmo"


@pytest.mark.skipif(not (LMO / "test").is_dir(), reason="LM-O is not beside the repository (../shared/data/lmo)")
def test_real_photo_with_the_lmo_checkpoint(app_url):
    """A real LM-O photo through the sidebar's checkpoint switch: the lmo checkpoint, its calibrated threshold,
    its own object models found beside the repository, and a prediction without an exception."""
    import re

    from playwright.sync_api import sync_playwright

    if not (ROOT / "assets" / "checkpoints" / "lmo.safetensors").is_file():
        pytest.skip("no bundled lmo checkpoint")
    url, tmp, shots = app_url
    photo = sorted((LMO / "test").glob("*/rgb/*.png"))[0]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1600})
            page.goto(url, timeout=60_000)
            sidebar = page.get_by_test_id("stSidebar")
            sidebar.get_by_test_id("stSelectbox").first.click()
            page.get_by_role("option", name="lmo.safetensors").click()
            sidebar.get_by_text("lmo's calibrated threshold", exact=False).first.wait_for(timeout=120_000)
            common.upload_when_ready(page, photo)
            page.get_by_text(re.compile(r"\d+ detections? in \d+ ms")).first.wait_for(timeout=180_000)
            assert not page.get_by_test_id("stException").count()
            side = sidebar.inner_text()
            assert "lmo" in side and "models" in side, side  # the LM-O models folder found and named
            _drop_iframes(page)
        finally:
            browser.close()
