"""``deep6dpose-recipe-mark``: copy a checkpoint with its recipe's name and commands stored in its summary
(:func:`deep6dpose.training.recipes.mark`); the last step of every recipe.

``deep6dpose-recipe-mark --checkpoint F --recipe NAME --out F2 [--recipes DIR]``
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from deep6dpose.cli.common import run_cli
from deep6dpose.training import recipes


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="deep6dpose-recipe-mark", description="store a recipe in a checkpoint's summary")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--recipe", required=True, help="a recipe of --recipes")
    p.add_argument("--out", required=True)
    p.add_argument("--recipes", default=None, metavar="DIR",
                   help="the recipes folder (default: the repository's recipes/)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (0 ok, 2 user error)."""
    args = build_parser().parse_args(argv)
    return run_cli(lambda: f"wrote {recipes.mark(args.checkpoint, args.recipe, args.out, args.recipes)}")


if __name__ == "__main__":
    sys.exit(main())
