"""The one training engine: the loop, the learning-rate schedule, gradient clipping, periodic atomic saves, resume,
stop signals and the time limit, for end-to-end training and the cached-feature stages alike.

A run is a :class:`LoopState` (its counters and history, which its state file stores and ``--resume`` restores)
driven by :func:`fit`: epochs of :func:`train_one_epoch` (in the manner of torchvision's
``references/detection/engine.py``) until the epochs or the steps are done, a signal arrives or the time is up.
What differs between trainings is given as functions: the batches of an epoch (``deep6dpose-train``: a DataLoader
over images, ``deep6dpose-pose-stage`` / ``deep6dpose-coords-stage``: sample indices of cached features,
:func:`index_batches`), the loss of a batch, the validation after an epoch and the save. The data order is a pure
function of (seed, epoch), and the state is saved between steps, so a resumed run continues exactly where the state
was saved.
"""

from __future__ import annotations

import csv
import io
import math
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, Iterable, Iterator, Mapping, TypeVar

import numpy as np
import torch

from deep6dpose.errors import Deep6DPoseError
from deep6dpose.fileio import atomic_output, atomic_write_text

B = TypeVar("B")
SCHEDULES = ("step", "cosine", "cosine_after_warmup")


# ----------------------------------------------------------------------------------------------- schedule
def lr_factor(it: int, total: int, steps: list[float], warmup: int, schedule: str) -> float:
    """Learning-rate multiplier at step ``it`` of ``total``: a linear warm-up over ``warmup`` steps times

    - ``"step"``: x0.1 at each fraction of ``total`` in ``steps`` (the paper drops at 150k of 350k);
    - ``"cosine"``: a cosine from 1 to 0 over the whole run (the warm-up overlaps its start);
    - ``"cosine_after_warmup"``: 1 during the warm-up, then a cosine from 1 to 0 over the remaining
      ``total - warmup`` steps.

    Raises:
        ValueError: an unknown ``schedule``.

    Example:
        >>> lr_factor(150, 350, [150 / 350], 0, "step"), lr_factor(350, 350, [], 0, "cosine")
        (0.1, 0.0)
        >>> lr_factor(4, 100, [], 10, "cosine_after_warmup"), lr_factor(10, 110, [], 10, "cosine_after_warmup")
        (0.5, 1.0)
    """
    w = min(1.0, (it + 1) / warmup) if warmup > 0 else 1.0
    if schedule == "step":
        return w * 0.1 ** sum(it >= s * total for s in steps)
    if schedule == "cosine":
        return w * 0.5 * (1 + math.cos(math.pi * min(it, total) / max(total, 1)))
    if schedule == "cosine_after_warmup":
        if it < warmup:
            return w
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (it - warmup) / max(1, total - warmup))))
    raise ValueError(f"unknown lr schedule {schedule!r} (known: {', '.join(SCHEDULES)})")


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


