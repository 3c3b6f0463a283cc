"""The recipes that made the bundled checkpoints, read from the repository's ``recipes/`` folder, and their runner:
``deep6dpose-recipe objects|lmo`` runs (or, with ``--dry-run``, prints) every step, from the synthetic data to the
marked checkpoint.

A recipe is data, ``recipes/NAME/recipe.json`` (``recipes/NAME/README.md`` tells its story): a list of steps, each
one command of the project's console scripts, named by what it does, with the placeholders ``$DATA`` (generated
data sets), ``$RUNS`` (training runs), ``$LMO`` (the LM-O dataset, of which only ``models/`` is read) and ``$PHOTOS``
(the photo backgrounds of ``scripts/backgrounds.sh``)::

    {"recipe": "objects", "checkpoint": "assets/checkpoints/objects.safetensors",
     "steps": [{"name": "render-objects_train", "tool": "deep6dpose-synth", "args": ["--models", ...],
                "output": null}, ...]}

``output`` is the file whose existence means the step is done (null: the tool resumes by itself, as the generator
skips the images it has written, so the step always runs); ``note`` (optional) is one line for the dry run. A step
whose output exists is skipped, and an interrupted training step is resumed (``--resume``), so the command can be
re-run after any interruption. Each step runs with the recipe's folders exported as ``DEEP6DPOSE_DATA``,
``DEEP6DPOSE_RUNS``, ``DEEP6DPOSE_LMO`` and ``DEEP6DPOSE_PHOTOS`` (:func:`step_environment`), so the checkpoints it
writes record their data and initial weights as ``$DATA/...`` and ``$RUNS/...``. The last step, ``deep6dpose-recipe-mark``, writes the recipe's name and commands
into the checkpoint's summary (``summary["recipe"]``), as the bundled checkpoints carry it.

Example:
    >>> [s.name for s in RECIPES["objects"]][:2]
    ['render-objects_train', 'render-objects_train2']
    >>> print(command_line(RECIPES["objects"][-1]))  # doctest: +NORMALIZE_WHITESPACE
    deep6dpose-recipe-mark --checkpoint $RUNS/objects_robust2_ps/calibrated.safetensors --recipe objects
        --out $RUNS/objects.safetensors
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from deep6dpose.errors import InputError
from deep6dpose.model.provenance import ROOT_VARIABLES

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
# The repository's recipes/ folder (a clone's; an installed package has none: give --recipes DIR).
RECIPES_DIR = Path(__file__).resolve().parents[2] / "recipes"
RECIPE_FILE = "recipe.json"


@dataclass(frozen=True)
class Step:
    """One command of a recipe.

    Attributes:
        name: what it does (unique in its recipe). tool: a key of :data:`TOOLS`.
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
# Reading
# ----------------------------------------------------------------------------------------------------------------
def _step(path: Path, k: int, raw: Any) -> Step:
    where = f"{path}: steps[{k}]"
    if not isinstance(raw, dict):
        raise InputError(f"{where}: expected an object with name, tool, args and output")
    unknown = set(raw) - {"name", "tool", "args", "output", "note"}
    if unknown:
        raise InputError(f"{where}: unknown field {sorted(unknown)[0]!r} (fields: name, tool, args, output, note)")
    name, tool, args, output = raw.get("name"), raw.get("tool"), raw.get("args"), raw.get("output")
    if not isinstance(name, str) or not name or name[0].isdigit():
        raise InputError(f"{where}.name: expected what the step does (a string not starting with a digit), "
                         f"got {name!r}")
    if tool not in TOOLS:
        raise InputError(f"{where}.tool: expected one of {', '.join(TOOLS)}, got {tool!r}")
    if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
        raise InputError(f"{where}.args: expected a list of strings")
    if output is not None and not isinstance(output, str):
        raise InputError(f"{where}.output: expected a path or null, got {output!r}")
    note = raw.get("note", "")
    if not isinstance(note, str):
        raise InputError(f"{where}.note: expected a string")
    return Step(name, tool, tuple(args), output, note)


def load_recipe(path: str | os.PathLike) -> list[Step]:
    """The steps of one recipe file (``recipes/NAME/recipe.json``).

    Raises:
        InputError: the file is missing, is not JSON, or a field is not what it should be (named), two steps share
            a name, or the last step is not ``deep6dpose-recipe-mark``.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: no such recipe file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not a readable JSON recipe ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("steps"), list) or not data["steps"]:
        raise InputError(f"{path}: expected an object with a non-empty list of steps")
    steps = [_step(path, k, raw) for k, raw in enumerate(data["steps"])]
    names = [s.name for s in steps]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise InputError(f"{path}: step name {twice[0]!r} is used twice (a name says which step it is)")
    if steps[-1].tool != "deep6dpose-recipe-mark":
        raise InputError(f"{path}: the last step must be deep6dpose-recipe-mark (it stores the recipe in the "
                         f"checkpoint), got {steps[-1].tool}")
    return steps


def load_recipes(folder: str | os.PathLike) -> dict[str, list[Step]]:
    """Every recipe of a recipes folder: ``NAME -> steps`` for each ``folder/NAME/recipe.json``, sorted by name.

    Raises:
        InputError: the folder does not exist, or a recipe file is malformed (see :func:`load_recipe`).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"--recipes {folder}: no such folder (the recipes/ folder of a clone of the repository)")
    return {p.parent.name: load_recipe(p) for p in sorted(folder.glob(f"*/{RECIPE_FILE}"))}


