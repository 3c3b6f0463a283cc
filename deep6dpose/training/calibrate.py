"""Choose a checkpoint's detection score threshold on validation data, and store it in the checkpoint.

Usage::

    python -m deep6dpose.cli.calibrate --checkpoint model.safetensors --data /path/to/validation_bop \\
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

from pathlib import Path
from typing import Any, Sequence

from deep6dpose.model.checkpoint import load_checkpoint, save_checkpoint
from deep6dpose.errors import InputError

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
