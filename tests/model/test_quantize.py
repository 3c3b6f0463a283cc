"""The int8 backbone (deep6dpose.model.quantize): a QAT checkpoint round-trips, its int8 network stays close to
its float parent, and where the int8 kernels cannot run it is emulated (with a warning) or refused."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from deep6dpose.data.bop import BOPDataset
from deep6dpose.errors import CheckpointError
from deep6dpose.inference.predictor import Predictor
from deep6dpose.model import quantize
from deep6dpose.model.checkpoint import Checkpoint, load_checkpoint, model_from_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "assets" / "checkpoints" / "objects.safetensors"
SAMPLES = ROOT / "assets" / "samples"

pytestmark = pytest.mark.skipif(quantize.int8_unavailable_reason() is not None,
                                reason=f"no int8 kernels here: {quantize.int8_unavailable_reason()}")


def _sample(i: int = 0) -> tuple[np.ndarray, np.ndarray]:
    ds = BOPDataset(SAMPLES, split="test")
    return ds.rgb(i), ds.K(i)


@pytest.fixture(scope="module")
def qat_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bundled float checkpoint made quantisation-aware and calibrated on two sample renders (its observers
    see the activations, no weight changes: post-training calibration through the QAT network), saved as a
    ``qat_int8`` checkpoint."""
    torch.manual_seed(0)
    parent = load_checkpoint(BUNDLED)
    model = quantize.prepare_qat(model_from_checkpoint(parent)).eval()
    with torch.no_grad():
        for i in (1, 2):
            rgb, K = _sample(i)
            model.predict([torch.from_numpy(rgb).permute(2, 0, 1).float() / 255],
                          [torch.as_tensor(K, dtype=torch.float32)])
    quantize.freeze_observers(model)
    path = tmp_path_factory.mktemp("qat") / "int8.safetensors"
    ckpt = dataclasses.replace(parent, state_dict=model.state_dict(),
                               config=parent.config.replace(quantization=quantize.QUANTIZATION),
                               summary={"quantization": quantize.quantization_summary()})
    save_checkpoint(path, ckpt, dtype=torch.float32)
    return path


def _by_object(dets: list) -> dict[int, object]:
    out: dict[int, object] = {}
    for d in dets:
        out.setdefault(d.obj_id, d)  # the highest-scored detection of each object (they come sorted)
    return out


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_int8_checkpoint_round_trips_and_stays_near_its_float_parent(qat_checkpoint: Path) -> None:
    """Tolerance: every object the float network finds at score >= 0.9 on the sample render, the int8 network
    finds too, with box IoU >= 0.85, score within 0.1, rotation within 10 degrees and translation within 5% of
    the object's distance (int8 activations of a calibrated-only network; measured on this image: score 0.005,
    R 3.3 degrees, t 0.3%)."""
    rgb, K = _sample(0)
    float_dets = Predictor.from_checkpoint(BUNDLED, device="cpu")(rgb, K, score_threshold=0.5)
    int8 = Predictor.from_checkpoint(qat_checkpoint, device="cpu")
    assert not quantize.is_qat(int8.model)  # converted: no fake quantisers left
    assert int8.config.quantization == "qat_int8" and int8.summary["quantization"]["scheme"] == "qat_int8"
    int8_dets = _by_object(int8(rgb, K, score_threshold=0.5))
    confident = [d for d in _by_object(float_dets).values() if d.score >= 0.9]
    assert len(confident) >= 2
    for f in confident:
        q = int8_dets.get(f.obj_id)
        assert q is not None, f"obj {f.obj_id} (float score {f.score:.3f}) not found by the int8 network"
        assert _iou(f.box, q.box) >= 0.85
        assert abs(f.score - q.score) <= 0.1
        angle = np.degrees(np.arccos(np.clip((np.trace(f.R.T @ q.R) - 1) / 2, -1, 1)))
        assert angle <= 10.0
        assert np.linalg.norm(f.t - q.t) <= 0.05 * f.t[2]


def _backbone_input(pred: Predictor, i: int = 0) -> torch.Tensor:
    rgb, _K = _sample(i)
    return pred.model.transform([torch.from_numpy(rgb).permute(2, 0, 1).float() / 255])[0].tensors


