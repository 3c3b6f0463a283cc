"""The size limits on what deep6dpose reads, in one place, each a setting.

Every limit has a default here and an environment variable that overrides it (read at each check, so a server
can be started with other values and a test can change one with ``monkeypatch.setenv``). A refusal names the
setting, e.g. ``... (at most 300 megapixel-frames, setting DEEP6DPOSE_MAX_VIDEO_PIXELS)``.

========================================  ===============  ==============================================
setting                                   default          what it bounds
========================================  ===============  ==============================================
``DEEP6DPOSE_MAX_VIDEO_PIXELS``           300,000,000      width x height x frames of one video clip
``DEEP6DPOSE_MAX_BATCH_PIXELS``           150,000,000      pixels of all images of one Predict run
``DEEP6DPOSE_MAX_IMAGE_BYTES``            256 MiB          size of one image file, checked before reading
``DEEP6DPOSE_MAX_JSON_BYTES``             128 MiB          size of one JSON file (BOP files, targets)
``DEEP6DPOSE_MAX_PLY_BYTES``              512 MiB          size of one object model (PLY) file
``DEEP6DPOSE_MAX_SYMMETRIES``             20,000           symmetry transformations of one object
                                                           (discrete x continuous steps)
========================================  ===============  ==============================================

>>> get("MAX_SYMMETRIES") > 0
True
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from deep6dpose.errors import InputError

PREFIX = "DEEP6DPOSE_"


@dataclass(frozen=True)
class Limit:
    """One limit: its default, its unit in messages and what it bounds."""

    default: int
    unit: str
    what: str


LIMITS: dict[str, Limit] = {
    "MAX_VIDEO_PIXELS": Limit(300_000_000, "pixels (width x height x frames)", "one video clip"),
    "MAX_BATCH_PIXELS": Limit(150_000_000, "pixels", "all images of one Predict run"),
    "MAX_IMAGE_BYTES": Limit(256 << 20, "bytes", "one image file"),
    "MAX_JSON_BYTES": Limit(128 << 20, "bytes", "one JSON file"),
    "MAX_PLY_BYTES": Limit(512 << 20, "bytes", "one object model (PLY) file"),
    "MAX_SYMMETRIES": Limit(20_000, "symmetry transformations", "one object's symmetries"),
}


def setting(name: str) -> str:
    """The environment variable of limit ``name``: ``setting("MAX_VIDEO_PIXELS") == "DEEP6DPOSE_MAX_VIDEO_PIXELS"``."""
    if name not in LIMITS:
        raise KeyError(f"no limit named {name!r} (known: {sorted(LIMITS)})")
    return PREFIX + name


def get(name: str) -> int:
    """The current value of limit ``name``: its environment variable when set to a positive integer, else the
    default. A malformed value is an :class:`InputError` naming the variable (a misconfigured server says so
    instead of silently running without the limit)."""
    env = setting(name)
    raw = os.environ.get(env)
    if raw is None or raw.strip() == "":
        return LIMITS[name].default
    try:
        value = int(raw.strip().replace("_", ""))
    except ValueError:
        raise InputError(f"{env}={raw!r}: expected a positive integer") from None
    if value <= 0:
        raise InputError(f"{env}={raw!r}: expected a positive integer")
    return value


def at_most(name: str) -> str:
    """The clause a refusal ends with: ``at most 300,000,000 pixels (...), setting DEEP6DPOSE_MAX_VIDEO_PIXELS``."""
    return f"at most {get(name):,} {LIMITS[name].unit}, setting {setting(name)}"


def check_file_size(path: Path | str, name: str, error: type[Exception] = InputError) -> int:
    """``stat`` a file before it is read: its size in bytes, or ``error`` naming the file when it is larger than
    limit ``name`` (``MAX_IMAGE_BYTES``, ``MAX_JSON_BYTES`` or ``MAX_PLY_BYTES``) or cannot be stat'ed."""
    try:
        size = os.stat(path).st_size
    except OSError as e:
        raise error(f"{path}: cannot read the file ({e.strerror or e})") from None
    if size > get(name):
        raise error(f"{path}: the file is too large ({size:,} bytes; {at_most(name)})")
    return size
