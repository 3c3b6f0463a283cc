"""The region refiner's figure for docs/refinement.md: detections before and after ``refine=True``, as crops.

For the first detections of a BOP dataset that the refinement changed and that match a ground-truth instance,
each crop shows the outline of the network's pose (red), of the refined and verified pose (blue) and of the
ground truth (green), drawn from the objects' viewpoint models. Several datasets make several rows.

    .venv/bin/python scripts/figure_region.py --out docs/region_refine.png \
        --set assets/checkpoints/objects.safetensors $DATA/objects_test test \
        --set assets/checkpoints/lmo.safetensors $LMO test --per-set 4
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deep6dpose.data.bop import BOPDataset  # noqa: E402
from deep6dpose.inference.predictor import Predictor  # noqa: E402
from deep6dpose.inference.region import project_contour  # noqa: E402
from deep6dpose.metrics.pose_error import box_iou  # noqa: E402

COLOURS = {"network": (230, 40, 40), "refined": (40, 90, 255), "ground truth": (40, 200, 60)}


def _outline(img: np.ndarray, vm, R: np.ndarray, t: np.ndarray, K: np.ndarray, colour, scale: float,
             offset: np.ndarray) -> None:
    lines = project_contour(vm, R[None], t[None], K)
    c = (lines.centre[0] - offset) * scale
    loops = vm.loop[lines.view[0]]
    for k in np.unique(loops):
        pts = np.round(c[loops == k] * 4).astype(np.int32)  # 2 bits of sub-pixel precision
        cv2.polylines(img, [pts], True, colour, 2, cv2.LINE_AA, shift=2)


def crops(checkpoint: str, data: str, split: str, n: int, size: int, cache: str | None) -> list[np.ndarray]:
    """Up to ``n`` crops (size x size RGB) of detections that ``refine=True`` moved."""
    ds = BOPDataset(data, split=split)
    p = Predictor.from_checkpoint(checkpoint, models=ds.models_dir, viewpoint_cache=cache)
    out = []
    for i in range(len(ds.images)):
        rgb, K, gts = ds.rgb(i), np.asarray(ds.K(i), np.float64), ds.gt(i)
        plain = p(rgb, K=K)
        refined = p(rgb, K=K, refine=True)
        for a, b in zip(plain, refined):
            match = [g for g in gts if g.obj_id == b.obj_id and box_iou(g.box, b.box) >= 0.5]
            if not b.refined or not match or b.obj_id not in p.viewpoint_models or a.obj_id not in p.viewpoint_models:
                continue
            g = max(match, key=lambda g: box_iou(g.box, b.box))
            x1, y1, x2, y2 = b.box
            side = 1.5 * max(x2 - x1, y2 - y1, 16.0)
            cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
            off = np.array([cx - side / 2, cy - side / 2])
            s = size / side
            M = np.array([[s, 0, -s * off[0]], [0, s, -s * off[1]]])
            crop = cv2.warpAffine(rgb, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            crop = (0.75 * crop).astype(np.uint8)  # darker, so the outlines stand out
            _outline(crop, p.viewpoint_models[g.obj_id], g.R, g.t, K, COLOURS["ground truth"], s, off)
            _outline(crop, p.viewpoint_models[a.obj_id], a.R, a.t, K, COLOURS["network"], s, off)
            _outline(crop, p.viewpoint_models[b.obj_id], b.R, b.t, K, COLOURS["refined"], s, off)
            label = f"{b.name}: {b.hypothesis}" + ("" if a.obj_id == b.obj_id else f" (was {a.name})")
            cv2.putText(crop, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
            out.append(crop)
            if len(out) >= n:
                return out
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", nargs=3, action="append", required=True, metavar=("CHECKPOINT", "DATA", "SPLIT"))
    ap.add_argument("--per-set", type=int, default=4)
    ap.add_argument("--size", type=int, default=220)
    ap.add_argument("--viewpoint-cache", default=None)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    rows = []
    for ckpt, data, split in a.set:
        cs = crops(ckpt, data, split, a.per_set, a.size, a.viewpoint_cache)
        cs += [np.zeros((a.size, a.size, 3), np.uint8)] * (a.per_set - len(cs))
        rows.append(np.concatenate(cs, 1))
    fig = np.concatenate(rows, 0)
    legend = np.full((24, fig.shape[1], 3), 255, np.uint8)
    x = 6
    for name, col in COLOURS.items():
        cv2.line(legend, (x, 12), (x + 24, 12), col, 3)
        cv2.putText(legend, name, (x + 30, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        x += 40 + 9 * len(name)
    fig = np.concatenate([fig, legend], 0)
    from deep6dpose.fileio import atomic_output

    with atomic_output(a.out, suffix=".png") as tmp:
        cv2.imwrite(str(tmp), fig[..., ::-1])
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
