"""Probe, not a shipped path: static int8 of the backbone + FPN through torchao's pt2e flow, compiled by inductor.

Needs ``torchao`` (``pip install torchao``; not a dependency of the project) and a C++ compiler (inductor). The
network's backbone (MobileNetV2 + FPN, or its body alone with ``--body-only``) is exported with
``torch.export``, annotated by ``X86InductorQuantizer`` (per-channel int8 weights, per-tensor int8 activations with
histogram observers), calibrated on ``--calib-images`` images of ``--calib`` (the *last* ones of the split, so that
an evaluation of the first images does not see them), converted and compiled by ``torch.compile`` (freezing on),
which lowers the quantised patterns to oneDNN's int8 kernels. It reports the relative L2 error of each feature map
against float32 and the backbone's median time in float32 eager, float32 inductor and int8 inductor; with
``--evaluate ...`` it then runs ``deep6dpose-evaluate`` with the int8 backbone put into the Predictor::

    .venv/bin/python benchmarks/probe_int8.py --checkpoint assets/checkpoints/objects.safetensors \\
        --calib $DATA/objects_val --threads 1 --out-json out/benchmarks/probe_int8.json \\
        --evaluate --data $DATA/objects_val --split val --max-images 50 --out $EVAL/objects_val50_int8

The images are fed at their own size (640x480 renders); the export is for that one shape.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def _images(root: str, split: str | None, n: int, last: bool) -> list[np.ndarray]:
    from deep6dpose.data.bop import BOPDataset

    ds = BOPDataset(root, split=split)
    idx = list(range(len(ds)))[-n:] if last else list(range(len(ds)))[:n]
    return [ds.rgb(i) for i in idx]


def quantised_backbone(predictor: Any, calib: list[np.ndarray], body_only: bool) -> tuple[Any, Any, list[str]]:
    """(the float32 module, its int8 inductor-compiled counterpart taking a normalised NCHW tensor, output keys)."""
    import torch
    import torch._inductor.config as inductor_config
    import torchao.quantization.pt2e.quantizer.x86_inductor_quantizer as xiq
    from torchao.quantization.pt2e.quantize_pt2e import convert_pt2e, prepare_pt2e

    inductor_config.freezing = True
    bb = predictor.model.backbone
    target = bb.body if body_only else bb

    class Tupled(torch.nn.Module):
        def __init__(self, m: Any) -> None:
            super().__init__()
            self.m = m

        def forward(self, x: Any) -> tuple[Any, ...]:
            return tuple(self.m(x).values())

    xs = [normalise(predictor, im) for im in calib]
    with torch.no_grad():
        keys = list(target(xs[0]).keys())
        exported = torch.export.export(Tupled(target).eval(), (xs[0],)).module()
        quantizer = xiq.X86InductorQuantizer()
        quantizer.set_global(xiq.get_default_x86_inductor_quantization_config())
        prepared = prepare_pt2e(exported, quantizer)
        for x in xs:
            prepared(x)
        compiled = torch.compile(convert_pt2e(prepared))
        compiled(xs[0])
    return Tupled(target).eval(), compiled, keys


def normalise(predictor: Any, rgb: np.ndarray) -> Any:
    """uint8 HxWx3 -> the network's normalised 1x3xHxW float input (channels-last, as the Predictor runs it)."""
    import torch

    cfg = predictor.config
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
    x = (x - torch.tensor(cfg.image_mean).view(1, 3, 1, 1)) / torch.tensor(cfg.image_std).view(1, 3, 1, 1)
    return x.contiguous(memory_format=torch.channels_last)


def median_ms(fn: Any, xs: list[Any], iterations: int) -> float:
    import torch

    with torch.no_grad():
        return common.summarize(common.time_calls(fn, xs, min(3, len(xs)), iterations))["median_ms"]


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    eval_args = argv[argv.index("--evaluate") + 1:] if "--evaluate" in argv else None
    argv = argv[:argv.index("--evaluate")] if eval_args is not None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--calib", required=True, help="BOP dataset root of the calibration (and timing) images")
    p.add_argument("--calib-split", default=None)
    p.add_argument("--calib-images", type=int, default=32)
    p.add_argument("--time-images", type=int, default=10, help="the first N images of --calib, timed (default 10)")
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--body-only", action="store_true", help="quantise the MobileNetV2 body, keep the FPN in float32")
    p.add_argument("--out-json", default="out/benchmarks/probe_int8.json")
    a = p.parse_args(argv)

    import torch

    import deep6dpose.cli.evaluate as evaluate
    from deep6dpose.inference.predictor import Predictor

    torch.set_num_threads(a.threads)
    predictor = Predictor.from_checkpoint(a.checkpoint, device="cpu")
    fp32, int8, keys = quantised_backbone(predictor, _images(a.calib, a.calib_split, a.calib_images, True),
                                          a.body_only)
    xs = [normalise(predictor, im) for im in _images(a.calib, a.calib_split, a.time_images, False)]
    with torch.no_grad():
        errors = np.array([[float((q - r).norm() / r.norm()) for q, r in zip(int8(x), fp32(x))] for x in xs])
    fp32_inductor = torch.compile(fp32)
    rec: dict[str, Any] = {
        "checkpoint": a.checkpoint, "quantised": "body" if a.body_only else "body + FPN", "outputs": keys,
        "relative_l2_error": dict(zip(keys, np.round(errors.mean(0), 4).tolist())),
        "median_ms": {"float32 eager": median_ms(fp32, xs, a.iterations),
                      "float32 inductor": median_ms(fp32_inductor, xs, a.iterations),
                      "int8 inductor": median_ms(int8, xs, a.iterations)},
        "threads": a.threads, "conditions": common.conditions(), "command": common.command_line()}
    print(json.dumps({k: rec[k] for k in ("quantised", "relative_l2_error", "median_ms")}, indent=1))
    Path(a.out_json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out_json).write_text(json.dumps(rec, indent=2, default=float) + "\n")
    if eval_args is None:
        return 0

    class Int8Backbone(torch.nn.Module):
        def __init__(self, out_channels: int) -> None:
            super().__init__()
            self.out_channels = out_channels

        def forward(self, x: Any) -> Any:
            return collections.OrderedDict(zip(keys, int8(x.contiguous(memory_format=torch.channels_last))))

    def load(*args: Any, **kwargs: Any) -> Any:
        pred = Predictor.from_checkpoint(a.checkpoint, device="cpu")
        if a.body_only:
            pred.model.backbone.body = Int8Backbone(0)
        else:
            pred.model.backbone = Int8Backbone(pred.model.backbone.out_channels)
        return pred

    evaluate._load_predictor = load
    return evaluate.main(["--checkpoint", a.checkpoint, *eval_args])


if __name__ == "__main__":
    sys.exit(main())
