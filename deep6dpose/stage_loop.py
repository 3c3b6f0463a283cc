"""The training loop of the stages that train one branch on cached RoI features (``deep6dpose-pose-stage``,
``deep6dpose-coords-stage``): epochs of shuffled mini-batches, the lr set per step, gradient clipping, history
rows, periodic atomic saves, a validation after each epoch, SIGTERM / SIGINT / a time limit stopping cleanly.

Each stage supplies what differs: the loss of a batch, the validation, the save and the lr at a step. The state
``st`` (``epoch``, ``step``, ``step_in_epoch``, ``seconds``, ``history``) is the stage's own, saved by its ``save``
and restored on ``--resume``, so a resumed run continues exactly where the state was saved.
"""

from __future__ import annotations

import signal
import time
from typing import Any, Callable

import torch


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
    stop = {"flag": False}
    previous = {sig: signal.signal(sig, lambda *_: stop.__setitem__("flag", True))
                for sig in (signal.SIGTERM, signal.SIGINT)}
    history = st["history"]
    last_save, t0 = time.time(), time.time()
    deadline = t0 + time_limit_min * 60 if time_limit_min else None
    try:
        while st["epoch"] < epochs and not stop["flag"]:
            perm = torch.randperm(num_samples, generator=torch.Generator().manual_seed(seed * 1000 + st["epoch"]))
            set_training(True)
            while st["step_in_epoch"] < steps_per_epoch and not stop["flag"]:
                if deadline is not None and time.time() > deadline:
                    stop["flag"] = True
                    break
                t_step = time.time()
                s = st["step_in_epoch"] * batch_size
                for g in optimizer.param_groups:
                    g["lr"] = lr_at(st["step"])
                loss, terms = batch_loss(perm[s:s + batch_size])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, 10.0)
                optimizer.step()
                st["step"] += 1
                st["step_in_epoch"] += 1
                st["seconds"] += time.time() - t_step
                if st["step"] % log_every == 0 or st["step"] == 1:
                    history.append({"iteration": st["step"], "epoch": st["epoch"],
                                    "lr": optimizer.param_groups[0]["lr"], loss_name: loss.item(), **terms,
                                    "samples_per_s": batch_size / max(time.time() - t_step, 1e-9)})
                if time.time() - last_save > checkpoint_every_min * 60:
                    save()
                    last_save = time.time()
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
            last_save = time.time()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    set_training(False)
