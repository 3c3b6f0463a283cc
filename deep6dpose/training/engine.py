"""The training loop's shared core: learning-rate schedules, history files, stop signals, the save clock, one
optimiser step, and the epoch loop of the stages that train one branch on cached RoI features.

``deep6dpose-train`` (end to end, images through a DataLoader, iterations counted) and the cached-feature stages
(``deep6dpose-pose-stage``, ``deep6dpose-coords-stage``: epochs of shuffled sample indices, :func:`train_epochs`)
share everything here. Each supplies what differs: the loss of a batch, the validation, the save and the lr at a
step. A stage's state (``epoch``, ``step``, ``step_in_epoch``, ``seconds``, ``history``) is its own, saved by its
``save`` and restored on ``--resume``, so a resumed run continues exactly where the state was saved.
"""

from __future__ import annotations

import csv
import io
import math
import signal
import time
from pathlib import Path
from types import TracebackType
from typing import Any, Callable

import numpy as np
import torch

from deep6dpose.fileio import atomic_output, atomic_write_text

# ----------------------------------------------------------------------------------------------- schedules
def lr_factor(it: int, total: int, steps: list[float], warmup: int, schedule: str) -> float:
    """Learning-rate multiplier at iteration ``it``: linear warm-up, then step (x0.1 at each fraction of
    ``total`` in ``steps``; the paper drops at 150k of 350k) or cosine."""
    w = min(1.0, (it + 1) / warmup) if warmup > 0 else 1.0
    if schedule == "cosine":
        return w * 0.5 * (1 + math.cos(math.pi * min(it, total) / max(total, 1)))
    return w * 0.1 ** sum(it >= s * total for s in steps)


def warmup_then_cosine(step: int, total: int, warmup: int) -> float:
    """Learning-rate multiplier of the cached-feature pose stage: linear warm-up over ``warmup`` steps, then a
    cosine from 1 to 0 over the remaining ``total - warmup``."""
    if step < warmup:
        return (step + 1) / warmup
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """The learning rate of every parameter group."""
    for g in optimizer.param_groups:
        g["lr"] = lr


