"""deep6dpose-train's run folder and --resume state: a folder holding a run is not replaced silently, and a bad
state file says what it is and what was expected."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import pytest
import torch

from deep6dpose.errors import CheckpointError, InputError
from deep6dpose.training.state import check_run_folder, load_train_state, restore


def _state(model: torch.nn.Module, config: dict | None = None) -> dict:
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    return {"model": model.state_dict(), "optimizer": opt.state_dict(), "iteration": 3, "epoch": 0,
            "batch_in_epoch": 3, "history": [], "images_seen": 3, "train_seconds": 1.0,
            "torch_rng": torch.get_rng_state(), "py_rng": [3, [0] * 625, None], "config": config or {"width": 3}}


def test_a_run_folder_is_neither_replaced_nor_continued_silently(tmp_path):
    from deep6dpose.cli.train import main

    out = tmp_path / "run"
    out.mkdir()
    (out / "train_state.pt").write_bytes(b"a run")
    check_run_folder(tmp_path / "new", "train_state.pt", False, False)  # a new folder: fine
    check_run_folder(out, "train_state.pt", True, False)
    check_run_folder(out, "train_state.pt", False, True)
    with pytest.raises(InputError, match=r"already holds a training run .*--resume .*--overwrite"):
        check_run_folder(out, "train_state.pt", False, False)
    with pytest.raises(InputError, match="exclude each other"):
        check_run_folder(out, "train_state.pt", True, True)
    # The command: exit 2 with one line, the state untouched.
    assert main(["--data", str(tmp_path / "no_data"), "--out", str(out)]) == 2
    assert (out / "train_state.pt").read_bytes() == b"a run"


def _bad_states(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    good = tmp_path / "good.pt"
    torch.save(_state(torch.nn.Linear(3, 2)), good)
    cases = {
        "random bytes": (os.urandom(4096), "a binary file that is no PyTorch archive"),
        "text": (b"iteration: 3\nmodel: resnet\n" * 20, "a text file"),
        "truncated": (good.read_bytes()[:-300], "a truncated or corrupt PyTorch archive"),
        "empty": (b"", "an empty file"),
        "pickle": (pickle.dumps({"model": 1}), "a binary file that is no PyTorch archive"),
    }
    out = {}
    for name, (data, what) in cases.items():
        p = tmp_path / f"{name.replace(' ', '_')}.pt"
        p.write_bytes(data)
        out[name] = (p, what)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3), "step": 5}, foreign)
    out["foreign dict"] = (foreign, "a PyTorch file holding a dict without ['model', 'optimizer'")
    return out


@pytest.mark.parametrize("case", ["random bytes", "text", "truncated", "empty", "pickle", "foreign dict"])
def test_a_bad_state_file_says_what_it_is_and_what_was_expected(case, tmp_path):
    path, what = _bad_states(tmp_path)[case]
    with pytest.raises(CheckpointError) as e:
        load_train_state(path)
    msg = str(e.value)
    assert msg.startswith(f"--resume {path}: {what}"), msg
    assert "not a training state saved by deep6dpose-train" in msg and "\n" not in msg


def test_a_state_of_another_network_names_the_config_fields_that_differ(tmp_path):
    path = tmp_path / "other.pt"
    torch.save(_state(torch.nn.Linear(4, 2), {"width": 4}), path)
    st = load_train_state(path)
    model = torch.nn.Linear(3, 2)
    with pytest.raises(CheckpointError, match=r"do not fit this run's network .*fields \['width'\] differ"):
        restore(path, st, model, torch.optim.SGD(model.parameters(), lr=0.1), {"width": 3})
    good = tmp_path / "good.pt"
    torch.save(_state(model), good)
    restore(good, load_train_state(good), model, torch.optim.SGD(model.parameters(), lr=0.1), {"width": 3})
