"""The folders the app's path inputs may name: the data roots.

A folder typed into the app (the Local BOP folder of the Ground-truth and Evaluate pages, the sidebar's models
folder) is resolved first (``~``, ``..`` and symbolic links) and used only when it lies inside a data root;
outside, every path gets the same message whether it exists or not, so the inputs do not reveal the server's
file system. The roots: the setting ``DEEP6DPOSE_DATA_ROOTS`` (folders separated by ``os.pathsep``), by default
the bundled ``assets/``, ``../shared/data`` beside the repository when present, and the working directory.
"""

from __future__ import annotations

import os
from pathlib import Path

from deep6dpose.errors import InputError
from deep6dpose.fileio import user_path

ROOTS_ENV = "DEEP6DPOSE_DATA_ROOTS"
_REPO = Path(__file__).resolve().parents[2]


def data_roots() -> list[Path]:
    """The data roots, resolved (see the module's docstring)."""
    raw = os.environ.get(ROOTS_ENV, "").strip()
    if raw:
        roots = [Path(r).expanduser() for r in raw.split(os.pathsep) if r.strip()]
    else:
        roots = [_REPO / "assets", Path.cwd()]
        shared = _REPO.parent / "shared" / "data"
        if shared.is_dir():
            roots.append(shared)
    return [Path(os.path.realpath(r)) for r in roots]


def confine(typed: str) -> Path:
    """The folder ``typed`` names, resolved, when it lies inside a data root.

    Raises:
        InputError: outside every data root (the same message whether it exists or not), naming the setting.
    """
    p = Path(os.path.realpath(user_path(typed)))  # symbolic links resolved before the check
    if not any(p == r or p.is_relative_to(r) for r in data_roots()):
        raise InputError(f"{str(typed).strip()}: not inside the data folders this app may read (the setting "
                         f"{ROOTS_ENV}; by default the bundled assets, ../shared/data and the working directory)")
    return p
