"""Throughput of the synthetic data generator (``python -m deep6dpose.synth.generator``) and of the renderer alone.

Plain script, not a test: writes a JSON record and a Markdown table. The machine is shared, so the record holds
the conditions (CPU count, load average before and after, renderer string) next to the numbers.

    .venv/bin/python benchmarks/bench_synth.py --models assets/objects --num-images 300 --workers 2 \
        --out-json out/bench_synth.json --out-md out/bench_synth.md

``--ratio-only N`` measures just the in-process generator with the default options against the options of
before the silhouette-bounded decimation (``max_faces=4000, decimation_iou=0``), the two generators taking
turns image by image so that both see the same machine load, and prints the ratio of their medians::

    OMP_NUM_THREADS=1 nice -n 15 .venv/bin/python benchmarks/bench_synth.py --models assets/objects --ratio-only 40

``--against JSON`` replaces the second generator's options (``SynthOptions`` fields), e.g. the cost of the key
light's shadows and fill lights: ``--against '{"lights": 3, "shadows": 1.0}'``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def bench_generator(models: str, n: int) -> dict:
    """In-process ``SceneGenerator.generate`` (render + masks + post-processing, no file writing)."""
    import numpy as np

    from deep6dpose.synth.generator import SceneGenerator, SynthOptions

    gen = SceneGenerator(models, SynthOptions(), seed=0)
    gen.generate(0)  # context creation, model upload, JIT of the shaders
    ts = []
    for i in range(1, n + 1):
        t = time.perf_counter()
        gen.generate(i)
        ts.append(time.perf_counter() - t)
    renderer = gen._renderer.ctx.info["GL_RENDERER"]
    gen.close()
    return {"images": n, "median_ms": 1e3 * float(np.median(ts)), "min_ms": 1e3 * float(np.min(ts)),
            "renderer": renderer}


def bench_ratio(models: str, n: int, against: dict | None = None) -> dict:
    """Median ``generate()`` time of the default options against other options, interleaved image by image.

    Args:
        against: ``SynthOptions`` fields of the second generator; None: the fixed 4000-triangle decimation.
    Setup (context, model upload, decimation) is timed apart: it happens once per process.
    """
    import numpy as np

    from deep6dpose.synth.generator import SceneGenerator, SynthOptions

    against = {"max_faces": 4000, "decimation_iou": 0.0} if against is None else against
    variants = {"default": SynthOptions(), ", ".join(f"{k}={v}" for k, v in against.items()): SynthOptions(**against)}
    gens, setup_s = {}, {}
    for name, opts in variants.items():
        gens[name] = SceneGenerator(models, opts, seed=0)
        t = time.perf_counter()
        gens[name].generate(0)
        setup_s[name] = time.perf_counter() - t
    ts: dict[str, list[float]] = {name: [] for name in gens}
    for i in range(1, n + 1):
        for name, g in gens.items():
            t = time.perf_counter()
            g.generate(i)
            ts[name].append(time.perf_counter() - t)
    out = {name: {"median_ms": 1e3 * float(np.median(v)), "setup_s": setup_s[name],
                  "triangles": sum(gens[name].render_faces.values())} for name, v in ts.items()}
    for g in gens.values():
        g.close()
    names = list(variants)
    out["speed_ratio_default_vs_other"] = out[names[1]]["median_ms"] / out[names[0]]["median_ms"]
    out["images"] = n
    return out


def bench_cli(models: str, n: int, workers: int) -> dict:
    """The CLI end to end (spawned workers, JPEG + PNG masks + JSON); rate measured after the first 10% images."""
    from deep6dpose.synth.generator import generate_dataset

    out = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        warm = max(workers * 4, n // 10)
        t0 = time.perf_counter()
        generate_dataset(models, out, warm, seed=0, workers=workers, progress=False)
        t1 = time.perf_counter()
        generate_dataset(models, out, n, seed=0, workers=workers, progress=False)  # resumes after the warm-up
        t2 = time.perf_counter()
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    finally:
        shutil.rmtree(out, ignore_errors=True)
    # The second call pays a pool start-up again; report both the steady rate and the whole-run rate.
    return {"images": n, "workers": workers, "startup_and_first_s": t1 - t0, "rest_s": t2 - t1,
            "images_per_s_rest": (n - warm) / (t2 - t1), "images_per_s_total": n / (t2 - t0),
            "bytes_per_image": size / n}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", required=True, help="BOP models folder")
    p.add_argument("--num-images", type=int, default=300)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--generator-images", type=int, default=30, help="images for the in-process measurement")
    p.add_argument("--out-json", default="out/bench_synth.json")
    p.add_argument("--out-md", default="out/bench_synth.md")
    p.add_argument("--ratio-only", type=int, default=0, metavar="N",
                   help="only the interleaved default-vs-old-decimation generator ratio over N images")
    p.add_argument("--against", type=json.loads, default=None, metavar="JSON",
                   help="with --ratio-only: the other generator's SynthOptions fields (default: the old decimation)")
    a = p.parse_args()
    if a.ratio_only:
        load_before = os.getloadavg()
        rec = bench_ratio(a.models, a.ratio_only, a.against)
        rec["conditions"] = {"cpus": os.cpu_count(), "loadavg_before": load_before, "loadavg_after": os.getloadavg()}
        print(json.dumps(rec, indent=2))
        return 0

    load_before = os.getloadavg()
    gen = bench_generator(a.models, a.generator_images)
    cli = bench_cli(a.models, a.num_images, a.workers)
    rec = {"conditions": {"cpus": os.cpu_count(), "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
                          "python": platform.python_version(), "renderer": gen.pop("renderer"),
                          "models": a.models, "image_size": "640x480"},
           "generator_in_process": gen, "cli": cli}
    Path(a.out_json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out_json).write_text(json.dumps(rec, indent=2) + "\n")
    c = rec["conditions"]
    md = [
        f"Synthetic generator, 640x480, models `{a.models}`, {c['cpus']} CPUs, renderer {c['renderer']}, "
        f"load average {c['loadavg_before'][0]:.2f} before / {c['loadavg_after'][0]:.2f} after (shared machine).",
        "",
        "| measurement | value |",
        "|---|---|",
        f"| generate() in process, median / min | {gen['median_ms']:.1f} / {gen['min_ms']:.1f} ms per image |",
        f"| CLI, {cli['workers']} workers, steady rate | {cli['images_per_s_rest']:.1f} images/s |",
        f"| CLI, {cli['workers']} workers, whole run incl. start-up ({cli['images']} images) | "
        f"{cli['images_per_s_total']:.1f} images/s |",
        f"| disk per image (JPEG + masks + JSON) | {cli['bytes_per_image'] / 1e3:.0f} kB |",
    ]
    Path(a.out_md).write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
