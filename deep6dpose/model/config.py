"""One configuration object per model, with the named presets ``paper`` and ``fast``.

``paper`` is the network of Do et al. (2018) as printed: VGG16 up to conv5_3 (stride 16, no FPN), 15 anchors,
RoIAlign 7x7 for every head, a class-agnostic 28x28 mask head of four 3x3 convs and one deconvolution, a pose head
of four FC layers 4096 -> 4096 -> 384 -> 4 regressing so(3) + t_z, loss weights (1, 1, 2, 2), beta = 1.5,
2000 / 1000 RoIs, score threshold 0.9, SGD at lr 1e-3.

``fast`` is the CPU configuration this project ships: an ImageNet-pretrained MobileNetV2 with a 128-channel FPN on
strides 8-32, lean proposal sampling (measured levers in ``shared/notes/environment.md``), and the pose options
that go beyond the paper (6D rotation, allocentric frame, class-specific outputs, projected-centre offset,
box-normalised depth, symmetry-aware loss). Every option is a named field, so any mix can be tried.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass
from typing import Any, Literal

from deep6dpose.errors import CheckpointError, InputError

Rotation = Literal["so3", "6d"]
RotationFrame = Literal["egocentric", "allocentric"]
Centre = Literal["box_centre", "offset"]
Depth = Literal["focal", "box"]
Symmetry = Literal["none", "min"]
PoseSource = Literal["regress", "pnp", "auto"]
Quantization = Literal["none", "qat_int8"]


@dataclass
class ModelConfig:
    """Every architectural and loss setting of a Deep-6DPose network.

    Pose options (each switchable; the paper's choice first):
        rotation: ``"so3"`` (axis-angle r, R = exp(r), the paper) or ``"6d"`` (two columns + Gram-Schmidt).
        rotation_frame: ``"egocentric"`` (regress ``cam_R_m2c`` directly, the paper) or ``"allocentric"`` (the
            rotation relative to the viewing ray through the object centre, which is what the crop shows).
        centre: ``"box_centre"`` (the projected origin is the box centre, the paper) or ``"offset"`` (regress the
            offset of the projected origin from the box centre, in units of the box width / height).
        depth: how t_z is normalised so that one model serves any camera:
            ``"focal"``: the head regresses ``z = t_z[m] * f_ref / f`` with ``f = (f_x + f_y) / 2`` in the
            network's input pixels: the depth the object would have seen by a camera of focal length ``f_ref``
            (the paper's t_z with the camera divided out).
            ``"box"``: the head regresses ``log(t_z * s / (f * 100 mm))`` with ``s = sqrt(w h)`` of the RoI box:
            the object's apparent metric size, which is independent of both camera and image scale.
        pose_class_specific: one pose output per class (pick the row of the predicted class) or one shared
            (class-agnostic, the paper).
        symmetry: ``"none"`` (the paper) or ``"min"``: the rotation loss is the minimum over the object's
            declared symmetries (``models_info.json``), so symmetric objects get a well-defined target.
    """

    name: str = "custom"
    # Backbone
    backbone: Literal["vgg16", "mobilenet_v2"] = "mobilenet_v2"
    backbone_weights: str | None = "imagenet"  # "imagenet" (offline wheel), None (random) or a local file path
    fpn: bool = True
    fpn_channels: int = 128
    frozen_backbone_blocks: int = 4  # leading backbone blocks kept frozen (ImageNet features)
    # "qat_int8": the backbone (body + FPN) was trained quantisation-aware and runs in int8
    # (:mod:`deep6dpose.model.quantize`); the checkpoint then holds its fake quantisers' state
    quantization: Quantization = "none"
    # Input (the network sees images at their native resolution; the Predictor rescales larger ones)
    max_size: int = 640  # the longest image side the Predictor feeds the network
    image_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    # Anchors: one tuple of sizes per feature map; aspect ratios are h / w
    anchor_sizes: tuple[tuple[int, ...], ...] = ((24, 32), (48, 64), (96, 128), (192, 256))
    aspect_ratios: tuple[float, ...] = (0.5, 1.0, 2.0)
    # RPN
    rpn_pre_nms_top_n_train: int = 1000
    rpn_post_nms_top_n_train: int = 500
    rpn_pre_nms_top_n_test: int = 500
    rpn_post_nms_top_n_test: int = 300
    rpn_batch_size_per_image: int = 256
    # RoI sampling and box head
    roi_size: int = 7
    box_batch_size_per_image: int = 128
    box_positive_fraction: float = 0.25  # 1:3 positives to negatives
    box_fg_iou_thresh: float = 0.5
    box_bg_iou_thresh: float = 0.5
    box_head_dim: int = 512
    box_score_thresh: float = 0.5
    box_nms_thresh: float = 0.5
    box_detections_per_img: int = 30
    # NMS across classes after torchvision's per-class NMS: of two detections of different objects whose boxes
    # overlap by IoU > this, only the higher-scoring one is kept. None: per-class NMS only (the paper, torchvision).
    class_agnostic_nms: float | None = None
    # Mask head: RoIAlign size, conv widths, upsampling factor of the single deconvolution
    mask_roi_size: int = 14
    mask_layers: tuple[int, ...] = (128, 128, 128, 128)
    mask_upsample: int = 2
    mask_class_specific: bool = False
    # Pose head: optional convs on a pose_roi_size RoI (pooled to 7x7 after them), then FC layers
    pose_roi_size: int = 14
    pose_convs: tuple[int, ...] = (128, 128)
    pose_fc: tuple[int, ...] = (1024, 1024, 256)
    pose_dropout: float = 0.0  # dropout after each FC layer of the pose head, in training only (the paper: none)
    pose_class_specific: bool = True
    rotation: Rotation = "6d"
    rotation_frame: RotationFrame = "allocentric"
    centre: Centre = "offset"
    depth: Depth = "box"
    symmetry: Symmetry = "min"
    f_ref: float = 572.0  # reference focal length (px) of the "focal" depth normalisation
    # Loss: L = a1 L_cls + a2 L_box + a3 L_mask + a4 L_pose (RPN losses weight 1);
    # L_pose = |rot - rot_gt|_1 + beta |z - z_gt|_1 (+ offset_weight |offset - offset_gt|_1)
    loss_weights: tuple[float, float, float, float] = (1.0, 1.0, 2.0, 2.0)
    beta: float = 1.5
    offset_weight: float = 1.0
    # Object-coordinate head (not in the paper): a sibling of the mask head on the mask branch's RoI features
    # (``mask_roi_pool``) that predicts, for each of (S * coords_upsample)^2 cells of a box, the model coordinates
    # (x, y, z, mm, normalised by the object's extent) of the surface seen there; the pose is then solved by
    # PnP-RANSAC on the cells of the predicted mask (:mod:`deep6dpose.inference.pnp`). Off in the paper preset.
    coords_head: bool = False
    coords_layers: tuple[int, ...] = (128, 128, 128, 128)
    coords_upsample: int = 2
    coords_class_specific: bool = True
    # FC layers on the whole RoI give every cell the object's global view (see model.py); coords_stage turns it on
    coords_context: bool = False
    coords_weight: float = 1.0  # weight of the coordinate loss (L1 on visible cells, normalised coordinates)
    # Which pose a detection reports: "regress" (the pose head, the paper), "pnp" (PnP on the predicted
    # coordinates, the regressed pose when PnP finds fewer than ``pnp_min_inliers`` inliers), "auto" ("pnp" when
    # the network has a coordinate head, else "regress").
    pose_source: PoseSource = "regress"
    pnp_min_inliers: int = 12
    pnp_min_inlier_ratio: float = 0.1  # and at least this fraction of the mask's cells must be inliers
    pnp_reprojection_px: float = 3.0  # RANSAC inlier threshold, pixels of the network's input image

    @property
    def resolved_pose_source(self) -> Literal["regress", "pnp"]:
        """``pose_source`` with ``"auto"`` resolved: ``"pnp"`` when the network has a coordinate head."""
        if self.pose_source == "auto":
            return "pnp" if self.coords_head else "regress"
        return self.pose_source  # type: ignore[return-value]

    @property
    def pose_out_dim(self) -> int:
        """Outputs per class of the pose predictor: rotation (3 or 6) + depth (1) + centre offset (0 or 2)."""
        return (3 if self.rotation == "so3" else 6) + 1 + (2 if self.centre == "offset" else 0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible dict (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`CheckpointError` (a file from another version)."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise CheckpointError(f"config has unknown fields {unknown}: written by another deep6dpose version?")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if isinstance(v, list):
                v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
            kw[k] = v
        return cls(**kw)

    def replace(self, **changes: Any) -> "ModelConfig":
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


# The fields only the pose branch (pose head trunk, pose predictor, pose loss and decoding) reads. Changing them
# leaves the backbone, FPN, RPN, box and mask heads and the pose branch's input (``pose_roi_size``) as they are.
POSE_BRANCH_FIELDS = ("pose_convs", "pose_fc", "pose_dropout", "pose_class_specific", "rotation", "rotation_frame",
                      "centre", "depth", "symmetry", "f_ref", "beta", "offset_weight")
# Of those, the fields only training reads (the pose loss, and the head's dropout): the pose weights fit any value of
# them, so a pose stage that keeps the trained branch may change them (``f_ref`` is not one: it is in the decoding
# of t_z).
POSE_TRAINING_FIELDS = ("symmetry", "beta", "offset_weight", "pose_dropout")
# The fields of the coordinate head and of solving the pose from it (read by ``deep6dpose.training.coords_stage``).
COORDS_FIELDS = ("coords_head", "coords_layers", "coords_upsample", "coords_class_specific", "coords_context",
                 "coords_weight",
                 "pose_source", "pnp_min_inliers", "pnp_min_inlier_ratio", "pnp_reprojection_px")
# Of those, the ones only inference reads: any trained coordinate head works with any value of them.
POSE_SOLVER_FIELDS = ("pose_source", "pnp_min_inliers", "pnp_min_inlier_ratio", "pnp_reprojection_px")
# The fields a trained network can run with other values of at test time (no weight depends on them).
TEST_TIME_FIELDS = ("rpn_pre_nms_top_n_test", "rpn_post_nms_top_n_test", "rpn_nms_thresh", "box_score_thresh",
                    "box_nms_thresh", "box_detections_per_img", "class_agnostic_nms", "max_size", *POSE_SOLVER_FIELDS)


def parse_overrides(items: list[str], allowed: tuple[str, ...] | None = None) -> dict[str, Any]:
    """``KEY=JSON`` items (the ``--set`` options of the CLIs) as ``{field: value}``; see :func:`with_overrides`.

    Raises:
        InputError: as :func:`with_overrides`.
    """
    hints = typing.get_type_hints(ModelConfig)
    names = allowed if allowed is not None else tuple(hints)
    changes: dict[str, Any] = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or key not in names:
            raise InputError(f"--set {item!r}: expected KEY=JSON with KEY one of {', '.join(names)}")
        try:
            value = json.loads(val)
        except json.JSONDecodeError:
            value = val
        options = typing.get_args(hints[key])
        if typing.get_origin(hints[key]) is Literal and value not in options:
            raise InputError(f"--set {item!r}: {key} must be one of {', '.join(map(repr, options))}")
        changes[key] = value
    return changes


def with_overrides(cfg: ModelConfig, items: list[str], allowed: tuple[str, ...] | None = None) -> ModelConfig:
    """``cfg`` with ``KEY=JSON`` overrides applied, as the ``--set`` options of the CLIs give them.

    A value that is not valid JSON is taken as a string (``--set rotation=so3``). Fields typed as a ``Literal``
    must take one of its values.

    Args:
        items: ``["rotation=\"so3\"", "pose_fc=[512,256]", ...]``; allowed: the field names that may be set
            (None: any field).
    Raises:
        InputError: an item without ``=``, a field that does not exist or is not allowed, or a value outside a
            ``Literal``'s options; the message names the item and what was expected.
    """
    changes = parse_overrides(items, allowed)
    if not changes:
        return cfg
    return ModelConfig.from_dict({**cfg.to_dict(), **changes})


def paper_config() -> ModelConfig:
    """The network exactly as the paper describes it (see the module docstring)."""
    return ModelConfig(
        name="paper",
        backbone="vgg16",
        backbone_weights=None,  # no VGG16 ImageNet weights exist offline; pass a local file to start from them
        fpn=False,
        frozen_backbone_blocks=0,
        max_size=640,
        anchor_sizes=((16, 32, 64, 128, 256),),
        aspect_ratios=(0.5, 1.0, 2.0),
        rpn_pre_nms_top_n_train=12000,
        rpn_post_nms_top_n_train=2000,
        rpn_pre_nms_top_n_test=6000,
        rpn_post_nms_top_n_test=1000,
        rpn_batch_size_per_image=256,
        roi_size=7,
        box_batch_size_per_image=2000,  # "the top 2000 RoIs ... (1:3 positive to negative) are used for the loss"
        box_positive_fraction=0.25,
        box_head_dim=1024,
        box_score_thresh=0.9,
        box_nms_thresh=0.5,
        box_detections_per_img=100,
        mask_roi_size=7,
        mask_layers=(512, 512, 512, 512),
        mask_upsample=4,
        mask_class_specific=False,
        pose_roi_size=7,
        pose_convs=(),
        pose_fc=(4096, 4096, 384),
        pose_class_specific=False,
        rotation="so3",
        rotation_frame="egocentric",
        centre="box_centre",
        depth="focal",
        symmetry="none",
        loss_weights=(1.0, 1.0, 2.0, 2.0),
        beta=1.5,
    )


def fast_config() -> ModelConfig:
    """The CPU preset shipped with the project (see the module docstring)."""
    return ModelConfig(name="fast")


PRESETS = {"paper": paper_config, "fast": fast_config}


def get_config(cfg: "ModelConfig | str") -> ModelConfig:
    """A config object from a preset name (``"paper"``, ``"fast"``) or a config passed through."""
    if isinstance(cfg, ModelConfig):
        return cfg
    try:
        return PRESETS[cfg]()
    except KeyError:
        raise ValueError(f"unknown config preset {cfg!r}: expected one of {sorted(PRESETS)}") from None
