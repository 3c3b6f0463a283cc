"""Region-based refinement and verification (deep6dpose.inference.{viewpoints,region,verify}): on OpenGL renders of
bundled objects a perturbed pose comes back, the true one stays, a wrong class scores worse, the viewpoint models
are cached by content, and the Predictor refines with models, refuses without them and keeps unmodelled objects."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from deep6dpose.data.bop import load_ply
from deep6dpose.errors import InputError
from deep6dpose.geometry.symmetry import axis_rotation
from deep6dpose.inference import region, verify, viewpoints
from deep6dpose.metrics import re as rotation_error

pytest.importorskip("moderngl")

ROOT = Path(__file__).resolve().parents[2]
OBJECTS = ROOT / "assets" / "objects"
BUNDLED = ROOT / "assets" / "checkpoints" / "objects.safetensors"
SAMPLE = ROOT / "assets" / "samples" / "test" / "000000" / "rgb" / "000000.jpg"
SAMPLE_2 = ROOT / "assets" / "samples" / "test" / "000000" / "rgb" / "000001.jpg"
K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
H, W = 480, 640


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("viewpoint_cache")


@pytest.fixture(scope="module")
def vms(cache) -> dict[int, viewpoints.ViewpointModel]:
    """Viewpoint models of the cereal box, the duck and the car, with the library's default settings."""
    return {o: viewpoints.load_or_build(OBJECTS / f"obj_{o:06d}.ply", o, cache)[0] for o in (3, 5, 8)}


