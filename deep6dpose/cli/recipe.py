"""``deep6dpose-recipe``: make a bundled checkpoint from scratch by running its recipe
(:mod:`deep6dpose.training.recipes`), or print the steps with ``--dry-run``.

``deep6dpose-recipe objects|lmo --data DIR --runs DIR [--lmo DIR] [--photos DIR] [--recipes DIR] [--dry-run]``
reads ``recipes/NAME/recipe.json`` of the repository (or of ``--recipes DIR``).
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from deep6dpose.cli.common import run_cli
from deep6dpose.training import recipes


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="deep6dpose-recipe", description=__doc__.split("\n\n")[0])
    p.add_argument("recipe", help=f"which checkpoint to make: a folder of --recipes ({', '.join(recipes.RECIPES)})")
    p.add_argument("--data", help="folder for the generated data sets ($DATA)")
    p.add_argument("--runs", help="folder for the training runs ($RUNS)")
    p.add_argument("--lmo", help="the LM-O dataset root ($LMO; only models/ is read)")
    p.add_argument("--photos", help="the photo backgrounds of scripts/backgrounds.sh ($PHOTOS)")
    p.add_argument("--recipes", default=None, metavar="DIR",
                   help="the recipes folder (default: the repository's recipes/)")
    p.add_argument("--dry-run", action="store_true", help="print each step with its status, run nothing")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns 0, 2 after a user error, or the exit status of the step that failed."""
    args = build_parser().parse_args(argv)
    failed: list[int] = []

    def work() -> str | None:
        env = {"DATA": args.data or "", "RUNS": args.runs or "", "LMO": args.lmo or "", "PHOTOS": args.photos or ""}
        rc, message = recipes.run(args.recipe, env, dry_run=args.dry_run, folder=args.recipes)
        if rc != 0:
            failed.append(rc)
        return message

    rc = run_cli(work)
    return failed[0] if rc == 0 and failed else rc


if __name__ == "__main__":
    sys.exit(main())
