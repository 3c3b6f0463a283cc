"""The recipes of the bundled checkpoints (recipes/NAME/recipe.json): every step parses with its tool's parser, the plan skips what
is done and resumes what was interrupted, the runner stops at a failing step, and the mark step stores the
recipe in the checkpoint's summary (the bundled checkpoints carry theirs)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from deep6dpose.cli import recipe as recipe_cli
from deep6dpose.cli import recipe_mark
from deep6dpose.training import recipes
from deep6dpose.model.checkpoint import read_metadata
from deep6dpose.errors import InputError

ROOT = Path(__file__).resolve().parents[2]
ENV = {"DATA": "/nonexistent/data", "RUNS": "/nonexistent/runs", "LMO": "/nonexistent/lmo",
       "PHOTOS": "/nonexistent/photos"}


def _parser(tool: str):
    """The parser of a recipe step's tool: that of the console script's module (``deep6dpose.cli.*``)."""
    import importlib
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    cli = importlib.import_module(scripts[tool].split(":")[0])
    assert cli.__name__ == recipes.TOOLS[tool]  # the runner's python -m module is the console script's
    return getattr(cli, "parse_args", None) or cli.build_parser().parse_args


@pytest.mark.parametrize("name", sorted(recipes.RECIPES))
def test_every_step_parses_and_each_run_feeds_the_next(name):
    steps = recipes.plan(name, ENV)
    outputs: set[str] = set()
    for step, argv, status in steps:
        assert status == "run"
        _parser(step.tool)(argv)  # SystemExit on an unknown option or a bad value
        # Every checkpoint a step reads was written by an earlier step of the same recipe.
        for flag in ("--checkpoint", "--init", "--coords-from"):
            if flag in argv:
                assert argv[argv.index(flag) + 1] in outputs, (step.name, flag)
        if step.output:
            outputs.add(recipes.expand(step.output, ENV))
        if step.tool == "deep6dpose-calibrate":
            outputs.add(argv[argv.index("--out") + 1])
    assert steps[-1][0].tool == "deep6dpose-recipe-mark"
    assert recipes.expand(steps[-1][0].output, ENV) == f"/nonexistent/runs/{name}.safetensors"


def test_the_training_doc_names_the_recipe_command():
    text = (ROOT / "docs" / "training.md").read_text()
    for name in recipes.RECIPES:
        assert f"deep6dpose-recipe {name}" in text


def test_plan_skips_done_steps_and_resumes_interrupted_ones(tmp_path):
    env = {**ENV, "RUNS": str(tmp_path)}
    e2e1 = tmp_path / "objects_e2e1"
    e2e1.mkdir()
    (e2e1 / "train_state.pt").write_bytes(b"state")
    ps1 = tmp_path / "objects_ps1"
    ps1.mkdir()
    (ps1 / "model.safetensors").write_bytes(b"done")
    status = {s.name: (st, argv) for s, argv, st in recipes.plan("objects", env)}
    first, pose, again = "end-to-end-from-imagenet", "pose-stage", "pose-stage-on-twice-the-scenes"
    assert status[first][0] == "resume" and status[first][1][-1] == "--resume"
    assert status[pose][0] == "done"
    assert status[again][0] == "run" and "--resume" not in status[again][1]
    assert status["render-objects_train"][0] == "run"  # the generator resumes by itself


def test_unknown_recipe_and_missing_folders_are_refused():
    with pytest.raises(InputError, match="unknown recipe 'nope'"):
        recipes.plan("nope", ENV)
    with pytest.raises(InputError, match=r"this recipe needs --lmo"):
        recipes.plan("lmo", {**ENV, "LMO": ""})
    assert recipe_cli.main(["lmo", "--data", "/d", "--runs", "/r", "--dry-run"]) == 2


def test_runner_runs_steps_in_order_and_stops_at_a_failure(tmp_path, monkeypatch, capsys):
    made = tmp_path / "made.txt"
    fake = [recipes.Step("one", "deep6dpose-synth", ("-c", f"open({str(made)!r}, 'a').write('1')"), None),
            recipes.Step("two", "deep6dpose-synth", ("-c", "import sys; sys.exit(3)"), None),
            recipes.Step("three", "deep6dpose-synth", ("-c", f"open({str(made)!r}, 'a').write('3')"), None)]
    monkeypatch.setitem(recipes.RECIPES, "objects", fake)
    monkeypatch.setitem(recipes.TOOLS, "deep6dpose-synth", "")
    calls = []
    real = recipes.subprocess.call

    def call(cmd, env=None):
        calls.append(cmd)
        return real([sys.executable, *cmd[3:]], env=env)  # python -m "" <args> -> python <args>

    monkeypatch.setattr(recipes.subprocess, "call", call)
    assert recipe_cli.main(["objects", "--runs", str(tmp_path)]) == 3
    assert made.read_text() == "1" and len(calls) == 2
    assert "step two failed (exit 3)" in capsys.readouterr().out


def test_each_step_runs_with_the_recipes_folders_exported(tmp_path, monkeypatch, capsys):
    """The steps see $DATA and $RUNS as DEEP6DPOSE_DATA / DEEP6DPOSE_RUNS, so what they write records
    ``$RUNS/...``; a root the recipe was not given is not passed on from the caller's shell."""
    from deep6dpose.model import provenance

    seen = tmp_path / "env.json"
    code = ("import json, os; json.dump({k: v for k, v in os.environ.items() if k.startswith('DEEP6DPOSE_')}, "
            f"open({str(seen)!r}, 'w'))")
    monkeypatch.setitem(recipes.RECIPES, "objects", [recipes.Step("env", "deep6dpose-synth", ("-c", code), None)])
    monkeypatch.setitem(recipes.TOOLS, "deep6dpose-synth", "")
    real = recipes.subprocess.call
    monkeypatch.setattr(recipes.subprocess, "call", lambda cmd, env=None: real([sys.executable, *cmd[3:]], env=env))
    monkeypatch.setenv("DEEP6DPOSE_LMO", "/elsewhere/lmo")
    runs, data = tmp_path / "runs", tmp_path / "data"
    assert recipe_cli.main(["objects", "--runs", str(runs), "--data", str(data)]) == 0
    env = json.loads(seen.read_text())
    assert env["DEEP6DPOSE_RUNS"] == str(runs) and env["DEEP6DPOSE_DATA"] == str(data)
    assert "DEEP6DPOSE_LMO" not in env and "DEEP6DPOSE_PHOTOS" not in env
    assert f"DEEP6DPOSE_RUNS={runs}" in capsys.readouterr().out
    roots = provenance.roots_from_environment(env)
    assert provenance.portable_path(str(runs / "objects_ps" / "model.safetensors"), roots) == \
        "$RUNS/objects_ps/model.safetensors"
    assert provenance.portable_path(str(data / "objects_train"), roots) == "$DATA/objects_train"


