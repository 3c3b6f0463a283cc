"""``deep6dpose-train``: train Deep-6DPose end to end on BOP-format data (:func:`deep6dpose.training.train.train`).

``python -m deep6dpose.cli.train --data DIR [--data DIR ...] --config fast|paper --out DIR`` writes
``OUT/model.safetensors``, ``OUT/train_state.pt`` (``--resume`` continues from it), ``history.csv`` and
``loss_curves.png``. Multi-GPU: ``torchrun --nproc_per_node K -m deep6dpose.cli.train ...``.
"""

from __future__ import annotations

import argparse
import os
import sys

from deep6dpose.cli.common import option_defaults, parse_options, run_cli
from deep6dpose.training.train import TrainOptions, train


def parse_args(argv: list[str] | None = None) -> TrainOptions:
    d = option_defaults(TrainOptions)
    p = argparse.ArgumentParser(prog="python -m deep6dpose.cli.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", action="append", required=True, help="BOP dataset root or split folder (repeatable)")
    p.add_argument("--split", default=d["split"], help="split folder under each --data root (default: the only one)")
    p.add_argument("--config", default=d["config"], help="preset: fast | paper")
    p.add_argument("--set", action="append", default=d["set"], metavar="KEY=JSON",
                   help="override a config field, e.g. --set rotation='\"so3\"' --set pose_fc='[512,256]'")
    p.add_argument("--out", required=True, help="output folder (train_state.pt, model.safetensors, history)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/train_state.pt")
    p.add_argument("--overwrite", action="store_true", help="replace the run already in OUT (without it, or "
                                                            "--resume, an OUT holding a run is refused)")
    p.add_argument("--init", default=d["init"], help="start from a model checkpoint (fine-tuning): its network "
                                                      "config (plus --set; --config is then not read) and weights")
    p.add_argument("--freeze", action="append", default=d["freeze"], metavar="PREFIX",
                   help="keep the parameters whose names start with PREFIX fixed (repeatable), e.g. --freeze "
                        "backbone. --freeze roi_heads.pose_ --freeze roi_heads.coords_ fine-tunes the detector while "
                        "the pose and coordinate branches, and the features they read, stay as they are")
    p.add_argument("--iterations", type=int, default=d["iterations"], help="total iterations (paper: 350k)")
    p.add_argument("--batch-size", type=int, default=d["batch_size"],
                   help="images per process and iteration (paper: 1)")
    p.add_argument("--optimizer", choices=["sgd", "adamw"], default=d["optimizer"], help="paper: SGD momentum 0.9")
    p.add_argument("--lr", type=float, default=d["lr"], help="paper: 1e-3")
    p.add_argument("--weight-decay", type=float, default=d["weight_decay"], help="paper: 5e-4")
    p.add_argument("--schedule", choices=["step", "cosine"], default=d["schedule"])
    p.add_argument("--lr-steps", type=float, nargs="*", default=d["lr_steps"],
                   help="fractions of --iterations where the lr drops x0.1 (paper: 150k of 350k)")
    p.add_argument("--warmup", type=int, default=d["warmup"], help="linear warm-up iterations")
    p.add_argument("--crop", type=int, nargs=2, default=d["crop"], metavar=("H", "W"),
                   help="train on random HxW windows of the camera image (K shifted; objects keep their scale)")
    p.add_argument("--min-visib-fract", type=float, default=d["min_visib_fract"])
    p.add_argument("--no-augment", action="store_true", help="disable photometric augmentation")
    p.add_argument("--workers", type=int, default=d["workers"], help="DataLoader worker processes")
    p.add_argument("--threads", type=int, default=d["threads"], help="torch CPU threads (0: all cores / processes)")
    p.add_argument("--device", default=d["device"], help="auto | cpu | cuda")
    p.add_argument("--amp", action="store_true", help="bfloat16 autocast on CUDA")
    p.add_argument("--seed", type=int, default=d["seed"])
    p.add_argument("--log-every", type=int, default=d["log_every"], help="iterations between history rows")
    p.add_argument("--checkpoint-every-min", type=float, default=d["checkpoint_every_min"])
    p.add_argument("--checkpoint-every-iters", type=int, default=d["checkpoint_every_iters"],
                   help="also every N iterations (0: off)")
    p.add_argument("--time-limit-min", type=float, default=d["time_limit_min"],
                   help="stop (and save) after this many minutes")
    p.add_argument("--stop-at", type=int, default=d["stop_at"], metavar="N",
                   help="stop (and save, resumable) at iteration N, keeping the lr schedule of --iterations (0: off)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--qat", action="store_true",
                   help="quantisation-aware fine-tune of the --init network's backbone + FPN for int8 (FX fake "
                        "quantisers, deep6dpose.model.quantize); its checkpoint loads as an int8 network")
    p.add_argument("--qat-freeze-observers", type=float, default=d["qat_freeze_observers"], metavar="FRACTION",
                   help="with --qat: fix the activation ranges after this fraction of --iterations (default 0.5)")
    return parse_options(p, argv, TrainOptions)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)

    def work() -> str | None:
        path = train(args)
        return f"checkpoint: {path}" if int(os.environ.get("RANK", "0")) == 0 else None

    return run_cli(work)


if __name__ == "__main__":
    sys.exit(main())
