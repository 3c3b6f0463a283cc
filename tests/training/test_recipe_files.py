"""The recipes are data in the repository's recipes/ folder: each has its README, its steps are named by what
they do, a malformed file is refused by name, and ``--recipes DIR`` runs a recipe from another folder (its mark
step reading the same folder)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from deep6dpose.cli import recipe as recipe_cli
from deep6dpose.errors import InputError
from deep6dpose.training import recipes

ROOT = Path(__file__).resolve().parents[2]
ENV = {"DATA": "/nonexistent/data", "RUNS": "/nonexistent/runs", "LMO": "/nonexistent/lmo",
       "PHOTOS": "/nonexistent/photos"}


def test_each_bundled_checkpoint_has_a_recipe_folder_with_its_readme():
    assert recipes.RECIPES_DIR == ROOT / "recipes"
    assert sorted(recipes.RECIPES) == ["lmo", "objects"]
    for name in recipes.RECIPES:
        readme = (ROOT / "recipes" / name / "README.md").read_text(encoding="utf-8")
        assert f"deep6dpose-recipe {name}" in readme
        for step in recipes.RECIPES[name]:  # every step is explained by its name
            assert f"`{step.name}`" in readme, (name, step.name)


def test_steps_are_named_by_what_they_do_never_by_number():
    for name, steps in recipes.RECIPES.items():
        for step in steps:
            assert re.fullmatch(r"[a-z][a-z0-9_-]*", step.name), step.name
            assert not re.match(r"\s*\(?\d+[.)]", step.note), step.note  # no "12. ..." notes
    for doc in ("training.md", "results.md"):
        text = (ROOT / "docs" / doc).read_text(encoding="utf-8")
        assert not re.search(r"(?<![-\w])steps? \d+", text, flags=re.I), doc  # not --lr-steps 0.8


def _copy(tmp_path: Path, name: str = "objects") -> Path:
    folder = tmp_path / "recipes"
    shutil.copytree(ROOT / "recipes" / name, folder / "mine")
    return folder


def test_a_recipe_from_another_folder_passes_it_to_its_mark_step(tmp_path, capsys):
    folder = _copy(tmp_path)
    steps = recipes.plan("mine", ENV, folder)
    assert [s.name for s, _, _ in steps] == [s.name for s in recipes.RECIPES["objects"]]
    mark_argv = steps[-1][1]
    assert mark_argv[-2:] == ["--recipes", str(folder)]
    assert recipe_cli.main(["mine", "--recipes", str(folder), "--data", "/d", "--runs", "/r", "--photos", "/p",
                            "--dry-run"]) == 0
    assert f"mark: deep6dpose-recipe-mark" in capsys.readouterr().out
    with pytest.raises(InputError, match=r"unknown recipe 'objects' \(known: mine\)"):
        recipes.plan("objects", ENV, folder)
    with pytest.raises(InputError, match="no such folder"):
        recipes.plan("mine", ENV, tmp_path / "nowhere")


@pytest.mark.parametrize("change, message", [
    (lambda d: d["steps"][0].update(name="1"), r"steps\[0\]\.name: expected what the step does"),
    (lambda d: d["steps"][0].update(tool="rm"), r"steps\[0\]\.tool: expected one of deep6dpose-synth"),
    (lambda d: d["steps"][1].update(args="--seed 3"), r"steps\[1\]\.args: expected a list of strings"),
    (lambda d: d["steps"][1].update(name=d["steps"][0]["name"]), "is used twice"),
    (lambda d: d["steps"][2].update(extra=1), r"steps\[2\]: unknown field 'extra'"),
    (lambda d: d["steps"].pop(), "the last step must be deep6dpose-recipe-mark"),
])
def test_a_malformed_recipe_file_is_refused_naming_the_field(tmp_path, change, message):
    folder = _copy(tmp_path)
    path = folder / "mine" / "recipe.json"
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=message) as e:
        recipes.load_recipes(folder)
    assert str(path) in str(e.value)
    path.write_text("{not json")
    with pytest.raises(InputError, match="not a readable JSON recipe"):
        recipes.load_recipes(folder)
