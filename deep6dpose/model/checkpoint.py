"""Model checkpoints: one safetensors file with the weights and everything needed to use them.

The file holds the weights (fp16 or fp32) and, in the safetensors metadata, one JSON document with: the format
name and version, the :class:`~deep6dpose.model.config.ModelConfig`, the class list (``obj_id``, ``name``), the
``models_info`` of every object (diameter, extents, symmetries; mm), the default intrinsics ``K`` and image size,
and the training summary. Loading never executes code from the file: safetensors holds only tensors and strings,
and pickle files (``torch.save``) are refused with a message, not unpickled.

A checkpoint may come from anyone (the app takes uploads), so loading validates everything before a network is
built: the safetensors header's structure, the metadata's types (nesting depth included), every
:class:`~deep6dpose.model.config.ModelConfig` field against its type and a range real models use
(:data:`CONFIG_LIMITS`), the image size and ``K`` (:func:`deep6dpose.geometry.check_intrinsics`), and an estimate
of the memory the heads need at inference against :data:`HEAD_MEMORY_BUDGET_MB` (environment variable
``DEEP6DPOSE_HEAD_MEMORY_MB``). Anything else is a :class:`~deep6dpose.errors.CheckpointError` naming the file and
the field.

Resumable *training state* (optimiser, schedule, RNG) lives elsewhere: see :mod:`deep6dpose.training.train`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import struct
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping

import numpy as np
import torch

from deep6dpose.model.config import ModelConfig
from deep6dpose.model.provenance import portable_summary
from deep6dpose.errors import CheckpointError, InputError
from deep6dpose.fileio import atomic_output, check_path_name, json_value, parse_json
from deep6dpose.data.bop import MAX_MM
from deep6dpose.geometry import check_image_size, check_intrinsics
from deep6dpose.images import MAX_PIXELS

FORMAT = "deep6dpose-checkpoint"
FORMAT_VERSION = 1
_META_KEY = "deep6dpose"


@dataclass
class Checkpoint:
    """Contents of a checkpoint file.

    Attributes:
        state_dict: model weights (float32 tensors after loading).
        config: the network's configuration.
        classes: ``[(obj_id, name), ...]``; class label ``i + 1`` is ``classes[i]``.
        models_info: obj_id -> BOP ``models_info.json`` entry (``diameter``, ``min_x`` ..., ``size_x`` ...,
            optional ``symmetries_discrete`` (list of 16 floats), ``symmetries_continuous``), mm.
        K: (3, 3) default intrinsics; image_size: (height, width) they belong to.
        summary: free-form training summary (iterations, images seen, data, timings, ``loss_history`` ...);
            stored with its paths made portable (``$DATA/...``, ``$RUNS/...`` or names: see
            :mod:`deep6dpose.model.provenance`).
    """

    state_dict: dict[str, torch.Tensor]
    config: ModelConfig
    classes: list[tuple[int, str]]
    models_info: dict[int, dict[str, Any]]
    K: np.ndarray
    image_size: tuple[int, int]
    summary: dict[str, Any] = field(default_factory=dict)

    def metadata(self) -> dict[str, Any]:
        """The JSON document stored beside the weights (the summary's absolute paths rewritten by
        :func:`~deep6dpose.model.provenance.portable_summary`)."""
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "config": self.config.to_dict(),
            "classes": [{"obj_id": int(o), "name": str(n)} for o, n in self.classes],
            "models_info": {str(k): json_value(v) for k, v in self.models_info.items()},
            "K": np.asarray(self.K, dtype=float).reshape(3, 3).tolist(),
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "summary": portable_summary(json_value(self.summary)),
        }


def save_checkpoint(path: str | os.PathLike, ckpt: Checkpoint, dtype: torch.dtype = torch.float16) -> None:
    """Write ``ckpt`` atomically (temporary file + rename) as safetensors, weights stored as ``dtype``.

    Floating-point tensors are stored as ``dtype`` (fp16 halves the file; outputs change by ~1e-3 relative);
    integer tensors are kept as they are.
    """
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    seen: set[int] = set()
    for k, v in ckpt.state_dict.items():
        t = (v.detach().to("cpu", dtype) if v.is_floating_point() else v.detach().cpu()).contiguous()
        if t.untyped_storage().data_ptr() in seen:
            t = t.clone()  # safetensors refuses shared storage (an int8 network's shared quantisers)
        seen.add(t.untyped_storage().data_ptr())
        tensors[k] = t
    meta = {_META_KEY: json.dumps(ckpt.metadata())}
    with atomic_output(path) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


# ----------------------------------------------------------------------------------------------------------------
# Validation of what a checkpoint declares
# ----------------------------------------------------------------------------------------------------------------

# Range of every numeric ModelConfig field (of each element, for tuples), inclusive: what a real Deep-6DPose
# network uses, with head room. Detections per image, RoI sizes and proposal counts bound the memory of the heads;
# the estimate below bounds their combination.
CONFIG_LIMITS: dict[str, tuple[float, float]] = {
    "fpn_channels": (1, 1024),
    "frozen_backbone_blocks": (0, 32),
    "max_size": (32, 4096),
    "image_mean": (0.0, 1.0),
    "image_std": (1e-3, 10.0),
    "anchor_sizes": (1, 4096),
    "aspect_ratios": (0.01, 100.0),
    "rpn_pre_nms_top_n_train": (1, 20000),
    "rpn_post_nms_top_n_train": (1, 20000),
    "rpn_pre_nms_top_n_test": (1, 20000),
    "rpn_post_nms_top_n_test": (1, 20000),
    "rpn_batch_size_per_image": (1, 20000),
    "roi_size": (1, 64),
    "box_batch_size_per_image": (1, 20000),
    "box_positive_fraction": (0.0, 1.0),
    "box_fg_iou_thresh": (0.0, 1.0),
    "box_bg_iou_thresh": (0.0, 1.0),
    "box_head_dim": (1, 8192),
    "box_score_thresh": (0.0, 1.0),
    "box_nms_thresh": (0.0, 1.0),
    "box_detections_per_img": (1, 1000),
    "class_agnostic_nms": (0.0, 1.0),
    "mask_roi_size": (1, 64),
    "mask_layers": (1, 2048),
    "mask_upsample": (1, 8),
    "pose_roi_size": (1, 64),
    "pose_convs": (1, 2048),
    "pose_fc": (1, 16384),
    "pose_dropout": (0.0, 0.99),
    "f_ref": (1.0, 1e6),
    "loss_weights": (0.0, 1000.0),
    "beta": (0.0, 1000.0),
    "offset_weight": (0.0, 1000.0),
    "coords_roi_size": (1, 64),
    "coords_layers": (1, 2048),
    "coords_upsample": (1, 8),
    "coords_weight": (0.0, 1000.0),
    "pnp_min_inliers": (3, 1_000_000),
    "pnp_min_inlier_ratio": (0.0, 1.0),
    "pnp_reprojection_px": (0.01, 1000.0),
}
# Length of the variable-length tuple fields (for anchor_sizes: the number of feature maps; each map's sizes use
# the same bound as aspect_ratios).
CONFIG_LENGTHS: dict[str, tuple[int, int]] = {
    "anchor_sizes": (1, 8), "aspect_ratios": (1, 16), "mask_layers": (1, 16), "pose_convs": (0, 16),
    "pose_fc": (0, 16), "coords_layers": (1, 16),
}
# Fallbacks for a declared field without an entry above (a field added to ModelConfig later).
_DEFAULT_LIMITS = {int: (0, 1_000_000), float: (-1e6, 1e6)}
_DEFAULT_LENGTH = (0, 64)
_MAX_STR = 4096
# Object classes a checkpoint may declare (BOP datasets have at most a few dozen objects).
MAX_CLASSES = 1000
# Budget of the memory estimate of the RoI heads (weights + activations of one image at inference), MiB;
# ``$DEEP6DPOSE_HEAD_MEMORY_MB`` overrides it. By :func:`estimate_head_memory`, the bundled checkpoints need
# 134 MiB, the paper's network (8 classes) 1092 MiB, the fast preset with 1000 detections per image 2613 MiB.
HEAD_MEMORY_BUDGET_MB = 2048
HEAD_MEMORY_ENV = "DEEP6DPOSE_HEAD_MEMORY_MB"


def head_memory_budget_bytes() -> int:
    """:data:`HEAD_MEMORY_BUDGET_MB`, or ``$DEEP6DPOSE_HEAD_MEMORY_MB`` when set, in bytes."""
    raw = os.environ.get(HEAD_MEMORY_ENV, "").strip()
    try:
        mb = float(raw) if raw else float(HEAD_MEMORY_BUDGET_MB)
    except ValueError:
        raise InputError(f"${HEAD_MEMORY_ENV}={raw!r}: expected a number of MiB") from None
    return int(mb * 2**20)


def _type_name(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return "one of " + ", ".join(map(repr, args))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of ({_type_name(args[0])})"
        return f"a list of {len(args)} values ({', '.join(_type_name(a) for a in args)})"
    if hint is type(None):
        return "null"
    return {bool: "true / false", int: "an integer", float: "a number", str: "a string"}.get(hint, str(hint))


class _WrongType(InputError):
    """A value of none of the declared types (as opposed to one of the right type, out of range)."""


def _check_value(where: str, field_name: str, value: Any, hint: Any) -> None:
    """Check ``value`` against the type ``hint`` and, for numbers, the range of ``field_name``; raise
    :class:`InputError` naming ``where`` (the field, with indices inside tuples)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    bad = _WrongType(f"config field {where!r} must be {_type_name(hint)}, got {value!r:.60}")
    if origin is Literal:
        if not any(value == a and type(value) is type(a) for a in args):
            raise bad
        return
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return
        for a in args:
            if a is type(None):
                continue
            try:
                _check_value(where, field_name, value, a)
                return
            except _WrongType:
                continue
        raise bad  # of a declared type, a value out of range raised above
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise bad
        if len(args) == 2 and args[1] is Ellipsis:
            lo, hi = CONFIG_LENGTHS.get(field_name, _DEFAULT_LENGTH) if where == field_name else (1, 16)
            if not lo <= len(value) <= hi:
                raise InputError(f"config field {where!r} must have {lo} to {hi} values, got {len(value)}")
            items = [(v, args[0]) for v in value]
        else:
            if len(value) != len(args):
                raise InputError(f"config field {where!r} must have {len(args)} values, got {len(value)}")
            items = list(zip(value, args))
        for i, (v, a) in enumerate(items):
            _check_value(f"{where}[{i}]", field_name, v, a)
        return
    if hint is bool:
        if not isinstance(value, bool):
            raise bad
        return
    if hint is str:
        if not isinstance(value, str):
            raise bad
        if len(value) > _MAX_STR:
            raise InputError(f"config field {where!r} is {len(value)} characters long (at most {_MAX_STR})")
        return
    if hint in (int, float):
        ok = isinstance(value, int) if hint is int else isinstance(value, (int, float))
        if not ok or isinstance(value, bool):
            raise bad
        if not math.isfinite(value):
            raise InputError(f"config field {where!r} must be finite, got {value!r}")
        lo, hi = CONFIG_LIMITS.get(field_name, _DEFAULT_LIMITS[hint])
        if not lo <= value <= hi:
            fmt = lambda x: str(x) if isinstance(x, int) else f"{x:g}"
            raise InputError(f"config field {where!r} must be between {fmt(lo)} and {fmt(hi)}, got {fmt(value)}")
        return
    raise InputError(f"config field {where!r}: this deep6dpose cannot check a field of type {hint!r}")


