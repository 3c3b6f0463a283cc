"""Evaluate a trained Deep-6DPose checkpoint on a BOP dataset split (the paper's tables).

Usage::

    python -m deep6dpose.evaluation.evaluate --checkpoint model.safetensors --data /path/to/lmo --split test \\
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

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from deep6dpose.cli.common import check_model_and_data, run_cli
from deep6dpose.data.bop_results import save_bop_results
from deep6dpose.data.bop_targets import keep_targets, load_test_targets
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


class _RenderedMasks:
    """Visible GT masks rendered from the GT poses (``--render-masks``); one renderer, in this thread."""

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


def _load_predictor(path: str, device: str, class_agnostic_nms: float | bool | None = None,
                    pose_source: str | None = None, overrides: Sequence[str] = ()) -> Any:
    """The checkpoint's Predictor; ``overrides``: ``KEY=JSON`` values of its test-time config fields
    (:data:`deep6dpose.model.config.TEST_TIME_FIELDS`, ``--set``)."""
    from deep6dpose.model.config import TEST_TIME_FIELDS, parse_overrides
    from deep6dpose.inference.predictor import Predictor

    changes = parse_overrides(list(overrides), allowed=TEST_TIME_FIELDS)
    return Predictor.from_checkpoint(path, device=device, class_agnostic_nms=class_agnostic_nms,
                                     pose_source=pose_source, config_overrides=changes)


def _nms_option(value: str) -> float | bool:
    """``--class-agnostic-nms``: ``off`` or an IoU in (0, 1]."""
    if value.strip().lower() == "off":
        return False
    try:
        iou = float(value)
    except ValueError:
        iou = -1.0
    if not 0.0 < iou <= 1.0:
        raise argparse.ArgumentTypeError(f"expected 'off' or an IoU in (0, 1], got {value!r}")
    return iou


SWEEP_THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95)


def _refine_option(value: str) -> tuple[str, float]:
    """``--refine-option NAME=VALUE``: a numeric keyword argument of :func:`deep6dpose.inference.refine.refine_poses`."""
    import inspect

    from deep6dpose.inference.refine import refine_poses

    names = [n for n, prm in inspect.signature(refine_poses).parameters.items() if prm.default is not prm.empty]
    name, sep, raw = value.partition("=")
    if not sep or name.strip() not in names:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME one of {', '.join(names)}, got {value!r}")
    try:
        number = float(raw)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name.strip()}: expected a number, got {raw!r}") from None
    return name.strip(), int(number) if name.strip() in ("iterations", "crop_px", "directions") else number


def _region_option(value: str) -> tuple[str, Any]:
    """``--region-option NAME=JSON``: a field of :class:`deep6dpose.inference.verify.VerifyOptions` or of its
    :class:`deep6dpose.inference.region.RegionOptions` (e.g. ``iterations=6``, ``scales=[4,2,1]``)."""
    import dataclasses
    import json

    from deep6dpose.inference.region import RegionOptions
    from deep6dpose.inference.verify import VerifyOptions

    names = sorted({f.name for f in dataclasses.fields(VerifyOptions) if f.name != "region"}
                   | {f.name for f in dataclasses.fields(RegionOptions)})
    name, sep, raw = value.partition("=")
    if not sep or name.strip() not in names:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME one of {', '.join(names)}, got {value!r}")
    try:
        parsed = json.loads(raw)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name.strip()}: expected a JSON value, got {raw!r}") from None
    return name.strip(), parsed


def region_options(pairs: Sequence[tuple[str, Any]]) -> Any:
    """The :class:`~deep6dpose.inference.verify.VerifyOptions` of ``--region-option`` pairs (defaults elsewhere)."""
    import dataclasses

    from deep6dpose.inference.region import RegionOptions
    from deep6dpose.inference.verify import VerifyOptions

    region_fields = {f.name for f in dataclasses.fields(RegionOptions)}
    region = RegionOptions(**{k: v for k, v in pairs if k in region_fields})
    return VerifyOptions(**{k: v for k, v in pairs if k not in region_fields}, region=region)


def sweep_thresholds(run_threshold: float) -> tuple[float, ...]:
    """The run's own score threshold and the :data:`SWEEP_THRESHOLDS` above it (a sweep is exact only upwards)."""
    return (float(run_threshold), *(t for t in SWEEP_THRESHOLDS if t > run_threshold + 1e-9))


