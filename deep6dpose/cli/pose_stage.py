"""``deep6dpose-pose-stage``: train the pose branch alone on cached RoI features of a frozen detector
(:func:`deep6dpose.training.pose_stage.run`).

``python -m deep6dpose.cli.pose_stage --checkpoint IN.safetensors --data DIR [--data DIR ...] --out DIR`` writes
``OUT/model.safetensors``: ``IN`` with the new pose branch (the cache, state and history beside it).
"""

from __future__ import annotations

import sys

from deep6dpose.cli.common import USER_ERRORS, option_defaults, parse_options, run_cli
from deep6dpose.cli.stages import stage_parser
from deep6dpose.model.config import POSE_BRANCH_FIELDS, POSE_TRAINING_FIELDS
from deep6dpose.training.pose_stage import STATE_FILE, PoseStageOptions, run


def parse_args(argv: list[str] | None = None) -> PoseStageOptions:
    d = option_defaults(PoseStageOptions)
    p = stage_parser("python -m deep6dpose.cli.pose_stage", __doc__.split("\n\n")[0], PoseStageOptions, STATE_FILE,
                     "seed of the cached sampling and augmentation (and, without --branch-seed, of the training)")
    p.add_argument("--fresh-pose-branch", action="store_true",
                   help="start the pose head and predictor from the network's initialisation, not IN's weights")
    p.add_argument("--set", action="append", default=d["set"], metavar="KEY=JSON",
                   help="change a pose field of the config, e.g. --set beta=6: with --fresh-pose-branch one of "
                        f"{', '.join(POSE_BRANCH_FIELDS)}; without it (a warm start) the training-only fields "
                        f"{', '.join(POSE_TRAINING_FIELDS)}")
    p.add_argument("--branch-seed", type=int, default=d["branch_seed"],
                   help="seed of the training order and a fresh branch's initialisation only: repeats on one cache")
    return parse_options(p, argv, PoseStageOptions)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    return run_cli(lambda: f"wrote {run(args)}", errors=USER_ERRORS + (ValueError,))


if __name__ == "__main__":
    sys.exit(main())
