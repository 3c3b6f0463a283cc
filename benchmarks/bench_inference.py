"""Per-image inference latency of Deep-6DPose (``fast``, ``paper``) against torchvision's stock Mask R-CNN.

Plain script, not a test: writes a JSON record and a Markdown table. All models run in one process on the same
images (held-out synthetic test renders by default, resized to 640x480), one image per call, after a warm-up.
Deep-6DPose rows time :class:`deep6dpose.inference.predictor.Predictor` end to end (uint8 image in, ``Detection`` list
out); the reference row times ``torchvision.models.detection.maskrcnn_resnet50_fpn(weights=None,
weights_backbone=None)`` in eval mode with its default settings (it resizes 640x480 to 1066x800 itself) on the
same uint8 images converted to float. A second pass with wrappers around the submodules gives a stage
breakdown. Random weights detect little at the default thresholds, so the detection count of every row is
recorded: the RoI heads' cost grows with it.

    .venv/bin/python benchmarks/bench_inference.py --threads 2 --checkpoint assets/checkpoints/objects.safetensors \
        --out-json out/bench_inference.json --out-md out/bench_inference.md

Threads follow :mod:`deep6dpose.threads` (``--threads`` is its maximum, ``--thread-policy`` its policy; the flags
win over the ``DEEP6DPOSE_*`` variables here); the record keeps the thread count of every timed call.

``--busy N`` measures something else: one model (the ``--checkpoint``, else the first of ``--presets``) under
each thread policy of ``--policies``, first on its own ("quiet"), then beside N plain Python busy loops (one
core each; bounded in time and killed at the end). Each policy runs in a fresh subprocess, since OpenMP reads
``OMP_WAIT_POLICY`` once, when torch loads it. ``old`` is the behaviour before the thread policy (``--threads``
threads, OpenMP's default wait policy); ``new`` is the library's default; ``SPEC+VAR=VALUE`` adds environment
variables (``new+DEEP6DPOSE_OMP_WAIT_POLICY=default``). ``--rounds R`` alternates the policies R times and pools
their calls, so drift of the machine hits all of them alike:

    .venv/bin/python benchmarks/bench_inference.py --busy 1 --rounds=2 \
        --checkpoint assets/checkpoints/objects.safetensors \
        --out-json out/bench_inference_busy.json --out-md out/bench_inference_busy.md

``--test-proposals N`` and ``--variant KEY=JSON[,KEY=JSON]`` add rows of the checkpoint with test-time settings
changed (``--variant max_size=480``: the network sees the image at 480 px on its long side). ``--checkpoint`` may be
given more than once (a float checkpoint and its int8 fine-tune, say): each gets the same rows, measured in turn.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common


def parse_variant(spec: str) -> tuple[str, dict[str, Any]]:
    """``"fast+fpn_channels=64+box_head_dim=256"`` -> ``("fast", {"fpn_channels": 64, "box_head_dim": 256})``.

    Values are JSON (lists become tuples, as in :meth:`ModelConfig.from_dict`); an unknown field raises."""
    import dataclasses
    import json

    from deep6dpose.model.config import ModelConfig

    base, *sets = spec.split("+")
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    changes: dict[str, Any] = {}
    for kv in sets:
        key, _, val = kv.partition("=")
        if key not in fields or not val:
            raise SystemExit(f"--presets {spec}: {kv!r} is not FIELD=JSON with a ModelConfig field")
        v = json.loads(val)
        changes[key] = tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
    return base, changes


def variant_overrides(spec: str) -> dict[str, Any]:
    """``"max_size=480,rpn_post_nms_top_n_test=100"`` -> the test-time config overrides of one ``--variant`` row.

    Only :data:`deep6dpose.model.config.TEST_TIME_FIELDS` (those of ``deep6dpose-evaluate --set``) are accepted."""
    from deep6dpose.model.config import TEST_TIME_FIELDS, parse_overrides
    from deep6dpose.errors import InputError

    try:
        return parse_overrides([kv for kv in spec.split(",") if kv], allowed=TEST_TIME_FIELDS)
    except InputError as e:
        raise SystemExit(f"--variant {spec}: {e}") from None


def random_predictor(preset: str, num_classes: int, device: str, seed: int = 0, optimize: bool = True):
    """A Predictor over a randomly initialised network of ``preset`` (no file, no download); ``preset`` may carry
    config changes (an architecture variant), see :func:`parse_variant`."""
    import torch

    from deep6dpose.model.checkpoint import Checkpoint
    from deep6dpose.model.config import get_config
    from deep6dpose.inference.predictor import Predictor
    from deep6dpose.model.network import build_model

    torch.manual_seed(seed)
    base, changes = parse_variant(preset)
    cfg = get_config(base).replace(backbone_weights=None, **changes)
    model = build_model(cfg, num_classes)
    info = {"diameter": 100.0, "min_x": -50.0, "min_y": -50.0, "min_z": -50.0,
            "size_x": 100.0, "size_y": 100.0, "size_z": 100.0}
    K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
    ck = Checkpoint(state_dict=model.state_dict(), config=cfg, classes=[(i + 1, f"obj{i + 1}") for i in range(num_classes)],
                    models_info={i + 1: dict(info) for i in range(num_classes)}, K=K, image_size=(480, 640))
    return Predictor(ck, device=device, optimize=optimize)


def stock_maskrcnn(device: str, min_size: int = 800, max_size: int = 1333):
    """torchvision's reference Mask R-CNN (ResNet-50-FPN, 91 classes, default settings), random weights, eval.

    ``min_size`` / ``max_size`` are torchvision's defaults; smaller values only serve quick smoke runs."""
    import torch
    from torchvision.models.detection import maskrcnn_resnet50_fpn

    torch.manual_seed(0)
    return maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, min_size=min_size,
                                 max_size=max_size).to(device).eval()


