"""The console scripts' modules are leaves of the import graph: each lives in ``deep6dpose/cli/``, parses its
arguments and calls the library, and no library module imports one (only ``deep6dpose.cli.common``, the shared
error handling and options helpers, may be imported from the library)."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "deep6dpose"
ALLOWED = {"deep6dpose.cli", "deep6dpose.cli.common"}


def _imported_modules(tree: ast.AST) -> set[str]:
    """Every module an ``import`` / ``from ... import`` of ``tree`` names (``from a import b`` names ``a`` and
    ``a.b``, since ``b`` may be a module), at any depth (function-local imports included)."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def _cli_imports(path: Path) -> set[str]:
    names = _imported_modules(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)))
    return {n for n in names if (n == "deep6dpose.cli" or n.startswith("deep6dpose.cli."))
            and n not in ALLOWED and not n.startswith("deep6dpose.cli.common.")}


def test_no_library_module_imports_a_console_script_module():
    library = [p for p in PACKAGE.rglob("*.py") if p.relative_to(PACKAGE).parts[0] != "cli"]
    assert len(library) > 40
    offenders = {str(p.relative_to(ROOT)): sorted(_cli_imports(p)) for p in library if _cli_imports(p)}
    assert offenders == {}


def test_the_check_sees_a_console_script_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from deep6dpose.cli import train\n    from deep6dpose.cli.common import run_cli\n")
    assert _cli_imports(bad) == {"deep6dpose.cli.train"}
    bad.write_text("import deep6dpose.cli.evaluate as e\n")
    assert _cli_imports(bad) == {"deep6dpose.cli.evaluate"}


def test_every_console_script_is_a_runnable_cli_module():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    for name, target in scripts.items():
        module, func = target.split(":")
        assert module.startswith("deep6dpose.cli.") and func == "main", name
        path = ROOT / (module.replace(".", "/") + ".py")
        text = path.read_text(encoding="utf-8")
        assert 'if __name__ == "__main__":' in text, f"python -m {module} does nothing"
