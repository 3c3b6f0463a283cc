"""Training throughput (images/s) of the Deep-6DPose presets on this machine.

Plain script, not a test: writes a JSON record and a Markdown table. One in-process training step is what
``deep6dpose-train`` does per iteration (:func:`deep6dpose.training.train.train_step` and the engine's optimiser
step: forward with losses, the weighted loss, backward, gradient clipping, optimizer step); the batches are read and cropped beforehand, so data loading is not timed (the CLI
overlaps it in a DataLoader worker). Networks start from random weights (the backbone's frozen blocks stay
frozen as in the preset), so the time does not depend on the offline ImageNet wheel.

    .venv/bin/python benchmarks/bench_train.py --threads 2 --presets fast paper --batch-size 2 \
        --out-json out/bench_train.json --out-md out/bench_train.md
    .venv/bin/python benchmarks/bench_train.py --threads 2 --presets fast --crop 240 320 --batch-size 4 ...
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

DEFAULT_DATA = common.DEFAULT_IMAGES


def load_batches(data: str | None, split: str | None, n_batches: int, batch_size: int, crop: tuple[int, int] | None,
                 seed: int = 0) -> tuple[list[tuple[list[Any], list[dict]]], list[tuple[int, str]], dict, str]:
    """``n_batches`` collated training batches of the dataset (with the training crop), read up front."""
    from deep6dpose.data.bop import BOPDataset
    from deep6dpose.data.dataset import (
        PhotometricAugment,
        PoseDetectionDataset,
        collate_fn,
    )
    from deep6dpose.training.train import classes_and_models

    root = Path(data) if data else next((p for p in DEFAULT_DATA if p.is_dir()), None)
    if root is None or not root.is_dir():
        raise FileNotFoundError(f"no training images: {data or DEFAULT_DATA} is not a BOP dataset folder")
    bop = BOPDataset(root, split=split)
    classes, models_info = classes_and_models([bop])
    ds = PoseDetectionDataset([bop], [o for o, _ in classes], min_visib_fract=0.1, min_px_visib=16,
                              crop_size=crop, augment=PhotometricAugment(), seed=seed)
    batches = []
    k = 0
    for _ in range(n_batches):
        items = [ds[(k + j) % len(ds)] for j in range(batch_size)]
        k += batch_size
        batches.append(collate_fn(items))
    return batches, classes, models_info, f"{root} ({len(bop)} images)"


def bench_preset(preset: str, batches: list, classes: list, models_info: dict, warmup: int, steps: int,
                 optimizer: str, lr: float) -> dict[str, Any]:
    """Median seconds of one training step of ``preset`` over ``steps`` batches after ``warmup`` steps."""
    import torch

    from deep6dpose.model.config import get_config
    from deep6dpose.model.network import build_model, count_parameters, weighted_loss
    from deep6dpose.geometry.symmetry import symmetry_rotations

    torch.manual_seed(0)
    cfg = get_config(preset).replace(backbone_weights=None)
    model = build_model(cfg, num_classes=len(classes))
    model.roi_heads.set_symmetries(
        {k: [torch.from_numpy(r) for r in v] for k, v in symmetry_rotations(classes, models_info).items()},
        len(classes) + 1)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = (torch.optim.SGD(params, lr=lr, momentum=0.9) if optimizer == "sgd"
           else torch.optim.AdamW(params, lr=lr, weight_decay=1e-4))
    model.train()
    ts, all_ts = [], []
    for s in range(warmup + steps):
        images, targets = batches[s % len(batches)]
        t = time.perf_counter()
        losses = model(images, targets)
        loss = weighted_loss(losses, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        all_ts.append(time.perf_counter() - t)
        if s >= warmup:
            ts.append(all_ts[-1])
    bs = len(batches[0][0])
    summ = common.summarize(ts)
    return {"preset": preset, "params": count_parameters(model), "trainable_params": sum(p.numel() for p in params),
            "batch_size": bs, "step": summ, "all_steps_s": all_ts, "images_per_s": bs / (summ["median_ms"] / 1e3),
            "last_loss": float(loss.item())}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=None, help="BOP dataset root (default: $DEEP6DPOSE_BENCH_DATA, else assets/samples)")
    p.add_argument("--split", default=None)
    p.add_argument("--presets", nargs="+", default=["fast", "paper"])
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--crop", type=int, nargs=2, default=None, metavar=("H", "W"), help="training crop (as train --crop)")
    p.add_argument("--warmup", type=int, default=4, help="untimed steps per preset (default 4: the first steps "
                   "pay oneDNN's kernel set-up for new RoI counts)")
    p.add_argument("--steps", "--iterations", dest="steps", type=int, default=3, help="timed steps per preset (default 3)")
    p.add_argument("--optimizer", choices=["sgd", "adamw"], default="adamw")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out-json", default="out/bench_train.json")
    p.add_argument("--out-md", default="out/bench_train.md")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    crop = tuple(a.crop) if a.crop else None
    batches, classes, models_info, source = load_batches(a.data, a.split, a.warmup + a.steps, a.batch_size, crop)
    cond = common.conditions()
    h, w = batches[0][0][0].shape[-2:]
    rows = [bench_preset(p, batches, classes, models_info, a.warmup, a.steps, a.optimizer, a.lr) for p in a.presets]
    rec = {"command": common.command_line(), "conditions": cond, "data": source, "image_size": f"{w}x{h}",
           "crop": list(crop) if crop else None, "optimizer": a.optimizer, "rows": rows}
    md = [f"Training throughput, images of {w}x{h}{' (random crops)' if crop else ''}, batch {a.batch_size}, "
          f"{a.optimizer}, {a.warmup} warm-up + {a.steps} timed steps, data {source} (loading not timed); "
          f"{common.conditions_line(cond)}", "",
          "| preset | params | trainable | step median s | step p90 s | images/s |", "|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['preset']} | {r['params'] / 1e6:.1f} M | {r['trainable_params'] / 1e6:.1f} M | "
                  f"{r['step']['median_ms'] / 1e3:.2f} | {r['step']['p90_ms'] / 1e3:.2f} | {r['images_per_s']:.2f} |")
    common.write_outputs(rec, md, a.out_json, a.out_md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
