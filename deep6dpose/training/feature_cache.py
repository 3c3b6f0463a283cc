"""The feature cache the cached-feature stages share (``deep6dpose-pose-stage``, ``deep6dpose-coords-stage``).

Once the detector is frozen, a branch's input (the FPN features of a box, pooled by one of the RoI heads' poolers)
is a fixed function of the image and the box, so it is computed once and written to disk. A cache is a folder of
shards, one per ``shard_images`` images: ``shard_00000.feats.npy`` (the pooled features, float16, (N, C, S, S))
beside ``shard_00000.npz`` (the stage's small fields, N rows each, and ``key``: what the shard was built from).
Each file is written atomically, the features first, so a shard whose ``.npz`` is there is complete; a rerun keeps
the shards whose stored key equals the key it would build and rebuilds the others. Training reads the features
memory-mapped (:class:`MappedRows`), so a cache larger than the free memory is read from disk rather than killed.
"""

from __future__ import annotations

import hashlib
import math
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from deep6dpose.data.dataset import PoseDetectionDataset
from deep6dpose.errors import Deep6DPoseError
from deep6dpose.fileio import atomic_output
from deep6dpose.model.network import Deep6DPose


# ----------------------------------------------------------------------------------------------- sampling
def jitter_boxes(boxes: np.ndarray, n: int, rng: np.random.Generator, sigma_centre: float, sigma_scale: float,
                 image_size: tuple[int, int]) -> np.ndarray:
    """``n`` perturbed copies of each box, like the boxes a detector returns around an object.

    Args:
        boxes: (M, 4) x1, y1, x2, y2 px; n: copies per box; sigma_centre: std of the centre shift as a fraction
            of the box width/height; sigma_scale: std of the log width/height factor; image_size: (H, W) to clip to.
    Returns:
        (M * n, 4) float32, the copies of box ``i`` at rows ``i * n .. i * n + n - 1``; every box keeps at least
        2 px per side.
    """
    b = np.repeat(np.asarray(boxes, np.float64).reshape(-1, 4), n, axis=0)
    wh = b[:, 2:] - b[:, :2]
    c = 0.5 * (b[:, :2] + b[:, 2:]) + rng.normal(0.0, sigma_centre, wh.shape) * wh
    wh = wh * np.exp(rng.normal(0.0, sigma_scale, wh.shape))
    out = np.concatenate([c - wh / 2, c + wh / 2], axis=1)
    H, W = image_size
    out[:, [0, 2]] = out[:, [0, 2]].clip(0, W)
    out[:, [1, 3]] = out[:, [1, 3]].clip(0, H)
    out[:, 2:] = np.maximum(out[:, 2:], out[:, :2] + 2)
    return out.astype(np.float32)


