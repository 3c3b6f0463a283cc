"""Int8 backbone + FPN: the quantisation-aware (QAT) network and the int8 network of a QAT checkpoint.

torch's FX graph mode quantisation (``torch.ao.quantization.quantize_fx``) runs in eager mode on the CPU's
quantised kernels (fbgemm / oneDNN through the ``x86`` engine): no compiler, at run time or at load time. Only the
backbone (MobileNetV2 body + FPN, its max-pooled extra level included) is quantised; the RPN and the RoI heads
stay float32 (they see dequantised feature maps).

The steps, on a float network (:func:`deep6dpose.model.network.build_model`):

1. :func:`prepare_qat` folds the frozen batch norms into their convolutions
   (:func:`~deep6dpose.model.network.fuse_frozen_batchnorm`), drops the identities they leave, turns each
   convolution + ReLU6 into a convolution + ReLU whose output quantiser has the fixed range [0, 6] (the clip at 6
   is then the int8 saturation; torch's FX flow fuses convolution + ReLU into one int8 kernel, not ReLU6), traces
   the backbone and inserts fake quantisers (:func:`qconfig_mapping`: int8 per-channel symmetric weights, uint8
   per-tensor activations over 0-255 with moving-average ranges). Training the network then adapts its weights
   to int8 rounding; :func:`freeze_observers` fixes the activation ranges for the last iterations.
2. The checkpoint of a QAT network holds its float32 weights *and* its quantisers' state (scales, zero points,
   observed ranges) under the backbone's traced names, with ``config.quantization == "qat_int8"``.
3. :func:`int8_network` rebuilds the QAT structure from the config, loads that state and converts the backbone
   to int8 (:func:`convert_int8`), deterministically: the weights' int8 values and every scale come from the
   stored state. Where the int8 kernels are unavailable (no ``x86`` / ``fbgemm`` engine in this torch, or a CUDA
   device), ``int8="auto"`` falls back to emulating int8 in float32 (the fake quantisers, observers off) with a
   warning saying why; ``int8="require"`` refuses.

The emulation has the int8 network's scales, zero points and clipping, but not its bits: float and integer
arithmetic round a few values differently, and one step of a coarse activation scale moves a feature by as much
as the quantisation itself. Emulated and int8 networks are equally far from the float one, not identical (on a
bundled sample render, calibrated only: mean relative difference of the finest FPN map 0.14 between any two of
float, emulated and int8). Activations use the full uint8 range: on x86 CPUs without VNNI (before AVX-512 VNNI /
AVX-VNNI) fbgemm's int16 accumulation of u8 x s8 pairs can saturate on such inputs, which the default 7-bit
``reduce_range`` of the ``x86`` qconfig avoids at half the resolution.
"""

from __future__ import annotations

import itertools
import warnings
from typing import Any, Literal, Mapping

import torch
from torch import nn

from deep6dpose.errors import CheckpointError

QUANTIZATION = "qat_int8"  # the config value of a network with a QAT int8 backbone
ENGINE = "x86"  # torch.backends.quantized engine the qconfig is made for (fbgemm's successor on x86)
Int8Mode = Literal["auto", "require", "emulate"]


class Int8Unavailable(RuntimeWarning):
    """The int8 kernels cannot run here: the backbone's int8 arithmetic is emulated in float32."""


