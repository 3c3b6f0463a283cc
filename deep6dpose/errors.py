"""Exception types raised by deep6dpose.

Every error a user can cause derives from :class:`Deep6DPoseError` and from ``ValueError``, so callers can
catch either. Messages name the file or field at fault and what was expected.
"""

from __future__ import annotations


class Deep6DPoseError(Exception):
    """Base class of every error raised on purpose by deep6dpose."""


class InputError(Deep6DPoseError, ValueError):
    """An argument is malformed: not an image, wrong dtype or shape, or an invalid intrinsic matrix ``K``."""


class BOPFormatError(Deep6DPoseError, ValueError):
    """A BOP dataset file is missing or malformed. The message names the file and the field."""


class CheckpointError(Deep6DPoseError, ValueError):
    """A checkpoint file is truncated, foreign, unsafe (pickle) or incompatible with this version."""
