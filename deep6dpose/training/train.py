"""End-to-end training (``deep6dpose-train``, :mod:`deep6dpose.cli.train`:
``python -m deep6dpose.cli.train --data DIR [--data DIR ...] --config fast|paper --out DIR``).

Trains on BOP-format data (``deep6dpose.synth.generator`` output or a real BOP dataset). Resumable: ``--resume`` continues
from ``OUT/train_state.pt`` with the optimiser, the schedule and the RNG state; the data order is a pure function
of (seed, epoch), so a resumed run sees the same images as an uninterrupted one. State is written atomically
(temporary file + rename) every ``--checkpoint-every-min`` minutes and at the end, so a kill loses at most that
interval. Beside it: ``model.safetensors`` (the usable checkpoint), ``history.csv`` and ``loss_curves.png``.

Multi-GPU: ``torchrun --nproc_per_node K -m deep6dpose.cli.train ...`` (DistributedDataParallel, one process per
device; gloo on CPU, nccl on CUDA). Each rank draws a disjoint share of every epoch; rank 0 writes the files.

The run is :func:`setup` (data, network, optimiser), then :func:`deep6dpose.training.engine.fit` over epochs of
:func:`epoch_loader` batches, each through :func:`train_step`; :func:`load_state` and :func:`save_state` are the
state file's I/O.
"""

from __future__ import annotations

import math
import os
import random
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Sampler

from deep6dpose.model.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from deep6dpose.cli.common import options_record
from deep6dpose.model.config import ModelConfig, get_config, with_overrides
from deep6dpose.data.bop import BOPDataset
from deep6dpose.training.state import check_run_folder, load_train_state, restore
from deep6dpose.data.dataset import PhotometricAugment, PoseDetectionDataset, collate_fn
from deep6dpose.errors import Deep6DPoseError, InputError
from deep6dpose.geometry.symmetry import symmetry_rotations
from deep6dpose.fileio import atomic_output
from deep6dpose.model.network import build_model, count_parameters, weighted_loss
from deep6dpose.model.quantize import QUANTIZATION, freeze_observers, is_qat, prepare_qat, quantization_summary
from deep6dpose.training.engine import (LoopSettings, LoopState, fit, lr_factor, subsample_history,
                                        write_history)

STATE_FILE = "train_state.pt"
MODEL_FILE = "model.safetensors"


