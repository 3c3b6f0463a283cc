"""Evaluate a trained Deep-6DPose checkpoint on a BOP dataset split (the paper's tables).

Usage (the command, :mod:`deep6dpose.cli.evaluate`)::

    python -m deep6dpose.cli.evaluate --checkpoint model.safetensors --data /path/to/lmo --split test \\
        [--models DIR] [--out DIR] [--max-images N] [--targets FILE] [--score-threshold X] [--score-sweep] [--min-visib-fract F]

Writes into ``--out`` (atomically): ``report.md`` (the table, one row per object plus "average"),
``report.json`` (the same numbers, every GT row and false positive) and ``results.csv`` (every estimate in
the BOP results format), and prints the Markdown table.

The core, :func:`evaluate_dataset`, takes any predictor callable ``predictor(image, K=..., score_threshold=...)
-> list[Detection]`` and any dataset with BOPDataset's interface, so it runs on an oracle built from GT as
well as on a network.

Segmentation: when the dataset has no GT visible masks (LM-O), segmentation F1 is reported as n/a. With
``--render-masks`` the visible masks are rendered instead from the GT poses of the annotated objects with
:mod:`deep6dpose.render.renderer`; occlusion by objects without a model (LM-O's unannotated clutter) is then missing,
so these numbers are approximate.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from deep6dpose.data.bop_results import save_bop_results
from deep6dpose.data.bop_targets import keep_targets
from deep6dpose.errors import InputError
from deep6dpose.fileio import atomic_write_text
from deep6dpose.metrics import DatasetReport, evaluate_image
from deep6dpose.structures import Detection, GTInstance


class PredictorLike(Protocol):
    """What :func:`evaluate_dataset` needs of a predictor (``deep6dpose.inference.predictor.Predictor`` is one)."""

    def __call__(self, image: np.ndarray, K: np.ndarray | None = None, score_threshold: float | None = None) -> list[Detection]: ...


class DatasetLike(Protocol):
    """What :func:`evaluate_dataset` needs of a dataset (``deep6dpose.data.bop.BOPDataset`` is one)."""

    images: list[tuple[int, int]]
    models_info: Mapping[int, Mapping[str, Any]]

    def rgb(self, i: int) -> np.ndarray: ...

    def K(self, i: int) -> np.ndarray: ...

    def gt(self, i: int) -> list[GTInstance]: ...


def load_model_points(models_dir: str | Path, obj_ids: Sequence[int]) -> dict[int, np.ndarray]:
    """Vertices of ``models_dir/obj_{obj_id:06d}.ply`` for each obj_id: ``{obj_id: (N, 3) float64 mm}``.

    Raises:
        BOPFormatError: a model file is missing or malformed (from :func:`deep6dpose.data.bop.load_ply`).
    """
    from deep6dpose.data.bop import load_ply

    return {int(o): np.asarray(load_ply(Path(models_dir) / f"obj_{int(o):06d}.ply").vertices, np.float64) for o in obj_ids}


def dataset_model_points(dataset: Any, obj_ids: Sequence[int]) -> dict[int, np.ndarray]:
    """Evaluation points of a dataset: ``<root>/models_eval`` (BOP's decimated eval models) when present, else its models."""
    root = getattr(dataset, "root", None)
    if root is not None and (Path(root) / "models_eval").is_dir():
        return load_model_points(Path(root) / "models_eval", obj_ids)
    if hasattr(dataset, "model"):
        return {int(o): np.asarray(dataset.model(int(o)).vertices, np.float64) for o in obj_ids}
    raise InputError("evaluate_dataset: no model_points given and the dataset has no models (pass models=)")


def keep_best_per_object(dets: list[Detection]) -> list[Detection]:
    """Keep the highest-scoring detection of each obj_id (the paper's single-instance LINEMOD protocol)."""
    best: dict[int, Detection] = {}
    for d in dets:
        if d.obj_id not in best or d.score > best[d.obj_id].score:
            best[d.obj_id] = d
    return [d for d in dets if best[d.obj_id] is d]


def listed_images(images: Sequence[tuple[int, int]], targets: Mapping[tuple[int, int], Any]) -> list[int]:
    """Indices of ``images`` (``(scene_id, im_id)`` pairs) that ``targets`` lists, in order."""
    return [i for i, (s, im) in enumerate(images) if (int(s), int(im)) in targets]


def evaluate_dataset(
    predictor: PredictorLike,
    dataset: DatasetLike,
    *,
    model_points: Mapping[int, np.ndarray] | None = None,
    models_info: Mapping[int, Mapping[str, Any]] | None = None,
    names: Mapping[int, str] | None = None,
    score_threshold: float | None = None,
    min_visib_fract: float = 0.1,
    max_images: int | None = None,
    iou_threshold: float = 0.5,
    best_per_object: bool = False,
    targets: Mapping[tuple[int, int], Mapping[int, int]] | None = None,
    gt_masks: Callable[[int, list[GTInstance]], list[np.ndarray | None]] | None = None,
    progress: bool = True,
) -> DatasetReport:
    """Run ``predictor`` over the images of ``dataset`` and accumulate the paper's metrics.

    Args:
        predictor: ``predictor(image (H, W, 3) uint8, K=(3, 3), score_threshold=float | None) -> list[Detection]``.
        dataset: ``.images`` (list of (scene_id, im_id)), ``.rgb(i)``, ``.K(i)``, ``.gt(i)``, ``.models_info``
            (a :class:`deep6dpose.data.bop.BOPDataset`, or anything alike).
        model_points: obj_id -> (N, 3) model points, mm; default: ``<root>/models_eval`` of the dataset when it
            exists, else its models' vertices.
        models_info: obj_id -> BOP models_info entry (diameters, symmetries); default: the dataset's, else the
            predictor's ``models_info``.
        names: obj_id -> name for the table; default: the dataset's ``names``, where they are placeholders
            (``obj_000001``) the predictor's ``classes``.
        score_threshold: passed to the predictor (None: its default).
        min_visib_fract: GT instances less visible than this are ignored (BOP19 targets use 0.1).
        max_images: evaluate only the first N images.
        iou_threshold: box IoU for a detection to count as a GT instance's estimate.
        best_per_object: keep only the best detection of each object per image (single-instance LINEMOD).
        targets: BOP's 6D localisation task, ``{(scene_id, im_id): {obj_id: inst_count}}``
            (:func:`deep6dpose.data.bop_targets.load_test_targets`): only the listed images are evaluated, in
            each only the ``inst_count`` best detections of each listed object are kept, and the GT instances of
            objects it does not list are ignored.
        gt_masks: optional ``(i, gts) -> masks`` supplying visible masks when the dataset has none.
        progress: show a tqdm bar on stderr.
    Returns:
        The :class:`DatasetReport`; its image results carry the per-image prediction time (s).
    """
    from tqdm import tqdm

    if models_info is None:
        models_info = getattr(dataset, "models_info", None) or getattr(predictor, "models_info", None)
    if not models_info:
        raise InputError("evaluate_dataset: no models_info (diameters) from the dataset or the predictor")
    # The dataset names its own objects; the checkpoint's names fill in where the dataset only has placeholders.
    table: dict[int, str] = {int(o): str(n) for o, n in (getattr(predictor, "classes", None) or [])}
    for k, v in (getattr(dataset, "names", None) or {}).items():
        if not str(v).startswith("obj_") or int(k) not in table:
            table[int(k)] = str(v)
    table.update({int(k): str(v) for k, v in (names or {}).items()})

    order = list(range(len(dataset.images))) if targets is None else listed_images(dataset.images, targets)
    if targets is not None and not order:
        raise InputError("evaluate_dataset: no image of the dataset is listed in the targets")
    n = len(order) if max_images is None else min(int(max_images), len(order))
    points: dict[int, np.ndarray] = {int(k): np.asarray(v, np.float64) for k, v in (model_points or {}).items()}
    report = DatasetReport(names=table)
    for i in tqdm(order[:n], desc="evaluate", unit="img", disable=not progress, file=sys.stderr):
        scene_id, im_id = dataset.images[i]
        image, K, gts = dataset.rgb(i), np.asarray(dataset.K(i), np.float64), list(dataset.gt(i))
        if gt_masks is not None and gts and any(g.mask_visib is None for g in gts):
            for g, m in zip(gts, gt_masks(i, gts)):
                g.mask_visib = m
        t0 = time.perf_counter()
        dets = list(predictor(image, K=K, score_threshold=score_threshold))
        elapsed = time.perf_counter() - t0
        if best_per_object:
            dets = keep_best_per_object(dets)
        counts = targets[int(scene_id), int(im_id)] if targets is not None else None
        if counts is not None:
            dets = keep_targets(dets, counts)
        missing = sorted({g.obj_id for g in gts} - set(points))
        if missing:
            points.update(dataset_model_points(dataset, missing))
        res = evaluate_image(
            dets, gts, K, models_info, points, iou_threshold=iou_threshold, min_visib_fract=min_visib_fract,
            ignore_obj_ids=() if counts is None else {g.obj_id for g in gts} - set(counts),
            scene_id=int(scene_id), im_id=int(im_id),
        )
        res.time = elapsed
        report.add_image(res)
    return report


def write_report(report: DatasetReport, out_dir: str | Path) -> dict[str, Path]:
    """Write ``report.md``, ``report.json`` and ``results.csv`` (BOP format) into ``out_dir``, atomically."""
    out = Path(out_dir)
    paths = {"markdown": out / "report.md", "json": out / "report.json", "csv": out / "results.csv"}
    atomic_write_text(paths["markdown"], report.to_markdown())
    atomic_write_text(paths["json"], report.to_json())
    save_bop_results(paths["csv"], report.bop_rows())
    return paths


class RenderedMasks:
    """Visible GT masks rendered from the GT poses (``--render-masks``), a ``gt_masks`` of :func:`evaluate_dataset`;
    one renderer, made in the thread that calls it."""

    def __init__(self, dataset: Any) -> None:
        from deep6dpose.render.renderer import Renderer

        self.dataset = dataset
        self.renderer: Any = None
        self._Renderer = Renderer

    def __call__(self, i: int, gts: list[GTInstance]) -> list[np.ndarray]:
        h, w = self.dataset.rgb(i).shape[:2]
        if self.renderer is None or (self.renderer.width, self.renderer.height) != (w, h):
            self.renderer = self._Renderer(w, h)
        for g in gts:
            if g.obj_id not in self.renderer.mesh_keys:
                self.renderer.add_mesh(g.obj_id, self.dataset.model(g.obj_id))
        inst = self.renderer.render([(g.obj_id, g.R, g.t) for g in gts], self.dataset.K(i)).instance
        return [inst == k for k in range(len(gts))]


SWEEP_THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95)


def sweep_thresholds(run_threshold: float) -> tuple[float, ...]:
    """The run's own score threshold and the :data:`SWEEP_THRESHOLDS` above it (a sweep is exact only upwards)."""
    return (float(run_threshold), *(t for t in SWEEP_THRESHOLDS if t > run_threshold + 1e-9))
