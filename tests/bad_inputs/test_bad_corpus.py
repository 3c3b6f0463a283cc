"""The corpus itself: every file covered, the committed files equal the generator's output.

Moved from tests/test_bad_inputs.py; the shared corpus tables and helpers are in ``bad_common.py``."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bad_common import (  # noqa: F401 - names and fixtures shared by the bad-input tests
    BAD, BAD_CHECKPOINTS, BAD_GT, BAD_INTRINSICS, CONVERTED_IMAGES, FAR_PP, REFUSED_IMAGES, mbi, struct,
)


def test_every_corpus_file_is_covered_here():
    covered = ({f"images/{n}" for n in {**REFUSED_IMAGES, **CONVERTED_IMAGES}}
               | {f"intrinsics/{n}" for n in [*BAD_INTRINSICS, FAR_PP]}
               | {f"gt/{n}" for n in BAD_GT} | {f"checkpoints/{n}" for n in BAD_CHECKPOINTS})
    assert covered == set(mbi.MANIFEST)


def test_committed_corpus_equals_generator_output():
    assert mbi.differences(BAD) == [], "run: python tests/make_bad_inputs.py"
    assert all((BAD / rel).stat().st_size < 100_000 for rel in mbi.MANIFEST)
    assert (BAD / "images/bomb_30000x30000.png").stat().st_size < 1000
    head = (BAD / "images/bomb_30000x30000.png").read_bytes()[:24]  # the size is declared in IHDR, not stored
    assert head[12:16] == b"IHDR" and struct.unpack(">II", head[16:24]) == (30000, 30000)
