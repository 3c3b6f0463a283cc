"""Second training stage: the pose branch alone, on cached RoI features of the frozen detector.

``python -m deep6dpose.cli.pose_stage --checkpoint IN.safetensors --data DIR [--data DIR ...] --out DIR``

Why: end to end, every step runs the backbone, the RPN and the box and mask heads for a few pose samples, so on a
CPU the pose branch sees a few hundred RoIs a minute and its rotation output stays at the mean (see
docs/results.md). Once detection works, the backbone can be frozen: the pose branch's input (the pooled FPN
features of a box) is then a fixed function of the image and the box and can be computed once. This stage

1. runs the frozen network of ``IN`` over every training image (photometric augmentation as in training, full
   camera frames) and pools the pose branch's RoI features (``roi_heads.pose_roi_pool``, (C, S, S)) for
   ``--jitter`` boxes per visible ground-truth instance, perturbed like detector outputs (centre noise
   ``--sigma-centre`` x box size, log-size noise ``--sigma-scale``). They go to ``OUT/cache/shard_*.feats.npy``
   (float16) beside ``shard_*.npz`` (boxes, labels, poses, ``K`` and the shard's key), one shard per
   ``--shard-images`` images, each file written atomically; a rerun skips finished shards. Training reads the
   features memory-mapped, so a cache larger than the free memory is read from disk rather than killed for memory.
2. trains ``roi_heads.pose_head`` and ``roi_heads.pose_predictor`` on them with the same loss as end-to-end
   training (:func:`deep6dpose.model.network.pose_loss`, symmetry-aware when the config says so), AdamW with warm-up and
   a cosine schedule. The last ``--val-shards`` shards are held out: each epoch logs their loss and median
   rotation error (deg, symmetry-aware). State goes to ``OUT/pose_stage_state.pt`` every
   ``--checkpoint-every-min`` minutes and after every epoch; ``--resume`` continues exactly.
3. writes ``OUT/model.safetensors``: ``IN`` with the new pose branch; its summary keeps ``IN``'s and adds
   ``pose_stage``. ``history.csv`` and ``loss_curves.png`` go beside it.

The network, its inference and its outputs are unchanged: the result is still one end-to-end model, and
``deep6dpose-train --init OUT/model.safetensors`` fine-tunes all of it again.

Comparing pose heads on one detector: ``--fresh-pose-branch`` starts the pose branch from the network's
initialisation (seeded by ``--branch-seed``, else ``--seed``) instead of ``IN``'s weights, and ``--set KEY=JSON`` (with it) changes the pose
fields of the config (:data:`deep6dpose.model.config.POSE_BRANCH_FIELDS`: rotation representation and frame, centre,
depth code, class-specific outputs, symmetry loss, head widths). ``--cache DIR`` lets such runs share one feature
cache, since the features depend on the backbone weights (and the sampling options and ``--seed``) only;
``--branch-seed`` repeats a run with another initialisation and training order on the same cache.
Without ``--fresh-pose-branch``, ``--set`` may change the training-only fields
(:data:`deep6dpose.model.config.POSE_TRAINING_FIELDS`, e.g. ``--set beta=6`` to weigh depth more, ``--set pose_dropout=0.3``),
which the trained weights fit whatever their value.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from torch.utils.data import DataLoader

from deep6dpose.model.checkpoint import Checkpoint, model_from_checkpoint, save_checkpoint
from deep6dpose.cli.common import options_record
from deep6dpose.model.config import POSE_BRANCH_FIELDS, POSE_TRAINING_FIELDS, with_overrides
from deep6dpose.data.dataset import PhotometricAugment, PoseDetectionDataset, collate_fn
from deep6dpose.errors import Deep6DPoseError, InputError
from deep6dpose.model.network import Deep6DPose, build_model, decode_poses, pose_loss
from deep6dpose.geometry.symmetry import symmetry_rotations
from deep6dpose.training import feature_cache
from deep6dpose.training.feature_cache import (MappedRows, augment_name, available_memory_bytes, build_shards,
                                              images_digest, jitter_boxes, network_fingerprint)
from deep6dpose.training.cached_stage import (branch_summary, cached_samples, stage_inputs, train_branch, train_only,
                                             with_branch)
from deep6dpose.training.stage_options import CachedStageOptions

STATE_FILE = "pose_stage_state.pt"
MODEL_FILE = "model.safetensors"
CACHE_DIR = "cache"
_FIELDS = ("feats", "boxes", "labels", "R", "t", "K")
_SMALL_FIELDS = _FIELDS[1:]  # everything but the features: kept in memory, in the .npz
POSE_PREFIXES = ("roi_heads.pose_head.", "roi_heads.pose_predictor.")


# ----------------------------------------------------------------------------------------------- network
def pose_stage_network(base: Checkpoint, fresh: bool = False, overrides: list[str] | None = None,
                       seed: int = 0) -> Deep6DPose:
    """The network of ``base`` in float32 eval mode, its pose branch kept or started afresh.

    Args:
        fresh: build ``roi_heads.pose_head`` and ``pose_predictor`` from the network's initialisation
            (``torch.manual_seed(seed)`` first) instead of loading ``base``'s pose weights.
        overrides: ``KEY=JSON`` changes of :data:`deep6dpose.model.config.POSE_BRANCH_FIELDS`. Without ``fresh`` only
            the training-only fields (:data:`deep6dpose.model.config.POSE_TRAINING_FIELDS`) may change, as ``base``'s
            pose weights do not fit other outputs.
    Raises:
        InputError: an override of another field (named in the message), or of an output field without ``fresh``.
    """
    cfg = with_overrides(base.config, overrides or [], allowed=POSE_BRANCH_FIELDS)
    if not fresh:
        outputs = [o for o in overrides or [] if o.partition("=")[0] not in POSE_TRAINING_FIELDS]
        if outputs:
            raise InputError(f"--set {outputs[0]!r} changes the pose branch's outputs: it needs --fresh-pose-branch "
                             f"(without it only {', '.join(POSE_TRAINING_FIELDS)} may change)")
        # built with the overridden config (the loss reads it, the head's dropout is set when it is built), then
        # given base's weights, which fit it: these fields change no weight
        return model_from_checkpoint(dataclasses.replace(base, config=cfg)).float().eval()
    torch.manual_seed(seed)
    model = build_model(cfg.replace(backbone_weights=None), num_classes=len(base.classes))
    rest = {k: v for k, v in base.state_dict.items() if not k.startswith(POSE_PREFIXES)}
    result = model.load_state_dict(rest, strict=False)
    if result.unexpected_keys or any(not k.startswith(POSE_PREFIXES) for k in result.missing_keys):
        # a foreign file: let the strict loader name what does not fit
        model_from_checkpoint(base)
    return model.float().eval()


# ----------------------------------------------------------------------------------------------- features
@torch.no_grad()
def pooled_pose_features(model: Deep6DPose, images: list[torch.Tensor], boxes: list[torch.Tensor]) -> torch.Tensor:
    """The pose branch's input for given boxes: the backbone + FPN features pooled by ``pose_roi_pool``.

    Args:
        images: list of (3, H, W) float in [0, 1]; boxes: per image (M_i, 4) x1, y1, x2, y2 px in that image.
    Returns:
        (sum M_i, C, S, S) float32, exactly what ``roi_heads.pose_head`` receives for these boxes at inference.
    """
    # the transform shrinks an image over cfg.max_size as at inference, and the boxes with it
    image_list, targets = model.transform(images, [{"boxes": b} for b in boxes])
    features = model.backbone(image_list.tensors)
    return model.roi_heads.pose_roi_pool(features, [t["boxes"] for t in targets], image_list.image_sizes)


def shard_key(fingerprint: str, dataset: PoseDetectionDataset, indices: list[int], jitter: int, sigma_centre: float,
              sigma_scale: float, seed: int) -> str:
    """What a shard's content depends on, as one string: network, images (split, scene, im_id), sampling, seed."""
    return (f"net={fingerprint[:16]} images={images_digest(dataset, indices)} jitter={jitter} "
            f"sigma={sigma_centre},{sigma_scale} seed={seed}/{dataset.seed} augment={augment_name(dataset)} "
            f"min_visib={dataset.min_visib_fract},{dataset.min_px_visib}")


