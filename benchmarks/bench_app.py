"""Time from upload to overlay in the Streamlit app (``app.py``, Predict page), with a real checkpoint.

Plain script, not a test: writes a JSON record and a Markdown table. It drives the app with
``streamlit.testing.v1.AppTest`` (the app's script runs in this process, as the Streamlit server would run it):
each measurement puts one image into the Predict page's uploader (widget key ``images``) and times the rerun
that decodes it, runs the network, draws the overlay and builds the table and downloads; it checks that the
overlay image is on the page. Every upload is a different image (the page caches predictions per image bytes),
so the network runs each time. The first page load, which loads the checkpoint, is reported separately.
Browser transfer and rendering are not included (AppTest has no browser).

The model time the page reports ("N detections in T ms") is compared with a direct call: beside each upload the
same image goes through a second ``Predictor.from_checkpoint`` of the same file, in the same process (right
after the upload's rerun, or right before it on odd uploads, so neither comes always first), so each pair runs
under the same load; the record keeps both times per image, their ratio and whether it is within
``--bar`` (the app's model time within that factor of a direct call). ``--viewer`` keeps the 3D viewer on (a
viser server per session, fed each result), as a user sees the page.

    .venv/bin/python benchmarks/bench_app.py --checkpoint assets/checkpoints/objects.safetensors --threads 2 \
        --viewer --out-json out/bench_app.json --out-md out/bench_app.md
"""

from __future__ import annotations

import argparse
import io
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

APP = common.ROOT / "app.py"
UPLOADER_KEY = "images"  # st.file_uploader(..., key="images") on pages/predict.py


class AppMissing(RuntimeError):
    """The app (or its Predict page's uploader) is not there to be measured."""


