"""An evaluation run inside the app, without Streamlit: its progress and ETA, the model points of the ADD metrics
(the same as the CLI's), the worst-images rows, the report CSV, and the store that keeps results across reloads."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from deep6dpose.errors import Deep6DPoseError, InputError
from deep6dpose.app.tables import fmt


def image_rows(report: Any) -> list[dict[str, Any]]:
    """One row per image of a :class:`deep6dpose.metrics.DatasetReport`, the worst first.

    "Worst" is the most detection errors (missed instances plus false positives), then the fewest ADD(-S)
    passes among the image's instances, then the largest median translation error of the matched ones; ties keep
    the report's order. Columns: ``scene_id``, ``im_id``, ``gt``, ``found``, ``missed``, ``false pos.``,
    ``ADD(-S) pass`` (count), ``ADD(-S) %`` and ``median te (mm)`` (blank without a match), ``time (s)``.
    """
    rows = []
    for k, r in enumerate(report.results):
        matched = [g for g in r.rows if g.matched]
        passes = sum(bool(g.add_pass) for g in r.rows)
        te = float(np.median([g.te for g in matched])) if matched else None
        rows.append((
            -(len(r.rows) - len(matched) + len(r.false_positives)),
            passes / len(r.rows) if r.rows else 1.0,
            -(te if te is not None else 0.0),
            k,
            {"scene_id": int(r.scene_id), "im_id": int(r.im_id), "gt": len(r.rows), "found": len(matched),
             "missed": len(r.rows) - len(matched), "false pos.": len(r.false_positives), "ADD(-S) pass": passes,
             "ADD(-S) %": fmt(100.0 * passes / len(r.rows)) if r.rows else None, "median te (mm)": fmt(te),
             "time (s)": fmt(r.time, 2)},
        ))
    rows.sort(key=lambda t: t[:4])
    return [t[4] for t in rows]


def eta_text(done: int, total: int, elapsed_s: float) -> str:
    """``"12 / 50 images, 8 s left"`` from the mean time per image so far (no estimate before the first)."""
    text = f"{done} / {total} images"
    if done <= 0 or done >= total:
        return text
    left = elapsed_s / done * (total - done)
    return text + (f", {left:.0f} s left" if left < 120 else f", {left / 60:.1f} min left")


class EvaluationStore:
    """The last evaluations of this server process, keyed by what they were run on (checkpoint file version,
    folder, split, image count, options, threshold), so a reloaded page shows its last result again. Bounded:
    the oldest entries go first. Thread-safe."""

    def __init__(self, max_entries: int = 16) -> None:
        import threading
        from collections import OrderedDict

        self._items: OrderedDict[tuple, Any] = OrderedDict()
        self._lock = threading.Lock()
        self._max = int(max_entries)

    @staticmethod
    def key(checkpoint: str | os.PathLike | None, folder: str, split: str, max_images: int, protocol: str,
            threshold: float) -> tuple:
        """The identity of one evaluation; the checkpoint's modification time is part of it."""
        ck = Path(checkpoint) if checkpoint else None
        stamp = ck.stat().st_mtime_ns if ck is not None and ck.is_file() else None
        return (str(ck) if ck else None, stamp, str(folder).strip(), str(split).strip(), int(max_images),
                str(protocol), round(float(threshold), 4))

    def put(self, key: tuple, value: Any) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self._max:
                self._items.popitem(last=False)

    def get(self, key: tuple) -> Any | None:
        with self._lock:
            return self._items.get(key)


class _ModelsFolder:
    """A BOP models folder seen as :func:`deep6dpose.evaluation.evaluate.dataset_model_points` sees a dataset: its ``root`` is
    the folder's parent (where ``models_eval`` would be) and ``model(obj_id)`` reads ``obj_{obj_id:06d}.ply``."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.root = self.folder.parent

    def model(self, obj_id: int) -> Any:
        from deep6dpose.data.bop import load_ply

        return load_ply(self.folder / f"obj_{int(obj_id):06d}.ply")


def evaluation_points(source: Any, obj_ids: Iterable[int]) -> tuple[dict[int, np.ndarray], list[int]]:
    """Model points (mm) for the ADD metrics, exactly as :mod:`deep6dpose.evaluation.evaluate` takes them.

    Args:
        source: a :class:`deep6dpose.data.bop.BOPDataset` (its ``<root>/models_eval`` when present, else its
            models' vertices, all of them: :func:`deep6dpose.evaluation.evaluate.dataset_model_points`), or a BOP models folder
            (the same rule with the folder's parent as the root).
        obj_ids: the objects needed.
    Returns:
        ({obj_id: (N, 3) float64 mm}, the obj_ids for which no model file was found).
    """
    from deep6dpose.evaluation.evaluate import dataset_model_points

    src = _ModelsFolder(Path(source)) if isinstance(source, (str, os.PathLike)) else source
    out: dict[int, np.ndarray] = {}
    missing: list[int] = []
    for oid in obj_ids:
        try:
            out.update(dataset_model_points(src, [int(oid)]))
        except Deep6DPoseError:  # no such file, or no models folder at all: the caller falls back
            missing.append(int(oid))
    return out, missing


PROTOCOLS = ("all detections", "the best per object", "BOP targets")
"""The Evaluate page's choice of what is scored (:func:`deep6dpose.evaluation.evaluate.evaluate_dataset`: all detections,
``best_per_object``, or ``targets``)."""


def dataset_targets(dataset: Any) -> dict[tuple[int, int], dict[int, int]]:
    """The BOP targets of a dataset: ``<root>/test_targets_bop19.json``
    (:func:`deep6dpose.data.bop_targets.load_test_targets`).

    Raises:
        InputError: the dataset's root has no such file (the message names where it was looked for), or the file
            lists none of the dataset's images.
        BOPFormatError: the file is malformed.
    """
    from deep6dpose.data.bop_targets import load_test_targets
    from deep6dpose.evaluation.evaluate import listed_images

    path = Path(dataset.root) / "test_targets_bop19.json"
    if not path.is_file():
        raise InputError(f"{path}: not found; BOP targets need the dataset's test_targets_bop19.json (BOP datasets "
                         "ship one beside their test split)")
    targets = load_test_targets(path)
    if not listed_images(dataset.images, targets):
        raise InputError(f"{path}: lists none of the {len(dataset.images)} images of {dataset.split_dir} "
                         "(scene_id, im_id)")
    return targets


class ProgressDataset:
    """Wrap a dataset so that reading image ``i`` reports progress: ``callback(done, total)``.

    :func:`deep6dpose.evaluation.evaluate.evaluate_dataset` reads every image once, in order, so this drives a progress bar
    without changing the evaluation code.
    """

    def __init__(self, dataset: Any, callback: Callable[[int, int], None], total: int | None = None) -> None:
        self._dataset = dataset
        self._callback = callback
        self._total = total if total is not None else len(dataset.images)
        self._done = 0

    def rgb(self, i: int) -> np.ndarray:
        """Image ``i``; reports how many images were read before it (not ``i``: targets skip images)."""
        self._callback(self._done, self._total)
        self._done += 1
        return self._dataset.rgb(i)

    def __getattr__(self, name: str) -> Any:  # everything else is the wrapped dataset's
        return getattr(self._dataset, name)

    def __len__(self) -> int:
        return len(self._dataset.images)


def report_csv(report: Any) -> str:
    """A :class:`deep6dpose.metrics.DatasetReport`'s estimates as BOP results CSV text."""
    from deep6dpose.data.bop_results import bop_results_text

    return bop_results_text(report.bop_rows())