def stages_of(model: Any, predictor: Any | None) -> dict[str, list[tuple[Any, str]]]:
    """The stage -> callables map of a torchvision Mask R-CNN (plus the pose branch and Predictor when present)."""
    import deep6dpose.model.network as d6m

    rh = model.roi_heads
    st: dict[str, list[tuple[Any, str]]] = {
        "preprocess": [(model.transform, "forward")],
        "backbone": [(model.backbone, "forward")],
        "rpn": [(model.rpn, "forward")],
        "box_heads": [(rh.box_roi_pool, "forward"), (rh.box_head, "forward"), (rh.box_predictor, "forward")],
        "box_nms": [(rh, "postprocess_detections")],
        "mask": [(rh.mask_roi_pool, "forward"), (rh.mask_head, "forward"), (rh.mask_predictor, "forward")],
        "postprocess": [(model.transform, "postprocess")],
    }
    if hasattr(rh, "pose_head"):
        st["pose"] = [(rh.pose_roi_pool, "forward"), (rh.pose_head, "forward"), (rh.pose_predictor, "forward")]
        st["postprocess"].append((d6m, "decode_poses"))
    if predictor is not None:
        st["postprocess"].append((predictor, "_to_detections"))
    return st


STAGE_ORDER = ["preprocess", "backbone", "rpn", "box_heads", "box_nms", "mask", "pose", "postprocess", "other"]


def measure(name: str, call: Callable[[int], int], model: Any, predictor: Any | None, n_inputs: int, warmup: int,
            iterations: int, breakdown_iterations: int, sync: Callable[[], None] | None) -> dict[str, Any]:
    """Time ``call(i)`` (runs image i, returns its number of detections) and break one more pass into stages."""
    dets: list[int] = []
    used = getattr(call, "threads_used", None)
    n0 = len(used) if used is not None else 0
    ts = common.time_calls(lambda i: dets.append(call(i)), list(range(n_inputs)), warmup, iterations, sync)
    row: dict[str, Any] = {"name": name, **common.summarize(ts), "detections_per_image": float(np.mean(dets[warmup:]))}
    row["fps"] = 1e3 / row["median_ms"]
    if used is not None:
        row["threads_per_call"] = count_threads(used[n0 + warmup:])
    if breakdown_iterations > 0:
        timer = common.StageTimer(stages_of(model, predictor), sync)
        totals = []
        with timer:
            for k in range(breakdown_iterations):
                t = time.perf_counter()
                call(k % n_inputs)
                if sync:
                    sync()
                totals.append(time.perf_counter() - t)
                timer.count()
        per = timer.per_call()
        total_ms = 1e3 * float(np.mean(totals))
        per["other"] = total_ms - sum(per.values())
        row["stages_ms"] = {k: per[k] for k in STAGE_ORDER if k in per}
        row["stages_total_ms"] = total_ms
    return row


