"""Which part of the pose limits ADD(-S)? The recall with the ground truth put into one pose component at a time.

``python -m deep6dpose.cli.error_budget --eval DIR --data DIR [--split S] [--models DIR] [--out FILE.json]``

``DIR`` is the output folder of ``deep6dpose-evaluate`` (``report.json`` and ``results.csv``); the dataset
is the one it evaluated. For every evaluated ground-truth instance the matched estimate ``(R, t)`` is scored again
with ADD(-S) after swapping in the ground truth of one component:

- ``predicted``: the estimate as it is (the report's ADD(-S) recall).
- ``gt_rotation``: ``(R_gt, t)``: what perfect rotation would give, so the remaining failures are translation's.
- ``gt_translation``: ``(R, t_gt)``.
- ``gt_depth``: ``(R, t * t_gt[2] / t[2])``: the depth made exact along the estimate's own viewing ray, so the
  projected centre (the box-centre offset) keeps its error.
- ``gt_rotation_and_depth``: ``(R_gt, t * t_gt[2] / t[2])``: only the projected centre's error remains.

A recall is over all evaluated instances, like the report's (an unmatched instance fails in every row, so
``100 - det_recall`` is out of reach of any pose component). The threshold and the metric (ADD or ADI) of each
instance are the report's (``add_threshold``, ``add_s_metric``). Units: mm throughout; recalls in %.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from deep6dpose.data.bop import BOPDataset
from deep6dpose.errors import InputError
from deep6dpose.evaluation.evaluate import dataset_model_points
from deep6dpose.data.bop_results import load_bop_results
from deep6dpose.metrics import add_or_adi

SWAPS = ("predicted", "gt_rotation", "gt_translation", "gt_depth", "gt_rotation_and_depth")


def swapped_poses(R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The estimate with one component replaced by the ground truth, for each of :data:`SWAPS`.

    Args:
        R, R_gt: (3, 3) model-to-camera rotations. t, t_gt: (3,) translations, mm (``t[2] > 0``).
    Returns:
        ``{swap: (R', t')}``.
    """
    t_depth = t * (t_gt[2] / t[2])
    return {"predicted": (R, t), "gt_rotation": (R_gt, t), "gt_translation": (R, t_gt), "gt_depth": (R, t_depth),
            "gt_rotation_and_depth": (R_gt, t_depth)}


def error_budget(
    gt_rows: Sequence[Mapping[str, Any]],
    estimates: Sequence[Mapping[str, Any]],
    gt_poses: Mapping[tuple[int, int, int], tuple[np.ndarray, np.ndarray]],
    model_points: Mapping[int, np.ndarray],
) -> dict[str, Any]:
    """ADD(-S) recall (%) of each swap of :data:`SWAPS` over the evaluated instances.

    Args:
        gt_rows: ``report.json``'s ``gt_rows`` (``scene_id``, ``im_id``, ``gt_id``, ``obj_id``, ``det_index``,
            ``add_threshold`` mm, ``add_s_metric``, ``add_s``).
        estimates: the BOP rows of the same run in the report's order (``results.csv``): an image's rows are its
            detections in order, which ``det_index`` counts.
        gt_poses: ``(scene_id, im_id, gt_id) -> (R_gt (3, 3), t_gt (3,) mm)``.
        model_points: obj_id -> (N, 3) model points, mm (the ones the report was computed with).
    Returns:
        ``{"n_gt": int, "n_matched": int, "recall": {swap: %}, "per_object": {obj_id: {swap: %}}}``: ``recall``
        is the mean over objects, as the report's average row.
    Raises:
        InputError: a row's estimate or ground truth is missing, or its recomputed ADD(-S) differs from the
            report's (the CSV, the report and the dataset are not of one run).
    """
    per_image: dict[tuple[int, int], list[Mapping[str, Any]]] = defaultdict(list)
    for e in estimates:
        per_image[(int(e["scene_id"]), int(e["im_id"]))].append(e)
    passed: dict[int, dict[str, int]] = defaultdict(lambda: dict.fromkeys(SWAPS, 0))
    n_gt: dict[int, int] = defaultdict(int)
    matched = 0
    for row in gt_rows:
        n_gt[int(row["obj_id"])] += 1
        if row["det_index"] is None:
            continue
        key = (int(row["scene_id"]), int(row["im_id"]))
        dets = per_image.get(key, [])
        if row["det_index"] >= len(dets) or int(dets[row["det_index"]]["obj_id"]) != int(row["obj_id"]):
            raise InputError(f"scene {key[0]} image {key[1]}: estimate {row['det_index']} of obj_id {row['obj_id']} "
                             "is not in results.csv: the CSV is not of the report's run")
        gt = gt_poses.get((*key, int(row["gt_id"])))
        if gt is None:
            raise InputError(f"scene {key[0]} image {key[1]}: no ground truth gt_id {row['gt_id']} in --data")
        R, t = np.asarray(dets[row["det_index"]]["R"], np.float64), np.asarray(dets[row["det_index"]]["t"], np.float64)
        R_gt, t_gt = (np.asarray(x, np.float64) for x in gt)
        symmetric = row["add_s_metric"] == "adi"
        pts = np.asarray(model_points[int(row["obj_id"])], np.float64)
        errors = {k: add_or_adi(Rs, ts, R_gt, t_gt, pts, symmetric)
                  for k, (Rs, ts) in swapped_poses(R, t, R_gt, t_gt).items()}
        if not np.isclose(errors["predicted"], row["add_s"], rtol=1e-4, atol=1e-3):
            raise InputError(f"scene {key[0]} image {key[1]} gt_id {row['gt_id']}: ADD(-S) {errors['predicted']:.3f} "
                             f"mm here but {row['add_s']:.3f} mm in the report: --data is not the evaluated dataset")
        matched += 1
        for k, err in errors.items():
            passed[int(row["obj_id"])][k] += err < row["add_threshold"]
    per_object = {o: {k: 100.0 * passed[o][k] / n for k in SWAPS} for o, n in sorted(n_gt.items())}
    recall = {k: float(np.mean([r[k] for r in per_object.values()])) if per_object else None for k in SWAPS}
    return {"n_gt": len(gt_rows), "n_matched": matched, "recall": recall, "per_object": per_object}


