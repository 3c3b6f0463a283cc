"""CLI ``deep6dpose-sensitivity``: one table row per rendering change, each checkpoint on renders of its own models.

    deep6dpose-sensitivity --pair assets/checkpoints/objects.safetensors assets/objects \\
        --pair assets/checkpoints/lmo.safetensors $LMO/models --out out/sensitivity --num-images 50

See :mod:`deep6dpose.evaluation.sensitivity` for what each row changes.
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from deep6dpose.cli.common import run_cli


def build_parser() -> argparse.ArgumentParser:
    """The command's options."""
    p = argparse.ArgumentParser(prog="deep6dpose-sensitivity", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--pair", nargs=2, action="append", required=True, metavar=("CHECKPOINT", "MODELS"),
                   help="a checkpoint and the BOP models folder of its objects (repeatable)")
    p.add_argument("--out", required=True, help="folder for the renders and sensitivity.md / sensitivity.json")
    p.add_argument("--num-images", type=int, default=50, help="images per rendering change")
    p.add_argument("--seed", type=int, default=2024, help="the generator's seed, the same for every change")
    p.add_argument("--changes", nargs="*", default=None, metavar="KEY",
                   help="only these changes (keys of deep6dpose.evaluation.sensitivity.CHANGES; the first is the "
                        "reference: 'defaults' is always measured)")
    p.add_argument("--workers", type=int, default=1, help="rendering processes")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (0 ok, 2 user error)."""
    args = build_parser().parse_args(argv)

    def work() -> None:
        from pathlib import Path

        from deep6dpose.errors import InputError
        from deep6dpose.evaluation.sensitivity import CHANGES, run_sensitivity, sensitivity_markdown, write_sensitivity

        changes = list(CHANGES)
        if args.changes is not None:
            known = {c.key: c for c in CHANGES}
            unknown = [k for k in args.changes if k not in known]
            if unknown:
                raise InputError(f"--changes: unknown {', '.join(unknown)}; known: {', '.join(known)}")
            changes = [CHANGES[0]] + [known[k] for k in args.changes if k != CHANGES[0].key]
        rows = run_sensitivity([(Path(c), Path(m)) for c, m in args.pair], Path(args.out) / "renders",
                               args.num_images, seed=args.seed, changes=changes, workers=args.workers,
                               progress=not args.no_progress)
        paths = write_sensitivity(rows, args.out)
        print(sensitivity_markdown(rows), end="")
        print(f"wrote {paths['markdown']}, {paths['json']}", file=sys.stderr)

    return run_cli(work)


if __name__ == "__main__":
    raise SystemExit(main())
