"""Regenerate the pictures under docs/ that are not screenshots, and a sim-vs-real figure for local use only.

    python scripts/figures.py synth  --models assets/objects --out docs/synth_examples.png
    python scripts/figures.py predictions --checkpoint assets/checkpoints/objects.safetensors \
        --data $DATA/objects_test --split test --out docs/predictions_objects.png

    python scripts/figures.py coords --checkpoint assets/checkpoints/objects.safetensors \
        --data $DATA/objects_test --split test --out docs/coords_objects.png
    python scripts/figures.py scenes --data $DATA/lmo_s2r --out docs/synth_s2r_examples.png
    python scripts/figures.py lights --models $LMO/models --backgrounds $PHOTOS/opencv-doc \
        --out docs/synth_lights_examples.png
    python scripts/figures.py lights --models assets/objects --backgrounds $PHOTOS/opencv-doc --vary soft_light \
        --out docs/synth_soft_light_examples.png
    python scripts/figures.py refine --checkpoint assets/checkpoints/objects.safetensors \
        --data $DATA/objects_test --split test --n 8 --out docs/refine_objects.png

    python scripts/figures.py simreal --data $LMO --split test --out out/sim_vs_real_lmo.png

    python scripts/figures.py compare --report "ours=eval/a/report.json" --report "paper=eval/b/report.json" \
        --title "objects, held-out renders" --out docs/pose_heads.png

``synth``: six generated scenes with their GT 3D boxes (green). ``coords``: the first images of a BOP split, each
beside the network's predicted object-coordinate maps (NOCS colours; a checkpoint with a coordinate head).
``refine``: the first detections of a BOP split that the refinement changed, each as two crops: the network's pose
(red), then the refined one (red), against the ground truth (green), as 3D boxes and the models' outlines. ``lights``: the three
of the first twelve generated scenes (targets clustered, up to three lights) that shadows change most, drawn twice, without and with the key light's shadows
(the same random draws, so the same scene). ``scenes``: the first six images of a generated dataset with their written GT visible masks (``mask_visib``). ``predictions``: the first six images of a BOP
split with the network's 3D boxes (red) beside the ground truth (green), as in the paper's figures. ``simreal``:
each object of one real image beside its model rendered at the ground-truth pose with the synthetic data's
default (white head) light: what the renders teach against what the camera saw. It holds LM-O pixels, so it is
not committed (nothing of the LM-O data, ``$LMO``, goes into the project). ``compare``: the average rows of
``deep6dpose.evaluation.evaluate`` reports side by side (success rates in %, median rotation and depth errors), one bar per
report.
"""

from __future__ import annotations

import argparse
import io
import json
import sys

import cv2
import numpy as np

from deep6dpose.data.bop import BOPDataset, load_models_info
from deep6dpose.fileio import atomic_write_bytes
from deep6dpose.structures import GTInstance
from deep6dpose.viz.overlay import draw_coords, draw_gt_vs_pred, draw_mask, instance_color


def grid(tiles: list[np.ndarray], cols: int = 3, width: int = 480) -> np.ndarray:
    tiles = [cv2.resize(t, (width, int(t.shape[0] * width / t.shape[1])), interpolation=cv2.INTER_AREA) for t in tiles]
    rows = [np.hstack(tiles[i : i + cols]) for i in range(0, len(tiles), cols)]
    return np.vstack(rows)


