"""What both cached-feature stages do alike (``deep6dpose-pose-stage``, ``deep6dpose-coords-stage``): freeze all
but their branch, build and read their feature cache, train the branch with AdamW over epochs of shuffled cached
samples (:func:`deep6dpose.training.engine.fit`, resumable through the stage's state file), and put the trained
branch and its summary into the output checkpoint.

A stage supplies what differs: the modules it trains (their names are the state file's keys), the loss of a batch
of sample indices, the validation, the lr schedule's shape and what else its state file must hold.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch

from deep6dpose.data.bop import BOPDataset
from deep6dpose.errors import Deep6DPoseError, InputError
from deep6dpose.model.checkpoint import Checkpoint, load_checkpoint
from deep6dpose.training.engine import (LoopSettings, LoopState, fit, index_batches, last_validation, lr_factor,
                                        read_state, restore_modules_state, save_modules_state, write_history)
from deep6dpose.training.feature_cache import memory_note
from deep6dpose.training.stage_options import CachedStageOptions


def train_branch(modules: Mapping[str, torch.nn.Module], num_samples: int, args: CachedStageOptions, out: Path,
                 state_file: str, *, batch_loss: Callable[[torch.Tensor], tuple[torch.Tensor, dict[str, float]]],
                 validate: Callable[[], dict[str, float]], set_training: Callable[[bool], None], loss_name: str,
                 schedule: str, seed: int, time_limit_min: float = 0.0, extra_state: dict[str, Any] | None = None,
                 check_resumed: Callable[[Mapping[str, Any]], None] | None = None) -> LoopState:
    """Train ``modules`` on ``num_samples`` cached samples for ``args.epochs`` epochs; returns the loop state.

    Each epoch is ``num_samples // args.batch_size`` batches of a permutation seeded by ``seed * 1000 + epoch``;
    the lr is ``args.lr`` times :func:`~deep6dpose.training.engine.lr_factor` (``schedule``, ``args.warmup``
    steps of warm-up). The state (each module under its name, the optimiser, the loop state and ``extra_state``)
    goes to ``OUT/state_file`` every ``args.checkpoint_every_min`` minutes and after every epoch, with the history
    files; ``args.resume`` continues from it exactly. SIGTERM / SIGINT finish the current step, save and return.

    Args:
        batch_loss: sample indices (1-D int64) -> (loss, extra history terms).
        validate: the held-out metrics, after each epoch. set_training: the trained modules' train/eval switch.
        loss_name: the history key of the loss. time_limit_min: stop (and save) after this long; 0: no limit.
        check_resumed: called with the saved state before it is restored (raises when it does not fit the run).
    Raises:
        Deep6DPoseError: fewer samples than one batch (with epochs to train), or ``--resume`` without a state file.
    """
    params = [p for m in modules.values() for p in m.parameters()]
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    steps_per_epoch = num_samples // args.batch_size
    if steps_per_epoch == 0 and args.epochs > 0:
        raise Deep6DPoseError(f"{num_samples} cached training samples are fewer than one batch of {args.batch_size}")
    total = steps_per_epoch * args.epochs
    state_path = out / state_file
    st = LoopState()
    if args.resume:
        saved = read_state(state_path, "start without --resume; the feature cache is reused either way")
        if check_resumed is not None:
            check_resumed(saved)
        st = restore_modules_state(saved, modules, opt)
        print(f"resumed from {state_path} at epoch {st.epoch}, step {st.step}", flush=True)

    def save(final: bool) -> None:
        save_modules_state(state_path, modules, opt, st, **(extra_state or {}))
        write_history(out, st.history)

    def step(idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float], int]:
        loss, terms = batch_loss(idx)
        return loss, terms, len(idx)

    settings = LoopSettings(steps_per_epoch=steps_per_epoch, epochs=args.epochs, time_limit_min=time_limit_min,
                            log_every=args.log_every, checkpoint_every_min=args.checkpoint_every_min,
                            loss_name=loss_name, rate_name="samples_per_s")
    fit(st, settings, epoch_batches=index_batches(num_samples, args.batch_size, steps_per_epoch, seed),
        optimizer=opt, params=params, lr_at=lambda s: args.lr * lr_factor(s, total, [], args.warmup, schedule),
        step=step, save=save, validate=validate, set_training=set_training)
    return st


def branch_summary(st: LoopState, args: CachedStageOptions, num_samples: int, num_val: int) -> dict[str, Any]:
    """What a stage's checkpoint records of its training (``summary["pose_stage"]`` / ``["coords_stage"]``):
    epochs and steps done, whether all epochs were, the samples, the seconds, the main options and the last
    validation numbers."""
    return {"epochs": st.epoch, "steps": st.step, "finished": st.epoch >= args.epochs, "train_samples": num_samples,
            "val_samples": num_val, "seconds": round(st.seconds, 1), "batch_size": args.batch_size, "lr": args.lr,
            "jitter": args.jitter, "sigma_centre": args.sigma_centre, "sigma_scale": args.sigma_scale,
            "data": [str(d) for d in args.data], **last_validation(st.history)}


def train_only(model: torch.nn.Module, modules: Sequence[torch.nn.Module]) -> None:
    """Freeze every parameter of ``model`` but those of ``modules`` (the branch a stage trains)."""
    for p in model.parameters():
        p.requires_grad_(False)
    for mod in modules:
        for p in mod.parameters():
            p.requires_grad_(True)


def cached_samples(build: Callable[[Callable[[int, int], None] | None], list[Path]], num_images: int,
                   args: CachedStageOptions, load: Callable[[list[Path]], dict[str, Any]], available: int | None
                   ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Build (or reuse) a stage's feature cache with a progress bar, and read it: (training samples, held-out
    samples of the last ``args.val_shards`` shards; ``{}`` when the cache has a single shard).

    Args:
        build: progress callback (shards done, shards) or None -> the shard paths (the stage's ``build_cache``).
        num_images: images the cache covers (for the bar). load: shard paths -> samples (the stage's
            ``load_shards``). available: the free memory in bytes (None: unknown), for :func:`memory_note`.
    """
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=math.ceil(num_images / args.shard_images), desc="cache shards", dynamic_ncols=True)
    paths = build((lambda k, n: bar.update(k - bar.n)) if bar else None)
    if bar:
        bar.close()
    n_val = min(args.val_shards, max(0, len(paths) - 1))
    if (note := memory_note(paths, available)) is not None:
        print(note, file=sys.stderr, flush=True)
    train_data = load(paths[: len(paths) - n_val])
    val_data = load(paths[len(paths) - n_val:]) if n_val else {}
    print(f"cached samples: {len(train_data['labels'])} train, {len(val_data.get('labels', []))} validation",
          flush=True)
    return train_data, val_data