def _quantize_fx() -> Any:
    """``torch.ao.quantization.quantize_fx``, its deprecation notice silenced (it points at torchao's pt2e flow,
    which needs torchao and, to reach int8 kernels, inductor and a C++ compiler)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from torch.ao.quantization import quantize_fx
    return quantize_fx


def _supported_engines() -> list[str]:
    return list(torch.backends.quantized.supported_engines)


def int8_unavailable_reason(device: torch.device | str = "cpu") -> str | None:
    """Why the int8 backbone cannot run on ``device`` here, or None when it can."""
    device = torch.device(device)
    if device.type != "cpu":
        return f"torch's int8 kernels run on the CPU only, the network is on {device.type}"
    engines = _supported_engines()
    if ENGINE not in engines and "fbgemm" not in engines:
        return (f"this torch build has no x86 int8 engine (torch.backends.quantized.supported_engines = {engines}; "
                f"the checkpoint's int8 scheme needs 'x86' or 'fbgemm')")
    return None


def _engine() -> str:
    engines = _supported_engines()
    return ENGINE if ENGINE in engines else "fbgemm"


def _trace_without_identities(backbone: nn.Module) -> torch.fx.GraphModule:
    """The backbone as an FX graph without the ``nn.Identity`` calls left by the batch-norm folding (each would get
    its own fake quantiser: a rounding and a requantisation for nothing)."""
    gm = torch.fx.symbolic_trace(backbone)
    for node in list(gm.graph.nodes):
        if node.op == "call_module" and isinstance(gm.get_submodule(node.target), nn.Identity):
            node.replace_all_uses_with(node.args[0])
            gm.graph.erase_node(node)
    gm.graph.eliminate_dead_code()
    gm.delete_all_unused_submodules()
    gm.recompile()
    return gm


def _relu6_to_relu(backbone: nn.Module) -> set[str]:
    """Replace every ``nn.ReLU6`` that follows a convolution in a ``nn.Sequential`` (MobileNetV2's
    Conv2dNormActivation, batch norm folded away) by ``nn.ReLU``, in place; returns the names of those convolutions.

    torch's FX flow fuses a convolution with a following ReLU into one int8 kernel whose output quantiser sees the
    activation; a ReLU6 is not fused, and its int8 version keeps the scale of the convolution's *unclipped* output
    (its own quantiser is dropped at conversion): the emulated network and the int8 one then differ (measured on
    the bundled ``objects`` backbone, calibrated on a sample render: mean relative difference 0.30 of the finest
    FPN map). The clip at 6 is kept by the fixed [0, 6] output range of :func:`_fix_relu6_ranges`.
    """
    names: set[str] = set()
    for prefix, seq in [(n, m) for n, m in backbone.named_modules() if isinstance(m, nn.Sequential)]:
        keys = [k for k in seq._modules if not isinstance(seq._modules[k], nn.Identity)]
        for a, b in itertools.pairwise(keys):
            if isinstance(seq._modules[a], nn.Conv2d) and isinstance(seq._modules[b], nn.ReLU6):
                seq._modules[b] = nn.ReLU()
                names.add(f"{prefix}.{a}" if prefix else a)
    return names


def _fix_relu6_ranges(prepared: torch.fx.GraphModule, convs: set[str]) -> int:
    """Give the output quantiser of each fused convolution + ReLU of ``convs`` the fixed range [0, 6] (observer
    off): its int8 output saturates at 6, ReLU6's clip, in the int8 network and in its emulation alike."""
    from torch.ao.quantization.fake_quantize import FakeQuantizeBase

    fixed = 0
    for node in prepared.graph.nodes:
        if node.op != "call_module" or node.target not in convs:
            continue
        for user in node.users:
            fq = prepared.get_submodule(user.target) if user.op == "call_module" else None
            if isinstance(fq, FakeQuantizeBase):
                obs = fq.activation_post_process
                obs.reset_min_max_vals()
                obs(torch.tensor([0.0, 6.0], device=fq.scale.device))
                scale, zero_point = obs.calculate_qparams()
                fq.scale.resize_(scale.shape).copy_(scale)
                fq.zero_point.resize_(zero_point.shape).copy_(zero_point)
                fq.disable_observer()
                fixed += 1
    return fixed


def qconfig_mapping() -> Any:
    """The QAT qconfig: ``get_default_qat_qconfig_mapping("x86")`` (int8 per-channel symmetric weights, uint8
    per-tensor activations with moving-average ranges) with activations over the full 0-255 range
    (``reduce_range=False``): the fake quantisers then clip where the int8 kernels do (with x86's default 7-bit
    ranges the emulation clips at 127 and the int8 network at 255)."""
    from torch.ao.quantization import QConfig, get_default_qat_qconfig_mapping
    from torch.ao.quantization.fake_quantize import FusedMovingAvgObsFakeQuantize
    from torch.ao.quantization.observer import MovingAverageMinMaxObserver

    mapping = get_default_qat_qconfig_mapping(ENGINE)
    base = mapping.global_qconfig
    activation = FusedMovingAvgObsFakeQuantize.with_args(observer=MovingAverageMinMaxObserver, quant_min=0,
                                                          quant_max=255, reduce_range=False)
    return mapping.set_global(QConfig(activation=activation, weight=base.weight))


def prepare_qat(model: nn.Module) -> nn.Module:
    """Replace ``model.backbone`` (in place) by its quantisation-aware version; returns ``model``.

    The backbone must be the ``mobilenet_v2`` + FPN of the fast preset (a VGG16 backbone traces too, untested).
    Its ReLU6 become fused convolution + ReLU with a fixed [0, 6] output range (:func:`_relu6_to_relu`), the same
    function. Parameters keep their ``requires_grad`` (frozen blocks stay frozen). The network is left in its
    train / eval mode; in train mode the fake quantisers also update their ranges.
    """
    from deep6dpose.model.network import fuse_frozen_batchnorm

    qfx = _quantize_fx()
    backbone = model.backbone
    out_channels = backbone.out_channels
    training = backbone.training
    fuse_frozen_batchnorm(backbone)
    relu6_convs = _relu6_to_relu(backbone)
    traced = _trace_without_identities(backbone)
    example = (torch.zeros(1, 3, 64, 64, device=next(backbone.parameters()).device),)  # tracing only: any shape
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prepared = qfx.prepare_qat_fx(traced.train(), qconfig_mapping(), example)
    _fix_relu6_ranges(prepared, relu6_convs)
    prepared.out_channels = out_channels
    prepared.train(training)
    model.backbone = prepared
    return model


def _fake_quantizers(model: nn.Module) -> list[nn.Module]:
    from torch.ao.quantization.fake_quantize import FakeQuantizeBase

    return [m for m in model.modules() if isinstance(m, FakeQuantizeBase)]


