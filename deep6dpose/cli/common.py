"""The one shape every ``python -m deep6dpose.<tool>`` entry point shares.

A user error (:class:`~deep6dpose.errors.Deep6DPoseError`, which includes malformed input and BOP files, or a
missing file) ends the command with ``error: <message naming the file or field>`` on stderr and exit status 2,
never a traceback; anything else is a bug and keeps its traceback. Every command runs under the thread policy of
:mod:`deep6dpose.threads` (a malformed ``DEEP6DPOSE_*`` thread override is a user error too).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any, Callable, TypeVar

from deep6dpose.errors import Deep6DPoseError, InputError
from deep6dpose.threads import ensure_configured

O = TypeVar("O")
USER_ERRORS: tuple[type[BaseException], ...] = (Deep6DPoseError, FileNotFoundError)


def run_cli(work: Callable[[], str | None], errors: tuple[type[BaseException], ...] = USER_ERRORS) -> int:
    """Run a command's body and turn user errors into exit status 2.

    Args:
        work: the command; returns the final line to print on stdout (None: print nothing).
        errors: the exception types that count as user errors.
    Returns:
        0 on success, 2 after a user error (its message printed as ``error: ...`` on stderr).
    """
    try:
        ensure_configured()
        message = work()
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if message:
        print(message)
    return 0


def check_model_and_data(checkpoint: str, data: str, max_images: int | None) -> None:
    """The checks every command reading ``--checkpoint F --data DIR [--max-images N]`` makes before any work.

    Raises:
        InputError: naming the flag: the checkpoint file or the data folder is missing, or ``max_images < 1``.
    """
    if not Path(checkpoint).is_file():
        raise InputError(f"--checkpoint {checkpoint}: file not found")
    if not Path(data).is_dir():
        raise InputError(f"--data {data}: folder not found")
    if max_images is not None and max_images < 1:
        raise InputError(f"--max-images must be >= 1, got {max_images}")


def parse_options(parser: argparse.ArgumentParser, argv: list[str] | None, options: type[O]) -> O:
    """Parse ``argv`` into the command's typed options record (a dataclass whose fields are the parser's
    destinations, so the two cannot drift apart: a missing or extra field is a ``TypeError`` on every parse)."""
    return options(**vars(parser.parse_args(argv)))


def option_defaults(options: type) -> dict[str, Any]:
    """Each field's default of an options dataclass (a factory's value for list fields): what its parser's flags
    default to, so that a default is written once."""
    out = {}
    for f in dataclasses.fields(options):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def options_record(options: Any) -> dict[str, Any]:
    """A command's options as the plain dict a checkpoint's summary stores (``summary["options"]``)."""
    return dataclasses.asdict(options)