def _load_dataset(data: str, split: str | None, models: str | None) -> Any:
    from deep6dpose.data.bop import BOPDataset

    return BOPDataset(data, split=split, models=models)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m deep6dpose.evaluation.evaluate",
        description="Evaluate a Deep-6DPose checkpoint on a BOP dataset: detection / segmentation F1, 2D-pose, "
        "5cm5deg, ADD(-S). Writes report.md, report.json and results.csv (BOP format) into --out.",
    )
    p.add_argument("--checkpoint", required=True, help="checkpoint file (.safetensors) written by deep6dpose.training.train")
    p.add_argument("--data", required=True, help="BOP dataset root (e.g. lmo/) or a split folder (lmo/test)")
    p.add_argument("--split", default=None, help="split folder under --data (default: the only one)")
    p.add_argument("--models", default=None, help="models folder with models_info.json (default: <data>/models); "
                   "ADD uses <data>/models_eval when present")
    p.add_argument("--out", default="eval", help="output folder (default: ./eval)")
    p.add_argument("--max-images", type=int, default=None, help="evaluate only the first N images")
    p.add_argument("--score-threshold", type=float, default=None, help="detection score threshold (default: the checkpoint's)")
    p.add_argument("--min-visib-fract", type=float, default=0.1, help="ignore GT instances less visible than this (default 0.1, as BOP19)")
    p.add_argument("--iou-threshold", type=float, default=0.5, help="box IoU matching a detection to a GT instance for the pose metrics")
    p.add_argument("--best-per-object", action="store_true", help="keep only the best detection per object and image (single-instance LINEMOD)")
    p.add_argument("--targets", default=None, metavar="FILE",
                   help="BOP's 6D localisation task: a targets file (e.g. <data>/test_targets_bop19.json); only its "
                        "images are evaluated, keeping per image the inst_count best detections of each listed object")
    p.add_argument("--class-agnostic-nms", type=_nms_option, default=None, metavar="IOU|off",
                   help="NMS across classes at this box IoU, or off (default: the checkpoint's setting)")
    p.add_argument("--pose-source", default=None, choices=("regress", "pnp", "auto"),
                   help="which pose the detections report (default: the checkpoint's config.pose_source): the pose "
                        "head's regression, or PnP on the coordinate head's output")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="a test-time config field for this run, e.g. --set rpn_post_nms_top_n_test=100 (repeatable; "
                        "fields: deep6dpose.model.config.TEST_TIME_FIELDS)")
    p.add_argument("--refine", action="store_true",
                   help="refine the poses with the objects' models (--models, default <data>/models): by default on "
                        "the image's colours with hypotheses and verification (deep6dpose.inference.verify)")
    p.add_argument("--refine-method", default="region", choices=("region", "mask"),
                   help="with --refine: region (the default: region-based refinement and verification) or mask "
                        "(the silhouette fit to the predicted masks, deep6dpose.inference.refine)")
    p.add_argument("--region-option", action="append", default=[], type=_region_option, metavar="NAME=JSON",
                   help="an option of the region refiner (VerifyOptions / RegionOptions fields; repeatable), "
                        "e.g. iterations=6 or class_score=0")
    p.add_argument("--viewpoint-cache", default=None, metavar="DIR",
                   help="where the objects' viewpoint models are cached (default: $XDG_CACHE_HOME/deep6dpose)")
    p.add_argument("--refine-option", action="append", default=[], type=_refine_option, metavar="NAME=VALUE",
                   help="an option of deep6dpose.inference.refine.refine_poses for --refine-method mask "
                        "(repeatable), e.g. accept_cost=1.0")
    p.add_argument("--refine-points", type=int, default=1000, metavar="N",
                   help="model vertices the refinement fits per object (default 1000)")
    p.add_argument("--score-sweep", action="store_true",
                   help="add detection F1 and pose recalls at each score threshold from the run's upwards (exact: "
                        "run with a low --score-threshold, e.g. 0.05, to sweep the whole range)")
    p.add_argument("--render-masks", action="store_true", help="render GT visible masks when the dataset has none (approximate)")
    p.add_argument("--device", default="auto", help="torch device for the network (default: auto)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (0 ok, 2 user error)."""
    args = build_parser().parse_args(argv)

    def work() -> None:
        check_model_and_data(args.checkpoint, args.data, args.max_images)
        if not 0.0 <= args.min_visib_fract <= 1.0:
            raise InputError(f"--min-visib-fract must be in [0, 1], got {args.min_visib_fract}")
        if args.targets is not None and args.best_per_object:
            raise InputError("--targets and --best-per-object are two protocols; give one of them")
        targets = load_test_targets(args.targets) if args.targets is not None else None
        dataset = _load_dataset(args.data, args.split, args.models)
        if not dataset.images:
            raise InputError(f"--data {args.data}: the split has no images")
        if targets is not None and not listed_images(dataset.images, targets):
            raise InputError(f"--targets {args.targets}: lists none of the {len(dataset.images)} images of --data "
                             f"{args.data} (scene_id, im_id)")
        predictor = _load_predictor(args.checkpoint, args.device, args.class_agnostic_nms, args.pose_source, args.set)
        points = None
        if args.refine:
            if args.refine_points < 3:
                raise InputError(f"--refine-points must be at least 3, got {args.refine_points}")
            # the models are read once: the refinement fits them and the metrics score with them
            points = dataset_model_points(dataset, [o for o, _ in predictor.classes])
            if args.refine_method == "mask":
                predictor.set_object_points(points, n=args.refine_points)
                predictor.refine_options = dict(args.refine_option)
            else:
                models = args.models if args.models is not None else getattr(dataset, "models_dir", None)
                if models is None:
                    raise InputError(f"--refine: no models folder (give --models DIR; {args.data} has no models/)")
                predictor.viewpoint_cache = args.viewpoint_cache
                predictor.set_models(models)
                predictor.verify_options = region_options(args.region_option)
            predictor.refine = args.refine_method
        report = evaluate_dataset(
            predictor, dataset, model_points=points, score_threshold=args.score_threshold,
            min_visib_fract=args.min_visib_fract,
            max_images=args.max_images, iou_threshold=args.iou_threshold, best_per_object=args.best_per_object,
            targets=targets, gt_masks=_RenderedMasks(dataset) if args.render_masks else None, progress=not args.no_progress,
        )
        if args.score_sweep:
            run_thr = args.score_threshold if args.score_threshold is not None else predictor.score_threshold
            report.sweep_thresholds = sweep_thresholds(run_thr)
        paths = write_report(report, args.out)
        print(report.to_markdown(), end="")
        print(f"wrote {paths['markdown']}, {paths['json']}, {paths['csv']}", file=sys.stderr)

    return run_cli(work)


if __name__ == "__main__":
    raise SystemExit(main())
