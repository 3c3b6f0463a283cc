"""Training: the end-to-end network, the cached-feature stages (pose branch, coordinate head), the shared engine,
the score threshold's calibration and the bundled checkpoints' recipes."""
