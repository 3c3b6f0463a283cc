"""BOP test targets: ``test_targets_bop19.json``, the images and object instances a BOP benchmark
scores (bop_toolkit's ``inout.load_json`` of that file, used by its ``eval_bop19_pose.py``).

The file is a JSON list of ``{"scene_id", "im_id", "obj_id", "inst_count"}``: in image ``(scene_id, im_id)``,
``inst_count`` instances of ``obj_id`` are to be localised. BOP's 6D *localisation* task gives a method these
identities and counts; :func:`keep_targets` applies them to a list of detections.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

from deep6dpose.errors import BOPFormatError
from deep6dpose.fileio import check_path_name
from deep6dpose.structures import Detection
from deep6dpose.data.bop import load_json

Targets = dict[tuple[int, int], dict[int, int]]
"""``{(scene_id, im_id): {obj_id: inst_count}}``."""

_FIELDS = ("scene_id", "im_id", "obj_id", "inst_count")


def load_test_targets(path: str | os.PathLike) -> Targets:
    """Read a BOP targets file into ``{(scene_id, im_id): {obj_id: inst_count}}``.

    Raises:
        BOPFormatError: the file is missing or unparsable, not a list, an entry lacks one of ``scene_id``,
            ``im_id``, ``obj_id``, ``inst_count`` or holds a non-integer there, ``inst_count`` is below 1, or an
            ``(scene_id, im_id, obj_id)`` is listed twice; the message names the file, the entry and the field.
    """
    path = check_path_name(path, BOPFormatError)
    entries = load_json(path)
    if not isinstance(entries, list):
        raise BOPFormatError(f"{path}: expected a JSON list of targets, got {type(entries).__name__}")
    targets: Targets = {}
    for n, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise BOPFormatError(f"{path}: entry {n}: expected an object, got {type(entry).__name__}")
        values: dict[str, int] = {}
        for field in _FIELDS:
            if field not in entry:
                raise BOPFormatError(f"{path}: entry {n}: missing key {field!r}")
            value = entry[field]
            if isinstance(value, bool) or not isinstance(value, int):
                raise BOPFormatError(f"{path}: entry {n}: {field} must be an integer, got {value!r:.40}")
            values[field] = value
        if values["inst_count"] < 1:
            raise BOPFormatError(f"{path}: entry {n}: inst_count must be at least 1, got {values['inst_count']}")
        image = targets.setdefault((values["scene_id"], values["im_id"]), {})
        if values["obj_id"] in image:
            raise BOPFormatError(f"{path}: entry {n}: scene_id {values['scene_id']}, im_id {values['im_id']}, "
                                 f"obj_id {values['obj_id']} is listed twice")
        image[values["obj_id"]] = values["inst_count"]
    return targets


def keep_targets(dets: Sequence[Detection], counts: Mapping[int, int]) -> list[Detection]:
    """The detections BOP's localisation task keeps: for each ``obj_id`` of ``counts`` its ``counts[obj_id]``
    highest-scoring detections; none of the other objects. The order of ``dets`` is kept.

    Args:
        dets: one image's detections.
        counts: ``{obj_id: inst_count}`` of that image (a value of :func:`load_test_targets`).
    """
    ranked = sorted(range(len(dets)), key=lambda i: -float(dets[i].score))
    kept: set[int] = set()
    taken: dict[int, int] = {}
    for i in ranked:
        o = int(dets[i].obj_id)
        if taken.get(o, 0) < int(counts.get(o, 0)):
            taken[o] = taken.get(o, 0) + 1
            kept.add(i)
    return [d for i, d in enumerate(dets) if i in kept]

