"""Portable provenance: the paths a checkpoint's summary records, with nothing of the training machine in them.

A training summary records where its data and its initial weights came from (``data``, ``init.from``,
``options.out`` ...). Written as they were given, these are absolute paths of the machine that trained, and a
bundled checkpoint would ship them. :func:`portable_summary` rewrites every such path before the summary is
stored (:meth:`deep6dpose.model.checkpoint.Checkpoint.metadata` calls it), by one rule:

1. A path under one of the recipe's roots becomes that root's placeholder plus the relative rest:
   ``$DATA/lmo_train``, ``$RUNS/lmo_ps/model.safetensors``. The roots are those of the recipes
   (:mod:`deep6dpose.training.recipes`), read from the environment: ``DEEP6DPOSE_DATA`` (generated data sets),
   ``DEEP6DPOSE_RUNS`` (training runs), ``DEEP6DPOSE_LMO`` (the LM-O dataset), ``DEEP6DPOSE_PHOTOS``; the most
   specific root wins (a ``$DATA`` inside ``$RUNS`` gives ``$DATA/...``).
2. Any other absolute path becomes a name: its last two components (``lmo_ps/model.safetensors``,
   ``data/lmo_train``), enough to tell runs apart, nothing of the folders above.

Relative paths and placeholders are left as they are, so the rewrite is idempotent. Inside a longer string (a
command line) each whitespace- or ``=``-separated word that is an absolute path is rewritten the same way.
``scripts/scrub_checkpoint.py`` applies the same rule to an existing file's metadata.

:func:`absolute_paths` finds what the rule leaves nowhere: the test over the bundled checkpoints and the tracked
text uses it.
"""

from __future__ import annotations

import os
import re
from pathlib import PurePosixPath, PureWindowsPath
from typing import Any, Mapping

#: placeholder -> environment variable holding its folder on this machine.
ROOT_VARIABLES: dict[str, str] = {
    "DATA": "DEEP6DPOSE_DATA",
    "RUNS": "DEEP6DPOSE_RUNS",
    "LMO": "DEEP6DPOSE_LMO",
    "PHOTOS": "DEEP6DPOSE_PHOTOS",
}

_WINDOWS_ABS = re.compile(r"^[A-Za-z]:[\\/]")
_WORD_SPLIT = re.compile(r"(\s+|=)")

#: An absolute path of a machine inside text: a folder that holds users' or jobs' files (home folders, /work,
#: /tmp, mounts, macOS' /Users and temporary folders, Windows drives), at the start of a word. System folders
#: (/usr/bin/env, /dev/null, /proc) name no machine and are not matched.
MACHINE_PATH = re.compile(
    r"(?:^|(?<=[\s\"'`=(\[,]))"
    r"(?:/(?:work|root|home|tmp|Users|mnt|scratch|private/var|var/folders|var/tmp)/[^\s\"'`)\],]*"
    r"|[A-Za-z]:\\(?:Users|Documents and Settings)\\[^\s\"'`)\],]*)"
)


def roots_from_environment(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """``{placeholder: folder}`` for each root variable set (non-empty) in ``env`` (default: ``os.environ``)."""
    env = os.environ if env is None else env
    return {name: env[var] for name, var in ROOT_VARIABLES.items() if env.get(var)}


def is_absolute(text: str) -> bool:
    """Whether ``text`` is an absolute POSIX (``/a/b``) or Windows (``C:\\a``) path."""
    return text.startswith("/") or text.startswith("\\\\") or bool(_WINDOWS_ABS.match(text))


def _parts(path: str) -> tuple[str, ...]:
    """The components of an absolute path, its anchor (``/``, ``C:\\``) first."""
    windows = bool(_WINDOWS_ABS.match(path)) or path.startswith("\\\\")
    return (PureWindowsPath(path) if windows else PurePosixPath(path)).parts


def portable_path(path: str, roots: Mapping[str, str] | None = None) -> str:
    """``path`` as a checkpoint may store it: see the module docstring for the rule.

    Args:
        path: any string; only absolute paths change.
        roots: ``{placeholder: folder}``, default :func:`roots_from_environment`.
    Returns:
        ``$ROOT/rest`` for a path under a root, ``parent/name`` for another absolute path (``name`` alone for a
        path of one component), ``path`` unchanged otherwise.
    """
    if not is_absolute(path):
        return path
    roots = roots_from_environment() if roots is None else roots
    parts = _parts(path)
    best: tuple[int, str, tuple[str, ...]] | None = None
    for name, folder in roots.items():
        if not folder or not is_absolute(folder):
            continue
        base = _parts(folder)
        if parts[:len(base)] == base and (best is None or len(base) > best[0]):
            best = (len(base), name, parts[len(base):])
    if best is not None:
        return "/".join((f"${best[1]}", *best[2]))
    return "/".join(parts[1:][-2:]) or "."


def portable_text(text: str, roots: Mapping[str, str] | None = None) -> str:
    """``text`` with every absolute path rewritten by :func:`portable_path`: the whole string when it is one path,
    else each word (split at whitespace and ``=``) that is one."""
    if is_absolute(text) and not any(c.isspace() for c in text):
        return portable_path(text, roots)
    if "/" not in text and "\\" not in text:
        return text
    pieces = _WORD_SPLIT.split(text)
    return "".join(portable_path(p, roots) if is_absolute(p) else p for p in pieces)


def portable_summary(value: Any, roots: Mapping[str, str] | None = None) -> Any:
    """A JSON value (dicts, lists, strings, numbers) with every string rewritten by :func:`portable_text`;
    containers are copied, nothing else changes. Keys are left as they are."""
    roots = roots_from_environment() if roots is None else dict(roots)
    if isinstance(value, str):
        return portable_text(value, roots)
    if isinstance(value, dict):
        return {k: portable_summary(v, roots) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [portable_summary(v, roots) for v in value]
    return value


def absolute_paths(value: Any, where: str = "") -> list[tuple[str, str]]:
    """Every string of a JSON value that holds an absolute path: ``[(field, string), ...]``, ``field`` in
    ``a.b[0]`` notation. A string counts when it is one absolute path or contains a :data:`MACHINE_PATH`."""
    found: list[tuple[str, str]] = []
    if isinstance(value, str):
        if (is_absolute(value) and not any(c.isspace() for c in value)) or MACHINE_PATH.search(value):
            found.append((where, value))
    elif isinstance(value, dict):
        for k, v in value.items():
            found += absolute_paths(v, f"{where}.{k}" if where else str(k))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            found += absolute_paths(v, f"{where}[{i}]")
    return found