def with_branch(state_dict: Mapping[str, torch.Tensor], prefixes: Sequence[str],
                modules: Sequence[torch.nn.Module]) -> dict[str, torch.Tensor]:
    """``state_dict`` with the weights under each of ``prefixes`` replaced by those of the matching trained module
    (entries under a prefix that the module lacks are dropped)."""
    state = {k: v for k, v in state_dict.items() if not k.startswith(tuple(prefixes))}
    for prefix, mod in zip(prefixes, modules):
        for k, v in mod.state_dict().items():
            state[prefix + k] = v.detach().clone()
    return state


def stage_inputs(args: CachedStageOptions) -> tuple[Path, Checkpoint, list[BOPDataset], list[int]]:
    """A stage's start: the torch threads set, the output folder made; (output folder, ``--checkpoint``, the
    ``--data`` datasets, the checkpoint's obj_ids in class order).

    Raises:
        InputError: the data has an object the checkpoint does not know (named).
    """
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = load_checkpoint(args.checkpoint)
    datasets = [BOPDataset(d, split=args.split) for d in args.data]
    ids = [o for o, _ in base.classes]
    unknown = sorted({o for ds in datasets for o in ds.obj_ids} - set(ids))
    if unknown:
        raise InputError(f"--data has obj_ids {unknown} that {args.checkpoint} does not know (classes {ids})")
    return out, base, datasets, ids
