"""Nothing of a machine ships: no tracked text file and no bundled checkpoint holds an absolute machine path.

Tracked text is every file ``git ls-files`` lists that is not binary (no NUL byte); a hit is a
:data:`deep6dpose.model.provenance.MACHINE_PATH`: a home folder, a temporary folder, a work or mount folder, a
Windows user folder.

A bundled checkpoint's metadata (``assets/checkpoints/*.safetensors``) may hold no absolute path at all: its
summary stores ``$DATA`` / ``$RUNS`` paths or names (``scripts/scrub_checkpoint.py`` rewrites an old file).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from deep6dpose.model.checkpoint import read_metadata
from deep6dpose.model.provenance import MACHINE_PATH, absolute_paths

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = sorted((ROOT / "assets" / "checkpoints").glob("*.safetensors"))
# gitignore patterns start with "/" to mean the repository's root, not the machine's
NOT_PATHS = {".gitignore"}


def _tracked_files() -> list[Path]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    return [ROOT / p for p in out.decode("utf-8").split("\0") if p]


def test_tracked_text_holds_no_machine_path():
    hits = []
    files = _tracked_files()
    for path in files:
        if path.name in NOT_PATHS or not path.is_file():
            continue
        raw = path.read_bytes()
        if b"\0" in raw[:8192]:
            continue  # binary: pictures, checkpoints (their metadata is checked below)
        for no, line in enumerate(raw.decode("utf-8", errors="replace").splitlines(), 1):
            hits += [f"{path.relative_to(ROOT)}:{no}: {m.group(0)}" for m in MACHINE_PATH.finditer(line)]
    assert len(files) > 100 and hits == []


def test_bundled_checkpoints_hold_no_absolute_path():
    assert CHECKPOINTS, "no bundled checkpoint found"
    for path in CHECKPOINTS:
        assert absolute_paths(read_metadata(path)) == [], path.name
