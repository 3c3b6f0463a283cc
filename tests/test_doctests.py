"""The examples in the library's docstrings run and print what they say (``doctest`` over every module).

Modules are chosen by their source text (``>>>``), so collection imports nothing; each is imported by its test.
"""

from __future__ import annotations

import doctest
import importlib
import importlib.util
import pkgutil
from pathlib import Path

import pytest

import deep6dpose

ALL_MODULES = sorted(m.name for m in pkgutil.walk_packages(deep6dpose.__path__, prefix="deep6dpose."))
WITH_EXAMPLES = [name for name in ALL_MODULES
                 if ">>>" in Path(importlib.util.find_spec(name).origin).read_text(encoding="utf-8")]


def test_modules_with_examples_are_found():
    assert {"deep6dpose.geometry", "deep6dpose.data.bop", "deep6dpose.viz.overlay"} <= set(ALL_MODULES)
    assert "deep6dpose.geometry" in WITH_EXAMPLES


@pytest.mark.parametrize("name", WITH_EXAMPLES)
def test_docstring_examples(name: str) -> None:
    module = importlib.import_module(name)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    tests = [t for t in doctest.DocTestFinder(exclude_empty=True).find(module, name) if t.examples]
    assert tests, f"{name}: '>>>' in the source but no docstring example found"
    report: list[str] = []
    for test in tests:
        runner.run(test, out=report.append)
    assert runner.failures == 0, "".join(report)
