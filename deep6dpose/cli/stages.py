"""The command-line flags both cached-feature stages share (``deep6dpose-pose-stage``, ``deep6dpose-coords-stage``),
with the defaults of the stage's options dataclass (:class:`deep6dpose.training.stage_options.CachedStageOptions`)."""

from __future__ import annotations

import argparse

from deep6dpose.cli.common import option_defaults
from deep6dpose.training.stage_options import CachedStageOptions


def stage_parser(prog: str, description: str, options: type[CachedStageOptions], state_file: str,
                 seed_help: str = "seed of the cached sampling, the augmentation and the training") \
        -> argparse.ArgumentParser:
    """The shared flags of a stage whose options are ``options``, with its defaults; the stage adds its own."""
    d = option_defaults(options)
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--checkpoint", required=True, help="trained model checkpoint (.safetensors) to start from")
    p.add_argument("--data", action="append", required=True, help="BOP dataset root or split folder (repeatable)")
    p.add_argument("--split", default=d["split"], help="split folder under each --data root (default: the only one)")
    p.add_argument("--out", required=True, help="output folder (cache/, state, model.safetensors, history)")
    p.add_argument("--resume", action="store_true", help=f"continue the training from OUT/{state_file}")
    p.add_argument("--cache", default=d["cache"], help="feature cache folder (default OUT/cache; runs on the same "
                                                        "checkpoint and data can share one)")
    p.add_argument("--epochs", type=int, default=d["epochs"])
    p.add_argument("--batch-size", type=int, default=d["batch_size"])
    p.add_argument("--lr", type=float, default=d["lr"])
    p.add_argument("--weight-decay", type=float, default=d["weight_decay"])
    p.add_argument("--warmup", type=int, default=d["warmup"], help="linear warm-up steps, then cosine decay")
    p.add_argument("--jitter", type=int, default=d["jitter"], help="perturbed boxes per ground-truth instance")
    p.add_argument("--sigma-centre", type=float, default=d["sigma_centre"])
    p.add_argument("--sigma-scale", type=float, default=d["sigma_scale"])
    p.add_argument("--shard-images", type=int, default=d["shard_images"])
    p.add_argument("--val-shards", type=int, default=d["val_shards"], help="last shards held out for validation")
    p.add_argument("--min-visib-fract", type=float, default=d["min_visib_fract"])
    p.add_argument("--no-augment", action="store_true", help="no photometric augmentation of the cached images")
    p.add_argument("--workers", type=int, default=d["workers"], help="image-decoding processes while caching")
    p.add_argument("--threads", type=int, default=d["threads"], help="torch CPU threads (0: torch's default)")
    p.add_argument("--seed", type=int, default=d["seed"], help=seed_help)
    p.add_argument("--log-every", type=int, default=d["log_every"])
    p.add_argument("--checkpoint-every-min", type=float, default=d["checkpoint_every_min"])
    p.add_argument("--no-progress", action="store_true")
    return p
