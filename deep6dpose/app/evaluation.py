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


TABLE_NOTE = ("Pose metrics in % of all ground-truth instances (unmatched = failure); F1 in %. 2D-pose: IoU of "
              "projected-model boxes > 0.5; 5cm5deg: te < 50 mm and re < 5 deg; ADD(-S) < 10 % of the diameter; "
              "proj 5px: mean 2D projection error < 5 px. Medians over the matched instances.")
"""What the Evaluate page's per-object table holds (the Markdown report's note, in short)."""


def object_table(report: Any, rows: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """The per-object table of a :class:`deep6dpose.metrics.DatasetReport`, then its "average" row, for
    ``st.dataframe``: the object and its counts first, then the pose recalls (%), the medians, the F1s (%).
    The object's label is ``"name (obj_id)"``, with ``" *"`` for a symmetric one (ADD-S)."""
    objs = report.object_rows() if rows is None else rows
    pct = lambda v: None if v is None else round(100.0 * float(v), 1)
    num = lambda v, d=1: None if v is None else round(float(v), d)
    out = []
    for r in objs + [report.average_row(objs)]:
        label = "average" if r["obj_id"] is None else (f"{r['name']} ({r['obj_id']})"
                                                       + (" *" if r.get("metric") == "ADD-S" else ""))
        out.append({"object": label, "GT": r["n_gt"], "matched": r["n_matched"], "FP": r["n_fp"],
                    "ADD(-S) %": num(r["add_s"]), "5cm5deg %": num(r["cm5deg5"]), "2D-pose %": num(r["pose2d"]),
                    "proj 5px %": num(r["proj5px"]), "med re (deg)": num(r["median_re_deg"], 2),
                    "med te (mm)": num(r["median_te_mm"], 2), "med dz (mm)": num(r["median_te_z_mm"], 2),
                    "det F1@0.5 %": pct(r["det_f1_50"]), "det F1@0.9 %": pct(r["det_f1_90"]),
                    "seg F1@0.5 %": pct(r["seg_f1_50"]), "seg F1@0.9 %": pct(r["seg_f1_90"])})
    return out


def miss_table(rows: list[dict[str, Any]], report: Any) -> list[dict[str, Any]]:
    """:meth:`DatasetReport.miss_rows` for ``st.dataframe``: who was missed, and mistaken for what."""
    name = lambda o: report.names.get(o, f"obj_{o:06d}")
    return [{"object": f"{r['name']} ({r['obj_id']})", "GT": r["n_gt"], "missed": r["n_missed"],
             "boxed by another object": r["n_other"],
             "mistaken for": ", ".join(f"{name(o)} ({c})" for o, c in r["mistaken_for"].items())} for r in rows]


def visibility_table(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """:meth:`DatasetReport.visibility_rows` for ``st.dataframe`` (% of each visible-fraction bin's instances)."""
    keys = (("n_gt", "GT", 0), ("detected", "detected %", 1), ("pose2d", "2D-pose %", 1), ("add_s", "ADD(-S) %", 1),
            ("median_re_deg", "med re (deg)", 2), ("median_te_z_mm", "med dz (mm)", 2))
    return [{"visible fraction": f"{r['visib_lo']:.1f}-{r['visib_hi']:.1f}",
             **{label: None if r.get(k) is None else (int(r[k]) if d == 0 else round(float(r[k]), d))
                for k, label, d in keys}} for r in rows]


def eta_text(done: int, total: int, elapsed_s: float) -> str:
    """``"12 / 50 images, 8 s left"`` from the mean time per image so far (no estimate before the first)."""
    text = f"{done} / {total} images"
    if done <= 0 or done >= total:
        return text
    left = elapsed_s / done * (total - done)
    return text + (f", {left:.0f} s left" if left < 120 else f", {left / 60:.1f} min left")


class RefiningPredictor:
    """A predictor whose calls all refine as ``refine`` asks (``predictor(image, ..., refine=refine)``), without
    changing the shared predictor; its other attributes are the predictor's."""

    def __init__(self, predictor: Any, refine: str) -> None:
        self.predictor, self.refine = predictor, refine

    def __call__(self, image: Any, *args: Any, **kwargs: Any) -> Any:
        return self.predictor(image, *args, refine=self.refine, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.predictor, name)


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
            threshold: float, refine: str | None = None) -> tuple:
        """The identity of one evaluation; the checkpoint's modification time and the refinement are part of it."""
        ck = Path(checkpoint) if checkpoint else None
        stamp = ck.stat().st_mtime_ns if ck is not None and ck.is_file() else None
        return (str(ck) if ck else None, stamp, str(folder).strip(), str(split).strip(), int(max_images),
                str(protocol), round(float(threshold), 4), refine or None)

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


class _OneImage:
    """Image ``i`` of a dataset seen as a one-image dataset (for :func:`evaluate_dataset`, one image at a time);
    everything else (models, names, root) is the dataset's."""

    def __init__(self, dataset: Any, i: int) -> None:
        self._dataset = dataset
        self._i = int(i)
        self.images = [dataset.images[self._i]]

    def rgb(self, i: int) -> np.ndarray:
        return self._dataset.rgb(self._i)

    def K(self, i: int) -> Any:
        return self._dataset.K(self._i)

    def gt(self, i: int, *args: Any, **kwargs: Any) -> Any:
        return self._dataset.gt(self._i, *args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._dataset, name)


class EvaluationJob:
    """One evaluation run in a thread of its own, so that the page's reruns (any widget the user touches) do not
    stop it; only :meth:`cancel` does. The report grows image by image, so a cancelled run keeps the images it
    scored.

    The images are scored one at a time by :func:`deep6dpose.evaluation.evaluate.evaluate_dataset` (the CLI's
    code), with the model points of the whole dataset read once, so the report equals one call over the same
    images. Thread-safe: the page reads :meth:`snapshot` while the thread works.

    Args:
        predictor: the model (``predictor(image, K=..., score_threshold=...) -> list[Detection]``).
        dataset: a :class:`deep6dpose.data.bop.BOPDataset` (or alike).
        n: how many images (of the dataset's order, or of those ``targets`` lists).
        key: what the run was asked for (:meth:`EvaluationStore.key`), kept with its result.
        meta: what the page shows with the result (folder, split).
        score_threshold, best_per_object, targets: as :func:`evaluate_dataset`'s.
        refine: the predictor's ``refine`` argument for every image (``"region"``), or None: its own default.
    """

    def __init__(self, predictor: Any, dataset: Any, n: int, key: tuple, meta: dict[str, Any], *,
                 score_threshold: float | None = None, best_per_object: bool = False,
                 targets: Any = None, refine: str | None = None) -> None:
        import threading

        from deep6dpose.evaluation.evaluate import listed_images

        self.key, self.meta = key, dict(meta)
        order = list(range(len(dataset.images))) if targets is None else listed_images(dataset.images, targets)
        self.order = order[:max(0, int(n))]
        self.total = len(self.order)
        self._predictor = predictor if not refine else RefiningPredictor(predictor, refine)
        self._dataset = dataset
        self._kwargs = dict(score_threshold=score_threshold, best_per_object=best_per_object, targets=targets)
        self._lock = threading.Lock()
        self._cancel = threading.Event()
        self._finished = threading.Event()
        self.report: Any = None
        self.error: BaseException | None = None
        self.elapsed = 0.0
        self._thread = threading.Thread(target=self._run, name="deep6dpose-evaluate", daemon=True)

    def start(self) -> EvaluationJob:
        self._thread.start()
        return self

    def _run(self) -> None:
        import time

        from deep6dpose.evaluation.evaluate import evaluate_dataset
        from deep6dpose.metrics import DatasetReport

        t0 = time.perf_counter()
        try:
            ids = sorted({int(o) for o in (getattr(self._dataset, "models_info", None) or {})})
            points, _ = evaluation_points(self._dataset, ids)  # those without a file: evaluate_dataset says so
            report = None
            for i in self.order:
                if self._cancel.is_set():
                    break
                one = evaluate_dataset(self._predictor, _OneImage(self._dataset, i), model_points=points,
                                       progress=False, **self._kwargs)
                with self._lock:
                    if report is None:
                        report = DatasetReport(names=dict(one.names))
                        self.report = report
                    for r in one.results:
                        report.add_image(r)
                    self.elapsed = time.perf_counter() - t0
            with self._lock:
                if self.report is None:
                    self.report = DatasetReport(names={})
        except BaseException as e:  # kept for the page to show; the thread ends
            with self._lock:
                self.error = e
        finally:
            with self._lock:
                self.elapsed = time.perf_counter() - t0
            self._finished.set()

    def cancel(self) -> None:
        """Stop after the image in progress; the images scored so far stay in the report."""
        self._cancel.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    @property
    def done(self) -> int:
        """How many images are scored."""
        with self._lock:
            return 0 if self.report is None else len(self.report.results)

    def finished(self) -> bool:
        return self._finished.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the thread to end; True when it has."""
        return self._finished.wait(timeout)

    def snapshot(self) -> Any:
        """A copy of the report so far (a :class:`deep6dpose.metrics.DatasetReport` of the scored images), or
        None before the first."""
        import dataclasses

        with self._lock:
            if self.report is None:
                return None
            return dataclasses.replace(self.report, results=list(self.report.results))
