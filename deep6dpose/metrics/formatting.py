"""Markdown tables of the report's extra views: the score sweep, the misses, the visibility bins."""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence



def _num(v: float | None, spec: str = ".1f", scale: float = 1.0) -> str:
    """A table cell: ``scale * v`` formatted with ``spec``, or "n/a" for None."""
    return "n/a" if v is None else format(scale * v, spec)


def sweep_markdown(sweep: Sequence[Mapping[str, Any]], chosen: float | None = None) -> str:
    """Rows of :meth:`DatasetReport.score_sweep` as a Markdown table; the row at ``chosen`` marked ``<-``."""
    lines = ["| score threshold | det F1 | 2D-pose | ADD(-S) | TP | FP | GT |", "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in sweep:
        mark = " **<-**" if chosen is not None and r["score_threshold"] == chosen else ""
        lines.append(f"| {r['score_threshold']:.2f}{mark} | {_num(r['det_f1'], scale=100.0)} | {_num(r['pose2d'])} | "
                     f"{_num(r['add_s'])} | {r['tp']} | {r['fp']} | {r['n_gt']} |")
    return "\n".join(lines) + "\n"


def misses_markdown(rows: Sequence[Mapping[str, Any]], name: Callable[[int], str]) -> str:
    """Rows of :meth:`DatasetReport.miss_rows` as a Markdown table; ``name(obj_id)`` labels the confused objects."""
    lines = ["| object | GT | missed | boxed as another object | mistaken for |", "|---|---:|---:|---:|---|"]
    for r in rows:
        which = ", ".join(f"{name(o)} ({o}) x{c}" for o, c in r["mistaken_for"].items()) or "-"
        lines.append(f"| {r['name']} ({r['obj_id']}) | {r['n_gt']} | {r['n_missed']} | {r['n_other']} | {which} |")
    return "\n".join(lines) + "\n"


def visibility_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """Rows of :meth:`DatasetReport.visibility_rows` as a Markdown table."""
    lines = ["| visible fraction | GT | detected | 2D-pose | ADD(-S) | med re (deg) | med dz (mm) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for k, r in enumerate(rows):
        close = "]" if k == len(rows) - 1 else ")"
        lines.append(f"| [{r['visib_lo']:.1f}, {r['visib_hi']:.1f}{close} | {r['n_gt']} | {_num(r['detected'])} | "
                     f"{_num(r['pose2d'])} | {_num(r['add_s'])} | {_num(r['median_re_deg'], '.2f')} | "
                     f"{_num(r['median_te_z_mm'], '.2f')} |")
    return "\n".join(lines) + "\n"
