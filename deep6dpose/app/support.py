"""The app's files and object models, without Streamlit: the bundled checkpoints and samples, stored uploads, each
checkpoint's own object models, the dataset browser's thumbnails and a checkpoint's training history for display.

The other helpers the pages use live beside it: :mod:`.uploads` (user files to checked values), :mod:`.tables`
(rows, downloads, the ground-truth figure), :mod:`.evaluation` (an evaluation run in the app).
"""

from __future__ import annotations

import atexit
import hashlib
import math
import os
import shutil
import tempfile
import threading
import weakref
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deep6dpose.errors import BOPFormatError, Deep6DPoseError, InputError
from deep6dpose.fileio import user_path
from deep6dpose.app.tables import fmt
from deep6dpose.app.uploads import check_upload_size


REPO_ROOT = Path(__file__).resolve().parents[2]
ASSETS = REPO_ROOT / "assets"
CHECKPOINTS_DIR = ASSETS / "checkpoints"
SAMPLES_DIR = ASSETS / "samples"
OBJECTS_DIR = ASSETS / "objects"
SHARED_DATA_DIR = REPO_ROOT.parent / "shared" / "data"  # real datasets next to the repository, when present


# ----------------------------------------------------------------------------------------------------------------
# The dataset browser's strip, a checkpoint's training history
# ----------------------------------------------------------------------------------------------------------------