def _feature_maps(cfg: ModelConfig) -> list[int]:
    """Strides of the feature maps the backbone gives the heads (see :func:`deep6dpose.model.network.build_backbone`)."""
    return [8, 16, 32, 64] if cfg.fpn else [16]


def estimate_head_memory(cfg: ModelConfig, num_classes: int) -> dict[str, int]:
    """Bytes (float32) the RPN and RoI heads of ``cfg`` need to predict one image of ``max_size`` x ``max_size``.

    Counted: the heads' weights; the RPN's anchors and proposals; the pooled RoI features, the largest pair of
    consecutive conv outputs (input and output alive together), the upsampled masks / coordinates and the FC
    activations of ``rpn_post_nms_top_n_test`` box RoIs and ``box_detections_per_img`` mask / pose / coordinate
    RoIs; and the masks pasted into the image (one float image per detection). The backbone is not counted (it
    grows with the image, which the Predictor bounds by ``max_size``). An upper bound, not a measurement: it
    is what makes a config of in-range fields whose combination would exhaust the machine (1000 detections of
    64 x 64 x 8 masks, say) refusable before anything is allocated.

    Returns:
        ``{"weights": bytes, "rpn": ..., "box": ..., "mask": ..., "pose": ..., "coords": ..., "total": ...}``.
    """
    C = 512 if cfg.backbone == "vgg16" else cfg.fpn_channels
    n = num_classes + 1
    S = cfg.max_size
    P, D = cfg.rpn_post_nms_top_n_test, cfg.box_detections_per_img
    r, m, u, p = cfg.roi_size, cfg.mask_roi_size, cfg.mask_upsample, cfg.pose_roi_size
    H = cfg.box_head_dim

    def convs(c_in: int, widths: tuple[int, ...]) -> tuple[int, int, int]:
        """(weights, widest pair of consecutive channel counts, last width) of a stack of 3x3 convs."""
        w, pair, c = 0, c_in, c_in
        for c_out in widths:
            w += 9 * c * c_out + c_out
            pair, c = max(pair, c + c_out), c_out
        return w, pair, c

    weights = C * r * r * H + H * H + 2 * H + H * 5 * n + 5 * n  # box: two FC layers, class + box outputs
    mw, mpair, ml = convs(C, tuple(cfg.mask_layers))
    weights += mw + ml * ml * u * u + ml + ml * (n if cfg.mask_class_specific else 1)
    pw, ppair, pl = convs(C, tuple(cfg.pose_convs))
    pool = 7 if cfg.pose_convs else p
    d, fc_acts = pl * pool * pool, 0
    for w_ in cfg.pose_fc:
        weights += d * w_ + w_
        fc_acts += w_
        d = w_
    weights += pw + d * (n if cfg.pose_class_specific else 1) * cfg.pose_out_dim
    anchors = sum((S // s + 1) ** 2 * len(sizes) * len(cfg.aspect_ratios)
                  for s, sizes in zip(_feature_maps(cfg), cfg.anchor_sizes))
    acts = {
        "rpn": anchors * 13,  # anchor boxes, deltas, decoded proposals (4 each) and objectness
        "box": P * C * r * r + 2 * P * H + P * 5 * n,
        "mask": D * (C * m * m + mpair * m * m + ml * (m * u) ** 2
                     + (n if cfg.mask_class_specific else 1) * (m * u) ** 2 + S * S),
        "pose": D * (C * p * p + ppair * p * p + pl * pool * pool + fc_acts),
        "coords": 0,
    }
    if getattr(cfg, "coords_head", False):
        cm = int(getattr(cfg, "coords_roi_size", m))
        cu = int(getattr(cfg, "coords_upsample", u))
        cw, cpair, cl = convs(C, tuple(getattr(cfg, "coords_layers", cfg.mask_layers)))
        groups = n if getattr(cfg, "coords_class_specific", True) else 1
        weights += cw + cl * cl * cu * cu + cl + cl * 3 * groups
        acts["coords"] = D * (C * cm * cm + cpair * cm * cm + cl * (cm * cu) ** 2 + 3 * groups * (cm * cu) ** 2)
    out = {"weights": 4 * weights, **{k: 4 * v for k, v in acts.items()}}
    out["total"] = sum(out.values())
    return out


def validate_config(cfg: ModelConfig | Mapping[str, Any], num_classes: int = 1) -> ModelConfig:
    """Check a network configuration before a network is built for it, and return it as a :class:`ModelConfig`.

    Every field is checked against its declared type (from the dataclass's annotations, so fields added later
    are checked too) and every number against :data:`CONFIG_LIMITS` (a generic range for a field the table
    lacks); then the fields that must agree (backbone and FPN, anchor levels and feature maps, IoU thresholds);
    then :func:`estimate_head_memory` against :func:`head_memory_budget_bytes`.

    Args:
        cfg: a config, or its :meth:`~deep6dpose.model.config.ModelConfig.to_dict` form as stored in a checkpoint
            (fields it lacks take their defaults). num_classes: object classes of the network.
    Raises:
        InputError: the first field at fault, by name, with what was expected and what was found.
    """
    hints = typing.get_type_hints(ModelConfig)
    d = cfg.to_dict() if isinstance(cfg, ModelConfig) else cfg
    if not isinstance(d, Mapping):
        raise InputError(f"config must be an object of fields, got {type(d).__name__}")
    unknown = sorted(str(k) for k in d if k not in hints)
    if unknown:
        raise InputError(f"config has unknown fields {unknown[:10]}: written by another deep6dpose version?")
    names = {f.name for f in dataclasses.fields(ModelConfig)}
    for k in [f.name for f in dataclasses.fields(ModelConfig)]:
        if k in d:
            _check_value(k, k, d[k], hints[k])
    if not isinstance(num_classes, int) or not 1 <= num_classes <= MAX_CLASSES:
        raise InputError(f"a network of {num_classes} classes: expected 1 to {MAX_CLASSES}")
    out = cfg if isinstance(cfg, ModelConfig) else ModelConfig.from_dict({k: v for k, v in d.items() if k in names})
    if (out.backbone == "vgg16") == out.fpn:
        raise InputError(f"config fields 'backbone' {out.backbone!r} and 'fpn' {out.fpn}: vgg16 is used without an "
                         f"FPN, mobilenet_v2 with one")
    if len(out.anchor_sizes) != len(_feature_maps(out)):
        raise InputError(f"config field 'anchor_sizes' must have one tuple per feature map ({len(_feature_maps(out))} "
                         f"for backbone {out.backbone!r}), got {len(out.anchor_sizes)}")
    if out.box_bg_iou_thresh > out.box_fg_iou_thresh:
        raise InputError(f"config fields 'box_bg_iou_thresh' {out.box_bg_iou_thresh} must not exceed "
                         f"'box_fg_iou_thresh' {out.box_fg_iou_thresh}")
    est, budget = estimate_head_memory(out, num_classes), head_memory_budget_bytes()
    if est["total"] > budget:
        part = max((k for k in est if k != "total"), key=est.__getitem__)
        raise InputError(f"the heads of this config would need about {est['total'] / 2**20:.0f} MiB for one image "
                         f"(the largest part: {part}, {est[part] / 2**20:.0f} MiB), more than the budget of "
                         f"{budget / 2**20:.0f} MiB (${HEAD_MEMORY_ENV}); box_detections_per_img "
                         f"{out.box_detections_per_img}, RoI sizes {out.roi_size} / {out.mask_roi_size} (x "
                         f"{out.mask_upsample}) / {out.pose_roi_size}, max_size {out.max_size}")
    return out


def _validate_metadata(path: Path | str,
                       meta: Any) -> tuple[ModelConfig, list[tuple[int, str]], tuple[int, int], np.ndarray]:
    """Check the checkpoint's JSON document field by field; returns (config, classes, image_size, K)."""
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: metadata must be a JSON object, got {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: format {meta.get('format')!r:.60}, expected {FORMAT!r}")
    version = meta.get("format_version", -1)
    if not isinstance(version, int) or isinstance(version, bool):
        raise CheckpointError(f"{path}: format_version must be an integer, got {version!r:.40}")
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format version {version} is newer than this deep6dpose "
            f"(reads up to {FORMAT_VERSION}): upgrade deep6dpose"
        )
    for key in ("config", "classes", "models_info", "K", "image_size"):
        if key not in meta:
            raise CheckpointError(f"{path}: metadata lacks {key!r}")
    raw = meta["classes"]
    if not isinstance(raw, list) or not 1 <= len(raw) <= MAX_CLASSES:
        raise CheckpointError(f"{path}: metadata 'classes' must be a list of 1 to {MAX_CLASSES} objects, got "
                              f"{len(raw) if isinstance(raw, list) else type(raw).__name__}")
    classes = []
    for i, c in enumerate(raw):
        o = c.get("obj_id") if isinstance(c, dict) else None
        name = c.get("name") if isinstance(c, dict) else None
        if not isinstance(o, int) or isinstance(o, bool) or not 0 <= o <= 1_000_000 or not isinstance(name, str) \
                or len(name) > 200:
            raise CheckpointError(f"{path}: metadata 'classes'[{i}] must be {{\"obj_id\": integer in [0, 1000000], "
                                  f"\"name\": string}}, got {c!r:.80}")
        classes.append((o, name))
    if len({o for o, _ in classes}) != len(classes):
        raise CheckpointError(f"{path}: metadata 'classes' repeats an obj_id: {[o for o, _ in classes][:20]}")
    info = meta["models_info"]
    if not isinstance(info, dict) or not all(isinstance(v, dict) for v in info.values()):
        raise CheckpointError(f"{path}: metadata 'models_info' must be an object {{obj_id: {{diameter, ...}}}}")
    for k, v in info.items():
        dia = v.get("diameter", 1.0)
        if not str(k).isdigit() or isinstance(dia, bool) or not isinstance(dia, (int, float)) \
                or not (math.isfinite(dia) and 0 < dia <= MAX_MM):
            raise CheckpointError(f"{path}: metadata 'models_info'[{k!r:.20}] must have an integer obj_id key and a "
                                  f"positive finite 'diameter' (mm, at most {MAX_MM:g}), got "
                                  f"{v.get('diameter')!r:.40}")
    try:
        image_size = check_image_size(meta["image_size"], name="metadata 'image_size'")
        if image_size[0] * image_size[1] > MAX_PIXELS:
            raise InputError(f"metadata 'image_size' {image_size[1]}x{image_size[0]} is larger than any camera "
                             f"image (at most {MAX_PIXELS / 1e6:.0f} megapixels)")
        K = check_intrinsics(meta["K"], image_size, name="metadata 'K'")
        config = validate_config(meta["config"], num_classes=len(classes))
    except InputError as e:
        raise CheckpointError(f"{path}: {e}") from None
    except (TypeError, ValueError) as e:  # from ModelConfig.from_dict, for types the checks above let through
        raise CheckpointError(f"{path}: malformed config ({e})") from None
    return config, classes, image_size, K


def _check_header(path: Path, header: Any) -> None:
    """The safetensors header's structure: ``{name: {"dtype": str, "shape": [int], "data_offsets": [begin, end]},
    "__metadata__": {str: str}}``; one message for every way it can be malformed."""
    def bad(what: str) -> CheckpointError:
        return CheckpointError(f"{path}: malformed safetensors header: {what}")

    if not isinstance(header, dict):
        raise bad(f"expected a JSON object of tensors, got {type(header).__name__}")
    meta = header.get("__metadata__", {})
    if not isinstance(meta, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items()):
        raise bad("'__metadata__' must be an object of strings")
    is_int = lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0
    for name, t in header.items():
        if name == "__metadata__":
            continue
        if not isinstance(t, dict):
            raise bad(f"tensor {name!r:.80} must be an object with dtype, shape, data_offsets, got {type(t).__name__}")
        for key in ("dtype", "shape", "data_offsets"):
            if key not in t:
                raise bad(f"tensor {name!r:.80} lacks {key!r}")
        offsets, shape = t["data_offsets"], t["shape"]
        if not isinstance(t["dtype"], str):
            raise bad(f"tensor {name!r:.80}: dtype must be a string, got {t['dtype']!r:.40}")
        if not isinstance(shape, list) or len(shape) > 16 or not all(is_int(v) for v in shape):
            raise bad(f"tensor {name!r:.80}: shape must be a list of non-negative integers, got {shape!r:.60}")
        if not isinstance(offsets, list) or len(offsets) != 2 or not all(is_int(v) for v in offsets) \
                or offsets[0] > offsets[1]:
            raise bad(f"tensor {name!r:.80}: data_offsets must be [begin, end] with 0 <= begin <= end, "
                      f"got {offsets!r:.60}")


def _sniff(path: Path) -> dict[str, Any]:
    """Refuse what is not a safetensors file, with a message saying what it is instead; returns the header."""
    path = check_path_name(path, CheckpointError)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(9)
        if len(head) < 8:
            raise CheckpointError(f"{path}: file is empty or truncated ({size} bytes): not a deep6dpose checkpoint")
        # A safetensors file is an 8-byte little-endian header length, then the JSON header ("{"). Only when that
        # layout is absent do the pickle signatures count: a header of 0x..80 bytes also starts with 0x80.
        looks_safetensors = head[8:9] == b"{"
        if not looks_safetensors and (head[:2] == b"PK" or head[:1] == b"\x80"):
            raise CheckpointError(
                f"{path}: this is a PyTorch pickle file (torch.save). Pickles can run code when loaded, so "
                "deep6dpose only loads .safetensors checkpoints written by deep6dpose.model.checkpoint.save_checkpoint"
            )
        (n,) = struct.unpack("<Q", head[:8])
        f.seek(8)
        if n <= 0 or n > 100_000_000 or 8 + n > size:
            raise CheckpointError(f"{path}: not a safetensors file, or truncated (header of {n} bytes, file of {size})")
        raw = f.read(n)
    try:
        header = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise CheckpointError(f"{path}: not a safetensors file (its header is not JSON)") from None
    except RecursionError:
        raise CheckpointError(f"{path}: malformed safetensors header: JSON nested too deeply") from None
    _check_header(path, header)
    ends = [v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"]
    if ends and 8 + n + max(ends) > size:
        raise CheckpointError(f"{path}: truncated: {size} bytes, the header promises {8 + n + max(ends)}")
    if _META_KEY not in header.get("__metadata__", {}):
        raise CheckpointError(f"{path}: a safetensors file, but not a deep6dpose checkpoint (no '{_META_KEY}' metadata)")
    return header


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint's JSON document (config, classes, models_info, K, summary) without loading the weights.

    The document is validated as :func:`load_checkpoint` validates it (config types, ranges and memory estimate,
    image size, K).

    Raises:
        CheckpointError: missing, truncated, pickle, foreign, malformed or newer-format files, and configs out of
            range; the message names the file and the field.
    """
    path = Path(path)
    header = _sniff(path)
    meta = parse_json(header["__metadata__"][_META_KEY], f"{path}: metadata", CheckpointError)
    _validate_metadata(path, meta)
    return meta


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read a checkpoint safely (no code execution); weights come back as float32.

    Raises:
        CheckpointError: the file is missing, truncated, a pickle, foreign, malformed (header, metadata, a config
            field out of its range, heads over the memory budget) or from an incompatible version.
    """
    from safetensors.torch import load_file

    path = Path(path)
    header = _sniff(path)
    meta = parse_json(header["__metadata__"][_META_KEY], f"{path}: metadata", CheckpointError)
    config, classes, image_size, K = _validate_metadata(path, meta)
    try:
        tensors = load_file(str(path))
    except Exception as e:
        raise CheckpointError(f"{path}: cannot read the weights: {e}") from None
    state = {k: v.float() if v.is_floating_point() else v for k, v in tensors.items()}
    models_info = {int(k): v for k, v in meta["models_info"].items()}
    _check_class_count(path, state, classes)
    summary = meta.get("summary", {})
    return Checkpoint(
        state_dict=state,
        config=config,
        classes=classes,
        models_info=models_info,
        K=K,
        image_size=image_size,
        summary=summary if isinstance(summary, dict) else {},
    )


# The classifier's bias has one entry per class plus background: the weights' own class count.
_CLASS_TENSOR = "roi_heads.box_predictor.cls_score.bias"


def _check_class_count(path: Path | str, state: dict[str, torch.Tensor], classes: list[tuple[int, str]]) -> None:
    """Refuse a file whose class list and classifier weights disagree (an edited or mixed-up checkpoint), before
    a network is built for it."""
    t = state.get(_CLASS_TENSOR)
    if t is not None and t.ndim == 1 and t.shape[0] - 1 != len(classes):
        raise CheckpointError(
            f"{path}: the weights do not fit the metadata: they are for {t.shape[0] - 1} classes, the metadata "
            f"lists {len(classes)} (obj_ids {[o for o, _ in classes]})"
        )


def model_from_checkpoint(ckpt: Checkpoint, device: torch.device | str = "cpu", int8: str = "auto"
                          ) -> torch.nn.Module:
    """Build the network of a checkpoint and load its weights (strict: shapes must match the class count).

    A checkpoint with ``config.quantization == "qat_int8"`` gives the int8 network of
    :func:`deep6dpose.model.quantize.int8_network` (``int8``: ``"auto"``, ``"require"`` or ``"emulate"``, see
    there), already on ``device`` and in eval mode; other networks come back in float32 on the CPU.

    Raises:
        CheckpointError: a config out of range or over the memory budget (:func:`validate_config`); tensors
            missing, unexpected or of another shape than the configured network's, the message counting each
            kind and naming the first of each.
    """
    from deep6dpose.model.network import build_model

    try:
        validate_config(ckpt.config, num_classes=len(ckpt.classes))
    except InputError as e:
        raise CheckpointError(f"checkpoint of {len(ckpt.classes)} classes: {e}") from None
    model = build_model(ckpt.config.replace(backbone_weights=None), num_classes=len(ckpt.classes))
    if ckpt.config.quantization != "none":
        from deep6dpose.model.quantize import int8_network

        model, _ = int8_network(model, ckpt.state_dict, device=device, int8=int8,  # type: ignore[arg-type]
                                where=f"checkpoint of {len(ckpt.classes)} classes")
        return model
    try:
        model.load_state_dict(ckpt.state_dict, strict=True)
    except RuntimeError:
        # torch's message lists every key (hundreds of lines for a foreign file): summarise it in one line
        want = model.state_dict()
        missing = [k for k in want if k not in ckpt.state_dict]
        unexpected = [k for k in ckpt.state_dict if k not in want]
        reshaped = [k for k in want if k in ckpt.state_dict and tuple(want[k].shape) != tuple(ckpt.state_dict[k].shape)]
        parts = [f"{len(v)} {what} (first: {v[0]})" for what, v in
                 (("missing", missing), ("unexpected", unexpected), ("of another shape", reshaped)) if v]
        raise CheckpointError(
            f"checkpoint weights do not fit a {ckpt.config.name!r} network with {len(ckpt.classes)} classes: "
            f"tensors {'; '.join(parts) or 'incompatible'}"
        ) from None
    return model