def _scene(obj: int, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The object rendered by the project's renderer over a blurred-noise background: rgb (H, W, 3), mask, box."""
    from deep6dpose.render.renderer import Light, Renderer

    rng = np.random.default_rng(obj)
    bg = cv2.GaussianBlur((rng.random((H, W, 3)) * 255).astype(np.uint8), (0, 0), 8)
    bg = np.clip((bg.astype(np.float64) - 128) * 4 + 128, 0, 255).astype(np.uint8)
    with Renderer(W, H) as r:
        r.add_mesh(obj, load_ply(OBJECTS / f"obj_{obj:06d}.ply"))
        out = r.render([(obj, R, t)], K, light=Light(direction=(0.3, -0.5, -1.0)))
    mask = out.instance == 0
    rgb = np.where(mask[..., None], out.rgb, bg)
    ys, xs = np.nonzero(mask)
    return rgb, mask, np.array([xs.min(), ys.min(), xs.max(), ys.max()], np.float64)


R_TRUE = axis_rotation(np.array([1.0, 0.3, 0.1]), 2.0)
T_TRUE = np.array([30.0, -20.0, 700.0])


@pytest.mark.parametrize("obj", [3, 5, 8])
def test_a_perturbed_pose_comes_back_and_the_true_pose_stays(obj, vms):
    rgb, mask, box = _scene(obj, R_TRUE, T_TRUE)
    img = region.ColourImage(rgb, region.RegionOptions().bins)
    rng = np.random.default_rng(10 + obj)
    starts_R, starts_t = [R_TRUE], [T_TRUE]
    for k in range(4):  # 10-15 degrees about a random axis, 5-10% in depth, both signs
        axis = rng.normal(size=3)
        R0 = axis_rotation(axis / np.linalg.norm(axis), np.radians(rng.uniform(10, 15))) @ R_TRUE
        starts_R.append(R0)
        starts_t.append(T_TRUE * (1 + (-1) ** k * rng.uniform(0.05, 0.10)))
    R0, t0 = np.stack(starts_R), np.stack(starts_t)
    hist = region.Histograms.from_mask(img, mask, box, len(R0))
    R, t, _ = region.refine_region(img, K, vms[obj], R0, t0, hist, mask=mask)
    for b in range(len(R)):
        assert abs(t[b, 2] - T_TRUE[2]) / T_TRUE[2] < 0.02, f"start {b}: depth {t[b, 2]:.1f} mm"
        assert rotation_error(R[b], R_TRUE) < 3.0, f"start {b}: rotation error {rotation_error(R[b], R_TRUE):.2f}"
    # the true pose stays put (within a fraction of the perturbed starts' errors)
    assert abs(t[0, 2] - T_TRUE[2]) / T_TRUE[2] < 0.01 and rotation_error(R[0], R_TRUE) < 2.0
    assert np.linalg.norm(t[0, :2] - T_TRUE[:2]) < 3.0


def test_hypotheses_in_one_batch_equal_one_at_a_time(vms):
    rgb, mask, box = _scene(8, R_TRUE, T_TRUE)
    img = region.ColourImage(rgb, region.RegionOptions().bins)
    R0 = np.stack([axis_rotation(np.array([0.0, 1.0, 0.0]), 0.2) @ R_TRUE, R_TRUE, R_TRUE])
    t0 = np.stack([T_TRUE, T_TRUE * 1.07, T_TRUE * 0.94])
    hist = region.Histograms.from_mask(img, mask, box, 3)
    Rb, tb, _ = region.refine_region(img, K, vms[8], R0, t0, hist, mask=mask)
    for b in range(3):
        Ri, ti, _ = region.refine_region(img, K, vms[8], R0[b:b + 1], t0[b:b + 1], hist.take([b]), mask=mask)
        assert np.allclose(Ri[0], Rb[b], atol=1e-6) and np.allclose(ti[0], tb[b], atol=1e-4)


def test_a_hypothesis_of_the_wrong_class_scores_worse_than_the_right_one(vms):
    rgb, mask, box = _scene(3, R_TRUE, T_TRUE)
    img = region.ColourImage(rgb, region.RegionOptions().bins)
    opts = verify.VerifyOptions(class_penalty=0.0)  # the network's scores left out: the image alone decides
    hyps = [verify.Hypothesis(8, 0.9, R_TRUE, T_TRUE * 1.03, "regress"),
            verify.Hypothesis(3, 0.9, R_TRUE, T_TRUE * 1.03, "class")]
    v = verify.verify_region(img, K, hyps, vms, mask, box, None, opts)
    assert v is not None and v.hypothesis.obj_id == 3 and v.refined
    right = max(s for _, o, _, s in v.scores if o == 3)
    wrong = max(s for _, o, _, s in v.scores if o == 8)
    assert right > wrong + 0.05
    assert abs(v.t[2] - T_TRUE[2]) / T_TRUE[2] < 0.02


def test_histograms_leave_out_the_mask_rim_and_the_ring_beside_it():
    """A 40 px square mask: red inside, a 5 px green rim, a 3 px yellow ring outside it, blue beyond. Eroding by
    0.15 of the side keeps the rim out of the foreground; a margin of 0.1 keeps the ring out of the background."""
    rgb = np.zeros((100, 100, 3), np.uint8)
    rgb[:] = (0, 0, 255)
    rgb[27:73, 27:73] = (255, 255, 0)  # the ring outside the mask
    rgb[30:70, 30:70] = (0, 255, 0)  # the mask's rim
    rgb[35:65, 35:65] = (255, 0, 0)
    mask = np.zeros((100, 100), bool)
    mask[30:70, 30:70] = True
    box = np.array([30.0, 30.0, 69.0, 69.0])
    img = region.ColourImage(rgb, 4)

    def share(h: np.ndarray, colour: tuple[int, int, int]) -> float:
        return float(h[0, img.index[np.all(rgb == colour, -1)][0]])

    plain = region.Histograms.from_mask(img, mask, box, erode=0.0, margin=0.0)
    tight = region.Histograms.from_mask(img, mask, box, erode=0.15, margin=0.1)
    assert share(plain.fg, (0, 255, 0)) > 0.3 and share(tight.fg, (0, 255, 0)) < 0.01
    assert share(tight.fg, (255, 0, 0)) > 0.97
    assert share(plain.bg, (255, 255, 0)) > 0.05 and share(tight.bg, (255, 255, 0)) < 0.01
    assert np.allclose(tight.fg.sum(), 1.0) and np.allclose(tight.bg.sum(), 1.0)


# -------------------------------------------------------------------------------------------- the cache
def test_the_viewpoint_model_is_built_once_per_model_content(tmp_path, monkeypatch):
    monkeypatch.setattr(viewpoints, "DEFAULT_VIEWS", 42)  # a coarse model: this test is about the cache
    ply = tmp_path / "models" / "obj_000007.ply"
    ply.parent.mkdir()
    shutil.copy(OBJECTS / "obj_000007.ply", ply)
    cache = tmp_path / "cache"
    vm, built = viewpoints.load_or_build(ply, 7, cache)
    assert built and vm.points.shape == (42, viewpoints.DEFAULT_POINTS, 3)
    files = list((cache / "viewpoints").iterdir())
    assert len(files) == 1 and not [f for f in files if f.name.startswith(".")]  # no temporary file left
    again, built = viewpoints.load_or_build(ply, 7, cache)
    assert not built and np.array_equal(again.points, vm.points) and again.key == vm.key
    # another Predictor-like reader of the same folder: the cache, not the renderer
    vms, verts = viewpoints.load_models(ply.parent, [7], cache)
    assert np.array_equal(vms[7].points, vm.points) and len(list((cache / "viewpoints").iterdir())) == 1
    # a changed model file is another content: built anew
    mesh = load_ply(ply)
    from deep6dpose.data.bop import save_ply

    save_ply(ply, mesh.vertices * 1.5, mesh.faces, mesh.colors)
    bigger, built = viewpoints.load_or_build(ply, 7, cache)
    assert built and bigger.key != vm.key and bigger.diameter == pytest.approx(1.5 * vm.diameter, rel=1e-3)
    assert len(list((cache / "viewpoints").iterdir())) == 2


def test_the_default_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("DEEP6DPOSE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert viewpoints.default_cache_dir() == tmp_path / "xdg" / "deep6dpose"
    monkeypatch.setenv("DEEP6DPOSE_CACHE", str(tmp_path / "mine"))
    assert viewpoints.default_cache_dir() == tmp_path / "mine"


# ------------------------------------------------------------------------------------------- Predictor
@pytest.fixture(scope="module")
def predictor(cache, vms):
    from deep6dpose.inference.predictor import Predictor

    return Predictor.from_checkpoint(BUNDLED, viewpoint_cache=cache)


def test_refinement_without_models_or_with_unknown_objects_is_refused_by_name(predictor, tmp_path):
    with pytest.raises(InputError, match=r"refine=True .* needs the objects' models.*models=DIR"):
        predictor(SAMPLE, refine=True)
    with pytest.raises(InputError, match="obj_id 99 unknown to the checkpoint"):
        predictor.set_models({99: OBJECTS / "obj_000001.ply"})
    with pytest.raises(InputError, match="is not a folder"):
        predictor.set_models(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="holds none of the checkpoint's objects"):
        predictor.set_models(tmp_path / "empty")
    with pytest.raises(InputError, match="refine must be"):
        predictor(SAMPLE, refine="colours")
    assert not predictor.viewpoint_models


def test_predictor_refines_with_models_and_unmodelled_objects_keep_the_network_pose(predictor, tmp_path):
    plain = predictor(SAMPLE)
    assert plain and all(d.hypothesis is None and not d.refined for d in plain)
    some = tmp_path / "models"
    some.mkdir()
    for o in (3, 5, 8):  # the three objects the module's viewpoint models cover (read from the cache)
        shutil.copy(OBJECTS / f"obj_{o:06d}.ply", some)
    try:
        assert predictor.set_models(some) == [3, 5, 8]
        refined = predictor(SAMPLE, refine=True)
        again = predictor(SAMPLE)  # the default path stays as it was
        # a batch of images (and so of detections) gives the poses one image at a time gives
        batch = predictor.predict_batch([SAMPLE, SAMPLE_2], refine=True)
        single = [refined, predictor(SAMPLE_2, refine=True)]
    finally:
        predictor.viewpoint_models.clear()
        predictor.object_points.clear()
    assert len(refined) == len(plain) == len(again)
    for p, r, a in zip(plain, refined, again):
        assert np.allclose(p.t, a.t, atol=0.01) and a.hypothesis is None
        if r.obj_id in (3, 5, 8):
            assert r.hypothesis is not None and r.verification is not None
        else:
            assert r.hypothesis is None and not r.refined
            assert r.obj_id == p.obj_id and np.allclose(r.t, p.t, atol=0.01) and np.allclose(r.R, p.R, atol=1e-5)
    assert any(r.refined for r in refined)
    for b, s in zip(batch, single):
        assert len(b) == len(s)
        for x, y in zip(b, s):  # the network's outputs agree up to float rounding, and so do the refinements
            assert x.obj_id == y.obj_id and x.hypothesis == y.hypothesis
            assert np.allclose(x.t, y.t, atol=0.5) and rotation_error(x.R, y.R) < 0.2
