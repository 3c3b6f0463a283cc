"""``deep6dpose-coords-stage``: train the object-coordinate head on cached RoI features of a frozen detector
(:func:`deep6dpose.training.coords_stage.run`).

``python -m deep6dpose.cli.coords_stage --checkpoint IN.safetensors --data DIR [--data DIR ...] --out DIR`` writes
``OUT/model.safetensors``: ``IN`` plus the coordinate head (the cache, state and history beside it).
"""

from __future__ import annotations

import sys

from deep6dpose.cli.common import USER_ERRORS, option_defaults, parse_options, run_cli
from deep6dpose.cli.stages import stage_parser
from deep6dpose.training.coords_stage import STATE_FILE, CoordsStageOptions, run


def parse_args(argv: list[str] | None = None) -> CoordsStageOptions:
    d = option_defaults(CoordsStageOptions)
    p = stage_parser("python -m deep6dpose.cli.coords_stage", __doc__.split("\n\n")[0], CoordsStageOptions, STATE_FILE)
    p.add_argument("--pose-source", default=d["pose_source"], choices=("regress", "pnp", "auto"),
                   help="the pose_source written into the output checkpoint")
    p.add_argument("--coords-from", default=d["coords_from"], metavar="FILE",
                   help="start the coordinate head from the one of this checkpoint (same classes and head shape), "
                        "e.g. to put a trained head on a detector fine-tuned with a frozen backbone (--epochs 0)")
    p.add_argument("--no-mask-init", action="store_true", help="start a new head from random weights, not the mask "
                                                                "head's")
    p.add_argument("--max-images", type=int, default=d["max_images"], help="use only the first N images of the data")
    p.add_argument("--time-limit-min", type=float, default=d["time_limit_min"],
                   help="stop training (and save) after this long; 0: no limit")
    return parse_options(p, argv, CoordsStageOptions)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    return run_cli(lambda: f"wrote {run(args)}", errors=USER_ERRORS + (ValueError,))


if __name__ == "__main__":
    sys.exit(main())
