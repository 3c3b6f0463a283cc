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


def test_the_core_imports_without_streamlit_and_only_the_app_package_imports_it():
    """Every module of deep6dpose outside deep6dpose.app imports in a process where Streamlit cannot be
    imported, and no source file outside deep6dpose/app names it in an import."""
    import subprocess
    import sys

    modules = sorted(
        ".".join(p.relative_to(ROOT).with_suffix("").parts)
        for p in (ROOT / "deep6dpose").rglob("*.py")
        if "app" not in p.relative_to(ROOT / "deep6dpose").parts[:1] and p.name != "__main__.py"
    )
    modules = [m[: -len(".__init__")] if m.endswith(".__init__") else m for m in modules]
    assert "deep6dpose.viz.viewer3d" in modules and "deep6dpose.inference.predictor" in modules
    code = (
        "import importlib, sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'streamlit' or name.startswith('streamlit.'):\n"
        "            raise ImportError('streamlit is blocked in this test')\n"
        "sys.meta_path.insert(0, Block())\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "assert not any(k == 'streamlit' or k.startswith('streamlit.') for k in sys.modules)\n"
        "print('ok', len(sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.startswith("ok"), out.stderr[-3000:]
    pattern = re.compile(r"^\s*(import streamlit|from streamlit)", re.M)
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / "deep6dpose").rglob("*.py")
                 if p.relative_to(ROOT / "deep6dpose").parts[0] != "app" and pattern.search(p.read_text())]
    assert offenders == []
    assert pattern.search((ROOT / "deep6dpose" / "app" / "sidebar.py").read_text())  # the check can see an import
