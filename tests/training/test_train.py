"""Training CLI: outputs, exact resume after SIGKILL, and DistributedDataParallel on gloo with 2 processes."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from conftest import make_tiny_bop
from deep6dpose.inference.predictor import Predictor
from deep6dpose.cli.common import options_record
from deep6dpose.model.provenance import portable_path, portable_summary
from deep6dpose.cli.train import main, parse_args
from deep6dpose.training.train import EpochSampler
from deep6dpose.training.engine import lr_factor

COMMON = ["--iterations", "{n}", "--batch-size", "1", "--workers", "0", "--threads", "1", "--log-every", "1",
          "--no-progress", "--min-visib-fract", "0", "--warmup", "2", "--seed", "3",
          "--set", "backbone_weights=null", "--set", "pose_fc=[64,64,32]", "--set", "box_head_dim=64"]


def args(data: Path, out: Path, n: int, *extra: str) -> list[str]:
    return ["--data", str(data), "--out", str(out)] + [a.format(n=n) for a in COMMON] + list(extra)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_tiny_bop(tmp_path_factory.mktemp("train") / "tiny").root


def test_a_few_steps_write_a_usable_checkpoint_and_history(data: Path, tmp_path: Path, capsys):
    out = tmp_path / "run"
    assert main(args(data, out, 4)) == 0
    printed = capsys.readouterr().out  # --no-progress: plain progress lines for logs instead of a bar
    assert "iteration 1/4: loss " in printed and f"checkpoint: {out / 'model.safetensors'}" in printed
    for f in ("model.safetensors", "train_state.pt", "history.csv", "loss_curves.png"):
        assert (out / f).is_file(), f
    rows = list(csv.DictReader(open(out / "history.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]
    assert {"loss", "loss_pose", "loss_mask", "img_per_s"} <= set(rows[0])
    p = Predictor.from_checkpoint(out / "model.safetensors", device="cpu")
    assert [o for o, _ in p.classes] == [1, 2, 3]
    assert p.summary["iterations"] == 4 and len(p.summary["loss_history"]["loss"]) == 4
    # the typed options are stored as parsed (the recipe of a checkpoint can be read back from it)
    assert p.summary["options"] == portable_summary(options_record(parse_args(args(data, out, 4))))
    assert p.summary["options"]["set"][-1] == "box_head_dim=64" and p.summary["options"]["iterations"] == 4
    assert main(args(data, tmp_path / "other", 4, "--resume")) == 2  # nothing to resume: one clear error
    # fine-tuning from it keeps what the starting checkpoint had been trained with
    assert main(args(data, tmp_path / "tuned", 2, "--init", str(out / "model.safetensors"))) == 0
    init = Predictor.from_checkpoint(tmp_path / "tuned" / "model.safetensors", device="cpu").summary["init"]
    assert init["from"] == portable_path(str(out / "model.safetensors")) and init["iterations"] == 4 and "loss_history" not in init


def _state(out: Path) -> dict:
    return torch.load(out / "train_state.pt", weights_only=True)


def test_resume_after_sigkill_reaches_the_same_state(data: Path, tmp_path: Path):
    n = 12
    a, b = tmp_path / "a", tmp_path / "b"
    cmd = [sys.executable, "-m", "deep6dpose.cli.train"]
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    subprocess.run(cmd + args(data, a, n, "--checkpoint-every-iters", "3"), check=True, env=env, timeout=300)
    proc = subprocess.Popen(cmd + args(data, b, n, "--checkpoint-every-iters", "3"), env=env)
    deadline = time.time() + 240
    while not (b / "train_state.pt").exists() and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    killed_at = _state(b)["iteration"]
    assert 0 < killed_at < n
    subprocess.run(cmd + args(data, b, n, "--checkpoint-every-iters", "3", "--resume"), check=True, env=env, timeout=300)
    sa, sb = _state(a), _state(b)
    assert sa["iteration"] == sb["iteration"] == n
    for k in sa["model"]:
        assert torch.equal(sa["model"][k], sb["model"][k]), k
    assert [h["loss"] for h in sa["history"]] == [h["loss"] for h in sb["history"]]


def test_ddp_on_gloo_with_two_processes(data: Path, tmp_path: Path):
    torchrun = shutil.which("torchrun", path=os.path.dirname(sys.executable))
    assert torchrun, "torchrun comes with torch"
    out = tmp_path / "ddp"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    r = subprocess.run([torchrun, "--standalone", "--nproc_per_node", "2", "-m", "deep6dpose.cli.train"] + args(data, out, 3),
                       env=env, timeout=300, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    st = _state(out)
    assert st["iteration"] == 3 and st["images_seen"] == 6  # 2 processes x 1 image x 3 iterations
    p = Predictor.from_checkpoint(out / "model.safetensors", device="cpu")
    assert p.summary["processes"] == 2


def test_epoch_sampler_is_a_pure_function_and_splits_ranks():
    full = EpochSampler(10, seed=1, epoch=2, rank=0, world=1, batch_size=2, start_batch=0).indices
    assert full == EpochSampler(10, 1, 2, 0, 1, 2, 0).indices and sorted(full) == list(range(10))
    assert EpochSampler(10, 1, 2, 0, 1, 2, 3).indices == full[6:]
    r0 = EpochSampler(10, 1, 2, 0, 2, 2, 0).indices
    r1 = EpochSampler(10, 1, 2, 1, 2, 2, 0).indices
    assert not set(r0) & set(r1) and len(r0) == len(r1) == 4


def test_lr_schedule_follows_the_paper_steps():
    total = 350_000
    assert lr_factor(100_000, total, [150 / 350], 0, "step") == 1.0
    assert lr_factor(150_000, total, [150 / 350], 0, "step") == pytest.approx(0.1)
    assert lr_factor(0, total, [0.5], 10, "step") == pytest.approx(0.1)
    assert lr_factor(total, total, [], 0, "cosine") == pytest.approx(0.0)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_the_process_group_saves_before_stopping(data: Path, tmp_path: Path, sig):
    """A scheduler's SIGTERM or a terminal's Ctrl-C reaches the DataLoader workers too; the run must still save
    and exit 0."""
    out = tmp_path / "int"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    cmd = [sys.executable, "-m", "deep6dpose.cli.train"] + args(data, out, 400, "--checkpoint-every-iters", "2")
    cmd[cmd.index("--workers") + 1] = "1"
    proc = subprocess.Popen(cmd, env=env, start_new_session=True)
    deadline = time.time() + 240
    while not (out / "train_state.pt").exists() and time.time() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, sig)
    assert proc.wait(timeout=120) == 0
    st = _state(out)
    assert 2 <= st["iteration"] < 400


def test_freeze_parameters_keeps_the_named_parameters_fixed() -> None:
    from deep6dpose.model.config import get_config
    from deep6dpose.errors import InputError
    from deep6dpose.model.network import build_model
    from deep6dpose.training.train import freeze_parameters

    model = build_model(get_config("fast").replace(backbone_weights=None), num_classes=2)
    trainable_before = {n for n, p in model.named_parameters() if p.requires_grad}
    n = freeze_parameters(model, ["backbone.", "roi_heads.pose_"])
    assert n > 0
    for name, p in model.named_parameters():
        if name.startswith(("backbone.", "roi_heads.pose_")):
            assert not p.requires_grad, name
        else:
            assert p.requires_grad == (name in trainable_before), name
    assert any(p.requires_grad for name, p in model.named_parameters() if name.startswith("roi_heads.box_"))
    with pytest.raises(InputError, match="matches no parameter"):
        freeze_parameters(model, ["backbone_typo."])


def test_stop_at_saves_a_resumable_state_on_the_full_schedule(data: Path, tmp_path: Path):
    """``--stop-at N`` ends the run at iteration N with the lr of the whole ``--iterations`` schedule, and
    ``--resume`` goes on to the end: the same history as an uninterrupted run."""
    out = tmp_path / "stopped"
    assert main(args(data, out, 6, "--stop-at", "3")) == 0
    assert _state(out)["iteration"] == 3
    rows = list(csv.DictReader(open(out / "history.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert main(args(data, out, 6, "--resume")) == 0
    full = tmp_path / "full"
    assert main(args(data, full, 6)) == 0
    a = list(csv.DictReader(open(out / "history.csv")))
    b = list(csv.DictReader(open(full / "history.csv")))
    assert [int(r["iteration"]) for r in a] == list(range(1, 7))
    assert [float(r["lr"]) for r in a] == [float(r["lr"]) for r in b]


@pytest.mark.parametrize("module", ["deep6dpose.cli.train", "deep6dpose.cli.pose_stage", "deep6dpose.cli.coords_stage"])
def test_each_training_cli_parses_into_its_typed_options(module: str):
    """Every flag is a field of the command's options dataclass and back (parse_options refuses a drift)."""
    import argparse
    import dataclasses
    import importlib

    mod = importlib.import_module(module)
    argv = ["--data", "D", "--out", "O"] + ([] if module.endswith("train") else ["--checkpoint", "C"])
    opts = mod.parse_args(argv)
    assert dataclasses.is_dataclass(opts) and not isinstance(opts, argparse.Namespace)
    fields = {f.name: f for f in dataclasses.fields(opts)}
    for name, f in fields.items():  # the dataclass defaults are the parser's
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        if name not in ("data", "out", "checkpoint"):
            assert getattr(opts, name) == default, name
    assert opts.data == ["D"] and opts.out == "O"


