"""The Deep-6DPose network: preset structure, pose coding, losses, training steps and inference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from deep6dpose import geometry as G
from deep6dpose.model.config import ModelConfig, fast_config, get_config, paper_config, with_overrides
from deep6dpose.errors import InputError
from deep6dpose.model.network import PoseHead, build_model, decode_poses, encode_pose_targets, pose_loss, weighted_loss

torch.set_num_threads(2)


def small_fast(**kw) -> ModelConfig:
    return fast_config().replace(backbone_weights=None, **kw)


def toy_image(seed: int, h: int = 120, w: int = 160, with_objects: bool = True):
    """An image with two coloured rectangles as 'objects', and its target dict (boxes, masks, poses, K)."""
    g = torch.Generator().manual_seed(seed)
    img = torch.rand(3, h, w, generator=g) * 0.2
    K = torch.tensor([[150.0, 0, w / 2 - 0.5], [0, 150.0, h / 2 - 0.5], [0, 0, 1]])
    boxes, masks, R, t, labels = [], [], [], [], []
    if with_objects:
        for k, (x1, y1, x2, y2) in enumerate([(20, 30, 70, 90), (90, 20, 150, 70)]):
            img[k, y1:y2, x1:x2] = 0.9
            m = torch.zeros(h, w, dtype=torch.uint8)
            m[y1:y2, x1:x2] = 1
            boxes.append([x1, y1, x2, y2])
            masks.append(m)
            uv = torch.tensor([(x1 + x2) / 2 - 0.5, (y1 + y2) / 2 - 0.5], dtype=torch.float64)
            t.append(G.recover_translation(uv, torch.tensor(500.0 + 100 * k, dtype=torch.float64), K.double()).float())
            R.append(G.so3_exp(torch.tensor([0.3 * (k + 1), -0.2, 0.5])))
            labels.append(k + 1)
    n = len(boxes)
    target = {
        "boxes": torch.tensor(boxes, dtype=torch.float32).reshape(n, 4),
        "labels": torch.tensor(labels, dtype=torch.int64),
        "masks": torch.stack(masks) if n else torch.zeros(0, h, w, dtype=torch.uint8),
        "R": torch.stack(R) if n else torch.zeros(0, 3, 3),
        "t": torch.stack(t) if n else torch.zeros(0, 3),
        "K": K,
    }
    return img, target


def test_paper_preset_has_the_paper_structure():
    cfg = paper_config()
    assert cfg.name == "paper" and get_config("paper") == cfg
    model = build_model(cfg, num_classes=13)
    # RPN: 5 scales x 3 ratios = 15 anchors on the single conv5_3 map
    assert model.rpn.anchor_generator.num_anchors_per_location() == [15]
    assert model.rpn.head.cls_logits.out_channels == 15
    assert cfg.anchor_sizes == ((16, 32, 64, 128, 256),) and sorted(cfg.aspect_ratios) == [0.5, 1.0, 2.0]
    # backbone: VGG16 through conv5_3 (13 convs), stride 16, 512 channels, no FPN
    convs = [m for m in model.backbone.body if isinstance(m, nn.Conv2d)]
    assert len(convs) == 13 and convs[-1].out_channels == 512
    x = model.backbone(torch.zeros(1, 3, 480, 640))
    assert list(x) == ["0"] and x["0"].shape == (1, 512, 30, 40)
    # pose head: four FC layers 4096 -> 4096 -> 384 -> 4 on 7x7x512, ReLU after the first three
    fcs = [m for m in model.roi_heads.pose_head.modules() if isinstance(m, nn.Linear)]
    fcs.append(model.roi_heads.pose_predictor.fc)
    assert [(f.in_features, f.out_features) for f in fcs] == [(7 * 7 * 512, 4096), (4096, 4096), (4096, 384), (384, 4)]
    relus = [m for m in model.roi_heads.pose_head.fc if isinstance(m, nn.ReLU)]
    assert len(relus) == 3
    # mask head: four 3x3 convs on the 7x7 RoI, one deconvolution to 28x28, one class-agnostic mask
    mask_convs = [m for m in model.roi_heads.mask_head.modules() if isinstance(m, nn.Conv2d)]
    assert len(mask_convs) == 4 and all(c.kernel_size == (3, 3) for c in mask_convs)
    assert model.roi_heads.mask_roi_pool.output_size == (7, 7)
    logits = model.roi_heads.mask_predictor(torch.zeros(2, 512, 7, 7))
    assert logits.shape == (2, 14, 28, 28)
    assert model.roi_heads.mask_predictor.logits.out_channels == 1
    # RoIs and thresholds
    assert model.rpn._post_nms_top_n == {"training": 2000, "testing": 1000}
    assert model.roi_heads.score_thresh == 0.9
    assert cfg.loss_weights == (1, 1, 2, 2) and cfg.beta == 1.5
    assert (cfg.rotation, cfg.rotation_frame, cfg.centre, cfg.depth, cfg.pose_class_specific) == (
        "so3", "egocentric", "box_centre", "focal", False)


def test_fast_preset_runs_on_a_640x480_image():
    model = build_model("fast", num_classes=8).eval()  # with the offline ImageNet weights
    model.roi_heads.score_thresh = 0.0
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    with torch.inference_mode():
        out = model.predict([torch.rand(3, 480, 640)], [K])[0]
    n = len(out["boxes"])
    assert n > 0
    assert out["R"].shape == (n, 3, 3) and out["t"].shape == (n, 3) and out["masks"].shape == (n, 1, 480, 640)
    assert torch.allclose(out["R"] @ out["R"].transpose(-1, -2), torch.eye(3).expand(n, 3, 3), atol=1e-4)


def test_offline_imagenet_weights_are_loaded():
    a = build_model("fast", 2).backbone.body["0"][0].weight
    b = build_model(small_fast(), 2).backbone.body["0"][0].weight
    assert not torch.allclose(a, b)  # weights came from the wheel, not the random init
    from deep6dpose.model.network import _offline_weights
    ref = torch.load(_offline_weights("mobilenet_v2"), weights_only=True)["features.0.0.weight"]
    assert torch.equal(a, ref)


VARIANTS = [
    dict(rotation="so3", rotation_frame="egocentric", centre="box_centre", depth="focal"),
    dict(rotation="6d", rotation_frame="allocentric", centre="offset", depth="box"),
    dict(rotation="so3", rotation_frame="allocentric", centre="offset", depth="focal"),
]


@pytest.mark.parametrize("variant", VARIANTS)
def test_decode_inverts_encode(variant):
    cfg = small_fast(**variant)
    R = G.so3_exp(torch.tensor([[0.1, 0.2, 0.3], [2.0, -1.0, 0.5]]))
    K = torch.tensor([[572.0, 0, 320], [0, 574.0, 240], [0, 0, 1]]).expand(2, 3, 3)
    t = torch.tensor([[120.0, -60.0, 900.0], [-30.0, 20.0, 600.0]])
    uv = (K @ t[:, :, None])[:, :2, 0] / t[:, 2:]
    # boxes centred on the projected origin when the rule is the box centre, offset otherwise
    shift = 0.0 if variant["centre"] == "box_centre" else 7.0
    boxes = torch.cat([uv - 40 + 0.5 + shift, uv + 40 + 0.5 + shift], dim=1)
    tgt = encode_pose_targets(R, t, K, boxes, cfg)
    rot = G.so3_log(tgt["R_frame"]) if cfg.rotation == "so3" else G.matrix_to_rot6d(tgt["R_frame"])
    pose = torch.cat([rot, tgt["depth"][:, None]] + ([tgt["offset"]] if cfg.centre == "offset" else []), dim=1)
    R2, t2 = decode_poses(pose, boxes, K, cfg)
    assert torch.allclose(R2, R, atol=1e-5)
    assert torch.allclose(t2, t, atol=1e-2)


def test_focal_normalisation_makes_depth_camera_independent():
    cfg = small_fast(depth="focal", centre="box_centre", rotation="so3", rotation_frame="egocentric")
    t = torch.tensor([[0.0, 0.0, 800.0]])
    R = torch.eye(3)[None]
    boxes = torch.tensor([[280.0, 200.0, 361.0, 281.0]])
    K1 = torch.tensor([[[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]])
    K2 = torch.tensor([[[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]]])
    z1 = encode_pose_targets(R, t, K1, boxes, cfg)["depth"]
    # the same code seen with a camera of twice the focal length means twice the depth
    _, t2 = decode_poses(torch.cat([torch.zeros(1, 3), z1[:, None]], 1), boxes, K2, cfg)
    assert torch.allclose(t2[:, 2], torch.tensor([1600.0]), rtol=1e-5)


def test_symmetric_min_loss_accepts_any_symmetric_rotation():
    cfg = small_fast(rotation="so3", rotation_frame="egocentric", centre="box_centre", depth="focal", symmetry="min")
    R = G.so3_exp(torch.tensor([[0.2, 0.1, -0.3]]))
    S = G.so3_exp(torch.tensor([0.0, 0.0, math.pi]))  # 180 deg about z
    sym = torch.stack([torch.eye(3), S])[None].expand(2, 2, 3, 3)  # (classes, S, 3, 3)
    t = torch.tensor([[0.0, 0.0, 700.0]])
    K = torch.tensor([[[572.0, 0, 320], [0, 572.0, 240], [0, 0, 1]]])
    boxes = torch.tensor([[290.0, 210.0, 351.0, 271.0]])
    z = encode_pose_targets(R, t, K, boxes, cfg)["depth"]
    pred = torch.cat([G.so3_log(R @ S), z[:, None]], 1)  # the symmetric twin of the GT rotation
    labels = torch.tensor([1])
    assert pose_loss(pred, boxes, R, t, K, labels, sym, cfg).item() < 1e-5
    assert pose_loss(pred, boxes, R, t, K, labels, None, cfg).item() > 1.0


def test_training_steps_reduce_the_loss_and_overfit_the_pose():
    torch.manual_seed(0)
    model = build_model(small_fast(), num_classes=2).train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    img, tgt = toy_image(0)
    history = []
    for _ in range(40):
        losses = model([img], [tgt])
        loss = weighted_loss(losses, model.cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append({k: v.item() for k, v in losses.items()} | {"total": loss.item()})
    first = np.mean([h["total"] for h in history[:3]])
    last = np.mean([h["total"] for h in history[-3:]])
    assert last < 0.6 * first
    p0 = np.mean([h["loss_pose"] for h in history[:3]])
    p1 = np.mean([h["loss_pose"] for h in history[-3:]])
    assert p1 < 0.3 * p0, (p0, p1)


def test_images_without_objects_train_and_infer():
    model = build_model(small_fast(), num_classes=2).train()
    empty_img, empty = toy_image(1, with_objects=False)
    img, tgt = toy_image(2)
    losses = model([empty_img, img], [empty, tgt])
    assert set(losses) >= {"loss_classifier", "loss_box_reg", "loss_mask", "loss_pose", "loss_objectness"}
    weighted_loss(losses, model.cfg).backward()
    losses = model([empty_img], [empty])
    assert losses["loss_pose"].item() == 0.0
    weighted_loss(losses, model.cfg).backward()
    model.eval()
    out = model.predict([empty_img], [empty["K"]])[0]
    assert out["R"].shape[1:] == (3, 3) and out["t"].shape[1:] == (3,)


def test_weighted_loss_uses_the_paper_weights():
    # Distinct powers of ten per loss, so a weight applied to the wrong term changes the sum.
    names = ["loss_classifier", "loss_box_reg", "loss_mask", "loss_pose", "loss_objectness", "loss_rpn_box_reg"]
    losses = {k: torch.tensor(10.0 ** i) for i, k in enumerate(names)}
    assert paper_config().loss_weights == (1.0, 1.0, 2.0, 2.0)
    assert weighted_loss(losses, paper_config()).item() == pytest.approx(1 * 1 + 1 * 10 + 2 * 100 + 2 * 1000 + 1e4 + 1e5)
    # Four different weights: a1 L_cls + a2 L_box + a3 L_mask + a4 L_pose, the RPN terms at weight 1.
    cfg = paper_config().replace(loss_weights=(3.0, 5.0, 7.0, 11.0))
    assert weighted_loss(losses, cfg).item() == pytest.approx(3 * 1 + 5 * 10 + 7 * 100 + 11 * 1000 + 1e4 + 1e5)


def test_config_round_trip_and_unknown_preset():
    cfg = fast_config()
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown config preset"):
        get_config("vgg")


def test_overrides_parse_json_or_plain_strings_and_name_what_is_wrong():
    cfg = with_overrides(fast_config(), ['rotation="so3"', "depth=focal", "pose_fc=[64,32]", "beta=2"])
    assert (cfg.rotation, cfg.depth, cfg.pose_fc, cfg.beta, cfg.backbone) == ("so3", "focal", (64, 32), 2, "mobilenet_v2")
    assert with_overrides(fast_config(), []) == fast_config()
    with pytest.raises(InputError, match="'backbone=resnet': backbone must be one of 'vgg16', 'mobilenet_v2'"):
        with_overrides(fast_config(), ["backbone=resnet"])
    with pytest.raises(InputError, match="expected KEY=JSON with KEY one of rotation, depth$"):
        with_overrides(fast_config(), ["fpn=false"], allowed=("rotation", "depth"))
    with pytest.raises(InputError, match="'rotation'"):
        with_overrides(fast_config(), ["rotation"])


@pytest.mark.parametrize("iou, expect", [(None, [1, 2]), (0.7, [1])])
def test_class_agnostic_nms_keeps_one_label_per_box(iou, expect):
    """One proposal scored as two similar classes: per-class NMS keeps both labels, NMS across classes the best."""
    model = build_model(small_fast(class_agnostic_nms=iou), num_classes=2).eval()
    heads = model.roi_heads
    heads.score_thresh = 0.05  # the Predictor's network-level threshold; the config's 0.5 would drop class 2
    proposals = [torch.tensor([[10.0, 10.0, 60.0, 50.0], [100.0, 60.0, 140.0, 110.0]])]
    logits = torch.tensor([[-10.0, 2.0, 1.9], [-10.0, -5.0, 3.0]])  # box 0: class 1 (0.52) vs 2 (0.47); box 1: class 2
    boxes, scores, labels = heads.postprocess_detections(logits, torch.zeros(2, 3 * 4), proposals, [(120, 160)])
    box0 = [lab for b, lab in zip(boxes[0], labels[0].tolist()) if torch.allclose(b, proposals[0][0])]
    assert sorted(box0) == expect
    assert 2 in [lab for b, lab in zip(boxes[0], labels[0].tolist()) if torch.allclose(b, proposals[0][1])]


def test_predictor_overrides_class_agnostic_nms_and_rejects_bad_values(tmp_path):
    from deep6dpose.model.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
    from deep6dpose.errors import InputError
    from deep6dpose.inference.predictor import Predictor

    cfg = small_fast()
    model = build_model(cfg, num_classes=1)
    path = tmp_path / "m.safetensors"
    K = np.array([[500.0, 0, 80], [0, 500.0, 60], [0, 0, 1]])
    save_checkpoint(path, Checkpoint(model.state_dict(), cfg, [(1, "a")], {1: {"diameter": 50.0}}, K, (120, 160)))
    assert Predictor.from_checkpoint(path).model.roi_heads.cfg.class_agnostic_nms is None
    p = Predictor.from_checkpoint(path, class_agnostic_nms=0.6)
    assert p.model.roi_heads.cfg.class_agnostic_nms == 0.6 and p.config.class_agnostic_nms == 0.6
    assert Predictor(load_checkpoint(path), class_agnostic_nms=False).config.class_agnostic_nms is None
    with pytest.raises(InputError, match="class_agnostic_nms"):
        Predictor.from_checkpoint(path, class_agnostic_nms=1.5)


def test_pose_dropout_acts_in_training_only_and_keeps_the_weight_names():
    torch.manual_seed(0)
    plain = PoseHead(8, 14, (8,), (32, 16))
    drop = PoseHead(8, 14, (8,), (32, 16), dropout=0.5)
    assert list(drop.state_dict()) == list(plain.state_dict())  # a warm start may switch it on
    drop.load_state_dict(plain.state_dict())
    x = torch.randn(4, 8, 14, 14)
    plain.eval(), drop.eval()
    assert torch.equal(drop(x), plain(x))  # inference: no dropout
    drop.train()
    a, b = drop(x), drop(x)
    assert not torch.equal(a, b) and (a == 0).float().mean() > 0.2  # about half the last layer's units dropped
    with pytest.raises(InputError, match=r"pose_dropout must be in \[0, 1\), got 1.5"):
        build_model(small_fast(pose_dropout=1.5), num_classes=2)
