"""The dense-correspondence pose path: symmetric canonical poses, coordinate targets, PnP, the coordinate head."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import random_rotation

from deep6dpose.data.coords import cell_centres, instance_coordinates, model_coordinates, sample_on_boxes
from deep6dpose.data.bop import load_ply
from deep6dpose.inference.pnp import solve_pose
from deep6dpose.geometry.symmetry import axis_rotation, canonical_pose

ROOT = Path(__file__).resolve().parents[2]
OBJECTS = ROOT / "assets" / "objects"
SHARED_LMO = ROOT.parent / "shared" / "data" / "lmo" / "models"




def _rot_err_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


# ----------------------------------------------------------------------------------------------- symmetry
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_canonical_pose_is_the_same_for_equivalent_poses_discrete(seed: int) -> None:
    rng = np.random.default_rng(seed)
    flip = np.eye(4)
    flip[:3, :3] = axis_rotation(np.array([0.0, 0, 1]), np.pi)
    flip[:3, 3] = [2.0, -1.0, 0.0]  # with an offset, as BOP's symmetries may have
    info = {"symmetries_discrete": [flip.reshape(-1).tolist()]}
    R, t = random_rotation(rng), rng.normal(size=3) * 50 + [0, 0, 800]
    R2, t2 = R @ flip[:3, :3], t + R @ flip[:3, 3]  # the same object seen in the equivalent pose
    a, b = canonical_pose(R, t, info), canonical_pose(R2, t2, info)
    assert np.allclose(a[0], b[0], atol=1e-9) and np.allclose(a[1], b[1], atol=1e-9)
    # and it is one of the two
    assert np.allclose(a[0], R) or np.allclose(a[0], R2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_canonical_pose_is_the_same_for_equivalent_poses_continuous(seed: int) -> None:
    rng = np.random.default_rng(seed)
    axis, offset = np.array([0.0, 1.0, 0.0]), np.array([5.0, 0.0, -3.0])
    info = {"symmetries_continuous": [{"axis": axis.tolist(), "offset": offset.tolist()}]}
    R, t = random_rotation(rng), np.array([10.0, -20.0, 700.0])
    Rs = axis_rotation(axis, rng.uniform(0, 2 * np.pi))
    ts = offset - Rs @ offset
    a = canonical_pose(R, t, info)
    b = canonical_pose(R @ Rs, t + R @ ts, info)
    assert np.allclose(a[0], b[0], atol=1e-9) and np.allclose(a[1], b[1], atol=1e-6)
    # the canonical one is at least as close to the identity as any sampled equivalent
    for th in np.linspace(0, 2 * np.pi, 37):
        assert np.trace(a[0]) >= np.trace(R @ axis_rotation(axis, th)) - 1e-9


def test_canonical_pose_without_symmetry_is_the_pose() -> None:
    R, t = random_rotation(np.random.default_rng(3)), np.array([1.0, 2.0, 3.0])
    for info in (None, {}, {"diameter": 100.0}):
        Rc, tc = canonical_pose(R, t, info)
        assert np.array_equal(Rc, R) and np.array_equal(tc, t)


# ----------------------------------------------------------------------------------------------- targets
def test_model_coordinates_back_project_R_X_plus_t() -> None:
    K = np.array([[500.0, 0, 32], [0, 510, 24], [0, 0, 1]])
    R, t = random_rotation(np.random.default_rng(4)), np.array([5.0, -3.0, 400.0])
    X = np.random.default_rng(5).uniform(-30, 30, (50, 3))
    cam = X @ R.T + t
    uv = cam @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    # a depth map with exactly those points at integer pixels: put each point's z where it projects
    depth = np.zeros((48, 64), np.float32)
    pix = np.round(uv).astype(int)
    ok = (pix[:, 0] >= 0) & (pix[:, 0] < 64) & (pix[:, 1] >= 0) & (pix[:, 1] < 48)
    # back-projection is exact for the pixel's own ray: move each point onto the ray of its pixel centre
    for (u, v), p in zip(pix[ok], cam[ok]):
        depth[v, u] = p[2]
    coords = model_coordinates(depth, K, R, t)
    for (u, v) in pix[ok]:
        z = depth[v, u]
        x_cam = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
        assert np.allclose(coords[v, u], R.T @ (x_cam - t), atol=1e-3)
        assert np.allclose(R @ coords[v, u] + t, x_cam, atol=1e-3)  # R X + t back-projected


def test_sample_on_boxes_reads_the_pixel_of_each_cell_centre() -> None:
    coords = np.arange(20 * 30 * 3, dtype=np.float32).reshape(20, 30, 3)
    valid = np.ones((20, 30), bool)
    valid[:, 25:] = False
    box = np.array([[2.0, 3.0, 30.0, 17.0]])
    tgt, ok = sample_on_boxes(coords, valid, box, 7)
    x, y = cell_centres(box, 7)
    for i in range(7):
        for j in range(7):
            u, v = int(np.floor(x[0, j])), int(np.floor(y[0, i]))
            assert np.array_equal(tgt[0, i, j], coords[v, u])
            assert ok[0, i, j] == valid[v, u]
    # cells outside the image are invalid
    tgt, ok = sample_on_boxes(coords, valid, np.array([[-20.0, -20.0, 10.0, 10.0]]), 4)
    assert not ok[0, 0, 0]


# ----------------------------------------------------------------------------------------------- PnP
def _render_case(K: np.ndarray, size: tuple[int, int], R: np.ndarray, t: np.ndarray, obj: int = 1, S: int = 28):
    pytest.importorskip("moderngl")
    from deep6dpose.render.renderer import Renderer

    mesh = load_ply(OBJECTS / f"obj_{obj:06d}.ply")
    H, W = size
    with Renderer(W, H) as r:
        r.add_mesh(obj, mesh)
        out = r.render([(obj, R, t)], K)
    (coords, valid), = instance_coordinates(out.depth, out.instance, K, [(R, t)], [None], [None])
    ys, xs = np.nonzero(valid)
    box = np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], np.float64)
    tgt, ok = sample_on_boxes(coords, valid, box, S)
    return tgt[0], ok[0], box[0]


@pytest.mark.parametrize("K, size", [
    (np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]]), (480, 640)),
    (np.array([[1200.0, 0, 700.0], [0, 1190.0, 380.0], [0, 0, 1]]), (720, 1280)),
    (np.array([[300.0, 0, 160.0], [0, 300.0, 120.0], [0, 0, 1]]), (240, 320)),
])
def test_pnp_from_exact_rendered_coordinates_recovers_the_pose(K: np.ndarray, size: tuple[int, int]) -> None:
    rng = np.random.default_rng(7)
    for _ in range(3):
        R = random_rotation(rng)
        t = np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(500, 900)])
        tgt, ok, box = _render_case(K, size, R, t)
        res = solve_pose(tgt, ok.astype(float), box, K, reprojection_px=1.0)
        assert res.ok and res.inliers >= 0.95 * ok.sum()
        assert np.linalg.norm(res.t - t) < 1.0  # mm
        assert _rot_err_deg(res.R, R) < 0.1  # deg


def test_pnp_with_too_few_points_fails() -> None:
    K = np.array([[572.0, 0, 320], [0, 573, 240], [0, 0, 1]])
    coords = np.zeros((28, 28, 3))
    mask = np.zeros((28, 28))
    mask[0, :5] = 1.0  # 5 cells
    res = solve_pose(coords, mask, np.array([0.0, 0.0, 28.0, 28.0]), K)
    assert not res.ok and res.R is None and res.points == 5


# ----------------------------------------------------------------------------------------------- network + Predictor
SAMPLE = ROOT / "assets" / "samples" / "test" / "000000" / "rgb" / "000000.jpg"
BUNDLED = ROOT / "assets" / "checkpoints" / "objects.safetensors"


def _old_checkpoint():
    """The bundled objects checkpoint as it was before it had a coordinate head (its other weights and config)."""
    from deep6dpose.model.checkpoint import load_checkpoint
    from deep6dpose.training.coords_stage import COORDS_PREFIXES

    base = load_checkpoint(BUNDLED)
    return dataclasses.replace(
        base, state_dict={k: v for k, v in base.state_dict.items() if not k.startswith(COORDS_PREFIXES)},
        config=base.config.replace(coords_head=False, coords_context=False, pose_source="regress"))


def _coords_checkpoint(min_inliers: int | None = None):
    """The bundled objects checkpoint with a new coordinate head added as coords_stage starts it (untrained)."""
    from deep6dpose.model.checkpoint import Checkpoint
    from deep6dpose.training.coords_stage import COORDS_PREFIXES, coords_network

    base = _old_checkpoint()
    cfg = base.config.replace(coords_head=True, coords_layers=tuple(base.config.mask_layers),
                              coords_upsample=base.config.mask_upsample, pose_source="pnp")
    if min_inliers is not None:
        cfg = cfg.replace(pnp_min_inliers=min_inliers)
    model = coords_network(base, cfg)
    state = dict(base.state_dict)
    state.update({k: v for k, v in model.state_dict().items() if k.startswith(COORDS_PREFIXES)})
    return Checkpoint(state_dict=state, config=cfg, classes=base.classes, models_info=base.models_info, K=base.K,
                      image_size=base.image_size, summary=base.summary)


def test_coords_head_output_shapes() -> None:
    from deep6dpose.model.network import build_model

    cfg = _coords_checkpoint().config.replace(backbone_weights=None)
    model = build_model(cfg, num_classes=8).eval()
    heads = model.roi_heads
    feats = torch.rand(5, 128, 14, 14)
    labels = torch.tensor([1, 2, 3, 8, 1])
    out = heads.coords_predictor(heads.coords_head(feats), labels)
    assert out.shape == (5, 3, 28, 28)
    mm = heads.coords_predictor.to_model_frame(out, labels)
    assert mm.shape == (5, 28, 28, 3)
    assert torch.allclose(heads.coords_predictor.normalise(mm, labels), out, atol=1e-5)


def test_the_global_context_starts_as_no_change() -> None:
    from deep6dpose.model.network import CoordsPredictor

    torch.manual_seed(0)
    plain = CoordsPredictor(128, 128, 9, 2, True, context=False)
    ctx = CoordsPredictor(128, 128, 9, 2, True, context=True)
    missing = ctx.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("context.") for k in missing)
    x, labels = torch.rand(3, 128, 14, 14), torch.tensor([1, 4, 8])
    assert torch.allclose(plain(x, labels), ctx(x, labels), atol=1e-6)
    # and it trains: the gradient reaches its last layer
    ctx(x, labels).sum().backward()
    assert ctx.context[-1].weight.grad is not None and ctx.context[-1].weight.grad.abs().sum() > 0


def test_checkpoint_round_trip_with_the_coords_head(tmp_path: Path) -> None:
    from deep6dpose.model.checkpoint import load_checkpoint, save_checkpoint
    from deep6dpose.inference.predictor import Predictor

    ckpt = _coords_checkpoint()
    save_checkpoint(tmp_path / "c.safetensors", ckpt)
    back = load_checkpoint(tmp_path / "c.safetensors")
    assert back.config.coords_head and back.config.pose_source == "pnp"
    assert any(k.startswith("roi_heads.coords_predictor.") for k in back.state_dict)
    # the extents (buffers) travel with the weights
    size = back.state_dict["roi_heads.coords_predictor.size"].float()
    assert float(size[1:].min()) > 1.0
    p = Predictor(back)
    dets = p(SAMPLE)
    assert dets and all(d.coords is not None and d.coords.shape == (28, 28, 3) for d in dets)
    assert all(d.coords_mask is not None and d.coords_mask.shape == (28, 28) for d in dets)


def test_old_checkpoint_without_the_head_loads_and_regresses(tmp_path: Path) -> None:
    from deep6dpose.model.checkpoint import save_checkpoint
    from deep6dpose.inference.predictor import Predictor

    old = _old_checkpoint()
    cfg = old.config.to_dict()
    for f in ("coords_head", "coords_layers", "coords_upsample", "coords_class_specific", "coords_context",
              "coords_weight", "pose_source", "pnp_min_inliers", "pnp_min_inlier_ratio", "pnp_reprojection_px"):
        cfg.pop(f)  # a file written before these fields existed
    from deep6dpose.model.config import ModelConfig

    old = dataclasses.replace(old, config=ModelConfig.from_dict(cfg))
    save_checkpoint(tmp_path / "old.safetensors", old)
    p = Predictor.from_checkpoint(tmp_path / "old.safetensors")
    assert not p.config.coords_head and p.pose_source == "regress"
    dets = p(SAMPLE)
    assert dets and all(d.pose_source == "regress" and d.coords is None and d.inliers == 0 for d in dets)
    with pytest.raises(ValueError, match="coordinate head"):
        Predictor.from_checkpoint(tmp_path / "old.safetensors", pose_source="pnp")
    # the bundled checkpoint has a head, regresses by default (chosen on validation renders) and can use PnP
    bundled = Predictor.from_checkpoint(BUNDLED)
    assert bundled.config.coords_head and bundled.pose_source == "regress"
    pnp = Predictor.from_checkpoint(BUNDLED, pose_source="pnp")(SAMPLE)
    assert pnp and all(d.coords is not None for d in pnp)
    assert any(d.pose_source == "pnp" and d.inliers > 0 for d in pnp)


def test_too_few_inliers_fall_back_to_the_regressed_pose() -> None:
    from deep6dpose.inference.predictor import Predictor

    regress = Predictor(_old_checkpoint())(SAMPLE)
    # an untrained head predicts every object's centre everywhere: no pose has enough inliers
    for ckpt in (_coords_checkpoint(), _coords_checkpoint(min_inliers=100000)):
        dets = Predictor(ckpt)(SAMPLE)
        assert len(dets) == len(regress)
        for d, r in zip(dets, regress):
            assert d.pose_source == "regress"
            assert np.allclose(d.R, r.R, atol=1e-4) and np.allclose(d.t, r.t, atol=1e-2)


def test_pnp_poses_when_the_head_is_right(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the coordinate output replaced by exact coordinates of a known pose, the Predictor reports that pose."""
    from deep6dpose.inference.predictor import Predictor

    p = Predictor(_coords_checkpoint())
    R_true = axis_rotation(np.array([1.0, 0.2, 0.0]), 0.7)
    t_true = np.array([20.0, -10.0, 700.0])
    original = p.model.predict

    def predict(images, Ks, **kw):
        outs = original(images, Ks, **kw)
        for o in outs:  # the coordinates are over the boxes in the network's pixels, with its K
            Kn = o["net_K"].numpy().astype(np.float64)
            for j, box in enumerate(o["net_boxes"].numpy()):
                S = o["coords"].shape[1]
                x, y = cell_centres(box[None].astype(np.float64), S)
                u, v = np.meshgrid(np.floor(x[0]), np.floor(y[0]))
                z = 700.0 + 0.3 * (u - Kn[0, 2])
                cam = np.stack([(u - Kn[0, 2]) / Kn[0, 0] * z, (v - Kn[1, 2]) / Kn[1, 1] * z, z], -1)
                o["coords"][j] = torch.from_numpy(((cam - t_true) @ R_true).astype(np.float32))
                o["coords_mask"][j] = 1.0
        return outs

    monkeypatch.setattr(p.model, "predict", predict)
    dets = p(SAMPLE)
    assert dets
    for d in dets:
        assert d.pose_source == "pnp" and d.inliers >= 700
        assert np.linalg.norm(d.t - t_true) < 1.0 and _rot_err_deg(d.R, R_true) < 0.1