def is_qat(model: nn.Module) -> bool:
    """Whether ``model``'s backbone holds fake quantisers (a :func:`prepare_qat` network)."""
    return bool(_fake_quantizers(model.backbone))


def freeze_observers(model: nn.Module) -> int:
    """Stop the fake quantisers' range updates (the scales stay as they are); returns how many were frozen."""
    fqs = _fake_quantizers(model)
    for fq in fqs:
        fq.disable_observer()
    return len(fqs)


def convert_int8(model: nn.Module) -> nn.Module:
    """Convert a :func:`prepare_qat` network's backbone (in place) to int8 modules; returns ``model`` in eval mode.

    Raises:
        CheckpointError: the backbone is not a QAT one.
    """
    if not is_qat(model):
        raise CheckpointError("convert_int8 needs a quantisation-aware backbone (prepare_qat)")
    qfx = _quantize_fx()
    torch.backends.quantized.engine = _engine()
    out_channels = model.backbone.out_channels
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        converted = qfx.convert_fx(model.backbone.eval())
    converted.out_channels = out_channels
    model.backbone = converted
    return model.eval()


def emulate_int8(model: nn.Module) -> nn.Module:
    """A :func:`prepare_qat` network set to emulate its int8 backbone in float32 (eval mode, observers off)."""
    freeze_observers(model)
    return model.eval()


def int8_network(model: nn.Module, state: Mapping[str, torch.Tensor], device: torch.device | str = "cpu",
                 int8: Int8Mode = "auto", where: str = "checkpoint") -> tuple[nn.Module, str]:
    """The network of a QAT int8 checkpoint: ``model`` (built float, from the checkpoint's config) made
    quantisation-aware, ``state`` loaded strictly, then converted to int8 or emulated.

    Args:
        int8: ``"auto"``: int8 where the kernels run (:func:`int8_unavailable_reason`), else emulated with an
            :class:`Int8Unavailable` warning; ``"require"``: int8 or :class:`CheckpointError`; ``"emulate"``:
            always emulated (the reference the int8 network is compared with).
        where: the file's name, for messages.
    Returns:
        (the network in eval mode on ``device``, ``"int8"`` or ``"emulated"``).
    Raises:
        CheckpointError: tensors that do not fit the QAT network; ``int8="require"`` where int8 cannot run.
    """
    if int8 not in ("auto", "require", "emulate"):
        raise CheckpointError(f"int8 must be 'auto', 'require' or 'emulate', got {int8!r}")
    prepare_qat(model)
    _load_strict(model, state, where)
    reason = int8_unavailable_reason(device)
    if int8 == "emulate" or reason is not None:
        if int8 == "require":
            raise CheckpointError(f"{where}: its backbone is int8 and cannot run here: {reason}")
        if int8 == "auto":
            warnings.warn(f"{where}: int8 backbone emulated in float32 (slower than int8, same results to rounding): "
                          f"{reason}", Int8Unavailable, stacklevel=3)
        return emulate_int8(model).to(device), "emulated"
    return convert_int8(model).to(device), "int8"


def _load_strict(model: nn.Module, state: Mapping[str, torch.Tensor], where: str) -> None:
    """Load every tensor (the fake quantisers resize their scales, zero points and ranges to the stored ones: a
    fresh per-channel quantiser holds one value until it has observed a tensor)."""
    want = model.state_dict()
    missing = [k for k in want if k not in state]
    unexpected = [k for k in state if k not in want]
    if missing or unexpected:
        parts = [f"{len(v)} {what} (first: {v[0]})" for what, v in (("missing", missing), ("unexpected", unexpected))
                 if v]
        raise CheckpointError(f"{where}: the weights do not fit the quantisation-aware network of its config: "
                              f"tensors {'; '.join(parts)}")
    try:
        # the quantisers' int buffers (zero points, enabled flags) keep their dtype, floats take the model's
        model.load_state_dict({k: v.to(want[k].dtype) for k, v in state.items()}, strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()[1:2] or [str(e)[:200]]
        raise CheckpointError(f"{where}: the weights do not fit the quantisation-aware network of its config: "
                              f"{first[0].strip()}") from None


def quantization_summary() -> dict[str, Any]:
    """What a checkpoint's summary records of its int8 scheme."""
    return {"scheme": QUANTIZATION, "quantised": "backbone (MobileNetV2 body + FPN)", "engine": ENGINE,
            "weights": "int8 per-channel symmetric",
            "activations": "uint8 per-tensor, 0-255 (moving-average ranges; convolution + ReLU6 as fused "
                           "convolution + ReLU of fixed range [0, 6])",
            "tool": "torch.ao.quantization.quantize_fx (prepare_qat_fx / convert_fx)"}


__all__ = ["QUANTIZATION", "ENGINE", "Int8Unavailable", "int8_unavailable_reason", "prepare_qat", "is_qat",
           "freeze_observers", "convert_int8", "emulate_int8", "int8_network", "quantization_summary"]
