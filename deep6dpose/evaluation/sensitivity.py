"""How much a checkpoint's scores move when one thing about the renders changes: the sim-to-sim stand-in for the
sim-to-real gap, measured on our own renders.

Each :class:`RenderingChange` is a set of :class:`~deep6dpose.synth.generator.SynthOptions` fields changed from
the generator's defaults (mesh detail, backgrounds, lights, blur and noise, JPEG). :func:`run_sensitivity` renders
the same seed once per change (the scenes, objects and poses come from the seed; the change alters how they look),
evaluates each checkpoint on the renders of its own models, and :func:`sensitivity_markdown` writes one row per
change and checkpoint with its difference to the defaults' row. A detection F1 drop of more than
:data:`FINDING_DROP` points from one change is marked: the detector depends on that part of the rendering.

The renders are written under ``work_dir/<models name>/<change key>`` (resumable: an interrupted run re-renders
only the missing images).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from deep6dpose.errors import InputError
from deep6dpose.fileio import atomic_write_text

__all__ = ["RenderingChange", "CHANGES", "FINDING_DROP", "SensitivityRow", "run_sensitivity", "sensitivity_markdown"]

#: a drop of detection F1@0.5 (points) from one rendering change that is a finding to act on
FINDING_DROP = 2.0


@dataclass(frozen=True)
class RenderingChange:
    """One change of the renders against the generator's defaults.

    Attributes:
        key: a short folder-safe name; label: what changed, for the table;
        options: ``SynthOptions`` field -> value (empty: the defaults themselves).
    """

    key: str
    label: str
    options: Mapping[str, Any] = field(default_factory=dict)


#: the rows of the table; the first is the reference every other row is compared with
CHANGES: tuple[RenderingChange, ...] = (
    RenderingChange("defaults", "the generator's defaults (the reference)"),
    RenderingChange("coarse_meshes", "mesh detail: 4000 triangles, no silhouette bound (--max-faces 4000 --decimation-iou 0)",
                    {"max_faces": 4000, "decimation_iou": 0.0}),
    RenderingChange("procedural_bg", "backgrounds: procedural only (--photo-background 0)", {"photo_background": 0.0}),
    RenderingChange("photo_bg", "backgrounds: photos only (--photo-background 1)", {"photo_background": 1.0}),
    RenderingChange("lights", "lights: 3 lights, key-light shadows always (--lights 3 --shadows 1)",
                    {"lights": 3, "shadows": 1.0}),
    RenderingChange("clean", "blur and noise: none (--blur 0 --noise 0)", {"blur": 0.0, "noise": 0.0}),
    RenderingChange("blur_noise", "blur and noise: always, with motion blur (--blur 1 --noise 1 --motion-blur 1)",
                    {"blur": 1.0, "noise": 1.0, "motion_blur": 1.0}),
    RenderingChange("jpeg", "JPEG: artefacts always (--jpeg-artefacts 1)", {"jpeg_artefacts": 1.0}),
)


@dataclass
class SensitivityRow:
    """One checkpoint on the renders of one change: the "average" row of its report (percent)."""

    checkpoint: str
    change: RenderingChange
    n_images: int
    n_gt: int
    det_f1_50: float | None
    pose2d: float | None
    add_s: float | None


def _options(change: RenderingChange) -> Any:
    from deep6dpose.synth.generator import SynthOptions

    names = {f.name for f in dataclasses.fields(SynthOptions)}
    unknown = sorted(set(change.options) - names)
    if unknown:
        raise InputError(f"rendering change {change.key!r}: no SynthOptions field {', '.join(unknown)}")
    return SynthOptions(**dict(change.options))


def _percent(v: float | None, scale: float) -> float | None:
    return None if v is None else float(v) * scale


def run_sensitivity(
    pairs: Sequence[tuple[str | Path, str | Path]],
    work_dir: str | Path,
    num_images: int,
    seed: int = 2024,
    changes: Sequence[RenderingChange] = CHANGES,
    workers: int = 1,
    progress: bool = False,
    predictor_factory: Callable[[Path], Any] | None = None,
) -> list[SensitivityRow]:
    """Render ``num_images`` images per change and evaluate each checkpoint on the renders of its models.

    Args:
        pairs: (checkpoint file, BOP models folder of its objects) per checkpoint.
        work_dir: where the renders go (``<models folder name>/<change key>``, resumable).
        num_images: images per change (the same seed for every change).
        seed: the generator's seed.
        changes: the rows; the first is the reference.
        workers: rendering processes.
        progress: tqdm bars on stderr.
        predictor_factory: checkpoint path -> predictor (default: ``Predictor.from_checkpoint``).
    Returns:
        one row per (checkpoint, change), in the order of ``pairs`` then ``changes``.
    Raises:
        InputError: no pairs or changes, ``num_images < 1``, a missing checkpoint or models folder.
    """
    from deep6dpose.data.bop import BOPDataset
    from deep6dpose.evaluation.evaluate import evaluate_dataset
    from deep6dpose.synth.generator import generate_dataset

    if not pairs:
        raise InputError("sensitivity: give at least one checkpoint and its models folder")
    if not changes:
        raise InputError("sensitivity: no rendering changes to measure")
    if num_images < 1:
        raise InputError(f"sensitivity: --num-images must be >= 1, got {num_images}")
    for ckpt, models in pairs:
        if not Path(ckpt).is_file():
            raise InputError(f"sensitivity: checkpoint {ckpt} not found")
        if not Path(models).is_dir():
            raise InputError(f"sensitivity: models folder {models} not found")
    if predictor_factory is None:
        from deep6dpose.inference import Predictor

        predictor_factory = Predictor.from_checkpoint
    rows: list[SensitivityRow] = []
    for ckpt, models in pairs:
        predictor = predictor_factory(Path(ckpt))
        for change in changes:
            out = Path(work_dir) / Path(models).resolve().name / change.key
            generate_dataset(models, out, num_images, seed=seed, options=_options(change), split="test",
                             workers=workers, progress=progress)
            dataset = BOPDataset(out, split="test")
            report = evaluate_dataset(predictor, dataset, progress=progress)
            avg = report.average_row()
            rows.append(SensitivityRow(
                checkpoint=Path(ckpt).stem, change=change, n_images=len(report.results), n_gt=int(avg["n_gt"]),
                det_f1_50=_percent(avg["det_f1_50"], 100.0), pose2d=avg["pose2d"], add_s=avg["add_s"]))
    return rows


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1f}"


def _delta(v: float | None, ref: float | None) -> str:
    return "" if v is None or ref is None else f" ({v - ref:+.1f})"


def sensitivity_markdown(rows: Sequence[SensitivityRow]) -> str:
    """The table: one row per (checkpoint, change), each value with its difference to that checkpoint's first row.

    A detection F1 drop of more than :data:`FINDING_DROP` points is marked **finding**.
    """
    lines = ["| checkpoint | rendering change | images | GT | det F1@0.5 | 2D-pose | ADD(-S) | |",
             "|---|---|---:|---:|---:|---:|---:|---|"]
    ref: dict[str, SensitivityRow] = {}
    for r in rows:
        base = ref.setdefault(r.checkpoint, r)
        first = base is r
        drop = (not first and r.det_f1_50 is not None and base.det_f1_50 is not None
                and base.det_f1_50 - r.det_f1_50 > FINDING_DROP)
        lines.append(
            f"| `{r.checkpoint}` | {r.change.label} | {r.n_images} | {r.n_gt} | "
            f"{_fmt(r.det_f1_50)}{'' if first else _delta(r.det_f1_50, base.det_f1_50)} | "
            f"{_fmt(r.pose2d)}{'' if first else _delta(r.pose2d, base.pose2d)} | "
            f"{_fmt(r.add_s)}{'' if first else _delta(r.add_s, base.add_s)} | {'**finding**' if drop else ''} |")
    return "\n".join(lines) + "\n"


def write_sensitivity(rows: Sequence[SensitivityRow], out_dir: str | Path) -> dict[str, Path]:
    """Write ``sensitivity.md`` (the table) and ``sensitivity.json`` (the rows) into ``out_dir``, atomically."""
    out = Path(out_dir)
    paths = {"markdown": out / "sensitivity.md", "json": out / "sensitivity.json"}
    atomic_write_text(paths["markdown"], sensitivity_markdown(rows))
    records = [{"checkpoint": r.checkpoint, "change": r.change.key, "label": r.change.label,
                "options": dict(r.change.options), "n_images": r.n_images, "n_gt": r.n_gt,
                "det_f1_50": r.det_f1_50, "pose2d": r.pose2d, "add_s": r.add_s} for r in rows]
    atomic_write_text(paths["json"], json.dumps(records, indent=1) + "\n")
    return paths