class PolicyCall:
    """``call(i)`` -> detections of image i, run under a :class:`deep6dpose.threads.ThreadPolicy` (``apply``:
    entered here; False: the callee, a Predictor with a ``thread_policy``, applies it itself); ``threads_used``
    gets the intra-op thread count of every call."""

    def __init__(self, run: Callable[[int], int], policy: Any | None, apply: bool = True) -> None:
        self.run, self.policy, self.apply = run, policy, apply
        self.threads_used: list[int] = []

    def __call__(self, i: int) -> int:
        import torch

        if self.policy is not None and self.apply:
            with self.policy.call():
                n = self.run(i)
        else:
            n = self.run(i)
        pol = self.policy
        self.threads_used.append(pol.last_threads if pol is not None and pol.policy != "off"
                                 else torch.get_num_threads())
        return n


def count_threads(used: list[int]) -> dict[str, int]:
    """Thread count -> calls (JSON keys are strings)."""
    return {str(k): v for k, v in sorted(Counter(used).items())}


def predictor_call(predictor: Any, rgbs: list[np.ndarray], Ks: list[np.ndarray], thr: float | None,
                   policy: Any | None = None) -> PolicyCall:
    def call(i: int) -> int:
        return len(predictor(rgbs[i], K=Ks[i], score_threshold=thr))

    own = getattr(predictor, "thread_policy", None)  # a Predictor that applies the policy itself: not twice
    return PolicyCall(call, own, apply=False) if own is not None else PolicyCall(call, policy)


def stock_call(model: Any, rgbs: list[np.ndarray], device: str, policy: Any | None = None) -> PolicyCall:
    import torch

    def call(i: int) -> int:
        x = torch.from_numpy(rgbs[i]).permute(2, 0, 1).float().div_(255.0).to(device)
        with torch.inference_mode():
            out = model([x])[0]
        return int(out["scores"].numel())

    return PolicyCall(call, policy)