def optimizer_step(optimizer: torch.optim.Optimizer, params: list[torch.nn.Parameter], loss: torch.Tensor,
                   max_norm: float = 10.0) -> None:
    """One step on ``loss``: gradients cleared, back-propagated, clipped to norm ``max_norm``, applied."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, max_norm)
    optimizer.step()


# ----------------------------------------------------------------------------------------------- history
def write_history(out: Path, history: list[dict[str, float]]) -> None:
    """``history.csv`` (one row per logged iteration) and ``loss_curves.png``, both atomically."""
    if not history:
        return
    keys = list(history[0].keys())
    for row in history:
        keys += [k for k in row if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(history)
    atomic_write_text(out / "history.csv", buf.getvalue())
    plot_history(history, out / "loss_curves.png")


def plot_history(history: list[dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    its = np.array([h["iteration"] for h in history])
    loss_keys = [k for k in history[0] if k.startswith("loss")]
    fig, ax = plt.subplots(1, 1, figsize=(8, 4.5), dpi=100)
    for k in loss_keys:
        v = np.array([h.get(k, np.nan) for h in history], dtype=float)
        n = max(1, len(v) // 50)  # running mean over ~2% of the run
        sm = np.convolve(v, np.ones(n) / n, mode="valid")
        ax.plot(its[n - 1 :], sm, label=k, lw=1.5 if k == "loss" else 1.0)
    # Validation losses are logged once per epoch: points, not a running mean.
    for k in sorted({k for h in history for k in h if k.startswith("val_loss")}):
        v = np.array([h.get(k, np.nan) for h in history], dtype=float)
        ok = np.isfinite(v)
        if ok.any():
            ax.plot(its[ok], v[ok], "o--", label=k, lw=1.0, ms=4)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss (running mean)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    with atomic_output(path, suffix=".png") as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def subsample_history(history: list[dict[str, float]], n: int = 400) -> dict[str, list[float]]:
    """Columns of the history, thinned to at most ``n`` rows (means over windows) for the checkpoint summary."""
    if not history:
        return {}
    step = max(1, math.ceil(len(history) / n))
    keys = [k for k in history[0] if k == "iteration" or k.startswith("loss")]
    out: dict[str, list[float]] = {k: [] for k in keys}
    for s in range(0, len(history), step):
        win = history[s : s + step]
        for k in keys:
            vals = [h[k] for h in win if k in h]
            out[k].append(float(win[-1][k]) if k == "iteration" else float(np.mean(vals)) if vals else float("nan"))
    return out


# ----------------------------------------------------------------------------------------------- stopping, saving
class StopSignals:
    """While in effect, SIGTERM and SIGINT set :attr:`requested` instead of killing the process (the loop
    finishes its step, saves and returns); the previous handlers come back on exit.

    Example:
        >>> with StopSignals() as stop:
        ...     stop.requested
        False
    """

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "StopSignals":
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class SaveClock:
    """When the next periodic save is due: ``every_min`` minutes after the last one (0: after every step)."""

    def __init__(self, every_min: float) -> None:
        self.every_s = every_min * 60
        self.last = time.time()

    def due(self) -> bool:
        return time.time() - self.last > self.every_s

    def saved(self) -> None:
        self.last = time.time()


# ----------------------------------------------------------------------------------------------- cached-feature stages

def train_epochs(
    st: dict[str, Any],
    *,
    optimizer: torch.optim.Optimizer,
    params: list[torch.nn.Parameter],
    epochs: int,
    num_samples: int,
    steps_per_epoch: int,
    batch_size: int,
    seed: int,
    lr_at: Callable[[int], float],
    batch_loss: Callable[[torch.Tensor], tuple[torch.Tensor, dict[str, float]]],
    validate: Callable[[], dict[str, float]],
    save: Callable[[], None],
    set_training: Callable[[bool], None],
    loss_name: str,
    log_every: int = 20,
    checkpoint_every_min: float = 5.0,
    time_limit_min: float = 0.0,
) -> None:
    """Train until ``epochs`` epochs are done, a signal arrives or ``time_limit_min`` has passed.

    Args:
        st: the stage's state (``epoch``, ``step``, ``step_in_epoch``, ``seconds``, ``history``), updated in place.
        optimizer, params: what is trained (gradients clipped to norm 10).
        epochs: the total. num_samples, steps_per_epoch, batch_size: an epoch is ``steps_per_epoch`` batches of
            ``batch_size`` from a permutation of the ``num_samples`` samples seeded by ``seed * 1000 + epoch``.
        lr_at: step -> learning rate. batch_loss: the sample indices of a batch -> (loss, extra history terms).
        validate: the held-out metrics after an epoch (added to its last history row). save: writes the state.
        set_training: switches the trained modules between training and evaluation mode.
        loss_name: the history key of the loss. log_every: steps between history rows.
        checkpoint_every_min: minutes between saves inside an epoch (one save also ends every epoch).
        time_limit_min: stop (and save) after this long; 0: no limit.
    """
    history = st["history"]
    clock, t0 = SaveClock(checkpoint_every_min), time.time()
    deadline = t0 + time_limit_min * 60 if time_limit_min else None
    with StopSignals() as stop:
        while st["epoch"] < epochs and not stop.requested:
            perm = torch.randperm(num_samples, generator=torch.Generator().manual_seed(seed * 1000 + st["epoch"]))
            set_training(True)
            while st["step_in_epoch"] < steps_per_epoch and not stop.requested:
                if deadline is not None and time.time() > deadline:
                    stop.requested = True
                    break
                t_step = time.time()
                s = st["step_in_epoch"] * batch_size
                set_lr(optimizer, lr_at(st["step"]))
                loss, terms = batch_loss(perm[s:s + batch_size])
                optimizer_step(optimizer, params, loss)
                st["step"] += 1
                st["step_in_epoch"] += 1
                st["seconds"] += time.time() - t_step
                if st["step"] % log_every == 0 or st["step"] == 1:
                    history.append({"iteration": st["step"], "epoch": st["epoch"],
                                    "lr": optimizer.param_groups[0]["lr"], loss_name: loss.item(), **terms,
                                    "samples_per_s": batch_size / max(time.time() - t_step, 1e-9)})
                if clock.due():
                    save()
                    clock.saved()
            if st["step_in_epoch"] >= steps_per_epoch:
                set_training(False)
                v = validate()
                if history:
                    history[-1].update(v)
                print(f"epoch {st['epoch'] + 1}/{epochs}: step {st['step']}, train loss "
                      f"{history[-1][loss_name]:.4f}, " + ", ".join(f"{k} {x:.3f}" for k, x in v.items())
                      + f", {time.time() - t0:.0f} s", flush=True)
                st["epoch"] += 1
                st["step_in_epoch"] = 0
            save()
            clock.saved()
    set_training(False)