def build_cache(model: Deep6DPose, dataset: PoseDetectionDataset, cache_dir: Path, shard_images: int, jitter: int,
                sigma_centre: float, sigma_scale: float, seed: int, workers: int = 1,
                progress: Callable[[int, int], None] | None = None) -> list[Path]:
    """Write the feature shards (see the module docstring and :mod:`deep6dpose.training.feature_cache`).

    Shard ``k`` holds images ``k * shard_images ..`` and is a function of the backbone weights, those images and the
    sampling options only; each stores that :func:`shard_key`. A shard already on disk with the same key is kept
    (an interrupted run, or a data list that extends an earlier one); one with another key (other weights, data or
    options) or unreadable is rebuilt. Returns the shard paths in order.
    """
    model.eval()
    fingerprint = network_fingerprint(model)

    def make(idx: list[int]) -> dict[str, np.ndarray]:
        loader = DataLoader(torch.utils.data.Subset(dataset, idx), batch_size=1, num_workers=workers,
                            collate_fn=collate_fn)
        parts: dict[str, list[np.ndarray]] = {f: [] for f in _FIELDS}
        for (image,), (tgt,) in loader:
            m = len(tgt["boxes"])
            if m == 0:
                continue
            rng = np.random.default_rng([seed, int(tgt["image_id"])])
            boxes = jitter_boxes(tgt["boxes"].numpy(), jitter, rng, sigma_centre, sigma_scale, image.shape[-2:])
            feats = pooled_pose_features(model, [image], [torch.from_numpy(boxes)])
            rep = lambda x: np.repeat(x.numpy(), jitter, axis=0)  # noqa: E731 - the GT of each jittered box
            parts["feats"].append(feats.numpy().astype(np.float16))
            parts["boxes"].append(boxes)
            parts["labels"].append(rep(tgt["labels"]))
            parts["R"].append(rep(tgt["R"]))
            parts["t"].append(rep(tgt["t"]))
            parts["K"].append(np.repeat(tgt["K"].numpy()[None], m * jitter, axis=0))
        return {f: np.concatenate(v) for f, v in parts.items()} if parts["feats"] else _empty_shard(model)

    return build_shards(len(dataset), shard_images, cache_dir,
                        lambda idx: shard_key(fingerprint, dataset, idx, jitter, sigma_centre, sigma_scale, seed),
                        make, progress)


