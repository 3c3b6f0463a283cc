"""Try region-refiner settings on the same detections: one network pass per image, then each setting's
``refine=True`` (or the refiner alone, ``--refiner-only``), scored as ``deep6dpose-evaluate`` scores.

Choose settings on validation renders only. Each ``--try`` is a label and ``NAME=JSON`` pairs of
:class:`deep6dpose.inference.verify.VerifyOptions` / :class:`~deep6dpose.inference.region.RegionOptions` fields
(as ``--region-option``), separated by spaces; the defaults are always tried first:

    .venv/bin/python scripts/tune_region.py --checkpoint assets/checkpoints/objects.safetensors \\
        --data $DATA/objects_val --split val --max-images 50 --out $EVAL/tune \\
        --try "erode=0.05 hist_erode=0.05" --try "margin=0.06 hist_margin=0.06"

Writes ``<out>/tune.json`` and ``<out>/tune.md`` (one row per setting: ADD(-S), 5cm5deg, 2D-pose, median te / dz).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from compare_refinement import add_dataset_arguments  # noqa: E402

from deep6dpose.cli.evaluate import _region_option, region_options  # noqa: E402
from deep6dpose.data.bop import BOPDataset  # noqa: E402
from deep6dpose.evaluation.evaluate import dataset_model_points  # noqa: E402
from deep6dpose.fileio import atomic_write_text  # noqa: E402
from deep6dpose.inference.predictor import Predictor  # noqa: E402
from deep6dpose.metrics.matching import evaluate_image  # noqa: E402
from deep6dpose.metrics.report import DatasetReport  # noqa: E402

COLUMNS = ("det_f1_50", "pose2d", "cm5deg5", "add_s", "median_re_deg", "median_te_mm", "median_te_z_mm")


def parse_try(text: str) -> tuple[str, list[tuple[str, object]]]:
    """``"LABEL NAME=JSON ..."`` -> (label, pairs)."""
    label, *pairs = text.split()
    return label, [_region_option(p) for p in pairs]


def main(argv: list[str] | None = None) -> int:
    ap = add_dataset_arguments(argparse.ArgumentParser(description=__doc__.split("\n\n")[0]))
    ap.add_argument("--try", dest="tries", action="append", default=[], metavar="'LABEL NAME=JSON ...'")
    ap.add_argument("--refiner-only", action="store_true", help="class_score=0, keep_unrefined=False (the refiner "
                    "from the network's pose alone)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    tries = [("default", [])] + [parse_try(t) for t in a.tries]
    options = {}
    for label, pairs in tries:
        o = region_options(pairs)
        options[label] = dataclasses.replace(o, class_score=0.0, keep_unrefined=False) if a.refiner_only else o
    ds = BOPDataset(a.data, split=a.split, models=a.models)
    p = Predictor.from_checkpoint(a.checkpoint, device="cpu", models=a.models or ds.models_dir)
    points = dataset_model_points(ds, [o for o, _ in p.classes])
    thr = p.score_threshold
    p.verify_options = region_options([])
    net_thr = min(p.network_threshold(thr, "region"), *(
        thr if o.class_score <= 0 else min(thr, o.class_score) for o in options.values()))
    reports = {k: DatasetReport(names=dict(p.classes)) for k in options}
    secs = {k: 0.0 for k in options}
    n = len(ds.images) if a.max_images is None else min(a.max_images, len(ds.images))
    for i in range(n):
        scene_id, im_id = ds.images[i]
        rgb, K, gts = ds.rgb(i), np.asarray(ds.K(i), np.float64), list(ds.gt(i))
        rgbs, K_in, converted, _ = p.detect([rgb], [K], net_thr)
        for k, o in options.items():
            p.verify_options = o
            t0 = time.perf_counter()
            dets = p.finish("region", rgbs, K_in, converted, thr)[0]
            secs[k] += time.perf_counter() - t0
            reports[k].add_image(evaluate_image(dets, gts, K, ds.models_info, points,
                                                min_visib_fract=a.min_visib_fract, scene_id=int(scene_id),
                                                im_id=int(im_id)))
        print(f"{i + 1}/{n}", file=sys.stderr, flush=True)
    rows = []
    for label, pairs in tries:
        avg = reports[label].average_row()
        rows.append({"setting": label, "options": {k: v for k, v in pairs}, **{c: avg.get(c) for c in COLUMNS},
                     "refine_s_per_image": secs[label] / max(n, 1)})
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "tune.json", json.dumps({"command": " ".join(sys.argv), "images": n, "rows": rows},
                                                    indent=1, default=str))

    def f(x: float | None, scale: float = 1.0) -> str:
        return "" if x is None else f"{x * scale:.1f}"

    md = ["| setting | options | det F1@0.5 | 2D-pose | 5cm5deg | ADD(-S) | med re (deg) | med te (mm) | med dz (mm) "
          "| refine s / image |", "|---|---|" + "---:|" * 8]
    for r in rows:
        opts = " ".join(f"{k}={json.dumps(v)}" for k, v in r["options"].items())
        md.append(f"| {r['setting']} | {opts} | {f(r['det_f1_50'], 100)} | {f(r['pose2d'])} | {f(r['cm5deg5'])} | "
                  f"{f(r['add_s'])} | {f(r['median_re_deg'])} | {f(r['median_te_mm'])} | "
                  f"{f(r['median_te_z_mm'])} | {r['refine_s_per_image']:.2f} |")
    md.append(f"\n{n} images.")
    atomic_write_text(out / "tune.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
