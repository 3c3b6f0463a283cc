"""deep6dpose: Deep-6DPose (Do et al., 2018) on torchvision's Mask R-CNN.

One network detects, segments and recovers the 6D pose (R, t) of object instances from a single RGB image.
Conventions are BOP's: ``x_cam = R @ x_model + t``, t and model coordinates in millimetres, ``K`` 3x3 in pixels.
"""

__version__ = "0.1.0"