def _empty_shard(model: Deep6DPose) -> dict[str, np.ndarray]:
    pool = model.roi_heads.pose_roi_pool
    c, s = model.backbone.out_channels, pool.output_size[0]
    return {"feats": np.zeros((0, c, s, s), np.float16), "boxes": np.zeros((0, 4), np.float32),
            "labels": np.zeros(0, np.int64), "R": np.zeros((0, 3, 3), np.float32),
            "t": np.zeros((0, 3), np.float32), "K": np.zeros((0, 3, 3), np.float32)}


def load_shards(paths: list[Path]) -> dict[str, torch.Tensor | MappedRows]:
    """The samples of feature shards: ``feats`` memory-mapped (:class:`MappedRows`, float16, ~50 kB per sample at
    128 x 14 x 14), the small fields (``boxes``, ``labels``, ``R``, ``t``, ``K``) concatenated in memory."""
    return feature_cache.load_shards(paths, _SMALL_FIELDS, "feature")


# ----------------------------------------------------------------------------------------------- training
def rotation_errors_deg(R_pred: torch.Tensor, R_gt: torch.Tensor, labels: torch.Tensor,
                        sym: torch.Tensor | None) -> torch.Tensor:
    """Geodesic rotation error (deg) per sample, the minimum over the object's symmetry rotations if given.

    R_pred, R_gt: (N, 3, 3); labels: (N,); sym: (num_classes, S, 3, 3) identity-padded or None -> (N,).
    """
    cand = R_gt[:, None] if sym is None else R_gt[:, None] @ sym[labels]  # (N, S, 3, 3)
    tr = (R_pred[:, None].transpose(-1, -2) @ cand).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1))).min(dim=1).values


