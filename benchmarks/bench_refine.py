"""What the silhouette refinement (``deep6dpose.inference.refine``) costs per image, beside the plain prediction.

Plain script, not a test: writes a JSON record and a Markdown table. For each pose source of the checkpoint
(``regress``, and ``pnp`` when it has a coordinate head) it times the Predictor on the same images with the
refinement off and on (the objects' models from ``--models``), and reports the median and p90 time per image,
the refinement's own share (``Predictor.last_timing["refine"]``), the detections per image and how many refined
poses were accepted.

    .venv/bin/python benchmarks/bench_refine.py --checkpoint assets/checkpoints/objects.safetensors \
        --models assets/objects --images $DATA/objects_test --num-images 20 \
        --out-json out/bench_refine.json --out-md out/bench_refine.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common


def build_parser() -> argparse.ArgumentParser:
    p = common.refinement_parser(__doc__.split("\n\n")[0], "bench_refine")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    from deep6dpose.app import evaluation
    from deep6dpose.model.checkpoint import load_checkpoint
    from deep6dpose.inference.predictor import Predictor

    rgbs, Ks, source = common.load_images(a.images, a.num_images, tuple(a.size), a.split)
    ckpt = load_checkpoint(a.checkpoint)  # read once; one Predictor per pose source is built from it
    vertices, missing = evaluation.evaluation_points(a.models, [o for o, _ in ckpt.classes])
    if missing:
        raise SystemExit(f"--models {a.models}: no model files for obj_ids {missing}")
    points = None
    sources = ["regress"] + (["pnp"] if ckpt.config.coords_head else [])
    rows = []
    with common.threads(a.threads):
        for src in sources:
            p = Predictor(ckpt, device="cpu", pose_source=src)
            # subsampled once, outside the timed calls (each call only checks and copies them)
            points = points or p.prepare_object_points(vertices)
            for refine in (False, True):
                refine_s, dets, accepted = [], [], []

                def call(i: int) -> None:
                    out = p(rgbs[i], K=Ks[i], refine="mask" if refine else False, object_points=points)
                    refine_s.append(p.last_timing.get("refine", 0.0))
                    dets.append(len(out))
                    accepted.append(sum(d.refined for d in out))

                ts = common.time_calls(call, list(range(len(rgbs))), a.warmup, a.iterations)
                n = a.iterations
                row = {"pose_source": src, "refine": refine, **common.summarize(ts),
                       "refine_median_ms": float(np.median(refine_s[-n:]) * 1e3) if refine else 0.0,
                       "detections_per_image": float(np.mean(dets[-n:])),
                       "refined_per_image": float(np.mean(accepted[-n:]))}
                rows.append(row)
        cond = common.conditions()  # inside the block: the thread count the rows ran with
    record = {"command": common.command_line(), "conditions": cond, "images": source, "rows": rows}
    md = [f"Silhouette refinement cost: {source}; checkpoint {Path(a.checkpoint).name}.", "",
          common.conditions_line(cond), "",
          "| pose from | refinement | median ms / image | p90 ms | of which refinement (median ms) | detections / image "
          "| refined poses accepted / image |",
          "|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        md.append(f"| {r['pose_source']} | {'on' if r['refine'] else 'off'} | {r['median_ms']:.0f} | {r['p90_ms']:.0f} "
                  f"| {r['refine_median_ms']:.0f} | {r['detections_per_image']:.1f} | {r['refined_per_image']:.1f} |")
    common.write_outputs(record, md, a.out_json, a.out_md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
