"""End-to-end training (``deep6dpose-train``, :mod:`deep6dpose.cli.train`:
``python -m deep6dpose.cli.train --data DIR [--data DIR ...] --config fast|paper --out DIR``).

Trains on BOP-format data (``deep6dpose.synth.generator`` output or a real BOP dataset). Resumable: ``--resume`` continues
from ``OUT/train_state.pt`` with the optimiser, the schedule and the RNG state; the data order is a pure function
of (seed, epoch), so a resumed run sees the same images as an uninterrupted one. State is written atomically
(temporary file + rename) every ``--checkpoint-every-min`` minutes and at the end, so a kill loses at most that
interval. Beside it: ``model.safetensors`` (the usable checkpoint), ``history.csv`` and ``loss_curves.png``.

Multi-GPU: ``torchrun --nproc_per_node K -m deep6dpose.cli.train ...`` (DistributedDataParallel, one process per
device; gloo on CPU, nccl on CUDA). Each rank draws a disjoint share of every epoch; rank 0 writes the files.
"""

from __future__ import annotations

import os
import random
import signal
import time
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
from deep6dpose.training.engine import (SaveClock, StopSignals, lr_factor, optimizer_step, set_lr, subsample_history,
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


# ----------------------------------------------------------------------------------------------- setup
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


# ----------------------------------------------------------------------------------------------- main loop
def train(args: TrainOptions) -> Path:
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
    main_proc = rank == 0

    torch.manual_seed(args.seed + rank)  # the initial weights are a function of the seed
    random.seed(args.seed + rank)
    datasets = [BOPDataset(d, split=args.split) for d in args.data]
    classes, models_info = classes_and_models(datasets)
    init_ckpt = load_checkpoint(args.init) if args.init else None
    # a fine-tune keeps the network of its --init checkpoint (e.g. its coordinate head); --set still applies
    cfg = with_overrides(init_ckpt.config, args.set) if init_ckpt is not None else build_config(args)
    model = build_model(cfg, num_classes=len(classes))
    model.roi_heads.set_symmetries(
        {k: [torch.from_numpy(r) for r in v] for k, v in symmetry_rotations(classes, models_info).items()},
        len(classes) + 1,
    )
    init_record: dict[str, Any] | None = None  # what the --init checkpoint had been trained with, kept in ours
    if init_ckpt is not None:
        init = init_ckpt
        model.load_state_dict(init.state_dict)
        init_record = {"from": str(args.init), **{k: v for k, v in init.summary.items() if k != "loss_history"}}
    model.to(device)
    frozen = freeze_parameters(model, args.freeze)
    if main_proc and args.freeze:
        print(f"--freeze: {frozen} parameter tensors kept fixed", flush=True)
    params = [p for p in model.parameters() if p.requires_grad]
    if args.optimizer == "sgd":
        opt = torch.optim.SGD(params, lr=args.lr, momentum=0.9, weight_decay=args.weight_decay)
    else:
        opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)

    it, epoch, batch_in_epoch, history, images_seen, train_seconds = 0, 0, 0, [], 0, 0.0
    state_path = out / STATE_FILE
    if args.resume:
        if not state_path.is_file():
            raise Deep6DPoseError(f"--resume: {state_path} does not exist (start without --resume)")
        st = load_train_state(state_path)
        restore(state_path, st, model, opt, cfg.to_dict())
        it, epoch, batch_in_epoch = st["iteration"], st["epoch"], st["batch_in_epoch"]
        history, images_seen, train_seconds = st["history"], st["images_seen"], st["train_seconds"]
        torch.set_rng_state(st["torch_rng"])
        random.setstate((st["py_rng"][0], tuple(st["py_rng"][1]), st["py_rng"][2]))
        init_record = st.get("init_record", init_record)
        if main_proc:
            print(f"resumed from {state_path} at iteration {it}", flush=True)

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

    def save(final: bool = False) -> None:
        if not main_proc:
            return
        st = {
            "model": model.state_dict(), "optimizer": opt.state_dict(), "iteration": it, "epoch": epoch,
            "batch_in_epoch": batch_in_epoch, "history": history, "images_seen": images_seen,
            "train_seconds": train_seconds, "torch_rng": torch.get_rng_state(),
            "py_rng": list(random.getstate()), "config": cfg.to_dict(), "args": options_record(args),
            "init_record": init_record,
        }
        with atomic_output(state_path) as tmp:
            torch.save(st, tmp)
        summary = {
            "iterations": it, "images_seen": images_seen, "train_hours": round(train_seconds / 3600, 3),
            "data": [str(d) for d in args.data], "crop": args.crop, "batch_size": args.batch_size * world,
            "optimizer": args.optimizer, "lr": args.lr, "schedule": args.schedule, "seed": args.seed,
            "parameters": count_parameters(model), "device": str(device), "processes": world,
            "final": final, "options": options_record(args), "loss_history": subsample_history(history),
            "last_losses": history[-1] if history else {},
        }
        if init_record is not None:
            summary["init"] = init_record
        save_checkpoint(out / MODEL_FILE, make_checkpoint(model, cfg, classes, models_info, datasets, summary))
        write_history(out, history)

    bar = None
    if main_proc and not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=args.iterations, initial=it, desc="train", dynamic_ncols=True)
    t_start = time.time()
    clock = SaveClock(args.checkpoint_every_min)
    amp = args.amp and device.type == "cuda"
    model.train()
    with StopSignals() as stop:  # a signal finishes the step, saves and returns
        while it < args.iterations and not stop.requested:
            dataset.set_epoch(epoch)
            sampler = EpochSampler(len(dataset), args.seed, epoch, rank, world, args.batch_size, batch_in_epoch)
            loader = DataLoader(dataset, batch_size=args.batch_size, sampler=sampler, collate_fn=collate_fn,
                                num_workers=args.workers, persistent_workers=False, worker_init_fn=_worker_init,
                                generator=torch.Generator().manual_seed(args.seed * 100_003 + epoch))  # keeps the global RNG untouched
            t_iter = time.time()
            for images, targets in loader:
                images = [im.to(device, non_blocking=True) for im in images]
                targets = [{k: v.to(device) for k, v in t.items()} for t in targets]
                set_lr(opt, args.lr * lr_factor(it, args.iterations, args.lr_steps, args.warmup, args.schedule))
                with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=amp):
                    losses = ddp_model(images, targets)
                    loss = weighted_loss(losses, cfg)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"non-finite loss at iteration {it}: { {k: v.item() for k, v in losses.items()} }")
                optimizer_step(opt, params, loss)
                it += 1
                batch_in_epoch += 1
                images_seen += len(images) * world
                dt = time.time() - t_iter
                t_iter = time.time()
                train_seconds += dt
                if it % args.log_every == 0 or it == 1:
                    row = {"iteration": it, "lr": opt.param_groups[0]["lr"], "loss": loss.item(),
                           **{k: v.item() for k, v in losses.items()},
                           **{f"pose_{k}": v for k, v in model.roi_heads.pose_terms.items()},
                           "img_per_s": len(images) * world / max(dt, 1e-9)}
                    history.append(row)
                    if bar is not None:
                        bar.set_postfix(loss=f"{row['loss']:.3f}", pose=f"{row.get('loss_pose', 0):.3f}",
                                        ips=f"{row['img_per_s']:.2f}")
                    elif main_proc and (it % (args.log_every * 10) == 0 or it == 1):
                        # --no-progress (logs, batch jobs): a plain line every 10 history rows instead of a bar
                        print(f"iteration {it}/{args.iterations}: loss {row['loss']:.3f}, pose {row.get('loss_pose', 0):.3f}, "
                              f"lr {row['lr']:.2e}, {row['img_per_s']:.2f} img/s", flush=True)
                if bar is not None:
                    bar.update(1)
                due = clock.due() or (args.checkpoint_every_iters and it % args.checkpoint_every_iters == 0)
                out_of_time = args.time_limit_min and time.time() - t_start > args.time_limit_min * 60
                if out_of_time or (args.stop_at and it >= args.stop_at):
                    stop.requested = True
                if due or it >= args.iterations or stop.requested:
                    save(final=it >= args.iterations)
                    clock.saved()
                if it >= args.iterations or stop.requested:
                    break
            else:
                epoch += 1
                batch_in_epoch = 0
    if bar is not None:
        bar.close()
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return out / MODEL_FILE