def test_an_odd_first_image_does_not_change_later_detections() -> None:
    """RoI pooler scales are fixed when the model is built, not inferred from the first image."""
    from deep6dpose.inference.predictor import Predictor

    fresh = Predictor.from_checkpoint(BUNDLED)(SAMPLE)
    p = Predictor.from_checkpoint(BUNDLED)
    for size in ((33, 640), (40, 640), (640, 33)):
        p(np.zeros((*size, 3), np.uint8) + 127)
    again = p(SAMPLE)
    assert len(fresh) >= 3 and len(again) == len(fresh)
    for a, b in zip(fresh, again):
        assert a.obj_id == b.obj_id and np.allclose(a.box, b.box, atol=1e-3)
        assert np.allclose(a.t, b.t, atol=1e-3)


def test_draw_coords_colours_the_mask_by_model_coordinates() -> None:
    from deep6dpose.structures import Detection
    from deep6dpose.viz.overlay import coords_colours, draw_coords

    info = {"min_x": -10.0, "min_y": -20.0, "min_z": -5.0, "size_x": 20.0, "size_y": 40.0, "size_z": 10.0}
    g = np.linspace(-10, 10, 28)
    coords = np.stack([np.tile(g, (28, 1)), np.zeros((28, 28)), np.full((28, 28), 5.0)], -1)
    mask = np.zeros((100, 120), bool)
    mask[20:76, 30:86] = True
    det = Detection(obj_id=3, name="x", score=0.9, box=np.array([30.0, 20.0, 86.0, 76.0]), mask=mask,
                    R=np.eye(3), t=np.array([0, 0, 500.0]), coords=coords, coords_mask=np.ones((28, 28)))
    img = np.full((100, 120, 3), 40, np.uint8)
    out = draw_coords(img, [det], {3: info}, alpha=1.0)
    assert np.array_equal(out[~mask], img[~mask])  # nothing outside the mask
    left, right = out[48, 31], out[48, 84]
    assert left[0] < 20 and right[0] > 235  # x from min to max: red from 0 to 255
    assert abs(int(left[1]) - 127) <= 1 and left[2] == 255  # y at the centre, z at its max
    assert np.array_equal(coords_colours(np.array([-10.0, 20.0, -5.0]), info), [0, 255, 0])
    # a detection without a map is left out
    det.coords = None
    assert np.array_equal(draw_coords(img, [det], {3: info}), img)
