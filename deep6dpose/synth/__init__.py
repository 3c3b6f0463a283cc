"""Synthetic training data: BOP scenes of rendered models over photos, with exact ground truth."""
