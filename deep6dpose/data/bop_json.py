"""BOP JSON files, common part: atomic writes, reading a document, and the checks every BOP loader uses.

:func:`save_json` and :func:`load_json` read and write one document; the private helpers check a loaded
document's fields (integer keys, number lists, required fields) and raise :class:`deep6dpose.errors.BOPFormatError`
naming the file and the field at fault. Used by :mod:`deep6dpose.data.bop_models` and
:mod:`deep6dpose.data.bop_scene`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from deep6dpose import limits
from deep6dpose.fileio import atomic_write_bytes, check_path_name, json_value, parse_json
from deep6dpose.errors import BOPFormatError

PathLike = str | os.PathLike

# ----------------------------------------------------------------------------------------------------------------
# Atomic writes and JSON helpers
# ----------------------------------------------------------------------------------------------------------------


def save_json(path: PathLike, content: Mapping | list) -> None:
    """Save a dict or list as JSON like bop_toolkit does: one top-level entry per line, atomically.

    Top-level keys are sorted numerically when they are integers (im_id, obj_id), so files diff cleanly.
    """
    content = json_value(content)
    if isinstance(content, dict):
        keys = sorted(content, key=lambda k: (0, int(k)) if str(k).lstrip("-").isdigit() else (1, str(k)))
        lines = [f"  {json.dumps(str(k))}: {json.dumps(content[k], sort_keys=True)}" for k in keys]
        text = "{\n" + ",\n".join(lines) + "\n}\n" if lines else "{}\n"
    elif isinstance(content, list):
        lines = [f"  {json.dumps(v, sort_keys=True)}" for v in content]
        text = "[\n" + ",\n".join(lines) + "\n]\n" if lines else "[]\n"
    else:
        raise TypeError(f"save_json: expected a dict or list, got {type(content).__name__}")
    atomic_write_bytes(path, text.encode("utf-8"))


def load_json(path: PathLike) -> Any:
    """Load a JSON file; a missing, unreadable or unparsable file (nesting too deep for the parser included)
    raises :class:`BOPFormatError` naming it."""
    path = check_path_name(path, BOPFormatError)
    return parse_json(read_checked_bytes(path, "MAX_JSON_BYTES"), str(path), BOPFormatError)


def read_checked_bytes(path: Path, limit: str, what: str = "file") -> bytes:
    """The bytes of a dataset file, its size checked (``stat``) against the setting ``limit`` of
    :mod:`deep6dpose.limits` before it is read; a missing, too large or unreadable file raises
    :class:`BOPFormatError` naming it (``what``: the kind of file, for the message)."""
    if not path.is_file():
        raise BOPFormatError(f"{path}: {what} not found")
    limits.check_file_size(path, limit, BOPFormatError)
    try:
        return path.read_bytes()
    except OSError as e:
        raise BOPFormatError(f"{path}: cannot read the file ({e.strerror or e})") from None


_READ: Any = object()  # a loader's ``content`` default: read the file at ``path``


def _document(path: Path, content: Any) -> Any:
    """The JSON document a loader validates: ``content`` when the caller already parsed it (an upload, named by
    ``path`` in messages), else the file at ``path``."""
    return load_json(path) if content is _READ else content


def _int_key(path: Path, key: str, what: str) -> int:
    try:
        return int(key)
    except (TypeError, ValueError):
        raise BOPFormatError(f"{path}: key {key!r} is not an integer {what}") from None


def _has_non_number(value: Any, depth: int = 0) -> bool:
    """Whether a JSON value holds, at any list depth, a leaf that is no number (a bool, a string, null, an
    object): numpy would turn ``true`` and ``"1"`` into 1.0 without a word."""
    if isinstance(value, (list, tuple)):
        return depth > 4 or any(_has_non_number(v, depth + 1) for v in value)
    if isinstance(value, np.ndarray):
        return value.dtype.kind not in "iuf"
    return isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating))


# Largest magnitude (mm) of a translation, a size or a diameter: 10 km; beyond that numbers overflow the
# geometry (1e300 squared is inf) and no camera sees the object.
MAX_MM = 1e7


def _numbers(path: Path, where: str, field: str, value: Any, n: int | None = None) -> np.ndarray:
    """Validate a flat list of ``n`` finite numbers (no bools, no strings) and return it as float64 (n,)."""
    prefix = f"{path}: {where}{', ' if where else ''}"
    if value is None:
        raise BOPFormatError(f"{prefix}{field} is missing")
    if _has_non_number(value):
        raise BOPFormatError(f"{prefix}{field} must be a list of numbers, got {value!r:.80}")
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError):  # OverflowError: JSON integers beyond float64
        raise BOPFormatError(f"{prefix}{field} must be a list of numbers, got {value!r:.80}") from None
    if n is not None and arr.size != n:
        raise BOPFormatError(f"{prefix}{field} must have {n} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise BOPFormatError(f"{prefix}{field} must be finite numbers, got {arr.tolist()}")
    return arr


def _list(path: Path, where: str, entry: Mapping, field: str) -> list:
    """An optional list field (absent or null: empty)."""
    value = entry.get(field) or []
    if not isinstance(value, list):
        raise BOPFormatError(f"{path}: {where}{', ' if where else ''}{field} must be a list, got {type(value).__name__}")
    return value


def _require(path: Path, where: str, entry: Any, field: str) -> Any:
    prefix = f"{path}: {where}{', ' if where else ''}"
    if not isinstance(entry, dict):
        raise BOPFormatError(f"{prefix}expected an object with {field!r}, got {type(entry).__name__}")
    if field not in entry:
        raise BOPFormatError(f"{prefix}missing key {field!r}")
    return entry[field]