def test_qat_fine_tune_writes_an_int8_checkpoint(data: Path, tmp_path: Path, capsys):
    """--qat fine-tunes a float checkpoint quantisation-aware: the activation ranges are fixed at the stated
    fraction, the checkpoint says what it is and loads as an int8 network, and it can be fine-tuned further."""
    from deep6dpose.model import quantize

    base = tmp_path / "float"
    assert main(args(data, base, 2)) == 0
    assert main(args(data, tmp_path / "none", 2, "--qat")) == 2  # nothing to quantise: one clear error
    assert "--init" in capsys.readouterr().err
    out = tmp_path / "qat"
    assert main(args(data, out, 4, "--init", str(base / "model.safetensors"), "--qat",
                     "--qat-freeze-observers", "0.5")) == 0
    assert "iteration 2: activation ranges of " in capsys.readouterr().out
    p = Predictor.from_checkpoint(out / "model.safetensors", device="cpu", int8="emulate")
    assert p.config.quantization == "qat_int8" and p.summary["quantization"]["scheme"] == "qat_int8"
    fqs = quantize._fake_quantizers(p.model)
    assert fqs and all(int(fq.observer_enabled) == 0 for fq in fqs)  # the ranges int8 will use, fixed
    if quantize.int8_unavailable_reason() is None:
        assert not quantize.is_qat(Predictor.from_checkpoint(out / "model.safetensors", device="cpu").model)
    again = tmp_path / "qat2"
    assert main(args(data, again, 1, "--init", str(out / "model.safetensors"))) == 0  # stays int8
    assert Predictor.from_checkpoint(again / "model.safetensors", device="cpu",
                                     int8="emulate").config.quantization == "qat_int8"