# ----------------------------------------------------------------------------------------------- data order
class EpochSampler(Sampler[int]):
    """Indices of one epoch: a permutation drawn from ``(seed, epoch)``, this rank's share, from batch ``start``.

    The order is a pure function of its arguments, so resuming mid-epoch replays exactly what remains.
    """

    def __init__(self, n: int, seed: int, epoch: int, rank: int, world: int, batch_size: int, start_batch: int) -> None:
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        per_rank = (n // world // batch_size) * batch_size
        if per_rank == 0:
            raise ValueError(f"{n} training images are fewer than one batch of {batch_size} per process ({world})")
        self.indices = perm[rank * per_rank : (rank + 1) * per_rank][start_batch * batch_size :].tolist()

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def batches_per_epoch(n: int, world: int, batch_size: int) -> int:
    return n // world // batch_size


def _worker_init(worker_id: int) -> None:
    """DataLoader workers leave SIGINT / SIGTERM to the main process, which saves and then stops them (a
    Ctrl-C or a scheduler's SIGTERM reaches the whole process group; a worker dying of it would abort the run
    before the save)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


# ----------------------------------------------------------------------------------------------- options, objects, the checkpoint
@dataclass
class TrainOptions:
    """The options of ``deep6dpose-train`` (one field per flag, ``--help`` explains each); stored in the state
    file and, as ``summary["options"]``, in the checkpoint. The defaults are the paper's."""

    data: list[str]  # BOP dataset roots or split folders
    out: str
    split: str | None = None
    config: str = "fast"  # preset: fast | paper
    set: list[str] = field(default_factory=list)  # KEY=JSON config overrides
    resume: bool = False
    overwrite: bool = False  # replace the run already in --out
    init: str | None = None  # checkpoint to fine-tune
    freeze: list[str] = field(default_factory=list)  # parameter-name prefixes kept fixed
    iterations: int = 350_000
    batch_size: int = 1  # images per process and iteration
    optimizer: str = "sgd"  # sgd | adamw
    lr: float = 1e-3
    weight_decay: float = 5e-4
    schedule: str = "step"  # step | cosine
    lr_steps: list[float] = field(default_factory=lambda: [150 / 350])  # fractions of iterations, lr x0.1 at each
    warmup: int = 200  # iterations
    crop: list[int] | None = None  # [H, W] training window
    min_visib_fract: float = 0.1
    no_augment: bool = False
    workers: int = 1
    threads: int = 0  # 0: all cores / processes
    device: str = "auto"
    amp: bool = False
    seed: int = 0
    log_every: int = 10  # iterations between history rows
    checkpoint_every_min: float = 10.0
    checkpoint_every_iters: int = 0
    time_limit_min: float = 0.0
    stop_at: int = 0  # stop (resumable) at this iteration, keeping the schedule of iterations
    no_progress: bool = False
    qat: bool = False  # quantisation-aware fine-tune of the backbone + FPN for int8 (needs --init)
    qat_freeze_observers: float = 0.5  # fraction of iterations after which the activation ranges stay fixed


def build_config(args: TrainOptions) -> ModelConfig:
    return with_overrides(get_config(args.config), args.set)


def classes_and_models(datasets: list[BOPDataset]) -> tuple[list[tuple[int, str]], dict[int, dict]]:
    """The union of the datasets' objects, sorted by obj_id, with names and models_info."""
    info: dict[int, dict] = {}
    names: dict[int, str] = {}
    for ds in datasets:
        for o in ds.obj_ids:
            info.setdefault(o, ds.models_info.get(o, {}))
            names.setdefault(o, ds.names.get(o, f"obj_{o:06d}"))
    return [(o, names[o]) for o in sorted(names)], info


def portable_info(info: dict) -> dict:
    """A models_info entry as plain JSON (symmetries as BOP writes them)."""
    out: dict[str, Any] = {}
    for k, v in info.items():
        if k == "symmetries_discrete":
            out[k] = [np.asarray(m, dtype=float).reshape(-1).tolist() for m in v]
        elif k == "symmetries_continuous":
            out[k] = [{"axis": np.asarray(s["axis"], float).tolist(), "offset": np.asarray(s["offset"], float).tolist()} for s in v]
        elif isinstance(v, (int, float, str)):
            out[k] = v
    return out


def freeze_parameters(model: torch.nn.Module, prefixes: list[str]) -> int:
    """Set ``requires_grad`` False on the parameters whose names start with one of ``prefixes``.

    Returns the number of parameter tensors frozen. Raises InputError for a prefix that matches no parameter (a
    typo would otherwise silently train everything).
    """
    names = [n for n, _ in model.named_parameters()]
    for pre in prefixes:
        if not any(n.startswith(pre) for n in names):
            raise InputError(f"--freeze {pre!r} matches no parameter of the network (names start with e.g. "
                             f"{', '.join(sorted({n.split('.')[0] + '.' for n in names}))})")
    count = 0
    for n, p in model.named_parameters():
        if any(n.startswith(pre) for pre in prefixes):
            p.requires_grad_(False)
            count += 1
    return count


def make_checkpoint(model: torch.nn.Module, cfg: ModelConfig, classes, models_info, datasets, summary) -> Checkpoint:
    ds0 = datasets[0]
    if ds0.camera is not None:
        K, size = ds0.camera["K"], (ds0.camera["height"], ds0.camera["width"])
    else:
        rgb = ds0.rgb(0)
        K, size = ds0.K(0), rgb.shape[:2]
    return Checkpoint(
        state_dict=model.state_dict(),
        config=cfg,
        classes=classes,
        models_info={o: portable_info(models_info.get(o, {})) for o, _ in classes},
        K=np.asarray(K),
        image_size=(int(size[0]), int(size[1])),
        summary=summary,
    )


# ----------------------------------------------------------------------------------------------- setup
@dataclass
class TrainRun:
    """What :func:`setup` builds for a run: the process's place, the data, the network and its optimiser.

    Attributes:
        world, rank: processes and this one's index (DDP); device: where the network runs; out: the run folder.
        datasets: the ``--data`` roots; classes, models_info: their objects (label ``i + 1`` is ``classes[i]``).
        cfg, model: the network (``ddp_model``: the same, wrapped for DistributedDataParallel when ``world > 1``).
        params, optimizer: what is trained. dataset: the training samples. steps_per_epoch: batches per process.
        init_record: what the ``--init`` checkpoint had been trained with (None without ``--init``).
    """

    args: TrainOptions
    world: int
    rank: int
    device: torch.device
    out: Path
    datasets: list[BOPDataset]
    classes: list[tuple[int, str]]
    models_info: dict[int, dict]
    cfg: ModelConfig
    model: torch.nn.Module
    ddp_model: torch.nn.Module
    params: list[torch.nn.Parameter]
    optimizer: torch.optim.Optimizer
    dataset: PoseDetectionDataset
    steps_per_epoch: int
    init_record: dict[str, Any] | None

    @property
    def main_process(self) -> bool:
        return self.rank == 0


def setup(args: TrainOptions) -> TrainRun:
    """The process group, the seeds, the data, the network (from ``--init`` if given; ``--freeze`` applied) and
    its optimiser, in this order (the initial weights are a function of the seed)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if args.device == "auto":
        device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(args.device)
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if device.type == "cpu":
        torch.set_num_threads(args.threads or max(1, (os.cpu_count() or 1) // world))
    out = Path(args.out)
    check_run_folder(out, STATE_FILE, args.resume, args.overwrite)
    out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(args.seed + rank)  # the initial weights are a function of the seed
    random.seed(args.seed + rank)
    datasets = [BOPDataset(d, split=args.split) for d in args.data]
    classes, models_info = classes_and_models(datasets)
    init_ckpt = load_checkpoint(args.init) if args.init else None
    # a fine-tune keeps the network of its --init checkpoint (e.g. its coordinate head); --set still applies
    cfg = with_overrides(init_ckpt.config, args.set) if init_ckpt is not None else build_config(args)
    if args.qat and init_ckpt is None:
        raise InputError("--qat fine-tunes a trained network for int8: give the float checkpoint with --init")
    quantized = args.qat or cfg.quantization != "none"
    model = build_model(cfg, num_classes=len(classes))
    model.roi_heads.set_symmetries(
        {k: [torch.from_numpy(r) for r in v] for k, v in symmetry_rotations(classes, models_info).items()},
        len(classes) + 1,
    )
    init_record: dict[str, Any] | None = None  # what the --init checkpoint had been trained with, kept in ours
    if quantized and init_ckpt is not None and init_ckpt.config.quantization != "none":
        prepare_qat(model)  # an int8 checkpoint fine-tuned further: its quantisers' state is part of its weights
    if init_ckpt is not None:
        model.load_state_dict(init_ckpt.state_dict)
        init_record = {"from": str(args.init), **{k: v for k, v in init_ckpt.summary.items() if k != "loss_history"}}
    if quantized and not is_qat(model):
        prepare_qat(model)
    if quantized:
        cfg = cfg.replace(quantization=QUANTIZATION)
    model.to(device)
    frozen = freeze_parameters(model, args.freeze)
    if rank == 0 and args.freeze:
        print(f"--freeze: {frozen} parameter tensors kept fixed", flush=True)
    params = [p for p in model.parameters() if p.requires_grad]
    if args.optimizer == "sgd":
        opt: torch.optim.Optimizer = torch.optim.SGD(params, lr=args.lr, momentum=0.9, weight_decay=args.weight_decay)
    else:
        opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    ddp_model = model
    if world > 1:
        ddp_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True
        )
    dataset = PoseDetectionDataset(
        datasets, [o for o, _ in classes], min_visib_fract=args.min_visib_fract, min_px_visib=16,
        crop_size=tuple(args.crop) if args.crop else None,
        augment=None if args.no_augment else PhotometricAugment(), seed=args.seed,
    )
    n_batches = batches_per_epoch(len(dataset), world, args.batch_size)
    if n_batches == 0:
        raise Deep6DPoseError(f"{len(dataset)} training images are fewer than one batch per process")
    return TrainRun(args, world, rank, device, out, datasets, classes, models_info, cfg, model, ddp_model, params,
                    opt, dataset, n_batches, init_record)


# ----------------------------------------------------------------------------------------------- one epoch
def epoch_loader(run: TrainRun, epoch: int, start_batch: int) -> DataLoader:
    """The batches of ``epoch`` from batch ``start_batch`` on, for this process (:class:`EpochSampler`)."""
    args = run.args
    run.dataset.set_epoch(epoch)
    sampler = EpochSampler(len(run.dataset), args.seed, epoch, run.rank, run.world, args.batch_size, start_batch)
    return DataLoader(run.dataset, batch_size=args.batch_size, sampler=sampler, collate_fn=collate_fn,
                      num_workers=args.workers, persistent_workers=False, worker_init_fn=_worker_init,
                      generator=torch.Generator().manual_seed(args.seed * 100_003 + epoch))  # keeps the global RNG


def train_step(run: TrainRun, batch: tuple[list[torch.Tensor], list[dict[str, torch.Tensor]]]
               ) -> tuple[torch.Tensor, dict[str, float], int]:
    """The weighted loss of one batch of (images (3, H, W), targets), its terms, and the images it counts (all
    processes').

    Raises:
        FloatingPointError: a non-finite loss (its terms named).
    """
    images, targets = batch
    images = [im.to(run.device, non_blocking=True) for im in images]
    targets = [{k: v.to(run.device) for k, v in t.items()} for t in targets]
    with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=run.args.amp and run.device.type == "cuda"):
        losses = run.ddp_model(images, targets)
        loss = weighted_loss(losses, run.cfg)
    if not torch.isfinite(loss):
        raise FloatingPointError(f"non-finite loss: { {k: v.item() for k, v in losses.items()} }")
    terms = {**{k: v.item() for k, v in losses.items()},
             **{f"pose_{k}": v for k, v in run.model.roi_heads.pose_terms.items()}}
    return loss, terms, len(images) * run.world


# ----------------------------------------------------------------------------------------------- state I/O
def load_state(run: TrainRun, path: Path) -> LoopState:
    """Resume: the network, the optimiser, the RNG and the loop state of ``path`` (``OUT/train_state.pt``)."""
    if not path.is_file():
        raise Deep6DPoseError(f"--resume: {path} does not exist (start without --resume)")
    st = load_train_state(path)  # a bad file is refused saying what it is and what was expected
    restore(path, st, run.model, run.optimizer, run.cfg.to_dict())
    torch.set_rng_state(st["torch_rng"])
    random.setstate((st["py_rng"][0], tuple(st["py_rng"][1]), st["py_rng"][2]))
    run.init_record = st.get("init_record", run.init_record)
    return LoopState(epoch=st["epoch"], step=st["iteration"], step_in_epoch=st["batch_in_epoch"],
                     seconds=st["train_seconds"], samples=st["images_seen"], history=st["history"])


def save_state(run: TrainRun, state: LoopState, final: bool = False) -> None:
    """Write (rank 0 only, atomically) ``OUT/train_state.pt``, the usable ``OUT/model.safetensors`` (its summary:
    the options, the counters, the thinned loss history; ``final``: the run is complete) and the history files."""
    if not run.main_process:
        return
    args = run.args
    st = {
        "model": run.model.state_dict(), "optimizer": run.optimizer.state_dict(), "iteration": state.step,
        "epoch": state.epoch, "batch_in_epoch": state.step_in_epoch, "history": state.history,
        "images_seen": state.samples, "train_seconds": state.seconds, "torch_rng": torch.get_rng_state(),
        "py_rng": list(random.getstate()), "config": run.cfg.to_dict(), "args": options_record(args),
        "init_record": run.init_record,
    }
    with atomic_output(run.out / STATE_FILE) as tmp:
        torch.save(st, tmp)
    summary = {
        "iterations": state.step, "images_seen": state.samples, "train_hours": round(state.seconds / 3600, 3),
        "data": [str(d) for d in args.data], "crop": args.crop, "batch_size": args.batch_size * run.world,
        "optimizer": args.optimizer, "lr": args.lr, "schedule": args.schedule, "seed": args.seed,
        "parameters": count_parameters(run.model), "device": str(run.device), "processes": run.world,
        "final": final, "options": options_record(args), "loss_history": subsample_history(state.history),
        "last_losses": state.history[-1] if state.history else {},
    }
    if run.init_record is not None:
        summary["init"] = run.init_record
    if run.cfg.quantization != "none":
        summary["quantization"] = quantization_summary()
    # an int8 network's quantisers (scales, observed ranges) are kept in float32, hence its weights too
    save_checkpoint(run.out / MODEL_FILE,
                    make_checkpoint(run.model, run.cfg, run.classes, run.models_info, run.datasets, summary),
                    dtype=torch.float32 if run.cfg.quantization != "none" else torch.float16)
    write_history(run.out, state.history)


# ----------------------------------------------------------------------------------------------- the run
def train(args: TrainOptions) -> Path:
    """Train end to end (or go on with ``--resume``) until ``--iterations``, ``--stop-at``, the time limit or a
    signal; returns the checkpoint's path. The state is saved every ``--checkpoint-every-min`` minutes (and
    ``--checkpoint-every-iters`` iterations) and at the end."""
    run = setup(args)
    state = LoopState()
    if args.resume:
        state = load_state(run, run.out / STATE_FILE)
        if run.main_process:
            print(f"resumed from {run.out / STATE_FILE} at iteration {state.step}", flush=True)
    bar = None
    if run.main_process and not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=args.iterations, initial=state.step, desc="train", dynamic_ncols=True)

    def on_step(row: dict[str, float] | None) -> None:
        if row is not None and bar is not None:
            bar.set_postfix(loss=f"{row['loss']:.3f}", pose=f"{row.get('loss_pose', 0):.3f}",
                            ips=f"{row['img_per_s']:.2f}")
        elif row is not None and run.main_process and (row["iteration"] % (args.log_every * 10) == 0
                                                       or row["iteration"] == 1):
            # --no-progress (logs, batch jobs): a plain line every 10 history rows instead of a bar
            print(f"iteration {row['iteration']}/{args.iterations}: loss {row['loss']:.3f}, pose "
                  f"{row.get('loss_pose', 0):.3f}, lr {row['lr']:.2e}, {row['img_per_s']:.2f} img/s", flush=True)
        if bar is not None:
            bar.update(1)

    settings = LoopSettings(
        steps_per_epoch=run.steps_per_epoch, total_steps=args.iterations, stop_at=args.stop_at,
        time_limit_min=args.time_limit_min, log_every=args.log_every, checkpoint_every_min=args.checkpoint_every_min,
        checkpoint_every_steps=args.checkpoint_every_iters, save_every_epoch=False, loss_name="loss",
        rate_name="img_per_s")
    run.model.train()
    freeze_at = math.ceil(args.qat_freeze_observers * args.iterations)

    def step(batch: tuple[list[torch.Tensor], list[dict[str, torch.Tensor]]]
             ) -> tuple[torch.Tensor, dict[str, float], int]:
        if run.cfg.quantization != "none" and state.step == freeze_at:
            # the last iterations train the weights for fixed activation scales (the ones int8 will use)
            n = freeze_observers(run.model)
            if run.main_process:
                print(f"iteration {state.step}: activation ranges of {n} quantisers fixed", flush=True)
        return train_step(run, batch)

    fit(state, settings, epoch_batches=lambda epoch, start: epoch_loader(run, epoch, start),
        optimizer=run.optimizer, params=run.params,
        lr_at=lambda it: args.lr * lr_factor(it, args.iterations, args.lr_steps, args.warmup, args.schedule),
        step=step, save=lambda final: save_state(run, state, final), on_step=on_step)
    if bar is not None:
        bar.close()
    if run.world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return run.out / MODEL_FILE
