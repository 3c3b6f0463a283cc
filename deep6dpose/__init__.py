"""deep6dpose: Deep-6DPose (Do et al., 2018) on torchvision's Mask R-CNN.

One network detects, segments and recovers the 6D pose (R, t) of object instances from a single RGB image.
Conventions are BOP's: ``x_cam = R @ x_model + t``, t and model coordinates in millimetres, ``K`` 3x3 in pixels.

Importing the package sets ``OMP_WAIT_POLICY=PASSIVE`` unless the user set it (or chose otherwise through
``DEEP6DPOSE_OMP_WAIT_POLICY`` / ``DEEP6DPOSE_THREAD_POLICY=off``): OpenMP reads it once, when torch loads it,
so this must come before any ``import torch``. See :mod:`deep6dpose.threads`.
"""

from deep6dpose.threads import apply_wait_policy as _apply_wait_policy

_apply_wait_policy()

__version__ = "0.1.0"