def save_png(path: str, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    atomic_write_bytes(path, buf.tobytes())


def synth_figure(models: str, out: str, seed: int) -> None:
    from deep6dpose.synth.generator import SceneGenerator, SynthOptions

    infos = load_models_info(f"{models}/models_info.json")
    gen = SceneGenerator(models, SynthOptions(), seed=seed)
    tiles = []
    for i in range(6):
        s = gen.generate(i)
        gts = [GTInstance(obj_id=g.obj_id, R=g.R, t=g.t, box=np.zeros(4)) for g in s.instances]
        tiles.append(draw_gt_vs_pred(s.rgb, [], gts, s.K, infos, show_labels=False))
    save_png(out, grid(tiles))


def lights_figure(models: str, out: str, seed: int, backgrounds: list[str], vary: str = "shadows") -> None:
    """The same scenes without (top row) and with (bottom row) one lighting option: ``vary`` is ``"shadows"`` (the
    key light's shadows) or ``"soft_light"`` (the soft, darker key light)."""
    from deep6dpose.synth.generator import SceneGenerator, SynthOptions

    opts = dict(cluster=1.0, lights=3, blur=0.0, noise=0.0, distractors=(0, 1), backgrounds=tuple(backgrounds))
    # Any probability > 0 draws the same random numbers before the scene's lights; one this small never switches
    # the option on: the same scene without it.
    rows = []
    for p in (1e-12, 1.0):
        gen = SceneGenerator(models, SynthOptions(**opts, **{vary: p}), seed=seed)
        rows.append([gen.generate(i).rgb for i in range(12)])
        gen.close()
    changed = [int(np.any(a != b, axis=2).sum()) for a, b in zip(*rows)]
    pick = sorted(np.argsort(changed)[::-1][:3])  # the three of the first twelve that the option changes most
    save_png(out, grid([rows[0][i] for i in pick] + [rows[1][i] for i in pick], cols=3))


def predictions_figure(checkpoint: str, data: str, split: str | None, out: str, n: int, coords: bool = False) -> None:
    """``coords``: each image is followed by its predicted coordinate maps (PnP pose source, so they are computed)."""
    from deep6dpose.inference.predictor import Predictor

    predictor = Predictor.from_checkpoint(checkpoint, pose_source="pnp" if coords else None)
    ds = BOPDataset(data, split=split)
    tiles = []
    for i in range(min(n, len(ds.images))):
        rgb, K = ds.rgb(i), ds.K(i)
        dets = predictor(rgb, K=K)
        gts = [g for g in ds.gt(i, load_masks=False) if g.visib_fract > 0]
        tiles.append(draw_gt_vs_pred(rgb, dets, gts, K, predictor.models_info, names=predictor.names))
        if coords:
            tiles.append(draw_coords((rgb * 0.35).astype(np.uint8), dets, predictor.models_info))
    save_png(out, grid(tiles, cols=2) if coords else grid(tiles))


def refine_figure(checkpoint: str, data: str, split: str | None, out: str, n: int) -> None:
    """Crops of the first ``n`` refined detections (in image order): the network's pose, then the refined one."""
    from deep6dpose.evaluation.evaluate import dataset_model_points
    from deep6dpose.inference.predictor import Predictor
    from deep6dpose.metrics import box_iou
    from deep6dpose.viz.mesh_overlay import draw_model_outlines
    from deep6dpose.viz.overlay import GT_COLOR, PRED_COLOR, draw_box3d

    predictor = Predictor.from_checkpoint(checkpoint)
    ds = BOPDataset(data, split=split)
    ids = [o for o, _ in predictor.classes]
    points = predictor.prepare_object_points(dataset_model_points(ds, ids))
    meshes = {o: ds.model(o) for o in ids}
    tiles: list[np.ndarray] = []
    for i in range(len(ds.images)):
        if len(tiles) >= 2 * n:
            break
        rgb, K = ds.rgb(i), ds.K(i)
        dets = predictor(rgb, K=K)
        refined = predictor(rgb, K=K, refine="mask", object_points=points)
        gts = [g for g in ds.gt(i, load_masks=False) if g.visib_fract > 0]
        for d, r in zip(dets, refined):
            match = [g for g in gts if g.obj_id == d.obj_id and box_iou(g.box, d.box) > 0.5]
            if not r.refined or not match or len(tiles) >= 2 * n:
                continue
            g = match[0]
            x1, y1 = np.minimum(g.box[:2], d.box[:2])
            x2, y2 = np.maximum(g.box[2:], d.box[2:])
            pad = 0.3 * max(x2 - x1, y2 - y1)
            x1, y1 = int(max(0, x1 - pad)), int(max(0, y1 - pad))
            x2, y2 = int(min(rgb.shape[1], x2 + pad)), int(min(rgb.shape[0], y2 + pad))
            for pose in (d, r):
                tile = draw_model_outlines(rgb, [(g.obj_id, g.R, g.t)], K, meshes, [GT_COLOR], thickness=1)
                tile = draw_model_outlines(tile, [(pose.obj_id, pose.R, pose.t)], K, meshes, [PRED_COLOR],
                                           thickness=1)
                info = predictor.models_info.get(pose.obj_id)
                if info is not None:
                    draw_box3d(tile, info, g.R, g.t, K, GT_COLOR, 1)
                    draw_box3d(tile, info, pose.R, pose.t, K, PRED_COLOR, 1)
                crop = tile[y1:y2, x1:x2]
                tiles.append(cv2.resize(crop, (240, 240), interpolation=cv2.INTER_CUBIC))
    save_png(out, grid(tiles, cols=4, width=240))


def scenes_figure(data: str, split: str | None, out: str, n: int = 6) -> None:
    ds = BOPDataset(data, split=split)
    tiles = []
    for i in range(min(n, len(ds.images))):
        rgb = ds.rgb(i)
        masked = rgb.copy()
        for k, g in enumerate(ds.gt(i, load_masks=False)):
            m = ds.mask_visib(i, g.gt_id)
            if m is not None:
                draw_mask(masked, m, instance_color(k))
        tiles += [rgb, masked]
    save_png(out, grid(tiles, cols=4))


def sim_vs_real_figure(data: str, split: str | None, out: str, image: int | None) -> None:
    from deep6dpose.render.renderer import Renderer

    ds = BOPDataset(data, split=split)
    if image is None:  # the image where the most objects are at least 70% visible
        image = max(range(len(ds.images)), key=lambda i: sum(g.visib_fract >= 0.7 for g in ds.gt(i, load_masks=False)))
    rgb, K = ds.rgb(image), ds.K(image)
    h, w = rgb.shape[:2]
    tiles = []
    with Renderer(w, h) as r:
        for g in sorted(ds.gt(image, load_masks=False), key=lambda g: g.obj_id):
            r.add_mesh(g.obj_id, ds.model(g.obj_id))
            ren = r.render([(g.obj_id, g.R, g.t)], K).rgb
            x1, y1, x2, y2 = g.box.astype(int)
            pad = max(x2 - x1, y2 - y1) // 8
            x1, y1, x2, y2 = max(x1 - pad, 0), max(y1 - pad, 0), min(x2 + pad, w), min(y2 + pad, h)
            pair = np.hstack([rgb[y1:y2, x1:x2], ren[y1:y2, x1:x2]])
            pair = cv2.resize(pair, (320, int(160 * (y2 - y1) / max(x2 - x1, 1))), interpolation=cv2.INTER_AREA)
            tile = np.zeros((200, 320, 3), np.uint8)
            ph = min(pair.shape[0], 176)
            tile[:ph] = pair[:ph]
            cv2.putText(tile, f"{ds.names[g.obj_id]} ({g.obj_id}) visib {g.visib_fract:.2f}", (4, 194), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(tile)
    save_png(out, grid(tiles, cols=4, width=320))
    print(f"image index {image}: {len(tiles)} objects")


COMPARED = {"rates": [("add_s", "ADD(-S)"), ("pose2d", "2D-pose"), ("proj5px", "2D proj < 5 px"),
                       ("cm5deg5", "5cm5deg")],
            "median_re_deg": "median rotation error (deg)", "median_te_z_mm": "median depth error (mm)"}


def compare_figure(reports: list[str], title: str, out: str) -> None:
    """Bars of the average rows of evaluate reports; ``reports`` are ``LABEL=PATH`` (a report.json)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels, rows = [], []
    for item in reports:
        label, sep, path = item.partition("=")
        if not sep:
            raise SystemExit(f"--report {item!r}: expected LABEL=PATH/report.json")
        with open(path) as f:
            rows.append(json.load(f)["average"])
        labels.append(label)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4 + 0.25 * len(rows)), gridspec_kw={"width_ratios": [2.2, 1, 1]})
    x = np.arange(len(COMPARED["rates"]))
    width = 0.8 / len(rows)
    for i, (label, row) in enumerate(zip(labels, rows)):
        bars = axes[0].bar(x + (i - (len(rows) - 1) / 2) * width, [row[k] for k, _ in COMPARED["rates"]], width,
                           label=label, color=f"C{i}")
        axes[0].bar_label(bars, fmt="%.1f", fontsize=7)
    axes[0].set_xticks(x, [name for _, name in COMPARED["rates"]])
    axes[0].set_ylabel("% of GT instances")
    for ax, key in zip(axes[1:], ("median_re_deg", "median_te_z_mm")):  # colours as in the legend
        bars = ax.bar(np.arange(len(rows)), [row[key] for row in rows], color=[f"C{i}" for i in range(len(rows))])
        ax.bar_label(bars, fmt="%.1f", fontsize=7)
        ax.set_title(COMPARED[key], fontsize=9)
        ax.set_xticks([])
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.06 + 0.05 * ((len(rows) + 1) // 2), 1, 1))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(out, buf.getvalue())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("synth")
    s.add_argument("--models", default="assets/objects")
    s.add_argument("--out", default="docs/synth_examples.png")
    s.add_argument("--seed", type=int, default=2024)
    q = sub.add_parser("predictions")
    q.add_argument("--checkpoint", required=True)
    q.add_argument("--data", required=True)
    q.add_argument("--split", default=None)
    q.add_argument("--out", required=True)
    q.add_argument("--n", type=int, default=6)
    c = sub.add_parser("simreal")
    c.add_argument("--data", required=True)
    c.add_argument("--split", default=None)
    c.add_argument("--out", required=True)
    c.add_argument("--image", type=int, default=None, help="image index (default: the most objects well visible)")
    q2 = sub.add_parser("coords")
    q2.add_argument("--checkpoint", required=True)
    q2.add_argument("--data", required=True)
    q2.add_argument("--split", default=None)
    q2.add_argument("--out", required=True)
    q2.add_argument("--n", type=int, default=3)
    rf = sub.add_parser("refine")
    rf.add_argument("--checkpoint", required=True)
    rf.add_argument("--data", required=True)
    rf.add_argument("--split", default=None)
    rf.add_argument("--out", required=True)
    rf.add_argument("--n", type=int, default=6, help="detections shown")
    li = sub.add_parser("lights")
    li.add_argument("--models", required=True)
    li.add_argument("--out", required=True)
    li.add_argument("--seed", type=int, default=5)
    li.add_argument("--backgrounds", action="append", default=[], metavar="DIR")
    li.add_argument("--vary", choices=("shadows", "soft_light"), default="shadows",
                    help="the option the two rows differ by")
    sc = sub.add_parser("scenes")
    sc.add_argument("--data", required=True)
    sc.add_argument("--split", default=None)
    sc.add_argument("--out", required=True)
    m = sub.add_parser("compare")
    m.add_argument("--report", action="append", required=True, metavar="LABEL=PATH", help="an evaluate report.json")
    m.add_argument("--title", default="")
    m.add_argument("--out", required=True)
    a = p.parse_args(argv)
    if a.what == "synth":
        synth_figure(a.models, a.out, a.seed)
    elif a.what == "compare":
        compare_figure(a.report, a.title, a.out)
    elif a.what == "coords":
        predictions_figure(a.checkpoint, a.data, a.split, a.out, a.n, coords=True)
    elif a.what == "refine":
        refine_figure(a.checkpoint, a.data, a.split, a.out, a.n)
    elif a.what == "lights":
        lights_figure(a.models, a.out, a.seed, a.backgrounds, a.vary)
    elif a.what == "scenes":
        scenes_figure(a.data, a.split, a.out)
    elif a.what == "simreal":
        sim_vs_real_figure(a.data, a.split, a.out, a.image)
    else:
        predictions_figure(a.checkpoint, a.data, a.split, a.out, a.n)
    print(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
