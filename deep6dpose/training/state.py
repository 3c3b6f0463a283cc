"""A training run's folder and its resumable state file, checked before use.

:func:`check_run_folder`: a folder that already holds a run is neither continued nor replaced silently.
:func:`load_train_state`: a ``--resume`` file that is not what ``deep6dpose-train`` wrote (random bytes, text,
a truncated or empty file, a foreign dictionary, a state of another network) is a :class:`CheckpointError` that
says what the file is and what was expected, never a raw traceback. Loading is ``weights_only`` (no pickled
code runs).
"""

from __future__ import annotations

import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from deep6dpose.errors import CheckpointError, InputError

STATE_KEYS = ("model", "optimizer", "iteration", "epoch", "batch_in_epoch", "history", "images_seen",
              "train_seconds", "torch_rng", "py_rng")
EXPECTED = "a training state saved by deep6dpose-train (torch.save of a dict with 'model', 'optimizer', 'iteration', ...)"


def check_run_folder(out: Path, state_file: str, resume: bool, overwrite: bool) -> None:
    """Refuse to start a run in ``out`` when it already holds one (``state_file``) unless ``resume`` continues it
    or ``overwrite`` replaces it; refuse both at once.

    Raises:
        InputError: naming the folder and the two flags.
    """
    if resume and overwrite:
        raise InputError("--resume and --overwrite exclude each other: continue the run or replace it")
    if not resume and not overwrite and (Path(out) / state_file).exists():
        raise InputError(f"--out {out}: the folder already holds a training run ({state_file}); pass --resume to "
                         "continue it or --overwrite to replace it")


def _describe(data: bytes) -> str:
    """What a file that is no PyTorch archive looks like, for the message."""
    if not data:
        return "an empty file"
    try:
        data[:4096].decode("utf-8")
        return "a text file"
    except UnicodeDecodeError:
        return f"a binary file that is no PyTorch archive (it starts {data[:8].hex(' ')})"


def load_train_state(path: Path | str) -> dict:
    """Read and check a ``--resume`` state file.

    Args:
        path: the state file (``train_state.pt``).
    Returns:
        the state dict (every key of :data:`STATE_KEYS`).
    Raises:
        CheckpointError: naming the file, what it is and what was expected.
    """
    import torch

    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError as e:
        raise CheckpointError(f"--resume {path}: cannot read the file ({e.strerror or e})") from None
    if head[:4] == b"PK\x03\x04" and not zipfile.is_zipfile(path):
        raise CheckpointError(f"--resume {path}: a truncated or corrupt PyTorch archive (no zip directory at its "
                              f"end), not {EXPECTED}")
    if not head or not zipfile.is_zipfile(path):
        raise CheckpointError(f"--resume {path}: {_describe(head)}, not {EXPECTED}")
    try:
        st = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:  # a zip archive holding what weights_only refuses (e.g. code)
        raise CheckpointError(f"--resume {path}: a PyTorch file holding more than tensors and plain values "
                              f"({str(e).splitlines()[0][:200]}), not {EXPECTED}") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as e:
        raise CheckpointError(f"--resume {path}: a truncated or corrupt PyTorch archive "
                              f"({str(e).splitlines()[0][:200]}), not {EXPECTED}") from None
    if not isinstance(st, dict):
        raise CheckpointError(f"--resume {path}: a PyTorch file holding a {type(st).__name__}, not {EXPECTED}")
    missing = [k for k in STATE_KEYS if k not in st]
    if missing:
        raise CheckpointError(f"--resume {path}: a PyTorch file holding a dict without {missing} (its keys: "
                              f"{sorted(map(str, st))[:12]}), not {EXPECTED}")
    if not isinstance(st["model"], Mapping) or not isinstance(st["optimizer"], Mapping):
        raise CheckpointError(f"--resume {path}: 'model' and 'optimizer' must be state dicts, not {EXPECTED}")
    for k in ("iteration", "epoch", "batch_in_epoch", "images_seen"):
        if not isinstance(st[k], int) or isinstance(st[k], bool) or st[k] < 0:
            raise CheckpointError(f"--resume {path}: '{k}' must be a non-negative integer, got {st[k]!r:.40}")
    return st


def restore(path: Path | str, st: Mapping[str, Any], model: Any, optimizer: Any,
            config: Mapping[str, Any] | None = None) -> None:
    """Load a checked state's weights into ``model`` and ``optimizer``; a mismatch (a state of another network)
    is a :class:`CheckpointError` naming the file and, given this run's ``config`` (``ModelConfig.to_dict()``),
    the config fields in which the state's differs."""
    try:
        model.load_state_dict(st["model"])
        optimizer.load_state_dict(st["optimizer"])
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        first = " ".join(str(e).strip().splitlines()[:2])[:300]
        saved = st.get("config")
        differ = ""
        if config is not None and isinstance(saved, Mapping):
            keys = sorted(k for k in set(saved) | set(config) if saved.get(k) != config.get(k))
            differ = f"; it was saved with another network config (fields {keys[:8]} differ)" if keys else ""
        raise CheckpointError(f"--resume {path}: its weights do not fit this run's network ({first}){differ}; "
                              "expected a state of the same --config and --set") from None