def profile_table(call: Callable[[int], int], n_inputs: int, iterations: int, path: str, row_limit: int = 30) -> list[dict]:
    """torch.profiler over ``iterations`` calls: write the operator table to ``path``; return the top operators."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.cuda.is_available() else [])
    with profile(activities=acts, record_shapes=False) as prof:
        for i in range(iterations):
            call(i % n_inputs)
    ka = prof.key_averages()
    table = ka.table(sort_by="self_cpu_time_total", row_limit=row_limit)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    common.atomic_write_text(path, table + "\n")
    top = sorted(ka, key=lambda e: e.self_cpu_time_total, reverse=True)[:15]
    return [{"op": e.key, "self_cpu_ms_per_image": e.self_cpu_time_total / 1e3 / iterations, "calls": e.count} for e in top]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--images", default=None, help="BOP dataset root of the test images (default: "
                   "$DEEP6DPOSE_BENCH_DATA, else assets/samples)")
    p.add_argument("--split", default=None, help="split folder of --images (default: the only one)")
    p.add_argument("--num-images", type=int, default=10, help="distinct images, cycled (default 10)")
    p.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"), help="image size (default 480 640)")
    p.add_argument("--threads", type=int, default=None,
                   help="maximum torch threads of the thread policy (default: the usable cores; with --busy, also "
                        "the thread count of the old policy, default torch's)")
    p.add_argument("--thread-policy", choices=["adaptive", "fixed", "off"], default=None,
                   help="deep6dpose.threads policy (default: the library's, adaptive; off: torch's own count)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or auto (default cpu)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--iterations", type=int, default=20, help="timed calls per fast-preset row (default 20)")
    p.add_argument("--slow-iterations", type=int, default=8, help="timed calls for the paper and stock rows (default 8)")
    p.add_argument("--breakdown-iterations", type=int, default=None,
                   help="calls of the stage pass (default: iterations, at most 10; at most 3 for the slow rows)")
    p.add_argument("--presets", nargs="*", default=["fast", "paper"],
                   help="presets measured with random weights; PRESET+FIELD=JSON+... measures a variant "
                        "(e.g. fast+fpn_channels=64)")
    p.add_argument("--num-classes", type=int, default=8, help="object classes of the random-weight networks (default 8)")
    p.add_argument("--random-score-threshold", type=float, default=None,
                   help="score threshold of the random-weight rows (default: each preset's; 0 gives the worst case, "
                        "box_detections_per_img detections)")
    p.add_argument("--checkpoint", action="append", default=[],
                   help="a trained fast checkpoint to measure too (repeatable: each gets its rows, in this order; "
                        "--busy measures the first)")
    p.add_argument("--score-threshold", type=float, default=None, help="threshold of the checkpoint row (default: its own)")
    p.add_argument("--compare-unoptimized", action="store_true",
                   help="also time the checkpoint with Predictor(optimize=False), the network as trained")
    p.add_argument("--reference-size", type=int, nargs=2, default=(800, 1333), metavar=("MIN", "MAX"),
                   help="the reference's resize (torchvision's defaults 800 1333; change only for smoke runs)")
    p.add_argument("--test-proposals", type=int, nargs="*", default=[], metavar="N",
                   help="also time the checkpoint with rpn_post_nms_top_n_test = N (a test-time setting)")
    p.add_argument("--variant", action="append", default=[], metavar="KEY=JSON[,KEY=JSON]",
                   help="also time the checkpoint with these test-time config fields (those of deep6dpose-evaluate's "
                        "--set, e.g. max_size=480); repeatable, one row each")
    p.add_argument("--no-reference", action="store_true", help="skip torchvision's maskrcnn_resnet50_fpn")
    p.add_argument("--profile-out", default=None, help="write a torch.profiler operator table of the checkpoint row "
                   "(else the first row) to this file")
    g = p.add_argument_group("busy machine (--busy N)")
    g.add_argument("--busy", type=int, default=0, metavar="N",
                   help="time quiet and beside N busy-loop processes, per thread policy (see the module docstring)")
    g.add_argument("--policies", nargs="+", default=["old", "new"], metavar="SPEC",
                   help="old, new, or either +VAR=VALUE+... (environment of that policy's process; default: old new)")
    g.add_argument("--rounds", type=int, default=1, help="alternate the policies this many times, pooling the calls")
    g.add_argument("--busy-settle", type=float, default=1.0, help="seconds between starting the loops and timing")
    g.add_argument("--busy-seconds", type=float, default=900.0,
                   help="each loop ends by itself after this long (it is killed when its phase ends anyway)")
    g.add_argument("--worker", choices=["old", "new"], default=None, help=argparse.SUPPRESS)
    g.add_argument("--worker-out", default=None, help=argparse.SUPPRESS)
    p.add_argument("--out-json", default="out/bench_inference.json")
    p.add_argument("--out-md", default="out/bench_inference.md")
    return p


def apply_thread_flags(max_threads: int | None, policy: str | None) -> Any:
    """Configure :mod:`deep6dpose.threads` from the flags, which win over the ``DEEP6DPOSE_*`` variables here."""
    from deep6dpose import threads

    env = dict(os.environ)
    if policy:
        env.pop(threads.ENV_POLICY, None)
    if max_threads:
        env.pop(threads.ENV_THREADS, None)
    if (env.get(threads.ENV_POLICY, "").strip().lower() or policy) == "off" and max_threads:
        import torch

        torch.set_num_threads(max_threads)
    return threads.configure_threads(max_threads, policy, environ=env)


def bench_images(a: argparse.Namespace) -> tuple[list[np.ndarray], list[np.ndarray], str]:
    size = (a.size[0], a.size[1])
    try:
        return common.load_images(a.images, a.num_images, size, a.split)
    except FileNotFoundError:
        if a.images:
            raise
        rgbs, Ks = common.random_texture_images(a.num_images, size)
        return rgbs, Ks, f"random texture ({size[1]}x{size[0]}): no test set found"


# ----------------------------------------------------------------------------------------------- --busy N
# variables that decide how threads run: a policy's process starts without them, then gets its spec's
THREAD_ENV = ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")


def parse_policy(spec: str) -> tuple[str, dict[str, str]]:
    """``"new+DEEP6DPOSE_OMP_WAIT_POLICY=default"`` -> ``("new", {"DEEP6DPOSE_OMP_WAIT_POLICY": "default"})``."""
    base, *sets = spec.split("+")
    if base not in ("old", "new"):
        raise SystemExit(f"--policies {spec}: starts with old or new, got {base!r}")
    env = {}
    for kv in sets:
        key, eq, val = kv.partition("=")
        if not key or not eq:
            raise SystemExit(f"--policies {spec}: {kv!r} is not VAR=VALUE")
        env[key] = val
    return base, env


def policy_env(base: str, extra: dict[str, str]) -> dict[str, str]:
    """The environment of a policy's process: this one's without the thread variables, then ``extra``."""
    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENV and not k.startswith("DEEP6DPOSE_")}
    if base == "old":
        env["DEEP6DPOSE_THREAD_POLICY"] = "off"  # importing deep6dpose leaves OMP_WAIT_POLICY unset
    env.update(extra)
    env["PYTHONPATH"] = os.pathsep.join([str(common.ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


def _timed_phase(call: PolicyCall, n_inputs: int, iterations: int, start: int, policy: Any) -> dict[str, Any]:
    ts, busy = [], []
    k0 = len(call.threads_used)
    for k in range(iterations):
        t = time.perf_counter()
        call((start + k) % n_inputs)
        ts.append(time.perf_counter() - t)
        busy.append(getattr(policy, "last_busy_cores", None))
    return {**common.summarize(ts), "all_ms": [1e3 * t for t in ts], "threads": call.threads_used[k0:],
            "busy_cores_estimate": busy, "loadavg_after": list(os.getloadavg())}


def busy_worker(a: argparse.Namespace) -> int:
    """One policy's process: warm up, time ``--iterations`` calls alone, then beside ``--busy`` loops."""
    import torch

    from deep6dpose import threads

    if a.worker == "old":
        if a.threads:
            torch.set_num_threads(a.threads)
        policy = threads.configure_threads(policy="off")
    else:
        policy = threads.configure_threads(a.threads)
    device = "cuda" if a.device == "auto" and torch.cuda.is_available() else ("cpu" if a.device == "auto" else a.device)
    rgbs, Ks, source = bench_images(a)
    if a.checkpoint:
        from deep6dpose.inference.predictor import Predictor

        pr = Predictor.from_checkpoint(a.checkpoint[0], device=device)
        name, thr = f"{pr.config.name}, trained ({Path(a.checkpoint[0]).name})", a.score_threshold
    else:
        preset = a.presets[0] if a.presets else "fast"
        pr = random_predictor(preset, a.num_classes, device)
        name, thr = f"{preset}, random weights", a.random_score_threshold
    call = predictor_call(pr, rgbs, Ks, thr, policy)
    n = len(rgbs)
    for i in range(a.warmup):
        call(i % n)
    cond = common.conditions()
    quiet = _timed_phase(call, n, a.iterations, a.warmup, policy)
    with common.busy_processes(a.busy, a.busy_seconds) as procs:
        time.sleep(a.busy_settle)
        running = [p.poll() is None for p in procs]
        busy = _timed_phase(call, n, a.iterations, a.warmup + a.iterations, policy)
        pids = [p.pid for p in procs]
    busy.update(loops=a.busy, loop_pids=pids, loops_running_when_timed=running,
                loop_returncodes=[p.returncode for p in procs])
    rec = {"policy": a.worker, "model": name, "images": source, "conditions": cond,
           "thread_policy": policy.as_dict(), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
           "env": {k: os.environ[k] for k in sorted(os.environ) if k in THREAD_ENV or k.startswith("DEEP6DPOSE_")},
           "quiet": quiet, "busy": busy}
    Path(a.worker_out).parent.mkdir(parents=True, exist_ok=True)
    common.atomic_write_text(a.worker_out, json.dumps(rec, indent=2, default=float) + "\n")
    return 0