# ----------------------------------------------------------------------------------------------- state
@dataclass
class LoopState:
    """Where a run is: what its state file stores and ``--resume`` restores.

    Attributes:
        epoch: epochs completed. step: optimiser steps taken. step_in_epoch: steps taken in the current epoch.
        seconds: time spent in steps (data loading included, saves excluded). samples: training samples seen
        (images or cached RoIs, over all processes). history: one row per logged step.
    """

    epoch: int = 0
    step: int = 0
    step_in_epoch: int = 0
    seconds: float = 0.0
    samples: int = 0
    history: list[dict[str, float]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "LoopState":
        """The state saved by :meth:`to_dict` (``samples`` may be missing: 0)."""
        return cls(epoch=int(d["epoch"]), step=int(d["step"]), step_in_epoch=int(d["step_in_epoch"]),
                   seconds=float(d["seconds"]), samples=int(d.get("samples", 0)), history=list(d["history"]))


def read_state(path: Path, start_hint: str = "start without --resume") -> dict[str, Any]:
    """The contents of a run's state file (``torch.save`` of plain tensors and containers), for ``--resume``.

    Raises:
        Deep6DPoseError: the file does not exist (the message names it and says ``start_hint``).
    """
    if not path.is_file():
        raise Deep6DPoseError(f"--resume: {path} does not exist ({start_hint})")
    return torch.load(path, map_location="cpu", weights_only=True)


def save_modules_state(path: Path, modules: Mapping[str, torch.nn.Module], optimizer: torch.optim.Optimizer,
                       state: LoopState, **extra: Any) -> None:
    """Write (atomically) the state of a run that trains ``modules``: each module's ``state_dict`` under its name,
    ``optimizer``, the :class:`LoopState` fields and ``extra``."""
    with atomic_output(path) as tmp:
        torch.save({**{k: m.state_dict() for k, m in modules.items()}, "optimizer": optimizer.state_dict(),
                    **extra, **state.to_dict()}, tmp)


def restore_modules_state(saved: Mapping[str, Any], modules: Mapping[str, torch.nn.Module],
                          optimizer: torch.optim.Optimizer) -> LoopState:
    """Load what :func:`save_modules_state` wrote into ``modules`` and ``optimizer``; returns the loop state."""
    for k, m in modules.items():
        m.load_state_dict(saved[k])
    optimizer.load_state_dict(saved["optimizer"])
    return LoopState.from_dict(saved)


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


def last_validation(history: list[dict[str, float]]) -> dict[str, float]:
    """The latest value of each ``val_*`` column of the history."""
    return {k: v for row in history for k, v in row.items() if k.startswith("val_")}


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


# ----------------------------------------------------------------------------------------------- the loop
@dataclass(frozen=True)
class LoopSettings:
    """How :func:`fit` runs.

    Attributes:
        steps_per_epoch: batches in an epoch. epochs: stop after this many (None: only ``total_steps`` ends it).
        total_steps: stop after this many steps (None: ``epochs * steps_per_epoch``). stop_at: stop (resumable)
            at this step, the schedule unchanged (0: off). time_limit_min: stop after this long (0: no limit).
        log_every: steps between history rows (the first step is always logged). checkpoint_every_min,
            checkpoint_every_steps: periodic saves inside an epoch (0 steps: off). save_every_epoch: also save
            when an epoch ends. max_grad_norm: gradient clipping.
        loss_name, rate_name: the history keys of the loss and of the samples per second.
    """

    steps_per_epoch: int
    epochs: int | None = None
    total_steps: int | None = None
    stop_at: int = 0
    time_limit_min: float = 0.0
    log_every: int = 20
    checkpoint_every_min: float = 5.0
    checkpoint_every_steps: int = 0
    save_every_epoch: bool = True
    max_grad_norm: float = 10.0
    loss_name: str = "loss"
    rate_name: str = "samples_per_s"

    def finished(self, st: LoopState) -> bool:
        """Whether the run is complete (its epochs or its steps done)."""
        total = self.total_steps if self.total_steps is not None else (
            None if self.epochs is None else self.epochs * self.steps_per_epoch)
        return (self.epochs is not None and st.epoch >= self.epochs) or (total is not None and st.step >= total)


def train_one_epoch(st: LoopState, batches: Iterable[B], settings: LoopSettings, *,
                    optimizer: torch.optim.Optimizer, params: list[torch.nn.Parameter], lr_at: Callable[[int], float],
                    step: Callable[[B], tuple[torch.Tensor, dict[str, float], int]],
                    must_stop: Callable[[], bool], save: Callable[[bool], None], clock: SaveClock,
                    on_step: Callable[[dict[str, float] | None], None] | None = None) -> None:
    """The steps of one epoch (or of what remains of it), in the manner of torchvision's ``train_one_epoch``.

    Each batch: the lr of the step (``lr_at(st.step)``), ``step(batch) -> (loss, extra history terms, samples)``,
    one clipped optimiser step, the counters, a history row every ``log_every`` steps, a periodic save when due.
    Returns early (``st`` saved by the caller) when ``must_stop()`` or the run is finished.

    Args:
        st: updated in place. batches: this epoch's, from ``st.step_in_epoch`` on.
        save: ``save(final)`` writes the state (and restarts ``clock``). on_step: called after each step with its
            history row (None when the step logged none): progress bars and log lines.
    """
    t = time.time()
    for batch in batches:
        set_lr(optimizer, lr_at(st.step))
        loss, terms, samples = step(batch)
        optimizer_step(optimizer, params, loss, settings.max_grad_norm)
        st.step += 1
        st.step_in_epoch += 1
        st.samples += samples
        dt = time.time() - t
        st.seconds += dt
        row = None
        if st.step % settings.log_every == 0 or st.step == 1:
            row = {"iteration": st.step, "epoch": st.epoch, "lr": optimizer.param_groups[0]["lr"],
                   settings.loss_name: loss.item(), **terms, settings.rate_name: samples / max(dt, 1e-9)}
            st.history.append(row)
        if on_step is not None:
            on_step(row)
        stopping = must_stop() or settings.finished(st)
        epoch_done = st.step_in_epoch >= settings.steps_per_epoch
        every = settings.checkpoint_every_steps
        # a periodic save, unless the caller saves now anyway (the run stops, or the epoch ends and it saves then)
        if not stopping and not (epoch_done and settings.save_every_epoch) and (
                clock.due() or (every and st.step % every == 0)):
            save(False)
        if stopping or epoch_done:
            return
        t = time.time()


def fit(st: LoopState, settings: LoopSettings, *, epoch_batches: Callable[[int, int], Iterable[B]],
        optimizer: torch.optim.Optimizer, params: list[torch.nn.Parameter], lr_at: Callable[[int], float],
        step: Callable[[B], tuple[torch.Tensor, dict[str, float], int]], save: Callable[[bool], None],
        validate: Callable[[], dict[str, float]] | None = None, set_training: Callable[[bool], None] | None = None,
        on_step: Callable[[dict[str, float] | None], None] | None = None) -> None:
    """Train from ``st`` until the run is finished (:meth:`LoopSettings.finished`), a SIGTERM / SIGINT arrives
    (the step in progress finishes), ``stop_at`` is reached or the time limit has passed; then save and return.

    Args:
        st: where the run is (a fresh :class:`LoopState` or a resumed one), updated in place.
        epoch_batches: (epoch, first batch) -> the batches of that epoch from that one on; a pure function of its
            arguments, so a resumed epoch replays exactly what remains.
        optimizer, params: what is trained. lr_at: step -> learning rate.
        step: a batch -> (loss, extra history terms, samples in it).
        save: ``save(final)`` writes the state (and whatever else the run keeps); ``final``: the run is complete.
        validate: the held-out metrics after each epoch (added to its last history row and printed).
        set_training: switches the trained modules to training (True) or evaluation (False) mode.
    """
    clock, t0 = SaveClock(settings.checkpoint_every_min), time.time()
    deadline = t0 + settings.time_limit_min * 60 if settings.time_limit_min else None
    with StopSignals() as stop:

        def must_stop() -> bool:
            if (deadline is not None and time.time() > deadline) or (settings.stop_at and st.step >= settings.stop_at):
                stop.requested = True
            return stop.requested

        saved_at: list[int] = []  # the step of the last save

        def save_now(final: bool) -> None:
            save(final)
            saved_at[:] = [st.step]
            clock.saved()

        while not settings.finished(st):
            if must_stop():  # before an epoch (a stop after a step is saved below): leave a state to resume
                if saved_at != [st.step]:
                    save_now(False)
                break
            if set_training is not None:
                set_training(True)
            train_one_epoch(st, epoch_batches(st.epoch, st.step_in_epoch), settings, optimizer=optimizer,
                            params=params, lr_at=lr_at, step=step, must_stop=must_stop, save=save_now,
                            clock=clock, on_step=on_step)
            if st.step_in_epoch >= settings.steps_per_epoch:
                if validate is not None:
                    if set_training is not None:
                        set_training(False)
                    v = validate()
                    if st.history:
                        st.history[-1].update(v)
                    print(f"epoch {st.epoch + 1}/{settings.epochs}: step {st.step}, train loss "
                          f"{st.history[-1][settings.loss_name]:.4f}, " + ", ".join(f"{k} {x:.3f}" for k, x in v.items())
                          + f", {time.time() - t0:.0f} s", flush=True)
                st.epoch += 1
                st.step_in_epoch = 0
            if settings.save_every_epoch or settings.finished(st) or stop.requested:
                save_now(settings.finished(st))
    if set_training is not None:
        set_training(False)


def index_batches(num_samples: int, batch_size: int, steps_per_epoch: int, seed: int
                  ) -> Callable[[int, int], Iterator[torch.Tensor]]:
    """The ``epoch_batches`` of cached samples: epoch ``e`` is a permutation of the ``num_samples`` indices seeded
    by ``seed * 1000 + e``, cut into ``steps_per_epoch`` batches of ``batch_size`` (1-D int64 tensors)."""

    def batches(epoch: int, start: int) -> Iterator[torch.Tensor]:
        perm = torch.randperm(num_samples, generator=torch.Generator().manual_seed(seed * 1000 + epoch))
        for s in range(start, steps_per_epoch):
            yield perm[s * batch_size:(s + 1) * batch_size]

    return batches
