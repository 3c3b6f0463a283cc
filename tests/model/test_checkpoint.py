"""Checkpoints: round trips, safety against pickles, clear errors for truncated, foreign or incompatible files."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from deep6dpose.model.checkpoint import Checkpoint, load_checkpoint, model_from_checkpoint, read_metadata, save_checkpoint
from deep6dpose.model.config import fast_config
from deep6dpose.errors import CheckpointError
from deep6dpose.model.network import build_model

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



# ------------------------------------------------------------------------------------------------ hostile files

import json  # noqa: E402
import struct  # noqa: E402
import typing  # noqa: E402

from deep6dpose.model import checkpoint as C  # noqa: E402
from deep6dpose.model.config import ModelConfig, paper_config  # noqa: E402
from deep6dpose.errors import InputError  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
BUNDLED = sorted((REPO / "assets" / "checkpoints").glob("*.safetensors"))


def _meta(**changes) -> dict:
    """A valid metadata document (fast preset, 2 classes); ``config_<field>=v`` changes a config field."""
    cfg = fast_config().replace(backbone_weights=None).to_dict()
    for k in [k for k in changes if k.startswith("config_")]:
        cfg[k[len("config_"):]] = changes.pop(k)
    meta = {"format": C.FORMAT, "format_version": C.FORMAT_VERSION, "config": cfg,
            "classes": [{"obj_id": 1, "name": "a"}, {"obj_id": 2, "name": "b"}],
            "models_info": {"1": {"diameter": 100.0}, "2": {"diameter": 80.0}}, "K": K.tolist(),
            "image_size": [480, 640], "summary": {}}
    meta.update(changes)
    return meta


def _write(path: Path, meta: dict | str) -> Path:
    """A small safetensors file (one 3-entry classifier bias: 2 classes) with ``meta`` as its metadata."""
    from safetensors.torch import save_file

    text = meta if isinstance(meta, str) else json.dumps(meta)
    save_file({C._CLASS_TENSOR: torch.zeros(3)}, str(path), metadata={C._META_KEY: text})
    return path


def _raw(path: Path, header: object, data: bytes = b"\0" * 12) -> Path:
    """A file with ``header`` as its safetensors header, as a hostile writer would make it."""
    h = json.dumps(header).encode() if not isinstance(header, bytes) else header
    path.write_bytes(struct.pack("<Q", len(h)) + h + data)
    return path


@pytest.mark.parametrize("path", BUNDLED, ids=[p.name for p in BUNDLED])
def test_bundled_checkpoints_pass_the_validator(path):
    ck = load_checkpoint(path)
    assert C.validate_config(ck.config, len(ck.classes)) == ck.config
    assert C.estimate_head_memory(ck.config, len(ck.classes))["total"] < C.head_memory_budget_bytes() / 4
    assert ModelConfig.from_dict(read_metadata(path)["config"]) == ck.config


def test_presets_pass_the_validator():
    presets = [fast_config(), paper_config()]
    if "coords_head" in typing.get_type_hints(ModelConfig):
        presets.append(fast_config().replace(coords_head=True))
    for cfg in presets:
        assert C.validate_config(cfg, 8) is cfg
    assert C.estimate_head_memory(paper_config(), 8)["total"] < C.head_memory_budget_bytes()


@pytest.mark.parametrize("value", [1_000_000, 1e6, 1001, 0, -5])
def test_huge_detections_per_image_is_refused_at_load(tmp_path, value):
    path = _write(tmp_path / "m.safetensors", _meta(config_box_detections_per_img=value))
    want = "must be an integer, got 1000000.0" if isinstance(value, float) else f"must be between 1 and 1000, got {value}"
    for load in (load_checkpoint, read_metadata):
        with pytest.raises(CheckpointError, match=rf"config field 'box_detections_per_img' {want}") as e:
            load(path)
        assert str(e.value).startswith(str(path))


@pytest.mark.parametrize("field, value, match", [
    ("mask_roi_size", 1024, "'mask_roi_size' must be between 1 and 64, got 1024"),
    ("pose_roi_size", 1024, "'pose_roi_size' must be between 1 and 64, got 1024"),
    ("roi_size", 0, "'roi_size' must be between 1 and 64"),
    ("rpn_pre_nms_top_n_test", 10 ** 7, "'rpn_pre_nms_top_n_test' must be between 1 and 20000"),
    ("rpn_post_nms_top_n_test", 20001, "'rpn_post_nms_top_n_test' must be between 1 and 20000"),
    ("max_size", "640", "'max_size' must be an integer, got '640'"),
    ("max_size", 0, "'max_size' must be between 32 and 4096, got 0"),
    ("max_size", 5000, "'max_size' must be between 32 and 4096"),
    ("box_score_thresh", float("nan"), "'box_score_thresh' must be finite"),
    ("box_score_thresh", 2.0, "'box_score_thresh' must be between 0 and 1"),
    ("box_score_thresh", True, "'box_score_thresh' must be a number, got True"),
    ("fpn", 1, "'fpn' must be true / false, got 1"),
    ("rotation", "quaternion", "'rotation' must be one of 'so3', '6d'"),
    ("class_agnostic_nms", "yes", "'class_agnostic_nms' must be a number or null"),
    ("class_agnostic_nms", 3.0, "'class_agnostic_nms' must be between 0 and 1"),
    ("mask_layers", [128] * 100, "'mask_layers' must have 1 to 16 values, got 100"),
    ("mask_layers", [], "'mask_layers' must have 1 to 16 values, got 0"),
    ("mask_layers", [128, 100000], r"'mask_layers\[1\]' must be between 1 and 2048"),
    ("pose_fc", 1024, r"'pose_fc' must be a list of \(an integer\)"),
    ("anchor_sizes", [[24, 32], [48, 64], [96, "x"], [192, 256]], r"'anchor_sizes\[2\]\[1\]' must be an integer"),
    ("anchor_sizes", [[24, 32]], "'anchor_sizes' must have one tuple per feature map"),
    ("loss_weights", [1.0, 1.0, 2.0], "'loss_weights' must have 4 values, got 3"),
    ("image_std", [0.2, 0.0, 0.2], r"'image_std\[1\]' must be between 0.001 and 10"),
    ("backbone", "vgg16", "'backbone' 'vgg16' and 'fpn' True"),
    ("box_bg_iou_thresh", 0.9, "'box_bg_iou_thresh' 0.9 must not exceed 'box_fg_iou_thresh' 0.5"),
    ("name", "x" * 5000, "'name' is 5000 characters long"),
    ("no_such_field", 3, r"unknown fields \['no_such_field'\]"),
])
def test_config_fields_out_of_type_or_range_are_refused_by_name(tmp_path, field, value, match):
    path = _write(tmp_path / "m.safetensors", _meta(**{f"config_{field}": value}))
    with pytest.raises(CheckpointError, match=match) as e:
        load_checkpoint(path)
    assert str(e.value).startswith(str(path))


def test_every_declared_field_is_type_checked():
    """Each field of ModelConfig, given a value of no declared type (a JSON object), is refused by its name;
    the known numeric fields all have a range of their own."""
    hints = typing.get_type_hints(ModelConfig)
    base = fast_config().to_dict()
    for name in hints:
        with pytest.raises(InputError, match=rf"config field '{name}' must be"):
            C.validate_config({**base, name: {"x": 1}})
    def numeric(h):
        return h in (int, float) or any(numeric(a) for a in typing.get_args(h) if a is not Ellipsis)
    known = {f for f in hints if numeric(hints[f])}
    missing = sorted(known - set(C.CONFIG_LIMITS))
    assert not missing, f"add a range for {missing} to deep6dpose.model.checkpoint.CONFIG_LIMITS (a generic one applies now)"


def test_a_field_without_a_range_gets_the_generic_one(monkeypatch):
    monkeypatch.delitem(C.CONFIG_LIMITS, "beta")
    C.validate_config(fast_config().replace(beta=2.5))
    with pytest.raises(InputError, match=r"'beta' must be between -1e\+06 and 1e\+06"):
        C.validate_config(fast_config().replace(beta=1e300))


def test_heads_over_the_memory_budget_are_refused(tmp_path, monkeypatch):
    # every field within its range, the combination far beyond any machine: 1000 detections of 512 x 512 masks
    big = dict(config_box_detections_per_img=1000, config_mask_roi_size=64, config_mask_upsample=8,
               config_mask_layers=[1024, 1024])
    path = _write(tmp_path / "m.safetensors", _meta(**big))
    with pytest.raises(CheckpointError, match=r"the heads of this config would need about \d+ MiB .* more than "
                                              r"the budget of 2048 MiB \(\$DEEP6DPOSE_HEAD_MEMORY_MB\)") as e:
        load_checkpoint(path)
    assert str(e.value).startswith(str(path)) and "the largest part: mask" in str(e.value)
    est = C.estimate_head_memory(fast_config().replace(box_detections_per_img=1000, mask_roi_size=64, mask_upsample=8,
                                                       mask_layers=(1024, 1024)), 2)
    assert est["mask"] > 1000 * 1024 * 512 * 512 * 4  # at least the deconvolution's output
    monkeypatch.setenv(C.HEAD_MEMORY_ENV, str(est["total"] / 2**20 + 1))  # a bigger machine may allow it
    C.validate_config(_meta(**big)["config"], 2)
    monkeypatch.setenv(C.HEAD_MEMORY_ENV, "lots")
    with pytest.raises(InputError, match=r"\$DEEP6DPOSE_HEAD_MEMORY_MB='lots': expected a number of MiB"):
        C.head_memory_budget_bytes()


def test_model_from_an_in_memory_checkpoint_is_validated_before_building():
    ck = Checkpoint(state_dict={}, config=fast_config().replace(backbone_weights=None, pose_roi_size=1024),
                    classes=[(1, "a")], models_info={1: {"diameter": 1.0}}, K=K, image_size=(480, 640))
    with pytest.raises(CheckpointError, match="'pose_roi_size' must be between 1 and 64, got 1024"):
        model_from_checkpoint(ck)


@pytest.mark.parametrize("change, match", [
    (dict(image_size=[0, 640]), r"metadata 'image_size' height must be between 1 and 65536 px, got 0"),
    (dict(image_size=[480, "640"]), r"metadata 'image_size' width must be an integer number of pixels"),
    (dict(image_size=480), r"metadata 'image_size' must be \(height, width\)"),
    (dict(K=[[1e30, 0, 320], [0, 500, 240], [0, 0, 1]]), r"metadata 'K' focal lengths must be between 1 and 1e\+06"),
    (dict(K="K"), r"metadata 'K' must be a 3x3 intrinsic matrix"),
    (dict(classes={"obj_id": 1}), r"metadata 'classes' must be a list of 1 to 1000 objects"),
    (dict(classes=[{"obj_id": "1", "name": "a"}, {"obj_id": 2, "name": "b"}]), r"'classes'\[0\] must be"),
    (dict(classes=[{"obj_id": 1, "name": "a"}, {"obj_id": 1, "name": "b"}]), r"'classes' repeats an obj_id"),
    (dict(models_info=[1, 2]), r"metadata 'models_info' must be an object"),
    (dict(models_info={"1": {"diameter": "big"}}), r"'models_info'\['1'\] must have .* positive finite 'diameter'"),
    (dict(format_version="1"), r"format_version must be an integer"),
    (dict(config=[1, 2]), r"config must be an object of fields, got list"),
])
def test_malformed_metadata_is_refused_by_name(tmp_path, change, match):
    path = _write(tmp_path / "m.safetensors", _meta(**change))
    for load in (load_checkpoint, read_metadata):
        with pytest.raises(CheckpointError, match=match) as e:
            load(path)
        assert str(e.value).startswith(str(path))


@pytest.mark.parametrize("text, match", [
    ("[" * 100_000 + "]" * 100_000, "metadata: JSON nested too deeply"),
    (json.dumps(_meta(summary={"x": "PLACEHOLDER"})).replace('"PLACEHOLDER"', "[" * 100_000 + "]" * 100_000),
     "metadata: JSON nested too deeply"),
    ("[1, 2]", "metadata must be a JSON object, got list"),
    ("{not json", "metadata: not valid JSON"),
])
def test_deep_or_malformed_metadata_json_is_refused(tmp_path, text, match):
    path = _write(tmp_path / "m.safetensors", text)
    with pytest.raises(CheckpointError, match=match) as e:
        load_checkpoint(path)
    assert str(e.value).startswith(str(path))


_T = {"dtype": "F32", "shape": [3], "data_offsets": [0, 12]}
_M = {"__metadata__": {C._META_KEY: "{}"}}


@pytest.mark.parametrize("header, match", [
    ([1, 2, 3], "expected a JSON object of tensors, got list"),
    ({**_M, "w": {"dtype": "F32", "shape": [3]}}, "tensor 'w' lacks 'data_offsets'"),
    ({**_M, "w": {"dtype": "F32", "data_offsets": [0, 12]}}, "tensor 'w' lacks 'shape'"),
    ({**_M, "w": {**_T, "data_offsets": 12}}, r"tensor 'w': data_offsets must be \[begin, end\]"),
    ({**_M, "w": {**_T, "data_offsets": [12, 0]}}, r"data_offsets must be \[begin, end\] with 0 <= begin <= end"),
    ({**_M, "w": {**_T, "data_offsets": ["0", "12"]}}, r"data_offsets must be \[begin, end\]"),
    ({**_M, "w": {**_T, "shape": ["3"]}}, "shape must be a list of non-negative integers"),
    ({**_M, "w": {**_T, "dtype": 7}}, "dtype must be a string"),
    ({**_M, "w": [0, 12]}, "tensor 'w' must be an object with dtype, shape, data_offsets, got list"),
    ({"__metadata__": 5, "w": _T}, "'__metadata__' must be an object of strings"),
    ({"__metadata__": {C._META_KEY: {"format": 1}}, "w": _T}, "'__metadata__' must be an object of strings"),
    (b"[" * 50_000 + b"]" * 50_000, "malformed safetensors header: JSON nested too deeply"),
])
def test_malformed_safetensors_headers_give_one_clear_error(tmp_path, header, match):
    path = _raw(tmp_path / "m.safetensors", header)
    for load in (load_checkpoint, read_metadata):
        with pytest.raises(CheckpointError, match=match) as e:
            load(path)
        assert str(e.value).startswith(str(path)) and "malformed safetensors header" in str(e.value)


def test_overlong_checkpoint_path_is_refused(tmp_path):
    with pytest.raises(CheckpointError, match="too long"):
        load_checkpoint(tmp_path / ("c" * 300 + ".safetensors"))


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10 ** 30, 10 ** 30) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=5) | st.sampled_from(["so3", "6d", "vgg16", "mobilenet_v2", "box", "offset"]),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=3), inner, max_size=3),
    max_leaves=12)
_FIELDS = sorted(typing.get_type_hints(ModelConfig))


@settings(max_examples=300, deadline=None)
@given(changes=st.dictionaries(st.sampled_from(_FIELDS), _json_values, min_size=1, max_size=3),
       num_classes=st.integers(-2, 1200))
def test_validate_config_raises_input_error_or_returns_a_bounded_config(changes, num_classes):
    try:
        cfg = C.validate_config({**fast_config().to_dict(), **changes}, num_classes)
    except InputError:
        return
    assert isinstance(cfg, ModelConfig) and 1 <= num_classes <= C.MAX_CLASSES
    assert C.estimate_head_memory(cfg, num_classes)["total"] <= C.head_memory_budget_bytes()
    assert 1 <= cfg.box_detections_per_img <= 1000 and 32 <= cfg.max_size <= 4096
    assert max(cfg.roi_size, cfg.mask_roi_size, cfg.pose_roi_size) <= 64
