"""The training engine on a small linear model: a run stopped and resumed from its saved state ends where an
uninterrupted one does, saves come when they are due, the epoch's validation lands in the history, and the lr
schedule is the one named."""

from __future__ import annotations

import copy

import pytest
import torch

from deep6dpose.training.engine import (LoopSettings, LoopState, fit, index_batches, lr_factor,
                                        restore_modules_state, save_modules_state)

N, BATCH = 24, 4  # 6 steps per epoch


def _problem():
    torch.manual_seed(0)
    x = torch.randn(N, 3)
    y = x @ torch.tensor([[1.0], [-2.0], [0.5]]) + 0.1 * torch.randn(N, 1)
    model = torch.nn.Linear(3, 1)
    opt = torch.optim.AdamW(model.parameters(), lr=0.05)
    return x, y, model, opt


def _run(st: LoopState, model, opt, x, y, settings: LoopSettings, saves: list, validate=None):
    def step(idx):
        loss = torch.nn.functional.mse_loss(model(x[idx]), y[idx])
        return loss, {"loss_extra": 2 * loss.item()}, len(idx)

    fit(st, settings, epoch_batches=index_batches(N, BATCH, N // BATCH, seed=3), optimizer=opt,
        params=list(model.parameters()), lr_at=lambda s: 0.05 * lr_factor(s, 18, [], 2, "cosine"), step=step,
        save=lambda final: saves.append((st.step, final, copy.deepcopy(st.to_dict()),
                                         copy.deepcopy(model.state_dict()), copy.deepcopy(opt.state_dict()))),
        validate=validate, set_training=model.train)


def test_a_stopped_run_resumed_from_its_state_ends_where_an_uninterrupted_one_does():
    settings = LoopSettings(steps_per_epoch=N // BATCH, epochs=3, log_every=1, checkpoint_every_min=60)
    x, y, model, opt = _problem()
    full_saves: list = []
    full = LoopState()
    _run(full, model, opt, x, y, settings, full_saves)
    assert (full.epoch, full.step, full.step_in_epoch, full.samples) == (3, 18, 0, 18 * BATCH)
    assert [s[:2] for s in full_saves] == [(6, False), (12, False), (18, True)]  # one save per epoch, the last final

    x, y, model, opt = _problem()
    saves: list = []
    stopped = LoopState()
    _run(stopped, model, opt, x, y, LoopSettings(**{**settings.__dict__, "stop_at": 8}), saves)
    assert stopped.step == 8 and stopped.step_in_epoch == 2 and saves[-1][:2] == (8, False)
    _, _, state, weights, opt_state = saves[-1]
    x, y, model, opt = _problem()  # a new process: fresh objects, then the saved state
    model.load_state_dict(weights)
    opt.load_state_dict(opt_state)
    resumed = LoopState.from_dict(state)
    _run(resumed, model, opt, x, y, settings, [])
    assert resumed.step == 18
    torch.testing.assert_close(model.state_dict(), full_saves[-1][3], rtol=0, atol=0)
    assert [h["loss"] for h in resumed.history] == pytest.approx([h["loss"] for h in full.history], rel=0, abs=0)


def test_validation_ends_each_epoch_and_periodic_saves_come_every_n_steps(capsys):
    x, y, model, opt = _problem()
    saves: list = []
    st = LoopState()
    settings = LoopSettings(steps_per_epoch=N // BATCH, epochs=2, log_every=4, checkpoint_every_min=60,
                            checkpoint_every_steps=4)
    _run(st, model, opt, x, y, settings, saves, validate=lambda: {"val_loss": 0.25})
    assert [s[:2] for s in saves] == [(4, False), (6, False), (8, False), (12, True)]
    assert [h["iteration"] for h in st.history] == [1, 4, 8, 12]  # the first step and every 4th
    ends = [h for h in st.history if "val_loss" in h]  # an epoch's validation joins its last row
    assert [h["iteration"] for h in ends] == [4, 12] and {"loss_extra", "lr", "samples_per_s"} <= set(ends[0])
    assert "epoch 2/2: step 12" in capsys.readouterr().out
    assert not model.training  # evaluation mode after the run


def test_a_time_limit_stops_and_saves_a_resumable_state():
    x, y, model, opt = _problem()
    saves: list = []
    st = LoopState()
    _run(st, model, opt, x, y, LoopSettings(steps_per_epoch=N // BATCH, epochs=3, time_limit_min=1e-9), saves)
    assert st.step == 0 and saves and saves[-1][:2] == (0, False)


def test_module_state_round_trip(tmp_path):
    x, y, model, opt = _problem()
    st = LoopState(epoch=1, step=7, step_in_epoch=1, seconds=2.5, samples=28, history=[{"iteration": 1, "loss": 1.0}])
    save_modules_state(tmp_path / "s.pt", {"head": model}, opt, st, tag="x")
    saved = torch.load(tmp_path / "s.pt", weights_only=True)
    assert saved["tag"] == "x" and saved["step"] == 7
    other = torch.nn.Linear(3, 1)
    back = restore_modules_state(saved, {"head": other}, torch.optim.AdamW(other.parameters()))
    assert back == st
    torch.testing.assert_close(other.state_dict(), model.state_dict())
    del saved["samples"]  # a state of an older version
    assert LoopState.from_dict(saved).samples == 0


def test_the_lr_schedules():
    assert lr_factor(0, 100, [], 10, "cosine") == pytest.approx(0.1)  # warm-up over the cosine's start
    assert lr_factor(9, 100, [], 10, "cosine_after_warmup") == 1.0
    assert lr_factor(55, 100, [], 10, "cosine_after_warmup") == pytest.approx(0.5)  # half way after the warm-up
    assert lr_factor(60, 100, [0.5], 0, "step") == pytest.approx(0.1)
    with pytest.raises(ValueError, match="unknown lr schedule 'linear'"):
        lr_factor(0, 10, [], 0, "linear")