def _batch(data: dict[str, torch.Tensor | MappedRows], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    out = {f: data[f][idx] for f in _FIELDS}
    out["feats"] = out["feats"].float()
    return out


@torch.no_grad()
def validate(model: Deep6DPose, data: dict[str, torch.Tensor | MappedRows], batch_size: int) -> dict[str, float]:
    """Mean pose loss and median rotation error (deg) of the pose branch on cached samples.

    The loss is the training loss (symmetry-aware only with ``symmetry="min"``); the rotation error is always the
    least over the declared symmetries (``roi_heads.set_symmetries``), so branches trained with either loss are
    measured alike.
    """
    heads, cfg = model.roi_heads, model.cfg
    sym = heads.sym_rotations if cfg.symmetry == "min" else None
    losses, errs, n = 0.0, [], len(data["labels"])
    for s in range(0, n, batch_size):
        b = _batch(data, torch.arange(s, min(n, s + batch_size)))
        pose = heads.pose_predictor(heads.pose_head(b["feats"]), b["labels"])
        losses += pose_loss(pose, b["boxes"], b["R"], b["t"], b["K"], b["labels"], sym, cfg).item() * len(pose)
        R, _ = decode_poses(pose, b["boxes"], b["K"], cfg)
        errs.append(rotation_errors_deg(R, b["R"], b["labels"], heads.sym_rotations))
    if n == 0:
        return {}
    return {"val_loss_pose": losses / n, "val_median_re_deg": float(torch.cat(errs).median())}


def train_pose_branch(model: Deep6DPose, train: dict[str, torch.Tensor | MappedRows],
                      val: dict[str, torch.Tensor | MappedRows], args: PoseStageOptions, out: Path) -> dict[str, Any]:
    """Train ``pose_head`` + ``pose_predictor`` on cached features; resumable through ``OUT/pose_stage_state.pt``
    (:func:`deep6dpose.training.cached_stage.train_branch`: AdamW, warm-up then a cosine).

    SIGTERM / SIGINT finish the current step, save and return (the previous handlers are restored).
    Returns the stage summary (epochs, steps, samples, seconds, last validation numbers).
    """
    heads, cfg = model.roi_heads, model.cfg
    sym = heads.sym_rotations if cfg.symmetry == "min" else None
    branch = {"fresh_pose_branch": args.fresh_pose_branch, "set": list(args.set)}

    def same_branch(saved: Mapping[str, Any]) -> None:
        if {k: saved.get(k, v) for k, v in branch.items()} != branch:  # states of older versions carry neither
            raise Deep6DPoseError(f"--resume: {out / STATE_FILE} was started with --fresh-pose-branch "
                                  f"{saved.get('fresh_pose_branch')} and --set {saved.get('set')}; resume with the same")

    def batch_loss(idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        b = _batch(train, idx)
        terms: dict[str, float] = {}
        pose = heads.pose_predictor(heads.pose_head(b["feats"]), b["labels"])
        loss = pose_loss(pose, b["boxes"], b["R"], b["t"], b["K"], b["labels"], sym, cfg, terms=terms)
        return loss, {f"pose_{k}": v for k, v in terms.items()}

    n = len(train["labels"])
    st = train_branch({"pose_head": heads.pose_head, "pose_predictor": heads.pose_predictor}, n, args, out,
                      STATE_FILE, batch_loss=batch_loss, validate=lambda: validate(model, val, args.batch_size),
                      set_training=heads.pose_head.train, loss_name="loss_pose", schedule="cosine_after_warmup",
                      seed=_branch_seed(args), extra_state=branch, check_resumed=same_branch)
    heads.pose_head.eval()
    return branch_summary(st, args, n, len(val.get("labels", [])))


# ----------------------------------------------------------------------------------------------- the stage
@dataclass
class PoseStageOptions(CachedStageOptions):
    """The options of ``deep6dpose-pose-stage``; stored in the output checkpoint's
    ``summary["pose_stage"]["options"]``."""

    fresh_pose_branch: bool = False
    set: list[str] = field(default_factory=list)  # KEY=JSON pose-field changes
    branch_seed: int | None = None
    epochs: int = 6
    batch_size: int = 256
    lr: float = 1e-3
    jitter: int = 4


def _branch_seed(args: PoseStageOptions) -> int:
    """Seed of the training order and of a fresh branch's initialisation: ``--branch-seed``, else ``--seed``."""
    return args.seed if args.branch_seed is None else args.branch_seed


def run(args: PoseStageOptions) -> Path:
    out, base, datasets, ids = stage_inputs(args)
    model = pose_stage_network(base, args.fresh_pose_branch, args.set, _branch_seed(args))
    model.roi_heads.set_symmetries(
        {k: [torch.from_numpy(r) for r in v] for k, v in symmetry_rotations(base.classes, base.models_info).items()},
        len(base.classes) + 1,
    )
    train_only(model, (model.roi_heads.pose_head, model.roi_heads.pose_predictor))
    dataset = PoseDetectionDataset(datasets, ids, min_visib_fract=args.min_visib_fract, min_px_visib=16,
                                   augment=None if args.no_augment else PhotometricAugment(), seed=args.seed)
    cache_dir = Path(args.cache) if args.cache else out / CACHE_DIR
    train_data, val_data = cached_samples(
        lambda progress: build_cache(model, dataset, cache_dir, args.shard_images, args.jitter, args.sigma_centre,
                                     args.sigma_scale, args.seed, args.workers, progress=progress),
        len(dataset), args, load_shards, available_memory_bytes())
    summary = train_pose_branch(model, train_data, val_data, args, out)

    state = with_branch(base.state_dict, POSE_PREFIXES, (model.roi_heads.pose_head, model.roi_heads.pose_predictor))
    summary = {**summary, "branch_seed": _branch_seed(args), "options": options_record(args)}
    if args.fresh_pose_branch:
        summary = {**summary, "fresh_pose_branch": True}
    if args.fresh_pose_branch or args.set:
        summary = {**summary, "set": list(args.set)}
    ckpt = Checkpoint(state_dict=state, config=model.cfg.replace(backbone_weights=base.config.backbone_weights), classes=base.classes, models_info=base.models_info,
                      K=base.K, image_size=base.image_size,
                      summary={**base.summary, "pose_stage": _stage_record(base.summary, str(args.checkpoint), summary)})
    save_checkpoint(out / MODEL_FILE, ckpt)
    return out / MODEL_FILE


def _stage_record(base_summary: dict[str, Any], source: str, summary: dict[str, Any]) -> dict[str, Any]:
    """This run's ``pose_stage`` summary; an earlier pose stage of ``source`` is kept under ``previous`` unless this
    run started the pose branch afresh (then none of its weights remain)."""
    record = {"from": source, **summary}
    if "pose_stage" in base_summary and not summary.get("fresh_pose_branch"):
        record["previous"] = base_summary["pose_stage"]
    return record