# The recipes of the repository's folder (none where the package is installed without it).
RECIPES: dict[str, list[Step]] = load_recipes(RECIPES_DIR) if RECIPES_DIR.is_dir() else {}


def recipe_steps(name: str, folder: str | os.PathLike | None = None) -> list[Step]:
    """The steps of recipe ``name``: from ``folder`` if given, else from the repository's (:data:`RECIPES`).

    Raises:
        InputError: an unknown recipe (the known ones named), or a malformed recipe file.
    """
    known = RECIPES if folder is None else load_recipes(folder)
    if name not in known:
        where = RECIPES_DIR if folder is None else Path(folder)
        raise InputError(f"unknown recipe {name!r} (known: {', '.join(known) or f'none, in {where}'})")
    return known[name]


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


def plan(name: str, env: dict[str, str], folder: str | os.PathLike | None = None
         ) -> list[tuple[Step, list[str], str]]:
    """(step, argv, status) for each step of recipe ``name``: status ``done`` (its output exists), ``resume`` (a
    training state is there) or ``run``. A recipe read from ``folder`` passes it on to its mark step.

    Raises:
        InputError: an unknown recipe, or a placeholder without a folder.
    """
    out = []
    for step in recipe_steps(name, folder):
        argv = [expand(a, env) for a in step.args]
        if step.tool == "deep6dpose-recipe-mark" and folder is not None:
            argv += ["--recipes", str(folder)]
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


def step_environment(env: dict[str, str], base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment each step runs in: ``base`` (default ``os.environ``) plus, for every placeholder with a
    folder, its root variable (``DEEP6DPOSE_DATA``, ``DEEP6DPOSE_RUNS``, ...; the folder made absolute), so that the
    summary a step writes stores its paths as ``$DATA/...`` / ``$RUNS/...``
    (:mod:`deep6dpose.model.provenance`), never this machine's folders.

    >>> e = step_environment({"DATA": "/d", "RUNS": "/r", "LMO": "", "PHOTOS": ""}, base={"PATH": "/bin"})
    >>> sorted(e.items())
    [('DEEP6DPOSE_DATA', '/d'), ('DEEP6DPOSE_RUNS', '/r'), ('PATH', '/bin')]
    """
    out = dict(os.environ if base is None else base)
    for key, var in ROOT_VARIABLES.items():
        if env.get(key):
            out[var] = os.path.abspath(env[key])
        else:
            out.pop(var, None)  # a root the recipe was not given is not one of the caller's shell either
    return out


def run(name: str, env: dict[str, str], dry_run: bool = False, folder: str | os.PathLike | None = None
        ) -> tuple[int, str | None]:
    """Run (or with ``dry_run`` print) recipe ``name``'s steps in order, each as ``python -m`` its tool's module
    with the recipe's folders exported (:func:`step_environment`); a step that is done is skipped, one that was
    interrupted resumes (:func:`plan`).

    Returns:
        (exit status, the last line to print): 0 when every step ran, else the failing step's status (the rest are
        not run; rerunning the same command goes on from there).
    Raises:
        InputError: an unknown recipe, or a placeholder without a folder.
    """
    steps = plan(name, env, folder)
    child_env = step_environment(env)
    exported = [f"{var}={child_env[var]}" for var in ROOT_VARIABLES.values() if var in child_env]
    print(f"{name}: each step runs with {' '.join(map(shlex.quote, exported))}", flush=True)
    for k, (step, argv, status) in enumerate(steps, start=1):
        print(f"[{k}/{len(steps)}] {status} {step.name}: {' '.join([step.tool, *map(shlex.quote, argv)])}",
              flush=True)
        if dry_run or status == "done":
            continue
        rc = subprocess.call([sys.executable, "-m", TOOLS[step.tool], *argv], env=child_env)
        if rc != 0:
            return rc, f"step {step.name} failed (exit {rc}); run the same command again to go on from there"
    return 0, None if dry_run else f"{name}: all {len(steps)} steps done"


def mark(checkpoint: str | os.PathLike, recipe: str, out: str | os.PathLike,
         folder: str | os.PathLike | None = None) -> Path:
    """Copy ``checkpoint`` to ``out`` with ``summary["recipe"]`` = the recipe's name and the commands of its steps
    before this one (weights unchanged)."""
    from deep6dpose.model.checkpoint import load_checkpoint, save_checkpoint

    commands = [command_line(s) for s in recipe_steps(recipe, folder)[:-1]]
    ck = load_checkpoint(checkpoint)
    ck.summary = {**(ck.summary or {}), "recipe": {"name": recipe, "commands": commands}}
    save_checkpoint(out, ck)
    return Path(out)
