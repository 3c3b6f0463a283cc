"""The folders the app's path inputs may name: the data roots.

A folder typed into the app (the Local BOP folder of the Ground-truth and Evaluate pages, the sidebar's models
folder) is resolved first (``~``, ``..`` and symbolic links) and used only when it lies inside a data root;
outside, every path gets the same message whether it exists or not, so the inputs do not reveal the server's
file system. The files the app then reads inside such a folder (a dataset's JSON files, images, masks and
models; a models folder's ``models_info.json`` and PLY files) are checked the same way (:func:`confine_file`), so a
link planted inside a data root cannot make the app read, or name in an error, a file elsewhere. The roots: the
setting ``DEEP6DPOSE_DATA_ROOTS`` (folders separated by ``os.pathsep``), by default
the bundled ``assets/``, ``../shared/data`` beside the repository when present, and the working directory.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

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


def _inside(p: Path) -> bool:
    return any(p == r or p.is_relative_to(r) for r in data_roots())


def confine(typed: str) -> Path:
    """The folder ``typed`` names, resolved, when it lies inside a data root.

    Raises:
        InputError: outside every data root (the same message whether it exists or not), naming the setting.
    """
    p = Path(os.path.realpath(user_path(typed)))  # symbolic links resolved before the check
    if not _inside(p):
        raise InputError(f"{str(typed).strip()}: not inside the data folders this app may read, symbolic links "
                         f"followed (the setting {ROOTS_ENV}; by default the bundled assets, ../shared/data and the "
                         f"working directory)")
    return p


def confine_file(path: str | os.PathLike) -> Path:
    """``path`` (a file inside a confined folder, as given) when it, symbolic links resolved, still lies inside a
    data root; the check :class:`deep6dpose.data.bop.BOPDataset` runs on every file before reading it (its
    ``confine`` argument).

    Raises:
        InputError: a link (the file, or a folder on its way) leads outside every data root; the message names
            ``path``, never where the link leads, the same whether that target exists or not.
    """
    if not _inside(Path(os.path.realpath(path))):
        raise InputError(f"{path}: a symbolic link out of the data folders this app may read; not read (the setting "
                         f"{ROOTS_ENV})")
    return Path(path)


def confine_models(folder: str | os.PathLike | None, obj_ids: Iterable[int]) -> None:
    """:func:`confine_file` on what the app reads of a models folder: ``models_info.json`` and
    ``obj_{obj_id:06d}.ply`` of each object (those present). None: nothing to check."""
    if folder is None:
        return
    folder = Path(folder)
    for f in [folder / "models_info.json", *(folder / f"obj_{int(o):06d}.ply" for o in obj_ids)]:
        if os.path.lexists(f):
            confine_file(f)
