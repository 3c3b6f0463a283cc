"""What the renders get wrong about the real photos: per object, real GT crops beside rendered GT crops, the
detector's confusions on the photos, and the numbers behind them.

    python scripts/domain_gap.py --real $LMO --real-split test --render $DATA/lmo_val_all --render-split val \\
        --checkpoint assets/checkpoints/lmo.safetensors --every 10 --out out/lmo_domain_gap.png --table out/gap.md

Per object, from the ground truth alone (no network): the mean colour of the visible pixels (RGB and HSV
saturation / value), their spread (std of value: a proxy for shading contrast), the visible box's diagonal (scale
in the image), the distance ``t_z`` and the view elevation. Then the checkpoint runs on every ``--every``-th real
photo at a low score threshold (``--score-threshold``), and each GT instance of the ``--objects`` it reports is
listed with what the detector made of its box (the best-overlapping detection's label and score).

The figure: one row per object of ``--objects``: real crops, rendered crops, and the false positives labelled as
that object on the photos. The photos are evaluation data: nothing is trained on them, and the figure (crops of
them) stays where the data is, outside the repository.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deep6dpose.data.bop import BOPDataset  # noqa: E402
from deep6dpose.metrics import box_iou  # noqa: E402


def _crop(image: np.ndarray, box: np.ndarray, size: int = 96) -> np.ndarray:
    """A square crop around ``box`` (x1, y1, x2, y2), 10% margin, resized to ``size``."""
    x1, y1, x2, y2 = [float(v) for v in box]
    cx, cy, s = (x1 + x2) / 2, (y1 + y2) / 2, max(x2 - x1, y2 - y1) * 1.1 + 4
    h, w = image.shape[:2]
    a, b = int(max(0, cx - s / 2)), int(max(0, cy - s / 2))
    c, d = int(min(w, cx + s / 2)), int(min(h, cy + s / 2))
    if c <= a or d <= b:
        return np.zeros((size, size, 3), np.uint8)
    return cv2.resize(np.ascontiguousarray(image[b:d, a:c]), (size, size), interpolation=cv2.INTER_AREA)


def _elevation_deg(R: np.ndarray, t: np.ndarray) -> float:
    """Elevation of the camera above the model's xy-plane, degrees (the generator's ``--elevation``)."""
    cam_in_model = -R.T @ t
    return float(np.degrees(np.arcsin(cam_in_model[2] / max(np.linalg.norm(cam_in_model), 1e-9))))


def instance_stats(dataset: BOPDataset, every: int, min_visib: float = 0.3, max_images: int | None = None):
    """obj_id -> list of per-instance dicts (colour, scale, distance, elevation) and crops."""
    from deep6dpose.render.renderer import Renderer

    out: dict[int, list[dict]] = {}
    renderer = None
    order = list(range(0, len(dataset.images), every))[:max_images]
    for i in order:
        image = dataset.rgb(i)
        hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
        gts = list(dataset.gt(i))
        if any(g.mask_visib is None for g in gts):  # no visible masks in the dataset (LM-O's BOP19 subset): render them
            h, w = image.shape[:2]
            if renderer is None or (renderer.width, renderer.height) != (w, h):
                renderer = Renderer(w, h)
            for g in gts:
                if g.obj_id not in renderer.mesh_keys:
                    renderer.add_mesh(g.obj_id, dataset.model(g.obj_id))
            inst = renderer.render([(g.obj_id, g.R, g.t) for g in gts], dataset.K(i)).instance
            for k, g in enumerate(gts):
                g.mask_visib = inst == k
        for g in gts:
            if g.visib_fract < min_visib or g.mask_visib is None or not g.mask_visib.any():
                continue
            px, hp = image[g.mask_visib].astype(np.float64), hsv[g.mask_visib].astype(np.float64)
            x1, y1, x2, y2 = g.box
            out.setdefault(g.obj_id, []).append({
                "image": i, "rgb": px.mean(0), "sat": hp[:, 1].mean(), "val": hp[:, 2].mean(), "val_std": hp[:, 2].std(),
                "diag": float(np.hypot(x2 - x1, y2 - y1)), "tz": float(g.t[2]), "elev": _elevation_deg(g.R, g.t),
                "crop": _crop(image, g.box)})
    return out


def _med(rows: list[dict], key: str) -> float:
    return float(np.median([r[key] for r in rows])) if rows else float("nan")


def stats_table(real: dict[int, list[dict]], render: dict[int, list[dict]], names: dict[int, str]) -> str:
    """Markdown: per object, real against rendered medians."""
    lines = ["| object | n real / render | mean RGB real | mean RGB render | saturation real / render | "
             "value real / render | value std real / render | box diag px real / render | t_z mm real / render | "
             "elevation deg real / render |", "|---|---|---|---|---|---|---|---|---|---|"]
    for o in sorted(real):
        a, b = real[o], render.get(o, [])
        rgb = lambda rows: "n/a" if not rows else "(" + ", ".join(f"{v:.0f}" for v in np.median([r["rgb"] for r in rows], 0)) + ")"
        pair = lambda key, f="{:.0f}": f"{f.format(_med(a, key))} / {f.format(_med(b, key))}"
        lines.append(f"| {names.get(o, o)} | {len(a)} / {len(b)} | {rgb(a)} | {rgb(b)} | {pair('sat')} | {pair('val')} | "
                     f"{pair('val_std')} | {pair('diag')} | {pair('tz')} | {pair('elev')} |")
    return "\n".join(lines) + "\n"


def confusions(dataset: BOPDataset, predictor, every: int, objects: list[int], score_threshold: float,
               max_images: int | None = None):
    """GT boxes of ``objects`` and what the detector said there; the false positives labelled as those objects."""
    seen: list[dict] = []
    fps: dict[int, list[dict]] = {o: [] for o in objects}
    order = list(range(0, len(dataset.images), every))[:max_images]
    for i in order:
        image = dataset.rgb(i)
        dets = predictor(image, K=np.asarray(dataset.K(i)), score_threshold=score_threshold)
        gts = list(dataset.gt(i))
        boxes = np.array([d.box for d in dets]).reshape(-1, 4)
        for g in gts:
            if g.obj_id not in objects or g.visib_fract < 0.3:
                continue
            ious = box_iou(g.box[None], boxes)[0] if len(boxes) else np.zeros(0)
            best = [dets[j] for j in np.argsort(-ious) if ious[j] >= 0.5]
            own = [d for d in best if d.obj_id == g.obj_id]
            seen.append({"image": i, "obj_id": g.obj_id, "found_as": [(d.name, round(d.score, 2)) for d in best[:3]],
                         "own_score": max((d.score for d in own), default=None)})
        for d in dets:
            if d.obj_id in objects and d.score >= predictor.score_threshold:
                same = [g for g in gts if g.obj_id == d.obj_id]
                if not same or max(box_iou(d.box[None], np.array([g.box for g in same]))[0]) < 0.5:
                    fps[d.obj_id].append({"image": i, "score": d.score, "crop": _crop(image, d.box),
                                          "under": [g.obj_id for g in gts if box_iou(d.box[None], g.box[None])[0, 0] >= 0.3]})
    return seen, fps


def figure(real, render, fps, objects, names, path: Path, per: int = 4) -> None:
    """One row per object: ``per`` real crops | ``per`` rendered crops | ``per`` false positives on the photos."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 3 * per
    fig, axes = plt.subplots(len(objects), cols, figsize=(cols * 1.1, len(objects) * 1.3 + 0.4), squeeze=False)
    for r, o in enumerate(objects):
        groups = [("real", real.get(o, [])), ("render", render.get(o, [])),
                  ("false positive", sorted(fps.get(o, []), key=lambda f: -f["score"]))]
        for g, (label, items) in enumerate(groups):
            step = max(1, len(items) // per) if label != "false positive" else 1
            picked = items[::step][:per]
            for k in range(per):
                ax = axes[r, g * per + k]
                ax.set_xticks([]), ax.set_yticks([])
                for s in ax.spines.values():
                    s.set_visible(False)
                if k < len(picked):
                    ax.imshow(picked[k]["crop"])
                    if label == "false positive":
                        ax.set_xlabel(f"score {picked[k]['score']:.2f}", fontsize=7, labelpad=1)
                if k == 0:
                    ax.set_ylabel(names.get(o, str(o)) if g == 0 else "", fontsize=8)
                if r == 0 and k == 0:
                    ax.set_title({"real": "LM-O photos (GT boxes)", "render": "renders (GT boxes)",
                                  "false positive": "false positives"}[label], fontsize=8, loc="left")
    fig.tight_layout(pad=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--real", required=True), p.add_argument("--real-split", default="test")
    p.add_argument("--render", required=True), p.add_argument("--render-split", default="val")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--objects", nargs="*", type=int, default=[8, 12, 5, 1], help="obj_ids of the figure's rows")
    p.add_argument("--every", type=int, default=10, help="every N-th real photo")
    p.add_argument("--score-threshold", type=float, default=0.05)
    p.add_argument("--out", required=True, help="the figure (PNG)")
    p.add_argument("--table", help="also write the tables (Markdown) here")
    args = p.parse_args(argv)

    from deep6dpose.inference import Predictor

    real_ds, render_ds = BOPDataset(args.real, split=args.real_split), BOPDataset(args.render, split=args.render_split)
    predictor = Predictor.from_checkpoint(args.checkpoint)
    names = {int(o): str(n) for o, n in predictor.classes}
    real = instance_stats(real_ds, args.every)
    render = instance_stats(render_ds, 1, max_images=len(real_ds.images[:: args.every]) * 2)
    seen, fps = confusions(real_ds, predictor, args.every, args.objects, args.score_threshold)
    figure(real, render, fps, args.objects, names, Path(args.out))
    text = ["## Real photos against renders (GT only)", "", stats_table(real, render, names),
            f"## What the detector made of each GT box (every {args.every}th photo, score >= {args.score_threshold})", "",
            "| image | object | boxes there (IoU >= 0.5), label and score, by overlap | own label's best score |",
            "|---|---|---|---|"]
    for s in seen:
        own = "none" if s["own_score"] is None else f"{s['own_score']:.2f}"
        text.append(f"| {s['image']} | {names.get(s['obj_id'])} | {', '.join(f'{n} {v}' for n, v in s['found_as']) or 'none'} | {own} |")
    text += ["", f"## False positives at the checkpoint's threshold ({predictor.score_threshold})", "",
             "| object | false positives | on GT of (IoU >= 0.3) |", "|---|---:|---|"]
    for o, items in fps.items():
        under = [names.get(u, u) for f in items for u in f["under"]]
        counts = {n: under.count(n) for n in sorted(set(under))}
        text.append(f"| {names.get(o)} | {len(items)} | {', '.join(f'{k} {v}' for k, v in counts.items()) or 'background'} |")
    md = "\n".join(text) + "\n"
    if args.table:
        Path(args.table).write_text(md, encoding="utf-8")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
