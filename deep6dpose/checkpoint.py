"""Model checkpoints: one safetensors file with the weights and everything needed to use them.

The file holds the weights (fp16 or fp32) and, in the safetensors metadata, one JSON document with: the format
name and version, the :class:`~deep6dpose.config.ModelConfig`, the class list (``obj_id``, ``name``), the
``models_info`` of every object (diameter, extents, symmetries; mm), the default intrinsics ``K`` and image size,
and the training summary. Loading never executes code from the file: safetensors holds only tensors and strings,
and pickle files (``torch.save``) are refused with a message, not unpickled.

Resumable *training state* (optimiser, schedule, RNG) lives elsewhere: see :mod:`deep6dpose.train`.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import ModelConfig
from .errors import CheckpointError
from .fileio import atomic_output

FORMAT = "deep6dpose-checkpoint"
FORMAT_VERSION = 1
_META_KEY = "deep6dpose"


@dataclass
class Checkpoint:
    """Contents of a checkpoint file.

    Attributes:
        state_dict: model weights (float32 tensors after loading).
        config: the network's configuration.
        classes: ``[(obj_id, name), ...]``; class label ``i + 1`` is ``classes[i]``.
        models_info: obj_id -> BOP ``models_info.json`` entry (``diameter``, ``min_x`` ..., ``size_x`` ...,
            optional ``symmetries_discrete`` (list of 16 floats), ``symmetries_continuous``), mm.
        K: (3, 3) default intrinsics; image_size: (height, width) they belong to.
        summary: free-form training summary (iterations, images seen, data, timings, ``loss_history`` ...).
    """

    state_dict: dict[str, torch.Tensor]
    config: ModelConfig
    classes: list[tuple[int, str]]
    models_info: dict[int, dict[str, Any]]
    K: np.ndarray
    image_size: tuple[int, int]
    summary: dict[str, Any] = field(default_factory=dict)

    def metadata(self) -> dict[str, Any]:
        """The JSON document stored beside the weights."""
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "config": self.config.to_dict(),
            "classes": [{"obj_id": int(o), "name": str(n)} for o, n in self.classes],
            "models_info": {str(k): _jsonable(v) for k, v in self.models_info.items()},
            "K": np.asarray(self.K, dtype=float).reshape(3, 3).tolist(),
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "summary": _jsonable(self.summary),
        }


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def save_checkpoint(path: str | os.PathLike, ckpt: Checkpoint, dtype: torch.dtype = torch.float16) -> None:
    """Write ``ckpt`` atomically (temporary file + rename) as safetensors, weights stored as ``dtype``.

    Floating-point tensors are stored as ``dtype`` (fp16 halves the file; outputs change by ~1e-3 relative);
    integer tensors are kept as they are.
    """
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {
        k: (v.detach().to("cpu", dtype) if v.is_floating_point() else v.detach().cpu()).contiguous()
        for k, v in ckpt.state_dict.items()
    }
    meta = {_META_KEY: json.dumps(ckpt.metadata())}
    with atomic_output(path) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def _sniff(path: Path) -> None:
    """Refuse what is not a safetensors file, with a message saying what it is instead."""
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(9)
        if len(head) < 8:
            raise CheckpointError(f"{path}: file is empty or truncated ({size} bytes): not a deep6dpose checkpoint")
        # A safetensors file is an 8-byte little-endian header length, then the JSON header ("{"). Only when that
        # layout is absent do the pickle signatures count: a header of 0x..80 bytes also starts with 0x80.
        looks_safetensors = head[8:9] == b"{"
        if not looks_safetensors and (head[:2] == b"PK" or head[:1] == b"\x80"):
            raise CheckpointError(
                f"{path}: this is a PyTorch pickle file (torch.save). Pickles can run code when loaded, so "
                "deep6dpose only loads .safetensors checkpoints written by deep6dpose.checkpoint.save_checkpoint"
            )
        (n,) = struct.unpack("<Q", head[:8])
        f.seek(8)
        if n <= 0 or n > 100_000_000 or 8 + n > size:
            raise CheckpointError(f"{path}: not a safetensors file, or truncated (header of {n} bytes, file of {size})")
        try:
            header = json.loads(f.read(n))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise CheckpointError(f"{path}: not a safetensors file (its header is not JSON)") from None
    ends = [v["data_offsets"][1] for k, v in header.items() if k != "__metadata__" and isinstance(v, dict)]
    if ends and 8 + n + max(ends) > size:
        raise CheckpointError(f"{path}: truncated: {size} bytes, the header promises {8 + n + max(ends)}")
    if _META_KEY not in header.get("__metadata__", {}):
        raise CheckpointError(f"{path}: a safetensors file, but not a deep6dpose checkpoint (no '{_META_KEY}' metadata)")


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint's JSON document (config, classes, models_info, K, summary) without loading the weights.

    Raises:
        CheckpointError: missing, truncated, pickle, foreign or newer-format files.
    """
    path = Path(path)
    _sniff(path)
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = json.loads(f.metadata()[_META_KEY])
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"{path}: cannot read the checkpoint: {e}") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if int(meta.get("format_version", -1)) > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format version {meta.get('format_version')} is newer than this deep6dpose "
            f"(reads up to {FORMAT_VERSION}): upgrade deep6dpose"
        )
    for key in ("config", "classes", "models_info", "K", "image_size"):
        if key not in meta:
            raise CheckpointError(f"{path}: metadata lacks {key!r}")
    return meta


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read a checkpoint safely (no code execution); weights come back as float32.

    Raises:
        CheckpointError: the file is missing, truncated, a pickle, foreign, or from an incompatible version.
    """
    from safetensors.torch import load_file

    meta = read_metadata(path)
    try:
        tensors = load_file(str(path))
    except Exception as e:
        raise CheckpointError(f"{path}: cannot read the weights: {e}") from None
    state = {k: v.float() if v.is_floating_point() else v for k, v in tensors.items()}
    try:
        classes = [(int(c["obj_id"]), str(c["name"])) for c in meta["classes"]]
        K = np.asarray(meta["K"], dtype=np.float64).reshape(3, 3)
        models_info = {int(k): v for k, v in meta["models_info"].items()}
        image_size = (int(meta["image_size"][0]), int(meta["image_size"][1]))
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: malformed metadata ({e})") from None
    _check_class_count(path, state, classes)
    return Checkpoint(
        state_dict=state,
        config=ModelConfig.from_dict(meta["config"]),
        classes=classes,
        models_info=models_info,
        K=K,
        image_size=image_size,
        summary=meta.get("summary", {}),
    )


# The classifier's bias has one entry per class plus background: the weights' own class count.
_CLASS_TENSOR = "roi_heads.box_predictor.cls_score.bias"


def _check_class_count(path: Path | str, state: dict[str, torch.Tensor], classes: list[tuple[int, str]]) -> None:
    """Refuse a file whose class list and classifier weights disagree (an edited or mixed-up checkpoint), before
    a network is built for it."""
    t = state.get(_CLASS_TENSOR)
    if t is not None and t.ndim == 1 and t.shape[0] - 1 != len(classes):
        raise CheckpointError(
            f"{path}: the weights do not fit the metadata: they are for {t.shape[0] - 1} classes, the metadata "
            f"lists {len(classes)} (obj_ids {[o for o, _ in classes]})"
        )


def model_from_checkpoint(ckpt: Checkpoint) -> torch.nn.Module:
    """Build the network of a checkpoint and load its weights (strict: shapes must match the class count).

    Raises:
        CheckpointError: tensors missing, unexpected or of another shape than the configured network's; the
            message counts each kind and names the first of each.
    """
    from .model import build_model

    model = build_model(ckpt.config.replace(backbone_weights=None), num_classes=len(ckpt.classes))
    try:
        model.load_state_dict(ckpt.state_dict, strict=True)
    except RuntimeError:
        # torch's message lists every key (hundreds of lines for a foreign file): summarise it in one line
        want = model.state_dict()
        missing = [k for k in want if k not in ckpt.state_dict]
        unexpected = [k for k in ckpt.state_dict if k not in want]
        reshaped = [k for k in want if k in ckpt.state_dict and tuple(want[k].shape) != tuple(ckpt.state_dict[k].shape)]
        parts = [f"{len(v)} {what} (first: {v[0]})" for what, v in
                 (("missing", missing), ("unexpected", unexpected), ("of another shape", reshaped)) if v]
        raise CheckpointError(
            f"checkpoint weights do not fit a {ckpt.config.name!r} network with {len(ckpt.classes)} classes: "
            f"tensors {'; '.join(parts) or 'incompatible'}"
        ) from None
    return model