def test_mark_stores_the_recipe_and_keeps_the_weights(tmp_path):
    from conftest import write_untrained_checkpoint

    import numpy as np

    from deep6dpose.model.checkpoint import load_checkpoint

    src = write_untrained_checkpoint(tmp_path / "a.safetensors", [(1, "a")], {1: {"diameter": 50.0, "min_x": -10.0,
                                     "min_y": -10.0, "min_z": -10.0, "size_x": 20.0, "size_y": 20.0,
                                     "size_z": 20.0}}, np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1.0]]),
                                     (480, 640))
    assert recipe_mark.main(["--checkpoint", str(src), "--recipe", "objects", "--out", str(tmp_path / "b.safetensors")]) == 0
    summary = read_metadata(tmp_path / "b.safetensors")["summary"]
    assert summary["recipe"]["name"] == "objects"
    assert summary["recipe"]["commands"][0].startswith("deep6dpose-synth --models assets/objects")
    a, b = load_checkpoint(src), load_checkpoint(tmp_path / "b.safetensors")
    assert a.state_dict.keys() == b.state_dict.keys()
    assert all((a.state_dict[k] == b.state_dict[k]).all() for k in a.state_dict)


@pytest.mark.parametrize("name", sorted(recipes.RECIPES))
def test_the_bundled_checkpoints_carry_their_recipe(name):
    path = ROOT / "assets" / "checkpoints" / f"{name}.safetensors"
    if not path.is_file():
        pytest.skip("no bundled checkpoint")
    recipe = read_metadata(path)["summary"].get("recipe")
    assert recipe is not None and recipe["name"] == name
    assert recipe["commands"] == [recipes.command_line(s) for s in recipes.RECIPES[name][:-1]]


def test_the_model_page_names_the_bundled_recipe(monkeypatch):
    from streamlit.testing.v1 import AppTest

    if not (ROOT / "assets" / "checkpoints" / "objects.safetensors").is_file():
        pytest.skip("no bundled checkpoint")
    monkeypatch.setenv("DEEP6DPOSE_VIEWER", "0")
    at = AppTest.from_file(str(ROOT / "app.py"), default_timeout=120)
    at.run()
    at.switch_page("pages/model.py").run()
    assert not at.exception, at.exception
    text = "\n".join(str(m.value) for m in at.markdown)
    assert "made by `deep6dpose-recipe` objects" in text and f"{len(recipes.RECIPES['objects']) - 1} steps" in text
    (code,) = [c for c in at.code if "deep6dpose-synth" in str(c.value)]
    assert str(code.value).splitlines()[0] == recipes.command_line(recipes.RECIPES["objects"][0])
