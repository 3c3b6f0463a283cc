"""``deep6dpose-error-budget``: which part of the pose limits ADD(-S) in an evaluation
(:mod:`deep6dpose.evaluation.error_budget`).

``python -m deep6dpose.cli.error_budget --eval DIR --data DIR [--split S] [--models DIR] [--out FILE.json]``
prints the recalls with the ground truth swapped into one pose component at a time; ``--out`` also writes them.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

from deep6dpose.cli.common import run_cli
from deep6dpose.data.bop import BOPDataset
from deep6dpose.evaluation.error_budget import budget_for_run, budget_markdown, read_report, report_names
from deep6dpose.fileio import atomic_write_text


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deep6dpose.cli.error_budget", description=__doc__.split("\n\n")[0])
    p.add_argument("--eval", required=True, help="output folder of deep6dpose-evaluate")
    p.add_argument("--data", required=True, help="the BOP dataset it evaluated (root or split folder)")
    p.add_argument("--split", default=None, help="split folder under --data")
    p.add_argument("--models", default=None, help="models folder (default: <data>/models)")
    p.add_argument("--out", default=None, help="also write the budget as JSON here")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (0 ok, 2 user error)."""
    args = build_parser().parse_args(argv)

    def work() -> None:
        report = read_report(args.eval)
        budget = budget_for_run(args.eval, BOPDataset(args.data, split=args.split, models=args.models), report)
        print(budget_markdown(budget, names=report_names(report)), end="")
        if args.out:
            atomic_write_text(args.out, json.dumps(budget, indent=2))

    return run_cli(work)


if __name__ == "__main__":
    sys.exit(main())