# ----------------------------------------------------------------------------------------------- keys
def network_fingerprint(model: Deep6DPose) -> str:
    """sha256 (hex) of the backbone + FPN weights: the cached features are a function of these only."""
    h = hashlib.sha256()
    for k, v in sorted(model.backbone.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().to(torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()


def images_digest(dataset: PoseDetectionDataset, indices: Sequence[int]) -> str:
    """16 hex digits naming the images ``indices`` of ``dataset``: split folder, scene_id, im_id and position."""
    h = hashlib.sha256()
    for i in indices:
        b, j = dataset._index[i]
        ds = dataset.bops[b]
        h.update(f"{ds.split_dir.resolve()}:{ds.images[j][0]}:{ds.images[j][1]}:{i};".encode())
    return h.hexdigest()[:16]


def augment_name(dataset: PoseDetectionDataset) -> str:
    """The photometric augmentation of ``dataset`` as it goes into a key (its class name, or ``none``)."""
    return type(dataset.augment).__name__ if dataset.augment is not None else "none"


# ----------------------------------------------------------------------------------------------- shards on disk
def feats_path(shard: Path) -> Path:
    """The features file of a shard: ``shard_00000.npz`` -> ``shard_00000.feats.npy``."""
    return shard.with_suffix(".feats.npy")


def stored_key(path: Path) -> str | None:
    """The key a finished shard was built with; None when it or its features file is missing, unreadable or of
    another length."""
    try:
        with np.load(path) as z:
            if "key" not in z.files:
                return None
            key, rows = str(z["key"]), len(z["labels"])
        if len(np.load(feats_path(path), mmap_mode="r")) != rows:
            return None
    except (OSError, ValueError, KeyError):
        return None
    return key


def write_shard(path: Path, arrays: dict[str, np.ndarray], key: str) -> None:
    """Write a shard atomically: ``arrays["feats"]`` to the features file first, then the other arrays and
    ``key`` to ``path`` (whose presence marks the shard done). ``arrays`` keeps its other entries."""
    arrays = dict(arrays)
    with atomic_output(feats_path(path), suffix=".npy") as tmp:
        np.save(tmp, arrays.pop("feats"))
    with atomic_output(path, suffix=".npz") as tmp:
        np.savez(tmp, key=np.array(key), **arrays)


def build_shards(num_images: int, shard_images: int, cache_dir: Path, key_of: Callable[[list[int]], str],
                 make: Callable[[list[int]], dict[str, np.ndarray]],
                 progress: Callable[[int, int], None] | None = None) -> list[Path]:
    """The shards of a cache of ``num_images`` images, each built unless a finished one with its key is there.

    Args:
        shard_images: images per shard (shard ``k`` holds images ``k * shard_images ..``).
        key_of: image indices -> the key of their shard (what its content depends on).
        make: image indices -> the shard's arrays (``feats`` and the stage's small fields).
        progress: called with (shards done, shards) after each shard.
    Returns:
        the shard paths, in order.
    """
    n_shards = math.ceil(num_images / shard_images)
    paths = [cache_dir / f"shard_{k:05d}.npz" for k in range(n_shards)]
    cache_dir.mkdir(parents=True, exist_ok=True)
    for k, path in enumerate(paths):
        idx = list(range(k * shard_images, min(num_images, (k + 1) * shard_images)))
        key = key_of(idx)
        if path.is_file():
            if stored_key(path) == key:
                if progress:
                    progress(k + 1, n_shards)
                continue
            print(f"{path}: built from other weights, data or options, or by an older version; rebuilding it",
                  file=sys.stderr, flush=True)
        write_shard(path, make(idx), key)
        if progress:
            progress(k + 1, n_shards)
    return paths


class MappedRows:
    """The rows of several (N_i, ...) arrays (memory-mapped files) read as one (sum N_i, ...) array.

    ``rows[idx]`` with a 1-D integer index (tensor or array) returns those rows as a tensor in the index's order;
    each array is read in increasing row order, so a shuffled batch touches each file sequentially.
    """

    def __init__(self, arrays: list[np.ndarray]) -> None:
        if not arrays:
            raise ValueError("MappedRows needs at least one array")
        self.arrays = arrays
        self.starts = np.cumsum([0] + [len(a) for a in arrays])
        self.shape = (int(self.starts[-1]), *arrays[0].shape[1:])

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, idx: torch.Tensor | np.ndarray) -> torch.Tensor:
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"row index out of range for {len(self)} rows")
        which = np.searchsorted(self.starts, idx, side="right") - 1
        out = np.empty((len(idx), *self.shape[1:]), dtype=self.arrays[0].dtype)
        for k in np.unique(which):
            at = np.flatnonzero(which == k)
            local = idx[at] - self.starts[k]
            order = np.argsort(local, kind="stable")
            out[at[order]] = self.arrays[k][local[order]]
        return torch.from_numpy(out)


def load_shards(paths: list[Path], fields: Sequence[str], kind: str = "feature") -> dict[str, Any]:
    """The samples of a cache's shards: ``feats`` memory-mapped (:class:`MappedRows`, float16), the small
    ``fields`` concatenated in memory as tensors; ``{}`` for no shards.

    The operating system keeps as much of the features in its page cache as memory allows and reads the rest from
    disk, so two large jobs can share a machine (slower) instead of one being killed.

    Raises:
        Deep6DPoseError: a shard that cannot be read (named, with what to do: ``kind`` says which cache).
    """
    if not paths:
        return {}
    small, feats = [], []
    for p in paths:
        try:
            with np.load(p) as z:
                small.append({f: z[f] for f in fields})
            feats.append(np.load(feats_path(p), mmap_mode="r"))
        except (OSError, ValueError, KeyError) as e:
            raise Deep6DPoseError(f"{p}: not a readable {kind} shard ({e}); delete it and rerun to rebuild it") from e
    out: dict[str, Any] = {f: torch.from_numpy(np.concatenate([s[f] for s in small])) for f in fields}
    out["feats"] = MappedRows(feats)
    return out


# ----------------------------------------------------------------------------------------------- memory
def available_memory_bytes() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` in bytes (what can be allocated without swapping), None elsewhere."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def memory_note(paths: list[Path], available: int | None) -> str | None:
    """A note when the cached features will not fit in the page cache, else None.

    The features are memory-mapped (:func:`load_shards`): a cache larger than the free memory is not killed but
    read from disk again every epoch, which is slower. Two 12,000-scene caches (~11 GB each) side by side on a
    24 GB machine are such a case.
    """
    need = sum(p.stat().st_size + feats_path(p).stat().st_size for p in paths)
    if available is None or need <= 0.9 * available:
        return None
    return (f"note: the feature cache ({len(paths)} shards in {paths[0].parent}) is ~{need / 2**30:.1f} GiB, "
            f"{available / 2**30:.1f} GiB of memory are available: its features are read from disk (memory-mapped), "
            f"so epochs will be slower than with a cache that fits.")
