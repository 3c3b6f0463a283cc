"""Shared helpers of the benchmark scripts: conditions of the machine, test images, timers, stage breakdowns, output.

Every benchmark writes one JSON record (numbers + the conditions they were measured under) and one Markdown table,
both atomically. Timings are wall-clock ``time.perf_counter`` seconds; summaries are reported in milliseconds.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deep6dpose.fileio import atomic_write_text

# $DEEP6DPOSE_BENCH_DATA (a generated held-out set, e.g. $DATA/objects_test) when set, else the bundled samples
DEFAULT_IMAGES = ([Path(os.environ["DEEP6DPOSE_BENCH_DATA"])] if os.environ.get("DEEP6DPOSE_BENCH_DATA") else []) + [
    ROOT / "assets" / "samples"]


# ----------------------------------------------------------------------------------------------- conditions
def cpu_model() -> str:
    """The CPU's marketing name from ``/proc/cpuinfo`` (or ``platform.processor()`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def conditions() -> dict[str, Any]:
    """What the numbers depend on: CPU, cores, torch threads, versions, GPU, load average."""
    import torch
    import torchvision

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    rec: dict[str, Any] = {
        "cpu_model": cpu_model(),
        "cpus": os.cpu_count(),
        "cpus_usable": cores,
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "python": platform.python_version(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "thread_policy": _thread_policy(),
        "loadavg": list(os.getloadavg()),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    return rec


def _thread_policy() -> dict[str, Any] | None:
    from deep6dpose import threads

    pol = threads.current_policy()
    return None if pol is None else pol.as_dict()


def conditions_line(c: dict[str, Any]) -> str:
    """One Markdown sentence of the conditions."""
    gpu = f", GPU {c['cuda']}" if c.get("cuda") else ", no GPU"
    pol = c.get("thread_policy")
    policy = f" (thread policy {pol['policy']})" if pol else ""
    wait = f", OMP_WAIT_POLICY {c.get('omp_wait_policy') or 'unset'}" if "omp_wait_policy" in c else ""
    return (f"{c['cpu_model']}, {c['cpus_usable']} usable cores, torch {c['torch']} with "
            f"{c['torch_threads']} threads{policy}{wait}{gpu}; load average {c['loadavg'][0]:.2f} at the start "
            "(shared machine).")


# ----------------------------------------------------------------------------------------------- images
def load_images(source: str | os.PathLike | None, n: int, size: tuple[int, int] = (480, 640),
                split: str | None = None) -> tuple[list[np.ndarray], list[np.ndarray], str]:
    """``n`` real-looking test images with their intrinsics, at the benchmark's input size ``size`` = (height, width).

    The size is the caller's image size the benchmark measures (what a user would hand the Predictor), not the
    network's: the network's transform shrinks whatever it is given to ``config.max_size`` itself.

    Args:
        source: a BOP dataset root (the held-out synthetic test set by default, else ``assets/samples``).
        n: number of images (cycled when the dataset has fewer).
        size: (H, W) px the images are resized to; ``K`` follows them (:meth:`deep6dpose.geometry.Camera.scaled_to`).
    Returns:
        rgbs: n (H, W, 3) uint8 arrays; Ks: n (3, 3) float64 in those pixels; the source's description.
    """
    import cv2

    from deep6dpose.data.bop import BOPDataset
    from deep6dpose.geometry import Camera

    roots = [Path(source)] if source else [p for p in DEFAULT_IMAGES if p.is_dir()]
    if not roots or not roots[0].is_dir():
        raise FileNotFoundError(f"no test images: {source or DEFAULT_IMAGES} is not a BOP dataset folder")
    ds = BOPDataset(roots[0], split=split)
    h, w = size
    rgbs, Ks = [], []
    for i in range(n):
        j = i % len(ds)
        rgb = ds.rgb(j)
        cam = Camera(ds.K(j), rgb.shape[:2], name=f"{ds.image_path(j)} cam_K")
        if rgb.shape[:2] != (h, w):
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            cam = cam.scaled_to((h, w))
        rgbs.append(np.ascontiguousarray(rgb))
        Ks.append(np.array(cam.K))
    return rgbs, Ks, f"{roots[0]} ({len(ds)} images, first {min(n, len(ds))} used, {w}x{h})"


def random_texture_images(n: int, size: tuple[int, int], seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Fallback images (smooth random texture) and a plausible K, for smoke runs without a dataset."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = size
    out = []
    for _ in range(n):
        small = rng.integers(0, 255, (max(1, h // 16), max(1, w // 16), 3), dtype=np.uint8)
        out.append(cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR))
    f = 572.0 * w / 640.0
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    return out, [K.copy() for _ in range(n)]


# ----------------------------------------------------------------------------------------------- timing
def summarize(ts: Sequence[float]) -> dict[str, float]:
    """Seconds -> ``median_ms``, ``p90_ms``, ``mean_ms``, ``min_ms``, ``n``."""
    a = np.asarray(ts, dtype=np.float64) * 1e3
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)), "mean_ms": float(a.mean()),
            "min_ms": float(a.min()), "n": int(a.size)}


def time_calls(fn: Callable[[Any], Any], inputs: Sequence[Any], warmup: int, iterations: int,
               sync: Callable[[], None] | None = None) -> list[float]:
    """Call ``fn(x)`` over ``inputs`` (cycled): ``warmup`` untimed calls, then ``iterations`` timed ones (s)."""
    for i in range(warmup):
        fn(inputs[i % len(inputs)])
    if sync:
        sync()
    ts = []
    for i in range(iterations):
        t = time.perf_counter()
        fn(inputs[i % len(inputs)])
        if sync:
            sync()
        ts.append(time.perf_counter() - t)
    return ts


class StageTimer:
    """Wall time per named stage of a model, from wrappers put around bound methods of its submodules.

    ``stages`` maps a stage name to ``[(object, attribute), ...]``; each such callable (a module's ``forward``, a
    method like ``transform.postprocess`` or a module-level function) is timed when called. Stages must not nest.
    Use as a context manager (wrappers are removed on exit); ``per_call()`` gives ms per ``count()``-ed call.
    """

    def __init__(self, stages: dict[str, list[tuple[Any, str]]], sync: Callable[[], None] | None = None) -> None:
        self.stages = stages
        self.sync = sync
        self.totals: dict[str, float] = defaultdict(float)
        self.calls = 0
        self._undo: list[Callable[[], None]] = []

    def _wrap(self, name: str, obj: Any, attr: str) -> None:
        orig = getattr(obj, attr)
        had_own = attr in getattr(obj, "__dict__", {})
        totals, sync = self.totals, self.sync

        def timed(*a: Any, **k: Any) -> Any:
            if sync:
                sync()
            t = time.perf_counter()
            try:
                return orig(*a, **k)
            finally:
                if sync:
                    sync()
                totals[name] += time.perf_counter() - t

        setattr(obj, attr, timed)
        self._undo.append((lambda: setattr(obj, attr, orig)) if had_own else (lambda: delattr(obj, attr)))

    def __enter__(self) -> StageTimer:
        for name, targets in self.stages.items():
            for obj, attr in targets:
                self._wrap(name, obj, attr)
        return self

    def __exit__(self, *exc: object) -> None:
        for undo in reversed(self._undo):
            undo()
        self._undo.clear()

    def count(self) -> None:
        self.calls += 1

    def reset(self) -> None:
        self.totals.clear()
        self.calls = 0

    def per_call(self) -> dict[str, float]:
        """Stage -> mean ms per counted call."""
        n = max(1, self.calls)
        return {k: 1e3 * v / n for k, v in self.totals.items()}


def torch_sync() -> Callable[[], None] | None:
    """``torch.cuda.synchronize`` when CUDA is in use, else None (CPU ops are synchronous)."""
    import torch

    return torch.cuda.synchronize if torch.cuda.is_available() else None


# ----------------------------------------------------------------------------------------------- load
BUSY_MARKER = "deep6dpose-bench-busy-loop"
"""Last argument of every busy-loop process, so they can be told apart from anything else."""
BUSY_LOOP = ("import sys, time\nend = time.monotonic() + float(sys.argv[1])\nprint('ready', flush=True)\n"
             "while time.monotonic() < end:\n    pass\n")


@contextlib.contextmanager
def busy_processes(n: int, seconds: float) -> Iterator[list[subprocess.Popen]]:
    """Run ``n`` plain Python busy loops (one core each) while the block runs; kill and reap them after it.

    Each loop also ends by itself after ``seconds`` (a bound in case this process is killed before cleaning up).
    The processes' command lines end with :data:`BUSY_MARKER`. The block starts only once every loop has said
    it runs, so the first measured call already meets the load.
    """
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(n):
            procs.append(subprocess.Popen([sys.executable, "-S", "-c", BUSY_LOOP, f"{seconds:.1f}", BUSY_MARKER],
                                          stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                          stderr=subprocess.DEVNULL, text=True))
        for p in procs:
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError(f"busy loop {p.pid} ended before it started (exit code {p.poll()})")
            p.stdout.close()
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for p in procs:
            p.wait(timeout=30)


@contextlib.contextmanager
def streamlit_server(port: int, env: dict[str, str], flags: Sequence[str] = (), log: Path | None = None,
                     timeout_s: float = 120.0) -> Iterator[str]:
    """``streamlit run app.py`` on 127.0.0.1:``port`` (plus ``flags``) while the block runs; yields its URL once
    ``/_stcore/health`` answers, then terminates it (killed after 20 s). Output goes to ``log`` (else nowhere).

    Raises:
        RuntimeError: the server exited or did not answer within ``timeout_s`` (the log's end in the message).
    """
    import urllib.request

    out = open(log, "wb") if log is not None else subprocess.DEVNULL  # noqa: SIM115 - closed below
    proc = subprocess.Popen([sys.executable, "-m", "streamlit", "run", str(ROOT / "app.py"), "--server.headless",
                             "true", "--server.port", str(port), "--browser.gatherUsageStats", "false", *flags],
                            cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with urllib.request.urlopen(url + "/_stcore/health", timeout=2) as r:
                    if r.read().strip() == b"ok":
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                tail = Path(log).read_text(errors="replace")[-2000:] if log is not None else ""
                raise RuntimeError(f"streamlit did not start (exit code {proc.poll()}): {tail}")
            time.sleep(0.3)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if log is not None:
            out.close()


_IDLE_JS = """() => {
    const app = document.querySelector('[data-testid=stApp]');
    return app !== null && app.dataset.testScriptState === 'notRunning'
        && app.dataset.testConnectionState === 'CONNECTED'
        && !document.querySelector('[data-testid=stStatusWidgetRunningIcon]');
}"""


def wait_idle(page, timeout_ms: int = 180_000) -> None:
    """Until the app's script run has finished: the app root's script state (``data-test-script-state``, which
    turns to ``rerunRequested`` the moment a widget changes, before any running icon shows) is ``notRunning``,
    connected, and no running icon is drawn. A click during a rerun can land on an element the rerun then
    replaces, and be lost."""
    page.wait_for_function(_IDLE_JS, timeout=timeout_ms)


def page_state(page) -> str:
    """One line on what the page shows, for a failure message: the script state and the alerts' text."""
    try:
        return str(page.evaluate("""() => {
            const app = document.querySelector('[data-testid=stApp]');
            const alerts = [...document.querySelectorAll('[data-testid=stAlert], [data-testid=stException]')]
                .map(e => e.innerText.slice(0, 300));
            return JSON.stringify({script: app && app.dataset.testScriptState,
                                   connection: app && app.dataset.testConnectionState, alerts: alerts});
        }"""))
    except Exception as e:  # noqa: BLE001 - a diagnostic must not hide the failure it describes
        return f"(page state unavailable: {e})"


def toggle_checkbox(scope, label: str, page, timeout_ms: int = 180_000) -> bool:
    """Click the checkbox labelled ``label`` (inside the locator ``scope``) once the app is idle, and return its
    new state once the browser shows it. A click the frontend dropped (the box unchanged after 10 s, the app idle)
    is given once more; a box that still does not change fails with the page's state."""
    box = scope.get_by_role("checkbox", name=label, exact=True).first
    box.wait_for(state="attached", timeout=timeout_ms)
    before = box.is_checked()
    for _attempt in range(2):
        wait_idle(page, timeout_ms)
        scope.get_by_text(label, exact=True).first.click()
        try:
            page.wait_for_function("([el, b]) => el.checked !== b", arg=[box.element_handle(), before],
                                   timeout=10_000)
            return not before
        except Exception:  # noqa: BLE001 - playwright's TimeoutError: look again below
            if box.is_checked() != before:
                return not before
    raise AssertionError(f"the checkbox {label!r} stayed {'on' if before else 'off'} after two clicks: "
                         f"{page_state(page)}")


def upload_ready(page, timeout_ms: int = 180_000) -> Any:
    """The Predict page's uploader (a Playwright locator), once the page's run is over: its last line, the size
    caption, is drawn and nothing is running. A file given to an uploader that a run is still drawing can be lost."""
    dropzone = page.get_by_test_id("stFileUploaderDropzoneInput").first
    dropzone.wait_for(state="attached", timeout=timeout_ms)
    page.get_by_text("Images of any size", exact=False).first.wait_for(timeout=timeout_ms)
    wait_idle(page, timeout_ms)
    return dropzone


def upload_when_ready(page, path: Path, timeout_ms: int = 180_000) -> None:
    """Hand ``path`` to the Predict page's uploader once it is ready (:func:`upload_ready`), and wait until the
    uploader lists it; a file the uploader did not take within 30 s (it lists nothing, the app idle) is given once
    more."""
    name = Path(path).name
    for attempt in range(2):
        upload_ready(page, timeout_ms).set_input_files(str(path))
        try:
            page.get_by_test_id("stFileChip").filter(has_text=name).first.wait_for(timeout=30_000)
            return
        except Exception:  # noqa: BLE001 - playwright's TimeoutError
            if attempt:
                raise AssertionError(f"the uploader did not take {name} after two tries: {page_state(page)}") from None


# ----------------------------------------------------------------------------------------------- output
def write_outputs(record: dict[str, Any], md_lines: list[str], out_json: str | os.PathLike, out_md: str | os.PathLike,
                  quiet: bool = False) -> None:
    """Write the JSON record and the Markdown text atomically (folders created), and print the Markdown."""
    for p in (out_json, out_md):
        Path(p).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_json, json.dumps(record, indent=2, default=float) + "\n")
    atomic_write_text(out_md, "\n".join(md_lines) + "\n")
    if not quiet:
        print("\n".join(md_lines))


def command_line() -> str:
    """The command that is running, to store next to its numbers."""
    return " ".join([Path(sys.executable).name, *sys.argv])


@contextlib.contextmanager
def threads(n: int | None) -> Iterator[None]:
    """Run with ``torch.set_num_threads(n)`` (unchanged when None)."""
    import torch

    old = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def refinement_parser(description: str, name: str) -> "argparse.ArgumentParser":
    """The options both refinement benchmarks take (``bench_refine.py``, ``bench_region.py``); ``name``: the
    default output files' stem."""
    import argparse

    p = argparse.ArgumentParser(description=description)
    p.add_argument("--checkpoint", default=str(ROOT / "assets" / "checkpoints" / "objects.safetensors"))
    p.add_argument("--models", default=str(ROOT / "assets" / "objects"),
                   help="BOP models folder of the checkpoint's objects (default: assets/objects)")
    p.add_argument("--images", default=None, help="BOP dataset root of the test images (default: as bench_inference)")
    p.add_argument("--split", default=None)
    p.add_argument("--num-images", type=int, default=20)
    p.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--iterations", type=int, default=20, help="timed calls per row (images cycled)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: the library's policy)")
    p.add_argument("--out-json", default=f"out/{name}.json")
    p.add_argument("--out-md", default=f"out/{name}.md")
    return p
