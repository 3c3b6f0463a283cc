"""The BOP results format, in and out: one CSV line per pose estimate, ``scene_id,im_id,obj_id,score,R,t,time``
(bop_toolkit's ``inout.save_bop_results`` / ``load_bop_results``). ``R`` is stored as 9 space-separated values,
row-major, model to camera; ``t`` as 3, in mm; ``time`` is the seconds for the whole image (-1 when unknown)."""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from deep6dpose.errors import BOPFormatError
from deep6dpose.fileio import atomic_write_text

BOP_CSV_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


def bop_results_text(rows: Iterable[Mapping[str, Any]]) -> str:
    """The BOP results CSV of ``rows`` as text (header included).

    Args:
        rows: dicts with ``scene_id``, ``im_id``, ``obj_id`` (ints), ``score`` (float), ``R`` (3, 3) model to
            camera, ``t`` (3,) mm, and optionally ``time`` (seconds for the whole image; -1 when unknown).
    """
    buf = io.StringIO()
    buf.write(",".join(BOP_CSV_HEADER) + "\n")
    for r in rows:
        R = np.asarray(r["R"], dtype=np.float64).reshape(9)
        t = np.asarray(r["t"], dtype=np.float64).reshape(3)
        # repr-precision floats so a round trip is exact.
        buf.write(
            f"{int(r['scene_id'])},{int(r['im_id'])},{int(r['obj_id'])},{float(r['score'])!r},"
            f"{' '.join(repr(float(v)) for v in R)},{' '.join(repr(float(v)) for v in t)},"
            f"{float(r.get('time', -1.0))!r}\n"
        )
    return buf.getvalue()


def save_bop_results(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]]) -> None:
    """Write :func:`bop_results_text` of ``rows`` to ``path`` (a ``.csv``), atomically."""
    atomic_write_text(path, bop_results_text(rows))


def load_bop_results(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a BOP results CSV (header ``scene_id,im_id,obj_id,score,R,t,time``).

    Returns:
        One dict per line: ``scene_id``, ``im_id``, ``obj_id`` (int), ``score`` (float), ``R`` (3, 3) float64,
        ``t`` (3,) float64 mm, ``time`` (float seconds, -1 when unknown).
    Raises:
        BOPFormatError: missing file, wrong header, or a malformed line (named with its line number).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise BOPFormatError(f"{path}: cannot read BOP results CSV ({e.strerror})") from None
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None or tuple(h.strip() for h in header) != BOP_CSV_HEADER:
        raise BOPFormatError(f"{path}: header must be {','.join(BOP_CSV_HEADER)}, got {','.join(header or [])!r}")
    out = []
    for lineno, fields in enumerate(reader, start=2):
        if not fields:
            continue
        try:
            if len(fields) != 7:
                raise ValueError(f"expected 7 fields, got {len(fields)}")
            R = np.array([float(v) for v in fields[4].split()], dtype=np.float64)
            t = np.array([float(v) for v in fields[5].split()], dtype=np.float64)
            if R.size != 9 or t.size != 3:
                raise ValueError(f"R needs 9 values and t 3, got {R.size} and {t.size}")
            out.append({
                "scene_id": int(fields[0]), "im_id": int(fields[1]), "obj_id": int(fields[2]),
                "score": float(fields[3]), "R": R.reshape(3, 3), "t": t, "time": float(fields[6]),
            })
        except ValueError as e:
            raise BOPFormatError(f"{path}, line {lineno}: {e}") from None
    return out
