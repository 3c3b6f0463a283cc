"""Rewrite a checkpoint's metadata so that it holds no absolute path of the machine that trained it.

    python scripts/scrub_checkpoint.py IN [OUT] [--data FOLDER] [--runs FOLDER] [--lmo FOLDER] [--photos FOLDER]

The summary's paths are rewritten by :func:`deep6dpose.model.provenance.portable_summary`: a path under one of
the given folders (default: ``$DEEP6DPOSE_DATA``, ``$DEEP6DPOSE_RUNS``, ...) becomes ``$DATA/...``,
``$RUNS/...``; any other absolute path becomes its last two components. Only the safetensors header changes: the
tensor bytes are copied as they are, and afterwards compared tensor by tensor (dtype, shape and bytes) with the
input's; any difference is an error and nothing is written. ``OUT`` defaults to ``IN`` (rewritten in place,
atomically). A file with nothing to rewrite is left untouched, so running the script twice changes nothing the
second time. It reads the weights once and writes them once (a 33 MB checkpoint takes well under a second).

Exit status 0 (rewritten or already clean), 2 (not a deep6dpose checkpoint, or the check failed).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import struct
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deep6dpose.errors import CheckpointError  # noqa: E402
from deep6dpose.fileio import atomic_output  # noqa: E402
from deep6dpose.model.checkpoint import _META_KEY, read_metadata  # noqa: E402
from deep6dpose.model.provenance import absolute_paths, portable_summary, roots_from_environment  # noqa: E402

_CHUNK = 1 << 22


def read_header(path: Path) -> tuple[dict[str, Any], int]:
    """The safetensors header of ``path`` (a JSON object, key order kept) and the offset its tensor data starts
    at; the file is validated by :func:`deep6dpose.model.checkpoint.read_metadata` first."""
    read_metadata(path)
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
    return header, 8 + n


def encode_header(header: dict[str, Any]) -> bytes:
    """The 8-byte length and the JSON header, padded with spaces to a multiple of 8 bytes as safetensors writes
    it (the tensor data that follows stays aligned)."""
    raw = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    raw += b" " * (-len(raw) % 8)
    return struct.pack("<Q", len(raw)) + raw


def tensor_digests(path: Path, header: dict[str, Any], data_start: int) -> dict[str, tuple[str, tuple, str]]:
    """``{name: (dtype, shape, sha256 of its bytes)}`` of every tensor of ``path``."""
    out = {}
    with open(path, "rb") as f:
        for name, t in header.items():
            if name == "__metadata__":
                continue
            begin, end = t["data_offsets"]
            f.seek(data_start + begin)
            h, left = hashlib.sha256(), end - begin
            while left > 0:
                block = f.read(min(_CHUNK, left))
                if not block:
                    raise CheckpointError(f"{path}: tensor {name!r} is truncated")
                h.update(block)
                left -= len(block)
            out[name] = (t["dtype"], tuple(t["shape"]), h.hexdigest())
    return out


def scrub(src: Path, dst: Path, roots: dict[str, str]) -> bool:
    """Write ``src`` to ``dst`` with portable summary paths; returns whether anything changed.

    Raises:
        CheckpointError: ``src`` is not a deep6dpose checkpoint, the result still holds an absolute path, or a
            tensor of the result differs from the input's (then ``dst`` is not written).
    """
    header, start = read_header(src)
    meta = json.loads(header["__metadata__"][_META_KEY])
    clean = {**meta, "summary": portable_summary(meta.get("summary", {}), roots)}
    left = absolute_paths(clean)
    if left:
        raise CheckpointError(f"{src}: absolute paths outside the summary, not rewritten: {left[:5]}")
    if clean == meta:
        if dst != src:
            with atomic_output(dst) as tmp:
                shutil.copyfile(src, tmp)
        return False
    header["__metadata__"] = {**header["__metadata__"], _META_KEY: json.dumps(clean)}
    before = tensor_digests(src, header, start)
    with atomic_output(dst) as tmp:
        with open(src, "rb") as f, open(tmp, "wb") as g:
            g.write(encode_header(header))
            f.seek(start)
            shutil.copyfileobj(f, g, _CHUNK)
        new_header, new_start = read_header(Path(tmp))
        after = tensor_digests(Path(tmp), new_header, new_start)
        if after != before:
            bad = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
            raise CheckpointError(f"{src}: tensors differ after the rewrite: {bad[:10]}")
        if absolute_paths(json.loads(new_header["__metadata__"][_META_KEY])):
            raise CheckpointError(f"{src}: the rewritten metadata still holds absolute paths")
    return True


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("src", type=Path, metavar="IN", help="checkpoint to rewrite")
    p.add_argument("dst", type=Path, metavar="OUT", nargs="?", help="where to write it (default: IN, in place)")
    for name in ("data", "runs", "lmo", "photos"):
        p.add_argument(f"--{name}", help=f"the folder written as ${name.upper()} (default: "
                                         f"$DEEP6DPOSE_{name.upper()})")
    args = p.parse_args(argv)
    roots = roots_from_environment()
    roots.update({k.upper(): v for k, v in vars(args).items() if k in ("data", "runs", "lmo", "photos") and v})
    try:
        changed = scrub(args.src, args.dst or args.src, roots)
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{args.dst or args.src}: {'metadata rewritten, tensors identical' if changed else 'already clean'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
