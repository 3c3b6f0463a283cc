"""The refinements side by side on one network pass: the same detectors, the same images, only the poses change.

For every image of a BOP split the network runs once (down to the region refiner's class-hypothesis score), and
its detections are finished four ways (:meth:`deep6dpose.inference.predictor.Predictor.finish`):

- ``network``: the network's poses (``refine=False``);
- ``mask``: the silhouette fit to the predicted masks (``refine="mask"``);
- ``region``: the region refiner from the network's pose alone (no class hypotheses, the refined pose always kept);
- ``region+verify``: ``refine=True``: hypotheses (the network's poses, the box's other classes) refined and
  verified against the image.

Each variant's report is written as ``deep6dpose-evaluate`` writes it (``<out>/<variant>/report.md``, ``.json``,
``results.csv``) and ``<out>/summary.json`` / ``summary.md`` hold the main columns with the time per image and per
detection. The detections are the same for all four; the network's time per image is that of the pass each variant
needs: at the score threshold alone (timed in a second pass where the class hypotheses ask for a lower one), or
down to the class hypotheses' score for ``region+verify``. Run with ``OMP_NUM_THREADS=1 DEEP6DPOSE_THREADS=1``
for times comparable between runs.

    .venv/bin/python scripts/compare_refinement.py --checkpoint assets/checkpoints/objects.safetensors \
        --data $DATA/objects_test --split test --out $EVAL/objects_test_compare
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

from deep6dpose.data.bop import BOPDataset  # noqa: E402
from deep6dpose.cli.evaluate import region_options  # noqa: E402
from deep6dpose.evaluation.evaluate import dataset_model_points, write_report  # noqa: E402
from deep6dpose.fileio import atomic_write_text  # noqa: E402
from deep6dpose.inference.predictor import Predictor  # noqa: E402
from deep6dpose.metrics.matching import evaluate_image  # noqa: E402
from deep6dpose.metrics.report import DatasetReport  # noqa: E402

VARIANTS = ("network", "mask", "region", "region+verify")
COLUMNS = ("det_f1_50", "pose2d", "cm5deg5", "add_s", "median_re_deg", "median_te_mm", "median_te_z_mm")


def add_dataset_arguments(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The checkpoint, BOP split and models options shared with ``scripts/tune_region.py``; returns ``ap``."""
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default=None)
    ap.add_argument("--models", default=None, help="models folder (default: <data>/models)")
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--min-visib-fract", type=float, default=0.1)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = add_dataset_arguments(argparse.ArgumentParser(description=__doc__.split("\n\n")[0]))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--region-option", action="append", default=[], metavar="NAME=JSON",
                    help="a VerifyOptions / RegionOptions field for both region variants (as deep6dpose-evaluate)")
    ap.add_argument("--viewpoint-cache", default=None)
    ap.add_argument("--write-every", type=int, default=25, metavar="N",
                    help="rewrite the reports and the summary every N images, so a stopped run leaves its table so "
                         "far (0: only at the end)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    from deep6dpose.cli.evaluate import _region_option

    ds = BOPDataset(a.data, split=a.split, models=a.models)
    regions = any(v.startswith("region") for v in a.variants)  # the viewpoint models are built only for these
    p = Predictor.from_checkpoint(a.checkpoint, device="cpu", models=(a.models or ds.models_dir) if regions else None,
                                  viewpoint_cache=a.viewpoint_cache)
    if not regions and "mask" in a.variants:  # the mask fit needs the meshes' vertices only
        p.set_object_points({o: np.asarray(ds.model(o).vertices, np.float64) for o, _ in p.classes})
    base = region_options([_region_option(v) for v in a.region_option])
    options = {"network": base, "mask": base, "region+verify": base,
               "region": dataclasses.replace(base, class_score=0.0, keep_unrefined=False)}
    obj_ids = [o for o, _ in p.classes]
    points = dataset_model_points(ds, obj_ids)
    thr = p.score_threshold
    p.verify_options = base
    net_thr = p.network_threshold(thr, "region")
    reports = {v: DatasetReport(names=dict(p.classes)) for v in a.variants}
    times: dict[str, list[tuple[float, int]]] = {v: [] for v in a.variants}
    network_s = []  # the network's time per image at the threshold of the variant's pass
    own_s = []  # at the score threshold alone (the variants without class hypotheses), where that differs
    n = len(ds.images) if a.max_images is None else min(a.max_images, len(ds.images))

    def write(done: int) -> list[str]:
        """The reports and the summary of the first ``done`` images (rewritten as the run goes on)."""
        rows = []
        for v in a.variants:
            write_report(reports[v], Path(a.out) / v.replace("+", "_"))
            avg = reports[v].average_row()
            ref = np.array([t for t, _ in times[v]])
            nd = np.array([k for _, k in times[v]])
            per_det = ref[nd > 0] / nd[nd > 0]
            net_v = np.array(network_s if v == "region+verify" else own_s)
            rows.append({"variant": v, **{c: avg.get(c) for c in COLUMNS},
                         "ms_per_image": float(np.median(net_v + ref) * 1e3),
                         "refine_ms_per_detection": float(np.median(per_det) * 1e3) if len(per_det) else 0.0,
                         "network_ms_per_image": float(np.median(net_v) * 1e3)})
        summary = {"command": " ".join(sys.argv), "images": done, "rows": rows}
        atomic_write_text(Path(a.out) / "summary.json", json.dumps(summary, indent=1))

        def f(x, scale=1.0):
            return "" if x is None else f"{x * scale:.1f}"

        md = ["| variant | det F1@0.5 | 2D-pose | 5cm5deg | ADD(-S) | med re (deg) | med te (mm) | med dz (mm) "
              "| ms / image (median) | network ms / image (median) | refinement ms / detection (median) |",
              "|---|" + "---:|" * 10]
        for r in rows:
            cells = [f(r["det_f1_50"], 100)] + [f(r[c]) for c in COLUMNS[1:]]
            md.append(f"| {r['variant']} | " + " | ".join(cells) + f" | {r['ms_per_image']:.0f} | "
                      f"{r['network_ms_per_image']:.0f} | {r['refine_ms_per_detection']:.1f} |")
        md.append(f"\n{done} images; the network's time is that of its own pass: at the score threshold, or down to "
                  "the class hypotheses' score for region+verify.")
        atomic_write_text(Path(a.out) / "summary.md", "\n".join(md) + "\n")
        return md

    for i in range(n):
        scene_id, im_id = ds.images[i]
        rgb, K, gts = ds.rgb(i), np.asarray(ds.K(i), np.float64), list(ds.gt(i))
        rgbs, K_in, converted, net = p.detect([rgb], [K], net_thr)
        network_s.append(net)
        if net_thr < thr:  # timed alone; its detections are the low pass's above thr (the fast path's promise)
            own_s.append(p.detect([rgb], [K], thr)[3])
        else:
            own_s.append(net)
        for v in a.variants:
            p.verify_options = options[v]
            refine = {"network": False, "mask": "mask", "region": "region", "region+verify": "region"}[v]
            t0 = time.perf_counter()
            dets = p.finish(refine, rgbs, K_in, converted, thr)[0]
            times[v].append((time.perf_counter() - t0, len(dets)))
            res = evaluate_image(dets, gts, K, ds.models_info, points, min_visib_fract=a.min_visib_fract,
                                 scene_id=int(scene_id), im_id=int(im_id))
            res.time = (net if v == "region+verify" else own_s[-1]) + times[v][-1][0]
            reports[v].add_image(res)
        print(f"{i + 1}/{n}", file=sys.stderr, flush=True)
        if a.write_every and (i + 1) % a.write_every == 0 and i + 1 < n:
            write(i + 1)
    print("\n".join(write(n)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
