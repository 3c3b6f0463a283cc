"""Image results accumulated into the paper's per-object tables (F1 at IoU 0.5 / 0.9, 2D-pose, 5cm5deg,
ADD(-S)) with an average row, the score sweep, misses and visibility bins, as Markdown and JSON."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import numpy as np

from deep6dpose.errors import InputError
from deep6dpose.fileio import json_value
from deep6dpose.metrics.formatting import _num, misses_markdown, sweep_markdown, visibility_markdown
from deep6dpose.metrics.matching import GTRow, ImageResult
from deep6dpose.metrics.pose_error import (ADD_FRACTION, CM_THRESHOLD, DEG_THRESHOLD, F1_IOU_THRESHOLDS, POSE2D_IOU_THRESHOLD,
                         PROJ_THRESHOLD_PX, VISIB_BINS)


# --------------------------------------------------------------------------------------------------------------
# Per-dataset aggregation
# --------------------------------------------------------------------------------------------------------------


def f1_score(tp: int, fp: int, fn: int) -> float | None:
    """F1 = 2PR / (P + R) with P = TP / (TP + FP), R = TP / (TP + FN); None when there is nothing to count."""
    if tp + fp + fn == 0:
        return None
    if tp == 0:
        return 0.0
    p, r = tp / (tp + fp), tp / (tp + fn)
    return 2 * p * r / (p + r)



@dataclass
class DatasetReport:
    """Accumulates :class:`ImageResult` s into the per-object table of the paper plus an "average" row.

    Conventions:
        * Pose metrics (2D-pose, 5cm5deg, ADD(-S), 2D projection) are recalls over all evaluated GT instances:
          an instance without a matched detection counts as a failure (the BOP / paper convention).
        * Median re / te are over the matched instances only (an unmatched one has no estimate).
        * F1 = 2PR / (P + R) from TP / FP / FN summed over images, per object, at box (detection) or mask
          (segmentation) IoU 0.5 and 0.9. Segmentation F1 is n/a unless every image had GT masks.
        * The "average" row is the mean over objects of the per-object values (as the paper's tables);
          its counts are sums and its medians are over all matched instances.

    Attributes:
        names: obj_id -> object name for the table. results: the accumulated image results.
        sweep_thresholds: score thresholds of a :meth:`score_sweep` to add to the outputs (none by default).
    """

    names: dict[int, str] = field(default_factory=dict)
    results: list[ImageResult] = field(default_factory=list)
    sweep_thresholds: tuple[float, ...] = ()

    def add_image(self, result: ImageResult) -> None:
        """Accumulate one image."""
        self.results.append(result)

    # -- aggregation -------------------------------------------------------------------------------------------

    def _name(self, obj_id: int) -> str:
        return self.names.get(obj_id, f"obj_{obj_id:06d}")

    def _seg_available(self) -> bool:
        return bool(self.results) and all(r.counts.get("mask@0.5") is not None for r in self.results)

    def _object_ids(self) -> list[int]:
        ids = {row.obj_id for r in self.results for row in r.rows}
        for r in self.results:
            for c in r.counts.values():
                if c:
                    ids |= set(c)
        return sorted(ids)

    def _rows_by_object(self) -> dict[int, list[GTRow]]:
        """obj_id -> its GT rows over all images, for every object of :meth:`_object_ids` (possibly empty)."""
        out: dict[int, list[GTRow]] = {obj: [] for obj in self._object_ids()}
        for r in self.results:
            for row in r.rows:
                out[row.obj_id].append(row)
        return out

    def _summed_counts(self, key: str) -> dict[int, list[int]]:
        out: dict[int, list[int]] = {}
        for r in self.results:
            for obj, c in (r.counts.get(key) or {}).items():
                acc = out.setdefault(obj, [0, 0, 0])
                for i in range(3):
                    acc[i] += c[i]
        return out

    def object_rows(self) -> list[dict[str, Any]]:
        """One dict per obj_id: identifiers, counts, F1s (fractions in [0, 1]), pose recalls (%), medians."""
        seg = self._seg_available()
        counts = {k: self._summed_counts(k) for k in ("box@0.5", "box@0.9", "mask@0.5", "mask@0.9")}
        out = []
        for obj, rows in self._rows_by_object().items():
            matched = [row for row in rows if row.matched]
            n = len(rows)
            pct = lambda key: (100.0 * sum(getattr(row, key) for row in rows) / n) if n else None
            c50, c90 = counts["box@0.5"].get(obj, [0, 0, 0]), counts["box@0.9"].get(obj, [0, 0, 0])
            out.append({
                "obj_id": obj,
                "name": self._name(obj),
                "n_gt": n,
                "n_matched": len(matched),
                "n_fp": c50[1],
                "metric": "ADD-S" if any(row.add_s_metric == "adi" for row in rows) else "ADD",
                "det_f1_50": f1_score(*c50),
                "det_f1_90": f1_score(*c90),
                "seg_f1_50": f1_score(*counts["mask@0.5"].get(obj, [0, 0, 0])) if seg else None,
                "seg_f1_90": f1_score(*counts["mask@0.9"].get(obj, [0, 0, 0])) if seg else None,
                "pose2d": pct("pose2d_pass"),
                "cm5deg5": pct("cm5deg5_pass"),
                "add_s": pct("add_pass"),
                "proj5px": pct("proj_pass"),
                "median_re_deg": float(np.median([row.re for row in matched])) if matched else None,
                "median_te_mm": float(np.median([row.te for row in matched])) if matched else None,
                "median_te_z_mm": float(np.median([row.te_z for row in matched])) if matched else None,
                "tp_fp_fn": {k: counts[k].get(obj, [0, 0, 0]) if (seg or k.startswith("box")) else None for k in counts},
            })
        return out

    def average_row(self, object_rows: list[dict[str, Any]] | None = None) -> dict[str, Any]:
        """The "average" row: means over objects of the per-object values; summed counts; pooled medians."""
        objs = self.object_rows() if object_rows is None else object_rows
        mean = lambda key: (float(np.mean(v)) if (v := [o[key] for o in objs if o[key] is not None]) else None)
        matched = [row for r in self.results for row in r.rows if row.matched]
        avg: dict[str, Any] = {"obj_id": None, "name": "average"}
        for key in ("n_gt", "n_matched", "n_fp"):
            avg[key] = int(sum(o[key] for o in objs))
        for key in ("det_f1_50", "det_f1_90", "seg_f1_50", "seg_f1_90", "pose2d", "cm5deg5", "add_s", "proj5px"):
            avg[key] = mean(key)
        avg["median_re_deg"] = float(np.median([r.re for r in matched])) if matched else None
        avg["median_te_mm"] = float(np.median([r.te for r in matched])) if matched else None
        avg["median_te_z_mm"] = float(np.median([r.te_z for r in matched])) if matched else None
        return avg

    def score_sweep(self, thresholds: Sequence[float]) -> list[dict[str, Any]]:
        """The "average" row's detection F1 and pose recalls at each of ``thresholds``, from this one run.

        Matching is greedy by descending score (:func:`match_detections`), so dropping the detections scored below
        ``tau`` leaves every other match as it was: a matched instance stays matched iff its detection scores
        ``>= tau``, a false positive stays one iff it does. The sweep is therefore what a run at ``tau`` reports,
        exactly, for every ``tau`` at or above the threshold this run used (bar an image hitting the network's
        per-image detection cap). F1 is at the pose-matching IoU of the run (``iou_threshold``, 0.5 by default).

        Args:
            thresholds: score thresholds in [0, 1].
        Returns:
            one dict per threshold: ``score_threshold``, ``det_f1`` (mean over objects, a fraction), ``pose2d``,
            ``add_s`` (means over objects, %), ``tp`` and ``fp`` (sums), ``n_gt``.
        """
        grouped = self._rows_by_object()
        n_gt = sum(len(v) for v in grouped.values())
        fps = [fp for r in self.results for fp in r.false_positives]
        by_obj = {obj: (orows, [f.score for f in fps if f.obj_id == obj]) for obj, orows in grouped.items()}
        out = []
        for tau in thresholds:
            tau = float(tau)
            f1s, pose2d, add_s, tp_all, fp_all = [], [], [], 0, 0
            for orows, fp_scores in by_obj.values():
                kept = [row for row in orows if row.matched and row.score is not None and row.score >= tau]
                tp, fp = len(kept), sum(1 for score in fp_scores if score >= tau)
                tp_all, fp_all = tp_all + tp, fp_all + fp
                if (f1 := f1_score(tp, fp, len(orows) - tp)) is not None:
                    f1s.append(f1)
                if orows:
                    pose2d.append(100.0 * sum(row.pose2d_pass for row in kept) / len(orows))
                    add_s.append(100.0 * sum(row.add_pass for row in kept) / len(orows))
            mean = lambda v: float(np.mean(v)) if v else None
            out.append({"score_threshold": tau, "det_f1": mean(f1s), "pose2d": mean(pose2d), "add_s": mean(add_s),
                        "tp": tp_all, "fp": fp_all, "n_gt": n_gt})
        return out

    def miss_rows(self) -> list[dict[str, Any]]:
        """Per object: its unmatched GT instances, and how many of them a detection of another object boxed.

        Returns:
            one dict per obj_id with GT rows: ``obj_id``, ``name``, ``n_gt``, ``n_missed`` (no matched detection),
            ``n_other`` (missed, but boxed at the matching IoU by a detection of another object) and
            ``mistaken_for`` (other obj_id -> count, most frequent first).
        """
        out = []
        for obj, rows in self._rows_by_object().items():
            if not rows:
                continue
            missed = [row for row in rows if not row.matched]
            other = Counter(row.other_obj_id for row in missed if row.other_obj_id is not None)
            out.append({"obj_id": obj, "name": self._name(obj), "n_gt": len(rows), "n_missed": len(missed),
                        "n_other": int(sum(other.values())), "mistaken_for": dict(other.most_common())})
        return out

    def visibility_rows(self, edges: Sequence[float] = VISIB_BINS) -> list[dict[str, Any]]:
        """Detection and pose recalls of the GT instances binned by their visible fraction (occlusion).

        Pooled over instances of all objects (a bin holds too few of one object for a mean over objects). Bins are
        ``[lo, hi)``, the last one closed; instances outside ``[edges[0], edges[-1]]`` are not counted.

        Args:
            edges: increasing bin edges in [0, 1].
        Returns:
            one dict per bin: ``visib_lo``, ``visib_hi``, ``n_gt``, ``detected`` (% of the bin's instances with
            a matched detection), ``pose2d``, ``add_s`` (%, None for an empty bin), ``median_re_deg`` and
            ``median_te_z_mm`` (over the matched ones, None when there is none).
        """
        edges = [float(e) for e in edges]
        if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
            raise InputError(f"visibility_rows: edges must increase, got {edges}")
        rows = [row for r in self.results for row in r.rows]
        out = []
        for k, (lo, hi) in enumerate(zip(edges, edges[1:])):
            last = k == len(edges) - 2
            b = [row for row in rows if lo <= row.visib_fract and (row.visib_fract <= hi if last else row.visib_fract < hi)]
            matched = [row for row in b if row.matched]
            pct = lambda key: (100.0 * sum(getattr(row, key) for row in b) / len(b)) if b else None
            med = lambda key: float(np.median([getattr(row, key) for row in matched])) if matched else None
            out.append({"visib_lo": lo, "visib_hi": hi, "n_gt": len(b), "detected": pct("matched"),
                        "pose2d": pct("pose2d_pass"), "add_s": pct("add_pass"),
                        "median_re_deg": med("re"), "median_te_z_mm": med("te_z")})
        return out

    # -- output ------------------------------------------------------------------------------------------------

    _COLUMNS = (
        ("det F1@0.5", "det_f1_50", "f1"), ("det F1@0.9", "det_f1_90", "f1"),
        ("seg F1@0.5", "seg_f1_50", "f1"), ("seg F1@0.9", "seg_f1_90", "f1"),
        ("2D-pose", "pose2d", "pct"), ("5cm5deg", "cm5deg5", "pct"), ("ADD(-S)", "add_s", "pct"),
        ("proj 5px", "proj5px", "pct"), ("med re (deg)", "median_re_deg", "num"), ("med te (mm)", "median_te_mm", "num"),
        ("med dz (mm)", "median_te_z_mm", "num"), ("GT", "n_gt", "int"), ("matched", "n_matched", "int"), ("FP", "n_fp", "int"),
    )

    def to_markdown(self) -> str:
        """A Markdown table laid out like the paper's: one row per object, then "average". Values in %."""
        objs = self.object_rows()
        rows = objs + [self.average_row(objs)]

        cell = {"f1": lambda v: _num(v, scale=100.0),  # the paper prints F1 in percent (99.7)
                "pct": _num, "num": lambda v: _num(v, ".2f"), "int": lambda v: _num(v, ".0f")}

        head = "| object | " + " | ".join(c[0] for c in self._COLUMNS) + " |"
        sep = "|---|" + "---:|" * len(self._COLUMNS)
        lines = [head, sep]
        for r in rows:
            label = r["name"] if r["obj_id"] is None else f"{r['name']} ({r['obj_id']})" + (" *" if r.get("metric") == "ADD-S" else "")
            if r["obj_id"] is None:
                label = f"**{label}**"
            lines.append("| " + label + " | " + " | ".join(cell[kind](r[k]) for _, k, kind in self._COLUMNS) + " |")
        n_img = len(self.results)
        lines.append("")
        lines.append(
            f"{n_img} images. F1 in %, pose metrics in % of all GT instances (unmatched = failure). "
            "`*`: symmetric object, ADD-S (adi) instead of ADD. 2D-pose: IoU of projected-model boxes > 0.5; "
            "5cm5deg: te < 50 mm and re < 5 deg; ADD(-S) < 10% of the diameter; proj 5px: mean 2D projection "
            "error < 5 px. Medians over matched instances; dz: the depth part of te, |t_z error|."
            + ("" if self._seg_available() else " seg F1 n/a: the dataset has no GT visible masks.")
        )
        if any(r.rows for r in self.results):
            lines += ["", "Missed GT instances, and those boxed by a detection of another object (at the matching IoU):", "",
                      misses_markdown(self.miss_rows(), self._name).rstrip("\n")]
            lines += ["", "By visible fraction of the GT instance (pooled over objects; % of the bin's instances):", "",
                      visibility_markdown(self.visibility_rows()).rstrip("\n")]
        if self.sweep_thresholds:
            lines += ["", "By score threshold (average row; detections below the threshold dropped):", "",
                      sweep_markdown(self.score_sweep(self.sweep_thresholds)).rstrip("\n")]
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: per-object rows, the average row, the conventions and every GT / FP row."""
        objs = self.object_rows()
        times = [r.time for r in self.results if r.time is not None]
        return {
            "num_images": len(self.results),
            "num_ignored_gt": int(sum(r.num_ignored for r in self.results)),
            "mean_time_s": float(np.mean(times)) if times else None,
            "segmentation_available": self._seg_available(),
            "thresholds": {
                "pose2d_iou": POSE2D_IOU_THRESHOLD, "proj_px": PROJ_THRESHOLD_PX, "add_fraction": ADD_FRACTION,
                "cm": CM_THRESHOLD, "deg": DEG_THRESHOLD, "f1_iou": list(F1_IOU_THRESHOLDS),
            },
            "conventions": (
                "pose metrics are recalls over all evaluated GT instances (unmatched = failure); F1 values are "
                "fractions; average = mean over objects"
            ),
            "objects": objs,
            "average": self.average_row(objs),
            "gt_rows": [asdict(row) for r in self.results for row in r.rows],
            "false_positives": [asdict(fp) for r in self.results for fp in r.false_positives],
            "by_visibility": self.visibility_rows(),
            "misses": self.miss_rows(),
            **({"score_sweep": self.score_sweep(self.sweep_thresholds)} if self.sweep_thresholds else {}),
        }

    def bop_rows(self) -> list[dict[str, Any]]:
        """Every accumulated estimate as a BOP results row, with ``time`` (s per image, -1 when unknown)."""
        return [
            {**e, "time": -1.0 if r.time is None else float(r.time)} for r in self.results for e in r.estimates
        ]

    def to_json(self) -> str:
        """:meth:`to_dict` as an indented JSON string."""
        return json.dumps(json_value(self.to_dict()), indent=2)
