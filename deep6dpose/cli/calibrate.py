"""``deep6dpose-calibrate``: choose a checkpoint's detection score threshold on validation data and store it in a
copy of the checkpoint (:func:`deep6dpose.training.calibrate.calibrate`).

``python -m deep6dpose.cli.calibrate --checkpoint model.safetensors --data /path/to/validation_bop --out
calibrated.safetensors [--split S] [--max-images N] [--objective det_f1|add_s]``
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from deep6dpose.cli.common import check_model_and_data, run_cli
from deep6dpose.metrics import sweep_markdown
from deep6dpose.training.calibrate import OBJECTIVES, calibrate


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deep6dpose.cli.calibrate", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="checkpoint to calibrate (.safetensors)")
    p.add_argument("--data", required=True, help="validation data: a BOP dataset root (or split folder)")
    p.add_argument("--out", required=True, help="where to write the calibrated checkpoint (may equal --checkpoint)")
    p.add_argument("--split", default=None, help="split folder under --data (default: the only one)")
    p.add_argument("--max-images", type=int, default=None, help="use only the first N images")
    p.add_argument("--objective", default="det_f1", choices=OBJECTIVES,
                   help="what the threshold maximises (default det_f1, the detection F1 at IoU 0.5)")
    p.add_argument("--device", default="auto", help="torch device (default: auto)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (0 ok, 2 user error)."""
    args = build_parser().parse_args(argv)

    def work() -> str:
        check_model_and_data(args.checkpoint, args.data, args.max_images)
        record = calibrate(args.checkpoint, args.data, args.out, split=args.split, max_images=args.max_images,
                           objective=args.objective, device=args.device, progress=not args.no_progress)
        print(sweep_markdown(record["sweep"], chosen=record["value"]), end="")
        return (f"score threshold {record['previous']:g} -> {record['value']:g} ({args.objective} on "
                f"{record['num_images']} images); wrote {args.out}")

    return run_cli(work)


if __name__ == "__main__":
    sys.exit(main())
