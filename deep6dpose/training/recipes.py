"""The recipes that made the bundled checkpoints, as code: ``deep6dpose-recipe objects|lmo`` runs (or, with
``--dry-run``, prints) every step, from the synthetic data to the calibrated checkpoint.

A recipe is a list of :class:`Step` s: one command of the project's CLIs each, with the placeholders ``$DATA``
(generated data sets), ``$RUNS`` (training runs), ``$LMO`` (the LM-O dataset, of which only ``models/`` is read)
and ``$PHOTOS`` (the photo backgrounds of ``scripts/backgrounds.sh``). A step whose output exists is skipped, and
an interrupted training step is resumed (``--resume``), so the command can be re-run after any interruption. The
last step writes the recipe's name and commands into the checkpoint's summary (``summary["recipe"]``), as the
bundled checkpoints carry it. ``docs/training.md`` explains the steps; a test checks that its commands are these.

Example:
    >>> [s.name for s in RECIPES["objects"]][:3]
    ['objects_train', 'objects_train2', 'objects_train3']
    >>> print(command_line(RECIPES["objects"][-1]))  # doctest: +NORMALIZE_WHITESPACE
    deep6dpose-recipe-mark --checkpoint $RUNS/objects_cs3/model.safetensors --recipe objects
        --out $RUNS/objects.safetensors
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from deep6dpose.errors import InputError

# The console scripts a step may run, and their modules (run as ``python -m`` so the active interpreter is used).
TOOLS = {
    "deep6dpose-synth": "deep6dpose.cli.synth",
    "deep6dpose-train": "deep6dpose.cli.train",
    "deep6dpose-pose-stage": "deep6dpose.cli.pose_stage",
    "deep6dpose-coords-stage": "deep6dpose.cli.coords_stage",
    "deep6dpose-calibrate": "deep6dpose.cli.calibrate",
    "deep6dpose-recipe-mark": "deep6dpose.cli.recipe_mark",
}
# Resumable tools: a step whose run folder holds this state file continues with --resume.
RESUME_STATE = {"deep6dpose-train": "train_state.pt", "deep6dpose-pose-stage": "pose_stage_state.pt",
                "deep6dpose-coords-stage": "coords_stage_state.pt"}
PLACEHOLDERS = ("DATA", "RUNS", "LMO", "PHOTOS")


@dataclass(frozen=True)
class Step:
    """One command of a recipe.

    Attributes:
        name: what it makes (a data set or a run folder's name). tool: a key of :data:`TOOLS`.
        args: its arguments, with ``$DATA`` / ``$RUNS`` / ``$LMO`` / ``$PHOTOS`` placeholders.
        output: the file whose existence means the step is done; None: the tool resumes by itself (the generator
            skips the images it has written), so the step always runs. note: one line for the dry run.
    """

    name: str
    tool: str
    args: tuple[str, ...]
    output: str | None
    note: str = ""


def command_line(step: Step) -> str:
    """The step as one shell line (placeholders kept)."""
    return " ".join([step.tool, *(a if a.startswith("$") else shlex.quote(a) for a in step.args)])


# ----------------------------------------------------------------------------------------------------------------
# The recipes
# ----------------------------------------------------------------------------------------------------------------

# The data sets of steps 1-11 were made before the generator bounded its mesh decimation by silhouette IoU;
# these two flags rebuild them byte for byte. The sim-to-real sets of steps 12-15 render the full-detail meshes.
_OLD_MESHES = ("--max-faces", "4000", "--decimation-iou", "0")
_SIMREAL = ("--backgrounds", "$PHOTOS/mate-backgrounds", "--backgrounds", "$PHOTOS/plasma-workspace-wallpapers",
            "--backgrounds", "$PHOTOS/lomiri-wallpapers-16.04", "--backgrounds", "$PHOTOS/opencv-doc",
            "--backgrounds", "$PHOTOS/openarena-081-textures", "--photo-background=0.8", "--color-temperature", "0.5",
            "--hsv", "0.5", "--motion-blur", "0.2", "--jpeg-artefacts", "0.3", "--occluders", "0.3")
# every generator lever of the later sim-to-real sets at once
_EVERY_LEVER = (*_SIMREAL, "--cluster", "0.5", "--lights", "3", "--shadows", "0.5", "--confusers", "0.5")
# what a pass of the detector heads alone keeps fixed
_HEADS_ONLY = ("backbone.", "roi_heads.pose_", "roi_heads.coords_")
_T = ("--batch-size", "4", "--crop", "240", "320", "--optimizer", "adamw", "--weight-decay", "1e-4", "--workers",
      "1", "--threads", "1", "--checkpoint-every-min", "10", "--no-progress")
_P = ("--threads", "1", "--workers", "1", "--no-progress")


def _synth(name: str, models: str, seed: int, n: int, split: str | None = None, extra: tuple[str, ...] = (),
           old_meshes: bool = True) -> Step:
    args = ("--models", models, "--out", f"$DATA/{name}", "--num-images", str(n), "--seed", str(seed),
            *(("--split", split) if split else ()), "--workers", "2", *extra, *(_OLD_MESHES if old_meshes else ()))
    return Step(name, "deep6dpose-synth", args, None)


def _e2e(run: str, data: Sequence[str], init: str | None, iterations: int, lr: str, seed: int | None = None,
         extra: tuple[str, ...] = (), note: str = "") -> Step:
    args = (*sum((("--data", f"$DATA/{d}") for d in data), ()), "--config", "fast", "--out", f"$RUNS/{run}", *_T,
            *(("--init", init) if init else ()), "--iterations", str(iterations), "--lr", lr, *extra,
            *(("--seed", str(seed)) if seed is not None else ()))
    return Step(run, "deep6dpose-train", args, f"$RUNS/{run}/model.safetensors", note)


def _pose(run: str, checkpoint: str, data: Sequence[str], epochs: int, extra: tuple[str, ...] = _P,
          note: str = "") -> Step:
    args = ("--checkpoint", checkpoint, *sum((("--data", f"$DATA/{d}") for d in data), ()), "--out", f"$RUNS/{run}",
            "--epochs", str(epochs), *extra)
    return Step(run, "deep6dpose-pose-stage", args, f"$RUNS/{run}/model.safetensors", note)


def _finetune(run: str, data: Sequence[str], init: str, iterations: int, minutes: int, freeze: Sequence[str],
              seed: int, note: str) -> Step:
    """A time-limited fine-tune on the sim-to-real renders (adamw at 1e-4, cosine, one thread), ``freeze`` fixed."""
    args = (*sum((("--data", f"$DATA/{d}") for d in data), ()), "--init", init, "--out", f"$RUNS/{run}",
            "--iterations", str(iterations), "--batch-size", "4", "--crop", "240", "320", "--optimizer", "adamw",
            "--lr", "1e-4", "--weight-decay", "1e-4", "--schedule", "cosine", "--warmup", "50", "--workers", "1",
            "--threads", "1", "--time-limit-min", str(minutes), *sum((("--freeze", f) for f in freeze), ()),
            "--seed", str(seed), "--no-progress")
    return Step(run, "deep6dpose-train", args, f"$RUNS/{run}/model.safetensors", note)


def _calibrate_s2r(run: str) -> Step:
    """The score threshold of ``$RUNS/run`` on the sim-to-real validation renders: ``$RUNS/{run}_cal``."""
    out = f"$RUNS/{run}_cal.safetensors"
    return Step(f"{run}_cal", "deep6dpose-calibrate", ("--checkpoint", f"$RUNS/{run}/model.safetensors", "--data",
                                                        "$DATA/lmo_val_s2r", "--split", "val", "--out", out,
                                                        "--no-progress"), out)


def _heads_pass(run: str, data: Sequence[str], init: str, minutes: int, seed: int, note: str) -> list[Step]:
    """The detector heads alone (RPN, box and mask heads: what the pose and coordinate branches read frozen) for
    up to 900 iterations or ``minutes``, then their score threshold (:func:`_calibrate_s2r`)."""
    return [_finetune(run, data, init, 900, minutes, _HEADS_ONLY, seed, note), _calibrate_s2r(run)]


def _recipe(name: str) -> list[Step]:
    """The bundled checkpoint ``name``'s recipe (``docs/training.md``, steps 1-19)."""
    lmo = name == "lmo"
    models = "$LMO/models" if lmo else "assets/objects"
    n = name
    seeds = (2, 4, 9, 10) if lmo else (1, 3, 7, 8)
    data = [_synth(f"{n}_train", models, seeds[0], 6000), _synth(f"{n}_train2", models, seeds[1], 6000),
            _synth(f"{n}_train3", models, seeds[2], 6000), _synth(f"{n}_train4", models, seeds[3], 6000)]
    if not lmo:
        data.append(_synth("objects_train5", models, 11, 6000))
    data.append(_synth(f"{n}_val", models, 1002 if lmo else 1001, 200, "val"))
    R = "$RUNS"
    last_data = f"{n}_train3" if lmo else "objects_train5"
    steps = data + [
        _e2e(f"{n}_e2e1", [f"{n}_train"], None, 200000, "3e-4",
             extra=("--lr-steps", "0.8", "--warmup", "300", "--stop-at", "1369" if lmo else "1399"),
             note="1. end to end from ImageNet weights (the lr is constant up to iteration 160,000)"),
        _pose(f"{n}_ps1", f"{R}/{n}_e2e1/model.safetensors", [f"{n}_train"], 6, note="2. pose stage"),
        _pose(f"{n}_ps2", f"{R}/{n}_ps1/model.safetensors", [f"{n}_train", f"{n}_train2"], 2,
              extra=("--lr", "5e-4", "--threads", "2", "--workers", "1", "--no-progress"),
              note="3. pose stage, warm-started, on twice the scenes"),
        _e2e(f"{n}_e2e2", [f"{n}_train", f"{n}_train2"], f"{R}/{n}_ps2/model.safetensors", 1300, "2e-4", 5,
             ("--schedule", "cosine", "--warmup", "50"), "4. end to end again on all 12,000 scenes"),
        _pose(f"{n}_ps3", f"{R}/{n}_e2e2/model.safetensors", [f"{n}_train2"], 4, ("--lr", "5e-4", *_P),
              "5. pose stage on the new features"),
        _e2e(f"{n}_e2e3", [f"{n}_train", f"{n}_train2"], f"{R}/{n}_ps3/model.safetensors", 1100, "2e-4", 6,
             ("--schedule", "cosine", "--warmup", "50"), "6. end to end once more"),
        _pose(f"{n}_ps4", f"{R}/{n}_e2e3/model.safetensors", [f"{n}_train"], 4, ("--lr", "5e-4", *_P),
              "7. pose stage on the other half"),
        _pose(f"{n}_ps5", f"{R}/{n}_ps4/model.safetensors", [f"{n}_train3", f"{n}_train4"], 3,
              ("--lr", "5e-4", *_P), "8. pose stage on 12,000 new scenes"),
        _e2e(f"{n}_e2e4", [last_data], f"{R}/{n}_ps5/model.safetensors", 1000, "2e-4", 10 if lmo else 9,
             ("--schedule", "cosine", "--warmup", "50"), "9. end to end on new scenes, then the pose stage on them"),
        _pose(f"{n}_ps6", f"{R}/{n}_e2e4/model.safetensors", [last_data], 3, ("--lr", "5e-4", *_P)),
        Step(f"{n}_ps6_cal", "deep6dpose-calibrate",
             ("--checkpoint", f"{R}/{n}_ps6/model.safetensors", "--data", f"$DATA/{n}_val", "--out",
              f"{R}/{n}_ps6/calibrated.safetensors"), f"{R}/{n}_ps6/calibrated.safetensors",
             "10. the score threshold, on the validation renders"),
    ]
    if not lmo:
        steps += [
            Step("objects_cs", "deep6dpose-coords-stage",
                 ("--checkpoint", f"{R}/objects_ps6/calibrated.safetensors", "--data", "$DATA/objects_train",
                  "--max-images", "1500", "--out", f"{R}/objects_cs", "--epochs", "8", "--lr", "1.5e-3",
                  "--threads", "2", "--no-progress"), f"{R}/objects_cs/model.safetensors",
                 "11. the coordinate head, started from the mask head"),
            Step("objects_cs3", "deep6dpose-coords-stage",
                 ("--checkpoint", f"{R}/objects_ps6/calibrated.safetensors", "--coords-from",
                  f"{R}/objects_cs/model.safetensors", "--data", "$DATA/objects_train", "--max-images", "1500",
                  "--cache", f"{R}/objects_cs/cache", "--out", f"{R}/objects_cs3", "--epochs", "7", "--lr",
                  "1.5e-3", "--warmup", "50", "--threads", "2", "--time-limit-min", "28", "--pose-source",
                  "regress", "--no-progress"), f"{R}/objects_cs3/model.safetensors",
                 "    warm-started with the global context; the pose source chosen on objects_val: regress"),
        ]
        final = f"{R}/objects_cs3/model.safetensors"
    else:
        steps += [
            _synth("lmo_s2r", models, 12, 2500, None, _SIMREAL, old_meshes=False),
            _synth("lmo_s2r2", models, 13, 4000, None, _SIMREAL, old_meshes=False),
            _synth("lmo_val_s2r", models, 1002, 200, "val", _SIMREAL, old_meshes=False),
            _finetune("lmo_det", ["lmo_s2r"], f"{R}/lmo_ps6/calibrated.safetensors", 1200, 45, ["roi_heads.pose_"], 7,
                      "12. the detector (backbone, FPN, RPN, box and mask heads) on the sim-to-real renders, pose "
                      "branch frozen"),
            _calibrate_s2r("lmo_det"),
            _pose("lmo_ps7", f"{R}/lmo_det_cal.safetensors", ["lmo_s2r"], 4, ("--lr", "5e-4", *_P),
                  "13. the pose branch on the new features, then on 4000 more sim-to-real scenes"),
            _pose("lmo_ps8", f"{R}/lmo_ps7/model.safetensors", ["lmo_s2r2"], 3, ("--lr", "5e-4", *_P)),
            Step("lmo_cs", "deep6dpose-coords-stage",
                 ("--checkpoint", f"{R}/lmo_ps8/model.safetensors", "--data", "$DATA/lmo_s2r", "--max-images", "1500",
                  "--out", f"{R}/lmo_cs", "--epochs", "8", "--lr", "1.5e-3", "--threads", "1", "--time-limit-min",
                  "6", "--no-progress"), f"{R}/lmo_cs/model.safetensors",
                 "14. the coordinate head on the same features"),
            Step("lmo_cs3", "deep6dpose-coords-stage",
                 ("--checkpoint", f"{R}/lmo_ps8/model.safetensors", "--coords-from", f"{R}/lmo_cs/model.safetensors",
                  "--data", "$DATA/lmo_s2r", "--max-images", "1500", "--cache", f"{R}/lmo_cs/cache", "--out",
                  f"{R}/lmo_cs3", "--epochs", "7", "--lr", "1.5e-3", "--warmup", "50", "--threads", "1",
                  "--time-limit-min", "28", "--pose-source", "regress", "--no-progress"),
                 f"{R}/lmo_cs3/model.safetensors", "    with the global context; the pose source chosen on lmo_val_s2r: regress"),
            *_heads_pass("lmo_heads", ["lmo_s2r", "lmo_s2r2"], f"{R}/lmo_cs3/model.safetensors", 55, 8,
                         "15. the detector heads on all 6500 sim-to-real scenes (what the pose and coordinates read "
                         "frozen)"),
            _synth("lmo_s2r_cluster", models, 12, 2500, None, (*_SIMREAL, "--cluster", "0.5"), old_meshes=False),
            _synth("lmo_val_cluster", models, 1003, 200, "val", (*_SIMREAL, "--cluster", "0.5"), old_meshes=False),
            _synth("lmo_val_all", models, 1004, 200, "val", (*_SIMREAL, "--cluster", "0.5", "--lights", "3",
                                                             "--shadows", "0.5"), old_meshes=False),
            *_heads_pass("lmo_heads2", ["lmo_s2r_cluster"], f"{R}/lmo_heads_cal.safetensors", 40, 9,
                         "16. the detector heads on 2500 scenes with their targets clustered (chosen on lmo_val_all)"),
            _synth("lmo_s2r_conf", models, 12, 2500, None, (*_SIMREAL, "--confusers", "0.5"), old_meshes=False),
            *_heads_pass("lmo_heads3", ["lmo_s2r_conf"], f"{R}/lmo_heads2_cal.safetensors", 28, 10,
                         "17. the detector heads on 2500 scenes with distractors painted in the targets' colours "
                         "(chosen on lmo_val_all)"),
            _synth("lmo_s2r_mix", models, 14, 2500, None, _EVERY_LEVER, old_meshes=False),
            *_heads_pass("lmo_heads4", ["lmo_s2r_mix"], f"{R}/lmo_heads3_cal.safetensors", 40, 11,
                         "18. the detector heads on 2500 scenes with every lever: clustered targets, fill lights, "
                         "shadows, colour-matched distractors (chosen on lmo_val_all)"),
            _synth("lmo_s2r_mix2", models, 15, 2500, None, _EVERY_LEVER, old_meshes=False),
            *_heads_pass("lmo_heads5", ["lmo_s2r_mix2"], f"{R}/lmo_heads4_cal.safetensors", 40, 12,
                         "19. the detector heads once more, on 2500 new renders with every lever (chosen on "
                         "lmo_val_all)"),
        ]
        final = f"{R}/lmo_heads5_cal.safetensors"
    steps.append(Step(name, "deep6dpose-recipe-mark", ("--checkpoint", final, "--recipe", name, "--out",
                                                      f"{R}/{name}.safetensors"), f"{R}/{name}.safetensors",
                      f"the checkpoint, its summary naming this recipe: assets/checkpoints/{name}.safetensors"))
    return steps


RECIPES: dict[str, list[Step]] = {name: _recipe(name) for name in ("objects", "lmo")}


# ----------------------------------------------------------------------------------------------------------------
# Running
# ----------------------------------------------------------------------------------------------------------------


def expand(text: str, env: dict[str, str]) -> str:
    """Replace ``$DATA`` ... in ``text`` by ``env``'s folders.

    Raises:
        InputError: a placeholder the recipe needs was not given.
    """
    for key in PLACEHOLDERS:
        if f"${key}" in text:
            if not env.get(key):
                raise InputError(f"this recipe needs --{key.lower()} (the folder ${key} stands for)")
            text = text.replace(f"${key}", env[key])
    return text


def plan(name: str, env: dict[str, str]) -> list[tuple[Step, list[str], str]]:
    """(step, argv, status) for each step of recipe ``name``: status ``done`` (its output exists), ``resume`` (a
    training state is there) or ``run``.

    Raises:
        InputError: an unknown recipe, or a placeholder without a folder.
    """
    if name not in RECIPES:
        raise InputError(f"unknown recipe {name!r} (known: {', '.join(RECIPES)})")
    out = []
    for step in RECIPES[name]:
        argv = [expand(a, env) for a in step.args]
        output = Path(expand(step.output, env)) if step.output else None
        state = RESUME_STATE.get(step.tool)
        run_dir = Path(argv[argv.index("--out") + 1]) if "--out" in argv else None
        if output is not None and output.is_file():
            status = "done"
        elif state and run_dir is not None and (run_dir / state).is_file():
            status, argv = "resume", [*argv, "--resume"]
        else:
            status = "run"
        out.append((step, argv, status))
    return out


def mark(checkpoint: str | os.PathLike, recipe: str, out: str | os.PathLike) -> Path:
    """Copy ``checkpoint`` to ``out`` with ``summary["recipe"]`` = the recipe's name and commands (weights
    unchanged)."""
    from deep6dpose.model.checkpoint import load_checkpoint, save_checkpoint

    ck = load_checkpoint(checkpoint)
    ck.summary = {**(ck.summary or {}), "recipe": {"name": recipe,
                                                   "commands": [command_line(s) for s in RECIPES[recipe][:-1]]}}
    save_checkpoint(out, ck)
    return Path(out)


def run(name: str, env: dict[str, str], dry_run: bool = False) -> tuple[int, str | None]:
    """Run (or with ``dry_run`` print) recipe ``name``'s steps in order, each as ``python -m`` its tool's module;
    a step that is done is skipped, one that was interrupted resumes (:func:`plan`).

    Returns:
        (exit status, the last line to print): 0 when every step ran, else the failing step's status (the rest are
        not run; rerunning the same command goes on from there).
    Raises:
        InputError: an unknown recipe, or a placeholder without a folder.
    """
    steps = plan(name, env)
    for k, (step, argv, status) in enumerate(steps, start=1):
        print(f"[{k}/{len(steps)}] {status} {step.name}: {' '.join([step.tool, *map(shlex.quote, argv)])}",
              flush=True)
        if dry_run or status == "done":
            continue
        rc = subprocess.call([sys.executable, "-m", TOOLS[step.tool], *argv])
        if rc != 0:
            return rc, f"step {step.name} failed (exit {rc}); run the same command again to go on from there"
    return 0, None if dry_run else f"{name}: all {len(steps)} steps done"
