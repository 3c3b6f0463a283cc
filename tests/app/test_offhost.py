"""No page makes a request off the host: the page icon is a file of the package, served by the app itself."""

from __future__ import annotations

import ast
import os
import shutil
import socket
import sys
from pathlib import Path
from urllib.parse import urlparse

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
import common  # noqa: E402 - benchmarks/common.py: streamlit_server

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def test_the_page_icon_is_a_file_of_the_package_not_a_web_font_glyph():
    from deep6dpose.app import PAGE_ICON

    tree = ast.parse((ROOT / "app.py").read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "attr", "") == "set_page_config"]
    (call,) = calls
    icon = next(k.value for k in call.keywords if k.arg == "page_icon")
    assert not isinstance(icon, ast.Constant), "a literal icon (an emoji or :material/...:) is fetched from a font host"
    assert PAGE_ICON.is_file() and PAGE_ICON.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert PAGE_ICON.is_relative_to(ROOT / "deep6dpose")


@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install -y chromium)")
def test_every_page_requests_only_the_app_itself(tmp_path):
    from playwright.sync_api import sync_playwright

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, PYTHONPATH=str(ROOT), DEEP6DPOSE_VIEWER="0", OMP_NUM_THREADS="1")
    off_host: list[str] = []
    with common.streamlit_server(port, env, ("--server.address", "127.0.0.1"), tmp_path / "streamlit.log") as url:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=["--headless", "--no-sandbox", "--disable-gpu",
                                                                        "--disable-background-networking"])
            try:
                page = browser.new_page()

                def log(request) -> None:
                    host = urlparse(request.url).hostname
                    if request.url.startswith(("http:", "https:", "ws:", "wss:")) and host not in ("127.0.0.1", "localhost"):
                        off_host.append(request.url)

                page.on("request", log)
                for path in ("", "/ground_truth", "/evaluate", "/model"):
                    page.goto(url + path, timeout=60_000)
                    page.get_by_test_id("stSidebar").wait_for(timeout=60_000)
                    page.wait_for_timeout(1500)
                icons = page.locator("link[rel*='icon']").evaluate_all("els => els.map(e => e.href)")
            finally:
                browser.close()
    assert not off_host, off_host
    assert icons and all(urlparse(h).hostname in ("127.0.0.1", "localhost") or h.startswith("data:") for h in icons), icons
