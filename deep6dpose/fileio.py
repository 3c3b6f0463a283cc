"""File I/O boundaries: atomic writes, JSON parsing and user-given paths, each with a clear error.

Every writer of the project goes through :func:`atomic_output`: a temporary file in the destination folder (same
file system), then ``os.replace``, so a reader sees the old file or the new one, never half of one. Files get
mode 0644 (``mkstemp`` alone would leave 0600).

Every JSON document read from a file or an upload goes through :func:`parse_json`, which turns malformed text and
nesting too deep for Python's parser (``[[[[...`` 100 000 levels: ``RecursionError``) into the caller's error
type, naming the file. Paths typed by a user go through :func:`user_path`: ``~user`` of an unknown user, names
longer than the file system allows and NUL bytes get a message instead of ``RuntimeError`` / ``OSError``.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from deep6dpose.errors import Deep6DPoseError, InputError

PathLike = str | os.PathLike

# POSIX limits of Linux / macOS file systems, in bytes: one path component, and a whole path.
NAME_MAX = 255
PATH_MAX = 4096


def json_value(x: Any) -> Any:
    """``x`` with every numpy array and scalar replaced by plain Python values, recursively (dict keys become
    strings, tuples lists): the one converter of everything the project writes as JSON.

    >>> json_value({1: np.arange(2), "s": (np.float32(0.5), np.bool_(True))})
    {'1': [0, 1], 's': [0.5, True]}
    """
    if isinstance(x, dict):
        return {str(k): json_value(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_value(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


@contextlib.contextmanager
def atomic_output(path: PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error it is removed.

    ``suffix`` lets libraries that pick a format by extension (matplotlib, cv2) write the temporary file.

    Example:
        >>> with atomic_output("out/state.pt") as tmp:   # doctest: +SKIP
        ...     torch.save(state, tmp)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # after the write: some writers (safetensors) recreate the file as 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: PathLike, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically (newlines as given)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def parse_json(data: bytes | str, name: str, error: type[Deep6DPoseError] = InputError) -> Any:
    """Parse a JSON document; every failure is one ``error`` whose message starts with ``name``.

    Args:
        data: the document (UTF-8 bytes or text). name: the file or upload name for messages.
        error: the exception type to raise (``BOPFormatError`` for BOP files, ``CheckpointError`` for checkpoint
            metadata, ...); a subclass of :class:`~deep6dpose.errors.Deep6DPoseError`.
    Raises:
        error: not UTF-8, not valid JSON, or nested deeper than Python's parser can go (about
            ``sys.getrecursionlimit()`` levels of arrays / objects).
    """
    try:
        text = data.decode("utf-8") if isinstance(data, (bytes, bytearray)) else data
        return json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise error(f"{name}: not valid JSON ({e})") from None
    except RecursionError:
        raise error(f"{name}: JSON nested too deeply (more than about {sys.getrecursionlimit()} levels of "
                    f"arrays / objects); no deep6dpose file nests more than a few levels") from None


def _short(text: str, n: int = 80) -> str:
    return text if len(text) <= n else f"{text[:n // 2]}...{text[-n // 4:]} ({len(text)} characters)"


def check_path_name(path: PathLike, error: type[Deep6DPoseError] = InputError) -> Path:
    """Refuse a path the operating system would refuse with ``OSError`` / ``ValueError`` when it is looked at.

    Raises:
        error: a NUL byte, a component longer than ``NAME_MAX`` bytes, or a path longer than ``PATH_MAX`` bytes;
            the message shows the (shortened) path.
    """
    text = os.fspath(path)
    text = text.decode("utf-8", "replace") if isinstance(text, bytes) else text
    if "\x00" in text:
        raise error(f"{_short(text)!r}: the path contains a NUL byte")
    raw = os.fsencode(text)
    if len(raw) > PATH_MAX:
        raise error(f"{_short(text)}: path too long ({len(raw)} bytes; the file system allows {PATH_MAX})")
    for part in Path(text).parts:
        if len(os.fsencode(part)) > NAME_MAX:
            raise error(f"{_short(text)}: a file or folder name of {len(os.fsencode(part))} bytes is too long "
                        f"(the file system allows {NAME_MAX})")
    return Path(text)


def user_path(path: PathLike, error: type[Deep6DPoseError] = InputError) -> Path:
    """A path typed by a user: surrounding whitespace dropped, ``~`` / ``~user`` expanded, and checked by
    :func:`check_path_name`.

    Raises:
        error: ``~user`` of an unknown user (or ``~`` without a home folder), or a name the file system refuses.
    """
    text = os.fspath(path)
    text = (text.decode("utf-8", "replace") if isinstance(text, bytes) else text).strip()
    p = check_path_name(text, error)
    if text.startswith("~"):
        try:
            p = p.expanduser()
        except RuntimeError:
            user = text[1:].split("/", 1)[0]
            raise error(f"{_short(text)}: cannot expand {'~' + user!r}: "
                        f"{'no such user' if user else 'no home folder is set'}") from None
        p = check_path_name(p, error)
    return p
