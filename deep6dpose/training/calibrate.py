"""Choose a checkpoint's detection score threshold on validation data, and store it in the checkpoint.

Usage::

    python -m deep6dpose.training.calibrate --checkpoint model.safetensors --data /path/to/validation_bop \\
        --out calibrated.safetensors [--split S] [--max-images N] [--objective det_f1|add_s]

The score threshold is the operating point of the detector: F1 trades precision for recall along it. The paper
keeps detections scoring >= 0.9 (``paper`` config); the ``fast`` config starts at 0.5. This tool runs the network
once at a low threshold (:data:`LOW`), sweeps the threshold upwards with
:meth:`deep6dpose.metrics.DatasetReport.score_sweep` (exact: matching is greedy by score), picks the threshold of the
best objective and writes a copy of the checkpoint whose ``config.box_score_thresh`` is that threshold, with the
sweep under ``summary["score_threshold"]``. The weights are not touched.

Choose on data the model will be judged on only if that is the point: the honest use is a validation set (for
example renders with a seed used neither for training nor for the test set), then the test set is evaluated once.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

from deep6dpose.model.checkpoint import load_checkpoint, save_checkpoint
from deep6dpose.cli.common import check_model_and_data, run_cli
from deep6dpose.errors import InputError
from deep6dpose.metrics import sweep_markdown

LOW = 0.05  # the run's threshold; the RoI heads of the Predictor already run down to it
OBJECTIVES = ("det_f1", "add_s")


def _check_objective(objective: str) -> None:
    if objective not in OBJECTIVES:
        raise InputError(f"--objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")


def choose_threshold(sweep: Sequence[dict[str, Any]], objective: str = "det_f1") -> dict[str, Any]:
    """The sweep row with the best ``objective``; ties go to the lower threshold (more recall).

    Args:
        sweep: rows of :meth:`~deep6dpose.metrics.DatasetReport.score_sweep`.
        objective: ``"det_f1"`` (detection F1 of the average row) or ``"add_s"`` (ADD(-S) recall).
    Raises:
        InputError: unknown objective, or no row has a value (no ground truth at all).
    """
    _check_objective(objective)
    rows = [r for r in sweep if r[objective] is not None]
    if not rows:
        raise InputError("calibrate: the validation data gave no ground truth to score against")
    best = max(r[objective] for r in rows)
    return min((r for r in rows if r[objective] == best), key=lambda r: r["score_threshold"])


def _predictor(ckpt: Any, device: str) -> Any:
    from deep6dpose.inference.predictor import Predictor

    return Predictor(ckpt, device=device)


def calibrate(checkpoint: str | Path, data: str | Path, out: str | Path, *, split: str | None = None,
              max_images: int | None = None, objective: str = "det_f1", device: str = "auto",
              progress: bool = True) -> dict[str, Any]:
    """Run the sweep on ``data`` and write the calibrated copy of ``checkpoint`` to ``out`` (atomically).

    Returns:
        the record stored as ``summary["score_threshold"]``: ``value``, ``objective``, ``previous``, ``data``,
        ``split``, ``num_images`` and ``sweep`` (every row).
    """
    from deep6dpose.data.bop import BOPDataset
    from deep6dpose.evaluation.evaluate import evaluate_dataset, sweep_thresholds

    _check_objective(objective)
    ckpt = load_checkpoint(checkpoint)
    dataset = BOPDataset(data, split=split)
    if not dataset.images:
        raise InputError(f"--data {data}: the split has no images")
    report = evaluate_dataset(_predictor(ckpt, device), dataset, score_threshold=LOW, max_images=max_images,
                              progress=progress)
    sweep = report.score_sweep(sweep_thresholds(LOW))
    chosen = choose_threshold(sweep, objective)
    record = {
        "value": chosen["score_threshold"], "objective": objective, "previous": ckpt.config.box_score_thresh,
        "data": str(data), "split": split, "num_images": len(report.results), "sweep": sweep,
    }
    ckpt.config = ckpt.config.replace(box_score_thresh=float(chosen["score_threshold"]))
    ckpt.summary = {**ckpt.summary, "score_threshold": record}
    save_checkpoint(out, ckpt)
    return record


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deep6dpose.training.calibrate", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="checkpoint to calibrate (.safetensors)")
    p.add_argument("--data", required=True, help="validation data: a BOP dataset root (or split folder)")
    p.add_argument("--out", required=True, help="where to write the calibrated checkpoint (may equal --checkpoint)")
    p.add_argument("--split", default=None, help="split folder under --data (default: the only one)")
    p.add_argument("--max-images", type=int, default=None, help="use only the first N images")
    p.add_argument("--objective", default="det_f1", choices=OBJECTIVES,
                   help="what the threshold maximises (default det_f1, the detection F1 at IoU 0.5)")
    p.add_argument("--device", default="auto", help="torch device (default: auto)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (0 ok, 2 user error)."""
    args = build_parser().parse_args(argv)

    def work() -> str:
        check_model_and_data(args.checkpoint, args.data, args.max_images)
        record = calibrate(args.checkpoint, args.data, args.out, split=args.split, max_images=args.max_images,
                           objective=args.objective, device=args.device, progress=not args.no_progress)
        print(sweep_markdown(record["sweep"], chosen=record["value"]), end="")
        return (f"score threshold {record['previous']:g} -> {record['value']:g} ({args.objective} on "
                f"{record['num_images']} images); wrote {args.out}")

    return run_cli(work)


if __name__ == "__main__":
    sys.exit(main())
