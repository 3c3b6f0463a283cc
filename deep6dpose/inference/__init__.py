"""Inference: the :class:`Predictor` (image + K -> detections with poses), PnP on the coordinate head, refinement.

``from deep6dpose.inference import Predictor`` is the public entry point."""

from deep6dpose.inference.predictor import Predictor

__all__ = ["Predictor"]
