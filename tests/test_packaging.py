"""pyproject.toml and the lock agree, and every console script names a real entry point."""

from __future__ import annotations

import importlib
import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    return re.split(r"[<>=!~\[; ]", requirement, maxsplit=1)[0].lower()


def test_every_locked_package_is_declared_once_and_the_lock_is_pinned():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = [_name(d) for d in project["dependencies"]]
    for extra, reqs in project["optional-dependencies"].items():
        declared += [_name(d) for d in reqs if _name(d) != "deep6dpose"]
    lock = [line.strip() for line in (ROOT / "requirements.txt").read_text().splitlines()
            if line.strip() and not line.startswith("#")]
    assert all(re.fullmatch(r"[A-Za-z0-9_.-]+==[0-9][A-Za-z0-9.]*", line) for line in lock), lock
    assert sorted(declared) == sorted(_name(line) for line in lock)
    assert len(set(declared)) == len(declared)


def test_console_scripts_resolve_to_main_functions():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"deep6dpose-train", "deep6dpose-evaluate", "deep6dpose-synth", "deep6dpose-calibrate",
            "deep6dpose-pose-stage"} <= set(scripts)
    for name, target in scripts.items():
        module, func = target.split(":")
        assert module.startswith("deep6dpose.") and callable(getattr(importlib.import_module(module), func)), name