def gallery_window(n: int, current: int, size: int = 8) -> list[int]:
    """Indices of at most ``size`` consecutive images of ``n`` around ``current`` (clamped to the ends).

    >>> gallery_window(20, 0, 5), gallery_window(20, 10, 5), gallery_window(20, 19, 5), gallery_window(3, 1, 5)
    ([0, 1, 2, 3, 4], [8, 9, 10, 11, 12], [15, 16, 17, 18, 19], [0, 1, 2])
    """
    if n <= 0:
        return []
    size = max(1, min(size, n))
    start = min(max(0, current - size // 2), n - size)
    return list(range(start, start + size))


def thumbnail(image: np.ndarray, max_side: int = 160) -> np.ndarray:
    """(h, w, 3) uint8 scaled down (area interpolation) so its longer side is at most ``max_side``."""
    import cv2

    h, w = image.shape[:2]
    s = max_side / max(h, w)
    if s >= 1.0:
        return image
    return cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def _data_names(data: Any) -> str:
    """Folder names of a summary's ``data`` entry (a path or a list of paths)."""
    items = data if isinstance(data, (list, tuple)) else [data] if data else []
    return ", ".join(Path(str(d)).name for d in items)


def _oldest_first(record: Any, key: str, limit: int = 100) -> list[Mapping[str, Any]]:
    """``record``, ``record[key]``, ``record[key][key]`` ... (while they are mappings, at most ``limit``), reversed."""
    chain: list[Mapping[str, Any]] = []
    while isinstance(record, Mapping) and len(chain) < limit:
        chain.append(record)
        record = record.get(key)
    return chain[::-1]


def training_rounds(summary: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """The training history of a checkpoint, oldest first, one row per stage, for display.

    A checkpoint trained from another (``--init``) keeps that one's summary under ``init``, and that one its own
    ``init``, and so on; ``deep6dpose.training.pose_stage`` adds ``pose_stage`` (an earlier one moves under its
    ``previous``) and ``deep6dpose.training.calibrate`` adds ``score_threshold`` to the summary they copy. This walks both
    chains.

    Args:
        summary: a checkpoint's ``summary`` metadata (``read_metadata(path)["summary"]``).

    Returns:
        Rows with ``run`` (1 = the first end-to-end run; the pose stages and threshold chosen after a run share its
        number), ``stage`` (``end to end``, ``pose stage`` (``pose stage, fresh`` for one that started the pose
        branch afresh; either followed by ``(KEY=JSON, ...)``, its ``--set``), ``score threshold``), ``steps`` (iterations, or epochs
        for the pose stage), ``hours``, ``lr``, ``seed``, ``data`` (folder names) and ``result`` (what the stage
        ended with: last loss, validation median rotation error, chosen threshold; the pose stage validates on the
        last shards of its own data, which earlier rounds may have trained on). Empty for a summary without
        training records.
    """
    rows: list[dict[str, Any]] = []

    def add(n: int, stage: str, steps: str, data: Any, result: str, hours: float | None = None,
            lr: float | None = None, seed: int | None = None) -> None:
        rows.append({"run": n, "stage": stage, "steps": steps, "hours": fmt(hours, 2), "lr": lr, "seed": seed,
                     "data": _data_names(data), "result": result})

    for n, rec in enumerate(_oldest_first(summary, "init"), start=1):
        if "iterations" in rec:
            loss = (rec.get("last_losses") or {}).get("loss")
            add(n, "end to end", f"{rec['iterations']} iterations", rec.get("data"),
                f"loss {loss:.3f}" if isinstance(loss, (int, float)) else "", rec.get("train_hours"), rec.get("lr"),
                rec.get("seed"))
        for ps in _oldest_first(rec.get("pose_stage"), "previous"):
            re_deg, seconds = ps.get("val_median_re_deg"), ps.get("seconds")
            stage = "pose stage"
            if ps.get("fresh_pose_branch"):  # started from the initialisation, maybe with other pose outputs
                stage += ", fresh"
            if ps.get("set"):  # other pose fields (a warm start: training-only fields)
                stage += f" ({', '.join(ps['set'])})"
            add(n, stage, f"{ps.get('epochs')} epochs", ps.get("data"),
                f"validation median re {re_deg:.1f} deg" if isinstance(re_deg, (int, float)) else "",
                seconds / 3600.0 if isinstance(seconds, (int, float)) else None, ps.get("lr"))
        st = rec.get("score_threshold")
        if isinstance(st, Mapping) and "value" in st:
            add(n, "score threshold", f"{st.get('num_images')} images", st.get("data"),
                f"{st['value']} (best {st.get('objective')}; was {st.get('previous')})")
    return rows


# ----------------------------------------------------------------------------------------------------------------
# Files the app offers
# ----------------------------------------------------------------------------------------------------------------


def bundled_checkpoints(folder: Path | None = None) -> list[Path]:
    """The ``*.safetensors`` checkpoints in ``folder`` (default ``assets/checkpoints``), sorted by name."""
    folder = Path(folder or CHECKPOINTS_DIR)
    return sorted(folder.glob("*.safetensors")) if folder.is_dir() else []


_store_lock = threading.Lock()
_store_dir: Path | None = None
_holders: dict[Path, int] = {}


def upload_dir() -> Path:
    """This process's private store of uploaded files: made once with ``tempfile.mkdtemp`` (mode 0700, a fresh
    name no other user can have planted), removed with its files when the process exits."""
    global _store_dir
    with _store_lock:
        if _store_dir is None or not _store_dir.is_dir():
            _store_dir = Path(tempfile.mkdtemp(prefix="deep6dpose_uploads_"))
            atexit.register(shutil.rmtree, str(_store_dir), True)
        return _store_dir


def _same_content(path: Path, digest: str) -> bool:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return False
    return h.hexdigest() == digest


def store_upload(data: bytes, name: str, folder: str | os.PathLike | None = None, kind: str = "checkpoint") -> Path:
    """Write an uploaded file to a content-addressed path in the private store (:func:`upload_dir`, or
    ``folder``): the same bytes give the same path, so model caches keyed by path hit again. A file found there
    is used only when its content matches the upload's SHA-256; else it is replaced, atomically. Returns the path.

    Raises:
        InputError: larger than ``MAX_UPLOAD_BYTES[kind]``.
    """
    check_upload_size(data, name, kind)
    full = hashlib.sha256(data).hexdigest()
    d = Path(folder) if folder is not None else upload_dir()
    d.mkdir(parents=True, exist_ok=True)
    suffix = "".join(Path(name).suffixes[-1:]) or ".bin"
    p = d / f"{full[:16]}{suffix}"
    if not (p.is_file() and not p.is_symlink() and _same_content(p, full)):
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".part")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, p)
    return p


def discard_upload(path: str | os.PathLike) -> None:
    """Delete a stored upload at once (a refused checkpoint), whoever else held it."""
    p = Path(path)
    with _store_lock:
        _holders.pop(p, None)
    p.unlink(missing_ok=True)


class UploadLease:
    """A session's hold on a stored upload: the file is deleted when the last lease on it is dropped (the
    session ends, or it uploads another file). Keep it in the session state."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        with _store_lock:
            _holders[self.path] = _holders.get(self.path, 0) + 1
        weakref.finalize(self, _release, self.path)


def _release(path: Path) -> None:
    with _store_lock:
        n = _holders.get(path, 0) - 1
        if n > 0:
            _holders[path] = n
            return
        _holders.pop(path, None)
    path.unlink(missing_ok=True)


def sample_datasets(folder: Path | None = None) -> list[Path]:
    """Bundled BOP sample folders (default ``assets/samples``, those holding a split with scenes), for pickers."""
    folder = Path(folder or SAMPLES_DIR)
    if not Path(folder).is_dir():
        return []
    if (Path(folder) / "test").is_dir() or any(Path(folder).glob("*/00*/scene_gt.json")):
        return [Path(folder)]
    return sorted(p for p in Path(folder).iterdir() if p.is_dir() and any(p.glob("*/00*/scene_gt.json")))


def sample_images(folder: Path | None = None, limit: int = 24) -> dict[str, Path]:
    """Bundled sample images for the pickers: {"<split>/<scene_id>/<file>": path}, at most ``limit``."""
    folder = Path(folder or SAMPLES_DIR)
    out: dict[str, Path] = {}
    if not Path(folder).is_dir():
        return out
    for p in sorted(Path(folder).glob("*/[0-9]*/rgb/*")):
        if p.suffix.lower() in (".png", ".jpg", ".jpeg"):
            out[f"{p.parents[2].name}/{p.parents[1].name}/{p.name}"] = p
            if len(out) >= limit:
                break
    return out


def sample_object_problems(name: str, names: Mapping[int, str], models_info: Mapping[Any, Mapping[str, Any]],
                           folder: Path | None = None) -> list[str]:
    """How a bundled sample's ground-truth objects differ from a checkpoint's (:func:`object_set_problems`), for
    a name of :func:`sample_images` (``"<split>/<scene_id>/<file>"``); empty when they are the checkpoint's or
    the sample has no ground truth.

    Args:
        name: the sample's picker name. names, models_info: the checkpoint's objects.
        folder: the samples' BOP folder (default: the bundled one).
    """
    from deep6dpose.data.bop import BOPDataset

    folder = Path(folder or SAMPLES_DIR)
    path = sample_images(folder, limit=10**6).get(name)
    if path is None:
        return []
    split, scene, im = path.parents[2].name, int(path.parents[1].name), int(path.stem)
    try:
        ds = BOPDataset(folder, split)
        i = ds.images.index((scene, im))
        ids = sorted({g.obj_id for g in ds.gt(i, load_masks=False)})
    except (Deep6DPoseError, ValueError, OSError):  # no ground truth for it: nothing to compare
        return []
    return object_set_problems(names, models_info, ds.models_info, ds.names, obj_ids=ids,
                               where="the sample's ground truth")


# ----------------------------------------------------------------------------------------------------------------
# Each checkpoint's own object models
# ----------------------------------------------------------------------------------------------------------------


def folder_objects(folder: str | os.PathLike) -> tuple[dict[int, dict], dict[int, str]]:
    """The objects of a BOP models folder: (``models_info`` {obj_id: info}, names {obj_id: name} where known).

    Names are ``models_info``'s ``name`` fields, else those of a known dataset named as the folder's parent
    (``lmo/models`` -> the LINEMOD names); objects without a known name are left out of the names.

    Raises:
        BOPFormatError: no or a malformed ``models_info.json``.
    """
    from deep6dpose.data.bop import known_object_names, load_models_info

    folder = Path(folder)
    info_path = folder / "models_info.json"
    if not info_path.is_file():
        raise BOPFormatError(f"{folder}: no models_info.json (expected a BOP models folder)")
    infos = load_models_info(info_path)
    table = known_object_names(folder.resolve().parent.name)
    names = {o: str(i.get("name") or table.get(o)) for o, i in infos.items() if i.get("name") or table.get(o)}
    return infos, names


def _norm_name(name: Any) -> str | None:
    """A comparable object name; None for unknown or placeholder names (``obj_000001``)."""
    n = " ".join(str(name or "").lower().replace("_", " ").split())
    return None if not n or (n.startswith("obj ") and n[4:].isdigit()) else n


def object_set_problems(names: Mapping[int, str], models_info: Mapping[Any, Mapping[str, Any]],
                        other_info: Mapping[Any, Mapping[str, Any]], other_names: Mapping[int, str] | None = None,
                        obj_ids: Iterable[int] | None = None, where: str = "the folder",
                        rtol: float = 0.01) -> list[str]:
    """How another object set differs from a checkpoint's, object by object: ids, names and diameters.

    Two sets that share ids can hold different objects (the bundled ``objects`` and LM-O both have ids 1-8), so a
    set counts as the checkpoint's only when every object's name (where both are known) and diameter agree.

    Args:
        names: the checkpoint's {obj_id: name}. models_info: its {obj_id: info} (``diameter`` mm; int or str keys).
        other_info: the other set's {obj_id: info}. other_names: its {obj_id: name} where known.
        obj_ids: the objects to compare (default: the checkpoint's). where: how messages name the other set.
        rtol: relative tolerance on the diameters.
    Returns:
        One line per differing object, e.g. ``"obj_id 1: 'ape', 102.1 mm in the folder; 'mug', 121.8 mm in the
        checkpoint"``; empty when the sets agree.
    """
    def get(m: Mapping[Any, Any] | None, k: int) -> Any:
        return None if m is None else m.get(k, m.get(str(k)))

    ids = sorted({int(k) for k in names} | {int(k) for k in models_info}) if obj_ids is None else sorted(obj_ids)
    problems = []
    for o in ids:
        mine, theirs = get(models_info, o), get(other_info, o)
        my_name = get(names, o) or (mine or {}).get("name")
        if theirs is None:
            problems.append(f"obj_id {o} ({my_name or 'unnamed'}): not in {where}")
            continue
        their_name = get(other_names, o) or theirs.get("name")
        d1 = float((mine or {}).get("diameter", float("nan")))
        d2 = float(theirs.get("diameter", float("nan")))
        name_differs = None not in (_norm_name(my_name), _norm_name(their_name)) and \
            _norm_name(my_name) != _norm_name(their_name)
        if mine is None:
            problems.append(f"obj_id {o} ({their_name or 'unnamed'} in {where}): not among the checkpoint's objects")
        elif name_differs or not math.isclose(d1, d2, rel_tol=rtol):
            problems.append(f"obj_id {o}: {their_name or 'unnamed'!r}, {d2:.1f} mm in {where}; "
                            f"{my_name or 'unnamed'!r}, {d1:.1f} mm in the checkpoint")
    return problems


def shown_path(p: str | os.PathLike) -> str:
    """A folder as the app shows it: relative to the repository when it is inside the repository's parent."""
    p = Path(p).resolve()
    try:
        return os.path.relpath(p, REPO_ROOT) if p.is_relative_to(REPO_ROOT.parent) else str(p)
    except ValueError:  # another drive
        return str(p)


@dataclass
class ObjectModels:
    """Where the app takes a checkpoint's object models from.

    Attributes:
        folder: a BOP models folder holding exactly the checkpoint's objects (ids, names, diameters checked), or
            None: 3D boxes from the checkpoint's ``models_info`` stand in for the meshes.
        how: ``"bundled"`` (``assets/objects``), ``"found"`` (found automatically), ``"chosen"`` (the user's
            folder) or ``"boxes"``.
        note: one line saying which and why, for the sidebar.
        problems: why a folder the user chose was refused (:func:`object_set_problems`).
    """

    folder: Path | None
    how: str
    note: str
    problems: list[str] = field(default_factory=list)


def candidate_models_folders(checkpoint_stem: str, shared_data: Path | None = None) -> list[Path]:
    """Folders searched for a checkpoint's object models, in order: ``assets/objects``, then
    ``../shared/data/<checkpoint name>/models`` and any other ``../shared/data/*/models`` next to the repository."""
    shared = Path(shared_data if shared_data is not None else SHARED_DATA_DIR)
    out = [Path(OBJECTS_DIR), shared / checkpoint_stem / "models"]
    if shared.is_dir():
        out += sorted(p for p in shared.glob("*/models") if p not in out)
    return [p for p in out if (p / "models_info.json").is_file()]


def _matching(folder: Path, names: Mapping[int, str], models_info: Mapping[Any, Mapping]) -> list[str]:
    try:
        infos, their_names = folder_objects(folder)
    except Deep6DPoseError as e:
        return [str(e)]
    problems = object_set_problems(names, models_info, infos, their_names, where=shown_path(folder))
    if not problems and not any((folder / f"obj_{int(o):06d}.ply").is_file() for o in names):
        problems.append(f"{shown_path(folder)}: no obj_*.ply mesh of the checkpoint's objects")
    return problems


def resolve_object_models(checkpoint_stem: str, names: Mapping[int, str], models_info: Mapping[Any, Mapping],
                          user_folder: str | os.PathLike | None = None,
                          shared_data: Path | None = None) -> ObjectModels:
    """The checkpoint's own object models: the user's folder when given (and it holds the checkpoint's objects),
    else the first of :func:`candidate_models_folders` that does, else none (3D boxes).

    Args:
        checkpoint_stem: the checkpoint's file name without suffix (``lmo``). names, models_info: its objects.
        user_folder: a folder the user typed (blank or None: search). shared_data: ``../shared/data`` by default.
    """
    if user_folder is not None and str(user_folder).strip():
        try:
            p = user_path(user_folder)
        except InputError as e:
            return ObjectModels(None, "boxes", f"{e}; 3D boxes from the checkpoint's models_info stand in for the "
                                               "meshes")
        if not p.is_dir():
            return ObjectModels(None, "boxes", f"{p}: not a folder; 3D boxes from the checkpoint's models_info "
                                               "stand in for the meshes")
        problems = _matching(p, names, models_info)
        if problems:
            return ObjectModels(None, "boxes", f"{shown_path(p)} does not hold this checkpoint's objects; 3D boxes "
                                               "from its models_info stand in for the meshes", problems)
        return ObjectModels(p, "chosen", f"Object models: {shown_path(p)} (your folder)")
    for p in candidate_models_folders(checkpoint_stem, shared_data):
        if not _matching(p, names, models_info):
            bundled = p.resolve() == Path(OBJECTS_DIR).resolve()
            return ObjectModels(p, "bundled" if bundled else "found",
                                f"Object models: {shown_path(p)} ({'bundled' if bundled else 'found automatically'})")
    looked = ", ".join(shown_path(p) for p in [Path(OBJECTS_DIR),
                                                Path(shared_data or SHARED_DATA_DIR) / checkpoint_stem / "models"])
    return ObjectModels(None, "boxes", f"No meshes of these objects found (looked in {looked}): 3D boxes from the "
                                       "checkpoint's models_info stand in for them")
