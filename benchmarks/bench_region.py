"""What the region refiner with hypotheses and verification (``refine=True``) costs per detection, beside the network.

Plain script, not a test: writes a JSON record and a Markdown table. On the same images it times the Predictor
with ``refine=False``, ``refine="mask"`` (the silhouette fit) and ``refine=True`` (region refinement and
verification, :mod:`deep6dpose.inference.verify`), and reports per image the median total time, the network's
own time (``last_timing["network"]``) and the refinement's (``last_timing["refine"]``), and per detection the
median refinement time and its ratio to the network's time per image in the same run. The viewpoint models are
built (or read from the cache) before the timed calls.

    .venv/bin/python benchmarks/bench_region.py --checkpoint assets/checkpoints/objects.safetensors \
        --models assets/objects --images $DATA/objects_test --num-images 20 \
        --out-json out/bench_region.json --out-md out/bench_region.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common


def build_parser() -> argparse.ArgumentParser:
    p = common.refinement_parser(__doc__.split("\n\n")[0], "bench_region")
    p.add_argument("--viewpoint-cache", default=None, help="viewpoint model cache (default: the user cache)")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    from deep6dpose.inference.predictor import Predictor

    rgbs, Ks, source = common.load_images(a.images, a.num_images, tuple(a.size), a.split)
    p = Predictor.from_checkpoint(a.checkpoint, device="cpu", models=a.models, viewpoint_cache=a.viewpoint_cache)
    rows = []
    with common.threads(a.threads):
        for refine in (False, "mask", True):
            net, ref, dets = [], [], []

            def call(i: int) -> None:
                out = p(rgbs[i], K=Ks[i], refine=refine)
                net.append(p.last_timing["network"])
                ref.append(p.last_timing.get("refine", 0.0))
                dets.append(len(out))

            ts = common.time_calls(call, list(range(len(rgbs))), a.warmup, a.iterations)
            n = a.iterations
            net_n, ref_n, det_n = np.array(net[-n:]), np.array(ref[-n:]), np.array(dets[-n:])
            per_det = ref_n[det_n > 0] / det_n[det_n > 0]
            row = {"refine": {False: "off", "mask": "mask", True: "region"}[refine], **common.summarize(ts),
                   "network_median_ms": float(np.median(net_n) * 1e3),
                   "refine_median_ms": float(np.median(ref_n) * 1e3),
                   "detections_per_image": float(det_n.mean()),
                   "refine_ms_per_detection_median": float(np.median(per_det) * 1e3) if len(per_det) else 0.0}
            row["per_detection_over_network"] = row["refine_ms_per_detection_median"] / row["network_median_ms"]
            rows.append(row)
        cond = common.conditions()
    record = {"command": common.command_line(), "conditions": cond, "images": source, "rows": rows}
    md = [f"Refinement cost per detection: {source}; checkpoint {Path(a.checkpoint).name}.", "",
          common.conditions_line(cond), "",
          "| refinement | median ms / image | p90 ms | network (median ms) | refinement (median ms / image) "
          "| detections / image | refinement, median ms / detection | per detection / network |",
          "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        md.append(f"| {r['refine']} | {r['median_ms']:.0f} | {r['p90_ms']:.0f} | {r['network_median_ms']:.0f} "
                  f"| {r['refine_median_ms']:.0f} | {r['detections_per_image']:.1f} "
                  f"| {r['refine_ms_per_detection_median']:.1f} | {r['per_detection_over_network']:.2f} |")
    common.write_outputs(record, md, a.out_json, a.out_md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
