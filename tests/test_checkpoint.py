"""Checkpoints: round trips, safety against pickles, clear errors for truncated, foreign or incompatible files."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from deep6dpose.checkpoint import Checkpoint, load_checkpoint, model_from_checkpoint, read_metadata, save_checkpoint
from deep6dpose.config import fast_config
from deep6dpose.errors import CheckpointError
from deep6dpose.model import build_model

torch.set_num_threads(2)

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])


def make_ckpt(num_classes: int = 2, seed: int = 0) -> Checkpoint:
    torch.manual_seed(seed)
    cfg = fast_config().replace(backbone_weights=None)
    model = build_model(cfg, num_classes)
    info = {"diameter": 100.0, "min_x": -30.0, "min_y": -30.0, "min_z": -40.0, "size_x": 60.0, "size_y": 60.0, "size_z": 80.0}
    return Checkpoint(
        state_dict=model.state_dict(), config=cfg, classes=[(i + 1, f"thing{i}") for i in range(num_classes)],
        models_info={i + 1: dict(info) for i in range(num_classes)}, K=K, image_size=(480, 640),
        summary={"iterations": 3, "loss_history": {"iteration": [1, 2], "loss": [2.0, 1.0]}},
    )


def run(model: torch.nn.Module, img: torch.Tensor) -> dict[str, torch.Tensor]:
    model.eval().roi_heads.score_thresh = 0.0
    with torch.inference_mode():
        return model.predict([img], [torch.tensor(K, dtype=torch.float32)])[0]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_round_trip_gives_identical_outputs(tmp_path: Path, dtype):
    ck = make_ckpt()
    path = tmp_path / "m.safetensors"
    save_checkpoint(path, ck, dtype=dtype)
    back = load_checkpoint(path)
    assert back.config == ck.config and back.classes == ck.classes and back.image_size == (480, 640)
    assert back.models_info[1]["diameter"] == 100.0 and back.summary["iterations"] == 3
    np.testing.assert_allclose(back.K, K)
    img = torch.rand(3, 240, 320, generator=torch.Generator().manual_seed(0))
    a = run(model_from_checkpoint(back), img)
    b = run(model_from_checkpoint(load_checkpoint(path)), img)
    for k in ("boxes", "scores", "R", "t"):
        assert torch.equal(a[k], b[k])
    if dtype == torch.float32:  # lossless storage: identical to the network that was saved
        model = build_model(ck.config, 2)
        model.load_state_dict(ck.state_dict)
        c = run(model, img)
        for k in ("boxes", "scores", "R", "t"):
            assert torch.equal(a[k], c[k])
    else:
        assert path.stat().st_size < 0.6 * sum(v.numel() * 4 for v in ck.state_dict.values())


def test_metadata_reads_without_weights(tmp_path: Path):
    path = tmp_path / "m.safetensors"
    save_checkpoint(path, make_ckpt())
    meta = read_metadata(path)
    assert meta["format"] == "deep6dpose-checkpoint" and meta["classes"][0] == {"obj_id": 1, "name": "thing0"}


class _Payload:
    """Unpickling this object creates a file: proof that code ran."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_without_running(tmp_path: Path):
    marker = tmp_path / "pwned"
    for name, writer in [("torch_zip.pt", lambda p: torch.save({"x": _Payload(str(marker))}, p)),
                         ("raw.pkl", lambda p: p.write_bytes(pickle.dumps(_Payload(str(marker)), protocol=2)))]:
        path = tmp_path / name
        writer(path)
        with pytest.raises(CheckpointError, match="pickle"):
            load_checkpoint(path)
        assert not marker.exists()


def test_truncated_and_foreign_files_give_clear_errors(tmp_path: Path):
    good = tmp_path / "m.safetensors"
    save_checkpoint(good, make_ckpt())
    data = good.read_bytes()
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(cut)
    empty = tmp_path / "empty.safetensors"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty"):
        load_checkpoint(empty)
    noise = tmp_path / "noise.safetensors"
    noise.write_bytes(np.random.default_rng(0).integers(0, 255, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(CheckpointError):
        load_checkpoint(noise)
    from safetensors.torch import save_file
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(foreign))
    with pytest.raises(CheckpointError, match="not a deep6dpose checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "missing.safetensors")


def test_checkpoint_for_another_class_count_is_refused(tmp_path: Path):
    ck = make_ckpt(num_classes=3)
    ck.classes = ck.classes[:2]  # metadata says 2 classes, weights are for 3
    path = tmp_path / "m.safetensors"
    save_checkpoint(path, ck)
    with pytest.raises(CheckpointError, match="do not fit"):
        model_from_checkpoint(load_checkpoint(path))


def test_header_length_ending_in_0x80_is_not_mistaken_for_a_pickle(tmp_path: Path):
    """A safetensors header of 0x..80 bytes starts the file with the pickle opcode 0x80 (met on a real run)."""
    ck, path = make_ckpt(), tmp_path / "m.safetensors"
    for _ in range(4):  # grow the metadata until the header length's low byte is 0x80
        save_checkpoint(path, ck)
        n = int.from_bytes(path.read_bytes()[:8], "little")
        if n % 256 == 0x80:
            break
        ck.summary["pad"] = ck.summary.get("pad", "") + "x" * ((0x80 - n) % 256)
    assert path.read_bytes()[:1] == b"\x80"
    assert load_checkpoint(path).summary["iterations"] == 3

