"""The commands the docs print still parse: every ``deep6dpose-*`` line in a bash block of README.md and docs/.

A renamed or removed option would otherwise leave the recipe of the bundled checkpoints silently wrong. Shell
variables set inside a block (``T="..."``) are expanded, ``$DATA``-style placeholders become dummy paths; the
arguments are only parsed, nothing runs (with each console script's own parser; error_budget's main must also fail on the
missing folder with a user error, exit status 2, not with an argparse usage error).
"""

from __future__ import annotations

import importlib
import re
import shlex
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _commands(path: Path) -> list[tuple[str, list[str]]]:
    """(a label, argv) for each ``.venv/bin/deep6dpose-*`` command in the bash blocks of ``path``."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", path.read_text(encoding="utf-8"), flags=re.S):
        env = {"DATA": "/nonexistent/data", "RUNS": "/nonexistent/runs", "LMO": "/nonexistent/lmo",
               "EVAL": "/nonexistent/eval"}
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" # ")[0].strip()
            assign = re.fullmatch(r'([A-Z_]+)="(.*)"', line)
            if assign:
                env[assign[1]] = assign[2]
                continue
            if not line.startswith(".venv/bin/deep6dpose-"):
                continue
            line = re.sub(r"\$([A-Z_]+)", lambda m: env.get(m[1], m[0]), line)
            argv = shlex.split(line)
            out.append((f"{path.name}: {line[:80]}", argv))
    return out


COMMANDS = [c for doc in DOCS for c in _commands(doc)]


def test_the_recipe_and_the_readme_are_covered():
    names = {argv[0].rsplit("/", 1)[1] for _, argv in COMMANDS}
    assert {"deep6dpose-synth", "deep6dpose-train", "deep6dpose-pose-stage", "deep6dpose-calibrate",
            "deep6dpose-evaluate", "deep6dpose-error-budget"} <= names
    assert sum("training.md" in label for label, _ in COMMANDS) >= 10


@pytest.mark.parametrize("argv", [argv for _, argv in COMMANDS], ids=[label for label, _ in COMMANDS])
def test_documented_command_parses(argv: list[str]) -> None:
    tool, args = argv[0].rsplit("/", 1)[1], argv[1:]
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    if tool not in scripts:
        pytest.fail(f"unknown tool {tool}")
    cli = importlib.import_module(scripts[tool].split(":")[0])
    if tool == "deep6dpose-error-budget":
        assert cli.main(args) == 2  # parsed, then refused: the --eval folder does not exist
        return
    parse_args = getattr(cli, "parse_args", None) or cli.build_parser().parse_args
    try:
        parse_args(args)
    except SystemExit as e:  # argparse: unknown option, bad value
        pytest.fail(f"{' '.join(argv)}: does not parse (exit {e.code})")


def _architecture_tree() -> set[str]:
    """The paths the tree of docs/architecture.md lists under ``deep6dpose/`` (indentation gives the folder)."""
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    block = re.search(r"```\n(deep6dpose/\n.*?)```", text, flags=re.S)[1]
    listed, stack = set(), []  # stack: (indent, folder)
    for line in block.splitlines():
        m = re.match(r"( *)(\S+)", line)
        if not m or not re.fullmatch(r"[\w.]+/?|[\w.]+/", m[2]) or not (m[2].endswith(".py") or m[2].endswith("/")):
            continue
        indent, name = len(m[1]), m[2]
        while stack and stack[-1][0] >= indent:
            stack.pop()
        path = "/".join([s for _, s in stack] + [name.rstrip("/")])
        if name.endswith("/"):
            stack.append((indent, name.rstrip("/")))
        else:
            listed.add(path)
    return listed


def test_the_architecture_page_lists_every_module_where_it_is():
    listed = _architecture_tree()
    modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "deep6dpose").rglob("*.py")}
    assert modules - listed == set(), "modules missing from docs/architecture.md"
    assert {p for p in listed if p.startswith("deep6dpose/")} - modules == set(), "listed but not there"
