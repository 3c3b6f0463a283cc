"""``deep6dpose-evaluate``: evaluate a checkpoint on a BOP dataset split with
:func:`deep6dpose.evaluation.evaluate.evaluate_dataset` and write the report.

``python -m deep6dpose.cli.evaluate --checkpoint model.safetensors --data /path/to/lmo --split test [--out DIR]``
writes ``report.md``, ``report.json`` and ``results.csv`` (BOP results format) into ``--out`` and prints the table.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, Sequence

from deep6dpose.cli.common import check_model_and_data, run_cli
from deep6dpose.data.bop_targets import load_test_targets
from deep6dpose.errors import InputError
from deep6dpose.evaluation.evaluate import (RenderedMasks, dataset_model_points, evaluate_dataset, listed_images,
                                            sweep_thresholds, write_report)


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


def verify_options_of(args: argparse.Namespace) -> Any:
    """The region refiner's options of parsed arguments: ``--region-option`` pairs, and ``--no-class-hypotheses``
    (``class_score=0``)."""
    pairs = list(args.region_option) + ([("class_score", 0.0)] if args.no_class_hypotheses else [])
    return region_options(pairs)


def _load_dataset(data: str, split: str | None, models: str | None) -> Any:
    from deep6dpose.data.bop import BOPDataset

    return BOPDataset(data, split=split, models=models)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m deep6dpose.cli.evaluate",
        description="Evaluate a Deep-6DPose checkpoint on a BOP dataset: detection / segmentation F1, 2D-pose, "
        "5cm5deg, ADD(-S). Writes report.md, report.json and results.csv (BOP format) into --out.",
    )
    p.add_argument("--checkpoint", required=True, help="checkpoint file (.safetensors) written by deep6dpose-train")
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
    p.add_argument("--no-class-hypotheses", action="store_true",
                   help="with --refine: no class hypotheses (the box's other classes are not tried), so the "
                        "network's heads run at the score threshold only, as without refinement (faster); the "
                        "same as --region-option class_score=0")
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
                predictor.verify_options = verify_options_of(args)
            predictor.refine = args.refine_method
        report = evaluate_dataset(
            predictor, dataset, model_points=points, score_threshold=args.score_threshold,
            min_visib_fract=args.min_visib_fract,
            max_images=args.max_images, iou_threshold=args.iou_threshold, best_per_object=args.best_per_object,
            targets=targets, gt_masks=RenderedMasks(dataset) if args.render_masks else None, progress=not args.no_progress,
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
