"""Evaluation: a checkpoint scored on a BOP dataset (the paper's tables) and the error budget of its poses.

The per-detection metrics themselves live in :mod:`deep6dpose.metrics` (pure numpy)."""
