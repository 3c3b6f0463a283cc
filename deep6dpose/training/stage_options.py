"""The options both cached-feature stages share (``deep6dpose-pose-stage``, ``deep6dpose-coords-stage``): what
to train from and where, the feature cache's sampling, the optimiser and the run's housekeeping.

Each stage's options are a dataclass derived from :class:`CachedStageOptions` (its own flags added, its own
defaults set); :func:`deep6dpose.cli.stages.stage_parser` builds the flags with that dataclass's defaults, so a
default is written once.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class CachedStageOptions:
    """The shared fields (one per flag; ``--help`` explains each)."""

    checkpoint: str  # the detector whose branch is trained (frozen otherwise)
    data: list[str]  # BOP dataset roots or split folders
    out: str
    split: str | None = None
    resume: bool = False
    cache: str | None = None  # feature cache folder (default OUT/cache)
    epochs: int = 4
    batch_size: int = 32  # RoIs per step
    lr: float = 5e-4
    weight_decay: float = 1e-4
    warmup: int = 100  # linear warm-up steps, then cosine decay
    jitter: int = 2  # perturbed boxes per ground-truth instance
    sigma_centre: float = 0.05
    sigma_scale: float = 0.07
    shard_images: int = 250
    val_shards: int = 1  # last shards held out for validation
    min_visib_fract: float = 0.1
    no_augment: bool = False
    workers: int = 1  # image-decoding processes while caching
    threads: int = 0  # torch CPU threads (0: torch's default)
    seed: int = 0
    log_every: int = 20
    checkpoint_every_min: float = 5.0
    no_progress: bool = False