def _alive_loops(pids: list[int]) -> list[int]:
    """Those of ``pids`` that are still busy-loop processes (a reused pid is not one)."""
    alive = []
    for pid in pids:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if common.BUSY_MARKER.encode() in cmd:
            alive.append(pid)
    return alive


def _threads_cell(used: list[int]) -> str:
    c = Counter(used)
    return str(next(iter(c))) if len(c) == 1 else ", ".join(f"{k} ({v})" for k, v in sorted(c.items()))


def busy_main(a: argparse.Namespace, argv: list[str]) -> int:
    """Run every policy of ``--policies`` in its own process, ``--rounds`` times alternating; pool and report."""
    if a.busy < 1 or a.rounds < 1 or a.iterations < 1:
        raise SystemExit("--busy, --rounds and --iterations must be >= 1")
    specs = [(spec, *parse_policy(spec)) for spec in a.policies]
    load_before = list(os.getloadavg())
    runs: dict[str, list[dict[str, Any]]] = {spec: [] for spec, _, _ in specs}
    with tempfile.TemporaryDirectory(prefix="bench_busy_") as tmp:
        for r in range(a.rounds):
            for k, (spec, base, extra) in enumerate(specs):
                out = Path(tmp) / f"round{r}_policy{k}.json"
                cmd = [sys.executable, str(Path(__file__).resolve()), *argv, "--worker", base, "--worker-out", str(out)]
                proc = subprocess.run(cmd, env=policy_env(base, extra), cwd=common.ROOT, capture_output=True,
                                      text=True, check=False)
                if proc.returncode != 0:
                    raise SystemExit(f"policy {spec}, round {r + 1}: its process failed (exit {proc.returncode}):\n"
                                     f"{proc.stderr[-4000:]}")
                runs[spec].append(json.loads(out.read_text()))
    all_pids = [pid for rs in runs.values() for w in rs for pid in w["busy"]["loop_pids"]]
    rows = []
    for spec, base, extra in specs:
        ws = runs[spec]
        row: dict[str, Any] = {"policy": spec, "base": base, "env": ws[0]["env"], "model": ws[0]["model"],
                               "thread_policy": ws[0]["thread_policy"], "omp_wait_policy": ws[0]["omp_wait_policy"]}
        for phase in ("quiet", "busy"):
            ms = [t for w in ws for t in w[phase]["all_ms"]]
            used = [t for w in ws for t in w[phase]["threads"]]
            row[phase] = {**common.summarize([t / 1e3 for t in ms]), "threads_per_call": count_threads(used),
                          "round_medians_ms": [w[phase]["median_ms"] for w in ws]}
            row[phase]["threads_cell"] = _threads_cell(used)
        row["busy_over_quiet"] = row["busy"]["median_ms"] / row["quiet"]["median_ms"]
        rows.append(row)
    c = runs[specs[0][0]][0]["conditions"]
    load_after = list(os.getloadavg())
    rec = {"command": common.command_line(), "busy_loops": a.busy, "rounds": a.rounds, "iterations": a.iterations,
           "warmup": a.warmup, "image_size": f"{a.size[1]}x{a.size[0]}", "images": runs[specs[0][0]][0]["images"],
           "conditions": {k: c[k] for k in ("cpu_model", "cpus", "cpus_usable", "torch", "torchvision", "python",
                                             "cuda", "time_utc")},
           "loadavg_before": load_before, "loadavg_after": load_after, "rows": rows, "runs": runs,
           "busy_pids_alive_after": _alive_loops(all_pids)}
    gpu = f", GPU {c['cuda']}" if c.get("cuda") else ", no GPU"
    md = [f"Latency per image of `{rows[0]['model']}`, {a.size[1]}x{a.size[0]}, alone (quiet) and beside {a.busy} "
          f"busy loop{'s' if a.busy > 1 else ''} (plain Python, one core each); {a.iterations} calls per phase x "
          f"{a.rounds} round{'s' if a.rounds > 1 else ''} per policy, each policy in its own process, after "
          f"{a.warmup} warm-up calls; images {rec['images']}; {c['cpu_model']}, {c['cpus_usable']} usable cores, "
          f"torch {c['torch']}{gpu}; load average {load_before[0]:.2f} before, {load_after[0]:.2f} after.", "",
          "| policy | OMP_WAIT_POLICY | threads quiet | threads busy | quiet median ms | quiet p90 ms "
          "| busy median ms | busy p90 ms | busy / quiet |",
          "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        q, b = r["quiet"], r["busy"]
        md.append(f"| {r['policy']} | {r['omp_wait_policy'] or 'unset'} | {q['threads_cell']} | {b['threads_cell']} | "
                  f"{q['median_ms']:.0f} | {q['p90_ms']:.0f} | {b['median_ms']:.0f} | {b['p90_ms']:.0f} | "
                  f"{r['busy_over_quiet']:.2f}x |")
    md += ["", "Threads: the intra-op thread count per call (calls in parentheses when it changed). `old`: torch's "
           "count, OpenMP's default wait policy; `new`: deep6dpose.threads' default policy."]
    common.write_outputs(rec, md, a.out_json, a.out_md)
    if rec["busy_pids_alive_after"]:
        print(f"warning: busy loops still running: {rec['busy_pids_alive_after']}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if a.worker:
        return busy_worker(a)
    if a.busy:
        return busy_main(a, list(sys.argv[1:] if argv is None else argv))
    import torch

    policy = apply_thread_flags(a.threads, a.thread_policy)
    device = "cuda" if a.device == "auto" and torch.cuda.is_available() else ("cpu" if a.device == "auto" else a.device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else None
    size = (a.size[0], a.size[1])
    rgbs, Ks, source = bench_images(a)
    cond = common.conditions()
    bd = a.breakdown_iterations if a.breakdown_iterations is not None else min(a.iterations, 10)
    n = len(rgbs)

    rows: list[dict[str, Any]] = []
    calls: dict[str, Callable[[int], int]] = {}
    if a.checkpoint:
        from deep6dpose.inference.predictor import Predictor

        variants: list[tuple[bool, dict[str, Any]]] = [(True, {})] + ([(False, {})] if a.compare_unoptimized else [])
        variants += [(True, {"rpn_post_nms_top_n_test": int(k)}) for k in a.test_proposals]
        variants += [(True, variant_overrides(v)) for v in a.variant]
        for ckpt, (optimize, overrides) in [(c, v) for c in a.checkpoint for v in variants]:
            # test-time-only settings (e.g. the RoIs the box head sees, the network's input size); they can change
            # the outputs, so their accuracy is measured by deep6dpose-evaluate --set, not here
            pr = Predictor.from_checkpoint(ckpt, device=device, optimize=optimize,
                                           config_overrides=overrides or None)
            name = (f"fast, trained ({Path(ckpt).name})" if pr.config.name == "fast"
                    else f"{pr.config.name}, trained")
            if pr.config.quantization != "none":
                name += f", {pr.config.quantization} backbone ({type(pr.model.backbone).__name__})"
            if not optimize:
                name += ", optimize=False"
            name += "".join(f", {k}={json.dumps(v)}" for k, v in overrides.items())
            call = predictor_call(pr, rgbs, Ks, a.score_threshold, policy)
            if optimize:
                calls[name] = call
            row = measure(name, call, pr.model, pr, n, a.warmup, a.iterations, bd, sync)
            row.update(kind="deep6dpose", preset=pr.config.name, weights="trained", optimize=optimize,
                       rpn_post_nms_top_n_test=pr.model.rpn._post_nms_top_n["testing"], overrides=overrides,
                       checkpoint=Path(ckpt).name, quantization=pr.config.quantization,
                       score_threshold=pr.score_threshold if a.score_threshold is None else a.score_threshold)
            rows.append(row)
            del pr, call
    for preset in a.presets:
        pr = random_predictor(preset, a.num_classes, device)
        name = f"{preset}, random weights"
        thr = a.random_score_threshold
        calls[name] = predictor_call(pr, rgbs, Ks, thr, policy)
        fast = parse_variant(preset)[0] == "fast"
        it = a.iterations if fast else a.slow_iterations
        row = measure(name, calls[name], pr.model, pr, n, a.warmup if fast else min(a.warmup, 2), it,
                      min(bd, it) if fast else min(bd, it, 3), sync)
        row.update(kind="deep6dpose", preset=preset, weights="random", score_threshold=thr if thr is not None else pr.score_threshold)
        rows.append(row)
        if not a.profile_out or rows[0]["name"] != name:
            calls.pop(name)
        del pr
    ref = None
    if not a.no_reference:
        m = stock_maskrcnn(device, *a.reference_size)
        name = "torchvision maskrcnn_resnet50_fpn (stock defaults)"
        if tuple(a.reference_size) != (800, 1333):
            name = f"torchvision maskrcnn_resnet50_fpn (resize {a.reference_size[0]}/{a.reference_size[1]})"
        ref = measure(name, stock_call(m, rgbs, device, policy), m, None, n, min(a.warmup, 2), a.slow_iterations,
                      min(bd, a.slow_iterations, 3), sync)
        ref.update(kind="reference", preset="maskrcnn_resnet50_fpn", weights="random", score_threshold=0.05,
                   note=f"resizes to min_size {a.reference_size[0]} / max_size {a.reference_size[1]} internally; 91 classes")
        del m
        for r in rows:
            r["speedup_vs_stock"] = ref["median_ms"] / r["median_ms"]
        rows.append(ref)

    profile = None
    if a.profile_out and calls:
        name = rows[0]["name"]
        profile = {"row": name, "file": a.profile_out,
                   "top_ops": profile_table(calls[name], n, max(5, min(a.iterations, 10)), a.profile_out)}

    rec = {"command": common.command_line(), "conditions": cond, "device": device, "images": source,
           "image_size": f"{size[1]}x{size[0]}", "warmup": a.warmup, "rows": rows, "profile": profile}
    md = [f"Inference latency per image, {size[1]}x{size[0]}, device `{device}`, {n} distinct images from {source}; "
          f"{common.conditions_line(cond)}", "",
          "| model | median ms | p90 ms | fps | detections / image | speed-up vs stock |", "|---|---|---|---|---|---|"]
    for r in rows:
        sp = f"{r['speedup_vs_stock']:.1f}x" if "speedup_vs_stock" in r else ("1.0x" if r is ref else "n/a")
        md.append(f"| {r['name']} | {r['median_ms']:.0f} | {r['p90_ms']:.0f} | {r['fps']:.1f} | "
                  f"{r['detections_per_image']:.1f} | {sp} |")
    varied = [r for r in rows if len(r.get("threads_per_call", {})) > 1]
    if varied:
        per = [f"{r['name']}: " + ", ".join(f"{k} threads x{v}" for k, v in r["threads_per_call"].items())
               for r in varied]
        md += ["", "Threads per timed call (the thread policy adapted to the load): " + "; ".join(per)]
    if any("stages_ms" in r for r in rows):
        names = [k for k in STAGE_ORDER if any(k in r.get("stages_ms", {}) for r in rows)]
        md += ["", "Stage breakdown (ms per image, mean of the stage pass; `other` = total minus the stages):", "",
               "| model | " + " | ".join(names) + " | total |", "|---|" + "---|" * (len(names) + 1)]
        for r in rows:
            s = r.get("stages_ms", {})
            md.append(f"| {r['name']} | " + " | ".join(f"{s[k]:.1f}" if k in s else "-" for k in names)
                      + f" | {r.get('stages_total_ms', float('nan')):.0f} |")
    if profile:
        md += ["", f"Top operators of `{profile['row']}` (torch.profiler, self CPU ms per image; table in "
               f"`{profile['file']}`):", "", "| operator | ms / image | calls |", "|---|---|---|"]
        md += [f"| `{o['op']}` | {o['self_cpu_ms_per_image']:.1f} | {o['calls']} |" for o in profile["top_ops"][:10]]
    common.write_outputs(rec, md, a.out_json, a.out_md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