def test_int8_features_stay_near_the_float_and_emulated_ones(qat_checkpoint: Path) -> None:
    """Each FPN map of the int8 backbone, against the float parent's and the emulation's: mean |difference| at
    most 0.2 of the map's mean |value| (measured 0.14, 0.07, 0.05, 0.05 from the finest level; with MobileNetV2's
    ReLU6 left unfused, their int8 outputs keep the unclipped convolution's scale: 0.30 against the emulation)."""
    float_pred = Predictor.from_checkpoint(BUNDLED, device="cpu")
    int8 = Predictor.from_checkpoint(qat_checkpoint, device="cpu")
    emulated = Predictor.from_checkpoint(qat_checkpoint, device="cpu", int8="emulate")
    x = _backbone_input(float_pred)
    with torch.no_grad():
        f, q, e = float_pred.model.backbone(x), int8.model.backbone(x), emulated.model.backbone(x)
    assert list(q) == list(f) == list(e)
    for k in f:
        assert q[k].shape == f[k].shape and q[k].dtype == torch.float32  # the heads get dequantised maps
        for ref in (f[k], e[k]):
            rel = ((q[k] - ref).abs().mean() / ref.abs().mean()).item()
            assert rel <= 0.2, f"FPN level {k}: int8 mean relative difference {rel:.3f}"


def test_relu6_clip_is_the_int8_saturation(qat_checkpoint: Path) -> None:
    """Every convolution + ReLU6 of the float body is one int8 convolution + ReLU whose output saturates at 6."""
    from torch.ao.nn.intrinsic.quantized import ConvReLU2d

    n_relu6 = sum(isinstance(m, torch.nn.ReLU6) for m in model_from_checkpoint(load_checkpoint(BUNDLED)).modules())
    int8 = Predictor.from_checkpoint(qat_checkpoint, device="cpu").model
    fused = [m for m in int8.backbone.modules() if isinstance(m, ConvReLU2d)]
    assert n_relu6 > 0 and len(fused) == n_relu6
    for m in fused:
        assert m.zero_point == 0 and m.scale * 255 == pytest.approx(6.0, rel=1e-6)
    assert not any(isinstance(m, torch.nn.ReLU6) for m in int8.backbone.modules())


def test_loading_twice_gives_the_same_int8_network(qat_checkpoint: Path) -> None:
    """The conversion is deterministic: the weights' int8 values and every scale come from the file."""
    rgb, K = _sample(0)
    a = Predictor.from_checkpoint(qat_checkpoint, device="cpu")(rgb, K, score_threshold=0.5)
    b = Predictor.from_checkpoint(qat_checkpoint, device="cpu")(rgb, K, score_threshold=0.5)
    assert [d.obj_id for d in a] == [d.obj_id for d in b]
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.box, y.box, atol=1e-4)
        np.testing.assert_allclose(x.t, y.t, atol=1e-3)
        assert abs(x.score - y.score) < 1e-5


def test_without_int8_kernels_the_backbone_is_emulated_or_refused(qat_checkpoint: Path, monkeypatch) -> None:
    monkeypatch.setattr(quantize, "_supported_engines", lambda: ["qnnpack", "none"])
    reason = quantize.int8_unavailable_reason()
    assert reason is not None and "x86" in reason
    with pytest.raises(CheckpointError, match="int8 and cannot run here.*x86"):
        Predictor.from_checkpoint(qat_checkpoint, device="cpu", int8="require")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pred = Predictor.from_checkpoint(qat_checkpoint, device="cpu")
    assert any(issubclass(w.category, quantize.Int8Unavailable) and "emulated" in str(w.message) for w in caught)
    assert quantize.is_qat(pred.model)  # the fake quantisers run in float32
    rgb, K = _sample(0)
    assert len(pred(rgb, K, score_threshold=0.9)) >= 2


def test_int8_is_cpu_only() -> None:
    assert "CPU only" in quantize.int8_unavailable_reason("cuda")


def test_a_foreign_state_is_refused_naming_the_tensors(qat_checkpoint: Path) -> None:
    ckpt = load_checkpoint(qat_checkpoint)
    state = {k: v for k, v in ckpt.state_dict.items() if "activation_post_process_3." not in k}
    with pytest.raises(CheckpointError, match="missing"):
        model_from_checkpoint(dataclasses.replace(ckpt, state_dict=state))
    float_ckpt = load_checkpoint(BUNDLED)
    with pytest.raises(CheckpointError, match="missing"):
        model_from_checkpoint(dataclasses.replace(float_ckpt,
                                                  config=float_ckpt.config.replace(quantization="qat_int8")))


def test_a_float_checkpoint_still_loads_float() -> None:
    ckpt: Checkpoint = load_checkpoint(BUNDLED)
    assert ckpt.config.quantization == "none"
    assert not quantize.is_qat(model_from_checkpoint(ckpt))
