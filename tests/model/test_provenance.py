"""Portable provenance: checkpoint summaries store ``$DATA`` / ``$RUNS`` paths or names, never a machine's paths.

The rewrite rule (:mod:`deep6dpose.model.provenance`), its use by ``save_checkpoint``, and
``scripts/scrub_checkpoint.py``, which rewrites an existing file's metadata with its tensors byte for byte the same.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import write_untrained_checkpoint
from deep6dpose.errors import CheckpointError
from deep6dpose.model.checkpoint import load_checkpoint, read_metadata, save_checkpoint
from deep6dpose.model.provenance import (MACHINE_PATH, absolute_paths, portable_path, portable_summary,
                                         portable_text, roots_from_environment)

ROOT = Path(__file__).resolve().parents[2]
INFO = {1: {"diameter": 50.0, "min_x": -10.0, "min_y": -10.0, "min_z": -10.0, "size_x": 20.0, "size_y": 20.0,
            "size_z": 20.0}}
K = np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1.0]])


def _scrub_module():
    spec = importlib.util.spec_from_file_location("scrub_checkpoint", ROOT / "scripts" / "scrub_checkpoint.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_paths_under_a_root_become_placeholders_and_others_names(tmp_path):
    runs = tmp_path / "runs"
    data = runs / "data"
    roots = {"RUNS": str(runs), "DATA": str(data) + "/"}
    assert portable_path(str(data / "lmo_train"), roots) == "$DATA/lmo_train"  # the most specific root wins
    assert portable_path(str(runs / "ps" / "model.safetensors"), roots) == "$RUNS/ps/model.safetensors"
    assert portable_path(str(runs), roots) == "$RUNS"
    assert portable_path(str(tmp_path / "elsewhere" / "a" / "m.safetensors"), roots) == "a/m.safetensors"
    assert portable_path("C:\\" "Users\\me\\runs\\a\\m.safetensors", {}) == "a/m.safetensors"
    for kept in ("rel/x", "$DATA/lmo_train", "x", "", "https://example.org/a/b"):
        assert portable_path(kept, roots) == kept
    # inside a command line every absolute word is rewritten, nothing else
    line = f"deep6dpose-train --data {data / 'a'} --out={runs / 'b'} --set beta=4"
    assert portable_text(line, roots) == "deep6dpose-train --data $DATA/a --out=$RUNS/b --set beta=4"


def test_the_rewrite_is_idempotent_and_keeps_everything_else(tmp_path):
    summary = {"iterations": 3, "lr": 1e-4, "flags": [True, None], "data": [str(tmp_path / "d" / "set")],
               "init": {"from": str(tmp_path / "r" / "m.safetensors"), "options": {"out": str(tmp_path / "r")}}}
    once = portable_summary(summary, {"DATA": str(tmp_path / "d")})
    assert once == {"iterations": 3, "lr": 1e-4, "flags": [True, None], "data": ["$DATA/set"],
                    "init": {"from": "r/m.safetensors", "options": {"out": f"{tmp_path.name}/r"}}}
    assert portable_summary(once, {"DATA": str(tmp_path / "d")}) == once
    assert absolute_paths(once) == [] and absolute_paths(summary) != []
    assert summary["data"] == [str(tmp_path / "d" / "set")]  # the input is not modified


def test_roots_come_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("DEEP6DPOSE_DATA", str(tmp_path / "data"))
    monkeypatch.setenv("DEEP6DPOSE_RUNS", "")
    assert roots_from_environment() == {"DATA": str(tmp_path / "data")}


def test_a_new_checkpoint_stores_no_absolute_path(tmp_path, monkeypatch):
    monkeypatch.setenv("DEEP6DPOSE_RUNS", str(tmp_path / "runs"))
    src = write_untrained_checkpoint(tmp_path / "a.safetensors", [(1, "a")], INFO, K, (480, 640))
    ck = load_checkpoint(src)
    ck.summary = {"data": [str(tmp_path / "gen" / "objects_train")],
                  "init": {"from": str(tmp_path / "runs" / "e2e" / "model.safetensors")}}
    save_checkpoint(tmp_path / "b.safetensors", ck)
    summary = read_metadata(tmp_path / "b.safetensors")["summary"]
    assert summary == {"data": ["gen/objects_train"], "init": {"from": "$RUNS/e2e/model.safetensors"}}


def _tensor_bytes(path: Path) -> dict[str, bytes]:
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        data = f.read()
    return {k: data[v["data_offsets"][0]:v["data_offsets"][1]] for k, v in header.items() if k != "__metadata__"}


def test_scrub_rewrites_the_metadata_only(tmp_path, monkeypatch):
    monkeypatch.delenv("DEEP6DPOSE_DATA", raising=False)
    monkeypatch.delenv("DEEP6DPOSE_RUNS", raising=False)
    src = write_untrained_checkpoint(tmp_path / "a.safetensors", [(1, "a")], INFO, K, (480, 640))
    # a file as older writers left it: the raw machine paths in the summary (written past the sanitiser)
    with open(src, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        data = f.read()
    meta = json.loads(header["__metadata__"]["deep6dpose"])
    meta["summary"] = {"data": [str(tmp_path / "runs" / "data" / "lmo_train")],
                       "init": {"from": str(tmp_path / "runs" / "ps" / "model.safetensors")}, "iterations": 7}
    header["__metadata__"]["deep6dpose"] = json.dumps(meta)
    scrub = _scrub_module()
    dirty = tmp_path / "dirty.safetensors"
    dirty.write_bytes(scrub.encode_header(header) + data)
    assert absolute_paths(read_metadata(dirty))

    out = tmp_path / "clean.safetensors"
    runs = tmp_path / "runs"
    assert scrub.main([str(dirty), str(out), "--runs", str(runs), "--data", str(runs / "data")]) == 0
    clean = read_metadata(out)
    assert clean["summary"] == {"data": ["$DATA/lmo_train"], "init": {"from": "$RUNS/ps/model.safetensors"},
                                "iterations": 7}
    assert {k: v for k, v in clean.items() if k != "summary"} == {k: v for k, v in meta.items() if k != "summary"}
    before, after = _tensor_bytes(dirty), _tensor_bytes(out)
    assert list(before) == list(after) and all(before[k] == after[k] for k in before)
    a, b = load_checkpoint(dirty), load_checkpoint(out)
    assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)
    # a second run finds nothing to do and leaves the file as it is
    digest = hashlib.sha256(out.read_bytes()).hexdigest()
    assert scrub.main([str(out)]) == 0
    assert hashlib.sha256(out.read_bytes()).hexdigest() == digest


def test_scrub_refuses_what_is_not_a_checkpoint(tmp_path, capsys):
    bad = tmp_path / "x.safetensors"
    bad.write_bytes(b"not a checkpoint")
    assert _scrub_module().main([str(bad)]) == 2
    assert "x.safetensors" in capsys.readouterr().err
    with pytest.raises(CheckpointError):
        _scrub_module().scrub(bad, bad, {})


def test_the_machine_path_pattern():
    hits = [m.group(0) for m in MACHINE_PATH.finditer(
        "--out /" "tmp/a.png `/" "home/me/x` (/" "work/runs/b) /usr/bin/env /dev/null <shared>/data/lmo "
        "https://example.org/" "home/page $RUNS/" "tmp/x")]
    assert hits == ["/" "tmp/a.png", "/" "home/me/x", "/" "work/runs/b"]