def budget_markdown(budget: Mapping[str, Any], names: Mapping[int, str] | None = None) -> str:
    """The budget as a Markdown table: one row per swap, one column per object and the average."""
    objs = list(budget["per_object"])
    head = [str((names or {}).get(o, o)) for o in objs]
    lines = [f"ADD(-S) recall (%) over {budget['n_gt']} instances ({budget['n_matched']} matched); average = mean "
             "over objects:", "", "| pose used | " + " | ".join(head) + " | average |",
             "|---|" + "---:|" * (len(objs) + 1)]
    for k in SWAPS:
        avg = budget["recall"][k]
        cells = [f"{budget['per_object'][o][k]:.1f}" for o in objs] + ["n/a" if avg is None else f"{avg:.1f}"]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def read_report(eval_dir: str | Path) -> dict[str, Any]:
    """``report.json`` of an ``evaluate`` output folder.

    Raises:
        InputError: the file is missing, not JSON, or has no ``gt_rows`` (named with its path).
    """
    path = Path(eval_dir) / "report.json"
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise InputError(f"--eval {eval_dir}: cannot read report.json ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e.msg}, line {e.lineno})") from None
    if "gt_rows" not in report:
        raise InputError(f"{path}: no gt_rows: not a report of deep6dpose-evaluate")
    return report


def report_names(report: Mapping[str, Any]) -> dict[int, str]:
    """obj_id -> name of the objects rows of a report (empty when it has none)."""
    return {int(r["obj_id"]): str(r["name"]) for r in report.get("objects", []) if r.get("obj_id") is not None}


def budget_for_run(eval_dir: str | Path, dataset: BOPDataset, report: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """:func:`error_budget` of an ``evaluate`` output folder and the dataset it evaluated.

    Args:
        report: the folder's ``report.json`` when already read (:func:`read_report`), else it is read here.
    """
    report = read_report(eval_dir) if report is None else report
    estimates = load_bop_results(Path(eval_dir) / "results.csv")
    keys = {(int(r["scene_id"]), int(r["im_id"])) for r in report["gt_rows"] if r["det_index"] is not None}
    index = {tuple(map(int, k)): i for i, k in enumerate(dataset.images)}
    gt_poses: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}
    for key in sorted(keys):
        if key not in index:
            raise InputError(f"scene {key[0]} image {key[1]} of {Path(eval_dir) / 'report.json'} is not in --data")
        for g in dataset.gt(index[key], load_masks=False):
            gt_poses[(*key, g.gt_id)] = (g.R, g.t)
    obj_ids = sorted({int(r["obj_id"]) for r in report["gt_rows"]})
    return error_budget(report["gt_rows"], estimates, gt_poses, dataset_model_points(dataset, obj_ids))