def _png(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def _checkpoint_folder(checkpoint: str | None) -> tuple[Path, str]:
    """A folder holding only the checkpoint to bundle (the app lists ``*.safetensors`` of it)."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_app_ckpt_"))
    if checkpoint:
        src = Path(checkpoint)
        if not src.is_file():
            raise FileNotFoundError(f"--checkpoint {checkpoint}: no such file")
        shutil.copy2(src, tmp / src.name)
        return tmp, src.name
    # no checkpoint given: a randomly initialised fast network (times the app, not a trained model's head load)
    from bench_inference import random_predictor

    from deep6dpose.model.checkpoint import Checkpoint, save_checkpoint

    pr = random_predictor("fast", 8, "cpu", optimize=False)  # the weights as trained (unfused), to save
    ck = Checkpoint(state_dict=pr.model.state_dict(), config=pr.config, classes=pr.classes,
                    models_info=pr.models_info, K=pr.default_K, image_size=pr.image_size)
    save_checkpoint(tmp / "random_fast.safetensors", ck)
    return tmp, "random_fast.safetensors (random weights)"


def direct_predictor(checkpoint: Path) -> Any:
    """A second ``Predictor.from_checkpoint(checkpoint)`` (the app's predictor, its own threshold), called directly
    on each uploaded image right after the page's call, timed as the page times its call."""
    from deep6dpose.inference.predictor import Predictor

    return Predictor.from_checkpoint(checkpoint)


def app_refine(at: Any, direct: Any, stem: str) -> str | None:
    """The page's refinement, given to the direct predictor too so both calls do the same work: ``"region"``
    when the app's "Refine poses on the image" switch is on (its default with the checkpoint's models found), the
    direct predictor then given the models folder the app finds for the checkpoint named ``stem``; else None."""
    from deep6dpose.app import support as sup

    if direct is None or "refine" not in at.session_state or not at.session_state["refine"]:
        return None
    folder = sup.resolve_object_models(stem, direct.names, direct.models_info).folder
    if folder is None:
        return None
    direct.set_models(folder)
    return "region"


def run_app(images: list[np.ndarray], ckpt_dir: Path, warmup: int, timeout: float, viewer: bool = False,
            direct: Any = None) -> dict[str, Any]:
    """Upload each image in turn to a running AppTest of ``app.py``; seconds per upload-to-overlay rerun, the
    model time the page reports, and (``direct``: a predictor) the same image's direct call right after."""
    if not APP.is_file():
        raise AppMissing(f"{APP} does not exist: the Streamlit app has to be written before it can be measured")
    from streamlit.testing.v1 import AppTest

    os.environ["DEEP6DPOSE_CHECKPOINTS"] = str(ckpt_dir)  # deep6dpose.app.sidebar.CHECKPOINTS_ENV
    os.environ["DEEP6DPOSE_VIEWER"] = "1" if viewer else "0"  # deep6dpose.app.viewer_panel.VIEWER_ENV
    t = time.perf_counter()
    at = AppTest.from_file(str(APP), default_timeout=timeout)
    at.run()
    first_load = time.perf_counter() - t
    if at.exception:
        raise AppMissing(f"{APP} raised on its first run: {at.exception[0].message}")
    try:
        at.file_uploader(key=UPLOADER_KEY)
    except KeyError:
        raise AppMissing(f"{APP}: no file uploader with key {UPLOADER_KEY!r} on the default page (Predict)") from None
    ts, dets, pred_ms, direct_ms = [], [], [], []
    refine = app_refine(at, direct, next(ckpt_dir.glob("*.safetensors")).stem)

    def call_direct(rgb: np.ndarray) -> float:
        if direct is None:
            return float("nan")
        t = time.perf_counter()
        direct(rgb, refine=refine) if refine else direct(rgb)
        return (time.perf_counter() - t) * 1e3

    for i, rgb in enumerate(images):
        data = _png(rgb)
        t_direct = call_direct(rgb) if i % 2 else float("nan")  # before the upload on odd uploads, after on even
        t = time.perf_counter()
        at.file_uploader(key=UPLOADER_KEY).set_value((f"bench_{i:04d}.png", data, "image/png")).run()
        dt = time.perf_counter() - t
        if at.exception:
            raise RuntimeError(f"the app raised on upload {i}: {at.exception[0].message}")
        if at.error:
            raise RuntimeError(f"the app showed an error on upload {i}: {at.error[0].value}")
        if len(at.get("image")) < 1:
            raise RuntimeError(f"upload {i}: no overlay image on the page after the rerun")
        # the page reports "**N detections** in T ms" (T: the predictor call, as timed by the app)
        found = [re.search(r"\*\*(\d+) detections?\*\* in (\d+) ms", str(m.value)) for m in at.markdown]
        found = [f for f in found if f]
        if not i % 2:
            t_direct = call_direct(rgb)
        if i >= warmup:
            ts.append(dt)
            dets.append(int(found[0].group(1)) if found else -1)
            pred_ms.append(float(found[0].group(2)) if found else float("nan"))
            direct_ms.append(t_direct)
    return {"first_page_load_s": first_load, "upload_to_overlay": common.summarize(ts), "refine": refine,
            "predictor_ms_median": float(np.nanmedian(pred_ms)) if ts else float("nan"),
            "predictor_ms": pred_ms, "direct_ms": direct_ms, "detections": dets, "uploads_timed": len(ts)}


def run_browser(images: list[np.ndarray], ckpt_dir: Path, warmup: int, timeout: float) -> dict[str, Any]:
    """The same uploads in a real browser: ``streamlit run app.py`` as a server, Debian's chromium driven by
    Playwright. Each image goes to a fresh page (a new session, so earlier uploads are not redrawn); the time runs
    from handing the file to the page's uploader until the overlay of that file is shown (its caption names it),
    so it includes the upload over the websocket, the rerun and the image's transfer and display."""
    import socket

    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise AppMissing("chromium is not installed (apt-get install -y chromium): no browser to measure with")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = dict(os.environ, DEEP6DPOSE_CHECKPOINTS=str(ckpt_dir), DEEP6DPOSE_VIEWER="0")
    tmp = Path(tempfile.mkdtemp(prefix="bench_app_browser_"))
    ts, pred_ms = [], []
    try:
        with common.streamlit_server(port, env, ("--server.address", "127.0.0.1"), tmp / "streamlit.log",
                                     timeout) as url, sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=["--headless", "--no-sandbox", "--disable-gpu"])
            try:
                for i, rgb in enumerate(images):
                    path = tmp / f"bench_{i:04d}.png"
                    path.write_bytes(_png(rgb))
                    page = browser.new_page(viewport={"width": 1400, "height": 1400})
                    page.goto(url, timeout=timeout * 1000)
                    drop = common.upload_ready(page, int(timeout * 1000))  # the page's first run is over
                    h, w = rgb.shape[:2]
                    caption = page.get_by_text(f"{path.name}: {w}x{h} px", exact=False).first
                    t = time.perf_counter()
                    drop.set_input_files(str(path))
                    caption.wait_for(timeout=timeout * 1000)
                    page.get_by_test_id("stImage").first.locator("img").wait_for(timeout=timeout * 1000)
                    dt = time.perf_counter() - t
                    found = re.search(r"(\d+) detections? in (\d+) ms", page.inner_text("body"))
                    page.close()
                    if i >= warmup:
                        ts.append(dt)
                        pred_ms.append(float(found.group(2)) if found else float("nan"))
            finally:
                browser.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"upload_to_overlay": common.summarize(ts), "predictor_ms_median": float(np.nanmedian(pred_ms)),
            "uploads_timed": len(ts)}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=None, help="checkpoint to load in the app (default: random fast weights)")
    p.add_argument("--images", default=None, help="BOP dataset root of the images (default: the held-out test set)")
    p.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    p.add_argument("--warmup", type=int, default=1, help="uploads not timed (default 1)")
    p.add_argument("--iterations", type=int, default=8, help="timed uploads (default 8)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--timeout", type=float, default=120.0, help="seconds allowed per app rerun")
    p.add_argument("--viewer", action="store_true",
                   help="keep the 3D viewer on (a viser server per session, fed each result), as a user sees it")
    p.add_argument("--bar", type=float, default=1.2,
                   help="the bar: the app's model time within this factor of a direct call (default 1.2)")
    p.add_argument("--browser", action="store_true",
                   help="also time the uploads in a real browser (streamlit run + chromium via Playwright)")
    p.add_argument("--browser-bar", type=float, default=1.5,
                   help="the bar in the browser: its model time within this factor of a direct call (default 1.5)")
    p.add_argument("--out-json", default="out/bench_app.json")
    p.add_argument("--out-md", default="out/bench_app.md")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    size = (a.size[0], a.size[1])
    n = a.warmup + a.iterations
    try:
        rgbs, _, source = common.load_images(a.images, n, size)
    except FileNotFoundError:
        if a.images:
            raise
        rgbs, _ = common.random_texture_images(n, size)
        source = "random texture: no test set found"
    if len({r.tobytes() for r in rgbs}) < len(rgbs):  # fewer dataset images than uploads: make each one unique
        rgbs = [np.ascontiguousarray(np.roll(r, i, axis=1)) for i, r in enumerate(rgbs)]
    cond = common.conditions()
    ckpt_dir, ck_name = _checkpoint_folder(a.checkpoint)
    try:
        res = run_app(rgbs, ckpt_dir, a.warmup, a.timeout, a.viewer,
                      direct_predictor(next(ckpt_dir.glob("*.safetensors"))))
        if a.browser:
            res["browser"] = run_browser(rgbs, ckpt_dir, a.warmup, a.timeout)
    except AppMissing as e:
        print(f"bench_app: {e}", file=sys.stderr)
        return 2
    finally:
        shutil.rmtree(ckpt_dir, ignore_errors=True)
    direct = res["direct_call"] = common.summarize(np.asarray(res["direct_ms"]) / 1e3)
    ratios = np.asarray(res["predictor_ms"]) / np.asarray(res["direct_ms"])
    ratio = res["predictor_ms_median"] / direct["median_ms"]
    res.update(ratio_of_medians=ratio, ratio_per_image=ratios.tolist(), bar=a.bar, viewer=a.viewer,
               within_bar=bool(ratio <= a.bar))
    u = res["upload_to_overlay"]
    rec = {"command": common.command_line(), "conditions": cond, "checkpoint": ck_name, "images": source,
           "image_size": f"{size[1]}x{size[0]}", "method": "streamlit.testing.v1.AppTest, Predict page", **res}
    md = [f"App upload-to-overlay time (AppTest rerun of the Predict page after one PNG upload, 3D viewer "
          f"{'shown' if a.viewer else 'off'}), "
          f"{size[1]}x{size[0]} images from {source}, checkpoint `{ck_name}`; {common.conditions_line(cond)}", "",
          "| measurement | value |", "|---|---|",
          f"| first page load (imports + checkpoint load) | {res['first_page_load_s']:.2f} s |",
          f"| upload to overlay, median / p90 ({u['n']} uploads) | {u['median_ms']:.0f} / {u['p90_ms']:.0f} ms |",
          f"| of which the predictor call (as the page reports it), median | {res['predictor_ms_median']:.0f} ms |",
          f"| the same predictor called directly on the same images, median / p90 | {direct['median_ms']:.0f} / "
          f"{direct['p90_ms']:.0f} ms |",
          f"| in-app call / direct call (medians) | {ratio:.2f}x |",
          f"| in-app / direct, each image (its direct call beside it), median / max | {np.median(ratios):.2f}x / "
          f"{ratios.max():.2f}x |",
          f"| bar: in-app model time within {a.bar:.2f}x of a direct call | {'met' if ratio <= a.bar else 'not met'} |",
          f"| detections shown per image | {', '.join(map(str, res['detections']))} |",
          f"| refinement in both calls (the page's switch) | {res['refine'] or 'off'} |"]
    if "browser" in res:
        b = res["browser"]
        md += [f"| in chromium (streamlit run; file handed to the uploader -> its overlay shown), median / p90 "
               f"({b['upload_to_overlay']['n']} uploads) | {b['upload_to_overlay']['median_ms']:.0f} / "
               f"{b['upload_to_overlay']['p90_ms']:.0f} ms |",
               f"| of which the predictor call in the browser session, median | {b['predictor_ms_median']:.0f} ms |"]
        b["ratio_of_medians"] = b["predictor_ms_median"] / direct["median_ms"]
        b["bar"], b["within_bar"] = a.browser_bar, bool(b["ratio_of_medians"] <= a.browser_bar)
        md += [f"| in chromium: its predictor call / the direct call (medians) | {b['ratio_of_medians']:.2f}x |",
               f"| bar: in-browser model time within {a.browser_bar:.2f}x of a direct call | "
               f"{'met' if b['within_bar'] else 'not met'} |"]
    common.write_outputs(rec, md, a.out_json, a.out_md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
