"""Per-image inference latency of Deep-6DPose (``fast``, ``paper``) against torchvision's stock Mask R-CNN.

Plain script, not a test: writes a JSON record and a Markdown table. All models run in one process on the same
images (held-out synthetic test renders by default, resized to 640x480), one image per call, after a warm-up.
Deep-6DPose rows time :class:`deep6dpose.inference.Predictor` end to end (uint8 image in, ``Detection`` list
out); the reference row times ``torchvision.models.detection.maskrcnn_resnet50_fpn(weights=None,
weights_backbone=None)`` in eval mode with its default settings (it resizes 640x480 to 1066x800 itself) on the
same uint8 images converted to float. A second pass with wrappers around the submodules gives a stage
breakdown. Random weights detect little at the default thresholds, so the detection count of every row is
recorded: the RoI heads' cost grows with it.

    .venv/bin/python benchmarks/bench_inference.py --threads 2 --checkpoint /tmp/objects.safetensors \
        --out-json out/bench_inference.json --out-md out/bench_inference.md
"""

from __future__ import annotations

import argparse
import sys
import time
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

    from deep6dpose.config import ModelConfig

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


def random_predictor(preset: str, num_classes: int, device: str, seed: int = 0, optimize: bool = True):
    """A Predictor over a randomly initialised network of ``preset`` (no file, no download); ``preset`` may carry
    config changes (an architecture variant), see :func:`parse_variant`."""
    import torch

    from deep6dpose.checkpoint import Checkpoint
    from deep6dpose.config import get_config
    from deep6dpose.inference import Predictor
    from deep6dpose.model import build_model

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
    import deep6dpose.model as d6m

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
    ts = common.time_calls(lambda i: dets.append(call(i)), list(range(n_inputs)), warmup, iterations, sync)
    row: dict[str, Any] = {"name": name, **common.summarize(ts), "detections_per_image": float(np.mean(dets[warmup:]))}
    row["fps"] = 1e3 / row["median_ms"]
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


def predictor_call(predictor: Any, rgbs: list[np.ndarray], Ks: list[np.ndarray], thr: float | None) -> Callable[[int], int]:
    def call(i: int) -> int:
        return len(predictor(rgbs[i], K=Ks[i], score_threshold=thr))

    return call


def stock_call(model: Any, rgbs: list[np.ndarray], device: str) -> Callable[[int], int]:
    import torch

    def call(i: int) -> int:
        x = torch.from_numpy(rgbs[i]).permute(2, 0, 1).float().div_(255.0).to(device)
        with torch.inference_mode():
            out = model([x])[0]
        return int(out["scores"].numel())

    return call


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
                   "/work/runs/data/objects_test, else assets/samples)")
    p.add_argument("--split", default=None, help="split folder of --images (default: the only one)")
    p.add_argument("--num-images", type=int, default=10, help="distinct images, cycled (default 10)")
    p.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"), help="image size (default 480 640)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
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
    p.add_argument("--checkpoint", default=None, help="a trained fast checkpoint to measure too")
    p.add_argument("--score-threshold", type=float, default=None, help="threshold of the checkpoint row (default: its own)")
    p.add_argument("--compare-unoptimized", action="store_true",
                   help="also time the checkpoint with Predictor(optimize=False), the network as trained")
    p.add_argument("--reference-size", type=int, nargs=2, default=(800, 1333), metavar=("MIN", "MAX"),
                   help="the reference's resize (torchvision's defaults 800 1333; change only for smoke runs)")
    p.add_argument("--test-proposals", type=int, nargs="*", default=[], metavar="N",
                   help="also time the checkpoint with rpn_post_nms_top_n_test = N (a test-time setting)")
    p.add_argument("--no-reference", action="store_true", help="skip torchvision's maskrcnn_resnet50_fpn")
    p.add_argument("--profile-out", default=None, help="write a torch.profiler operator table of the checkpoint row "
                   "(else the first row) to this file")
    p.add_argument("--out-json", default="out/bench_inference.json")
    p.add_argument("--out-md", default="out/bench_inference.md")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    device = "cuda" if a.device == "auto" and torch.cuda.is_available() else ("cpu" if a.device == "auto" else a.device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else None
    size = (a.size[0], a.size[1])
    try:
        rgbs, Ks, source = common.load_images(a.images, a.num_images, size, a.split)
    except FileNotFoundError:
        if a.images:
            raise
        rgbs, Ks = common.random_texture_images(a.num_images, size)
        source = f"random texture ({size[1]}x{size[0]}): no test set found"
    cond = common.conditions()
    bd = a.breakdown_iterations if a.breakdown_iterations is not None else min(a.iterations, 10)
    n = len(rgbs)

    rows: list[dict[str, Any]] = []
    calls: dict[str, Callable[[int], int]] = {}
    if a.checkpoint:
        from deep6dpose.inference import Predictor

        variants = [(True, None)] + ([(False, None)] if a.compare_unoptimized else [])
        variants += [(True, int(k)) for k in a.test_proposals]
        for optimize, proposals in variants:
            pr = Predictor.from_checkpoint(a.checkpoint, device=device, optimize=optimize)
            name = (f"fast, trained ({Path(a.checkpoint).name})" if pr.config.name == "fast"
                    else f"{pr.config.name}, trained")
            if not optimize:
                name += ", optimize=False"
            if proposals is not None:
                # a test-time-only setting (the RoIs the box head sees); it can change the outputs
                pr.model.rpn._post_nms_top_n["testing"] = proposals
                name += f", rpn_post_nms_top_n_test={proposals}"
            call = predictor_call(pr, rgbs, Ks, a.score_threshold)
            if optimize:
                calls[name] = call
            row = measure(name, call, pr.model, pr, n, a.warmup, a.iterations, bd, sync)
            row.update(kind="deep6dpose", preset=pr.config.name, weights="trained", optimize=optimize,
                       rpn_post_nms_top_n_test=pr.model.rpn._post_nms_top_n["testing"],
                       score_threshold=pr.score_threshold if a.score_threshold is None else a.score_threshold)
            rows.append(row)
            del pr, call
    for preset in a.presets:
        pr = random_predictor(preset, a.num_classes, device)
        name = f"{preset}, random weights"
        thr = a.random_score_threshold
        calls[name] = predictor_call(pr, rgbs, Ks, thr)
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
        ref = measure(name, stock_call(m, rgbs, device), m, None, n, min(a.warmup, 2), a.slow_iterations,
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
