"""The bundled objects of assets/objects: BOP layout, deterministic regeneration, real and complete symmetries."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull, cKDTree
from scipy.spatial.distance import pdist

from deep6dpose.data import bop

REPO = Path(__file__).resolve().parents[2]


def _load_script(name: str):
    """A script of ``scripts/`` imported as a module (scripts are not part of the installed package)."""
    spec = importlib.util.spec_from_file_location(f"scripts_{name}", REPO / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (dataclasses look their module up there)
    spec.loader.exec_module(module)
    return module


objects_mod = _load_script("objects")
ASSETS = REPO / "assets" / "objects"

# A rotation S is a symmetry when (almost) every vertex mapped by S lands on a vertex (within 1% of the diameter:
# grids are 1-2.5 mm, so a rotation that is not a grid shift lands at most half a spacing away) of about the
# same colour. The thresholds are far apart: declared symmetries score >= 0.98 on the committed objects, the
# undeclared half turns <= 0.61 (the mostly red toy car end for end; most score < 0.3).
_POS_TOL = 0.01  # fraction of the diameter
_COLOR_TOL = 60  # max channel difference, of 255
_SYMMETRIC = 0.95
_ASYMMETRIC = 0.7


@pytest.fixture(scope="module")
def infos() -> dict[int, dict]:
    return bop.load_models_info(ASSETS / "models_info.json")


@pytest.fixture(scope="module")
def meshes(infos) -> dict[int, bop.Mesh]:
    return {obj_id: bop.load_ply(ASSETS / f"obj_{obj_id:06d}.ply") for obj_id in infos}


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


_TREES: dict[int, cKDTree] = {}


def _match_fraction(mesh: bop.Mesh, R: np.ndarray, t: np.ndarray, diameter: float) -> float:
    """Fraction of vertices that ``x -> R x + t`` maps onto a vertex of the same colour."""
    v = mesh.vertices.astype(np.float64)
    tree = _TREES.get(id(mesh))
    if tree is None:
        tree = _TREES[id(mesh)] = cKDTree(v)
    dist, idx = tree.query(v @ R.T + t, distance_upper_bound=_POS_TOL * diameter)
    idx = np.minimum(idx, len(v) - 1)  # misses come back as len(v) with dist = inf
    dcol = np.abs(mesh.colors[idx].astype(int) - mesh.colors.astype(int)).max(1)
    return float(np.mean((dist < _POS_TOL * diameter) & (dcol < _COLOR_TOL)))


def test_committed_folder_is_a_bop_models_folder(infos):
    plys = sorted(ASSETS.glob("obj_*.ply"))
    assert len(plys) >= 6
    assert [p.name for p in plys] == [f"obj_{i:06d}.ply" for i in sorted(infos)]
    names = [info["name"] for info in infos.values()]
    assert len(set(names)) == len(names) and all(names)
    assert sum(bool(i["symmetries_discrete"]) for i in infos.values()) >= 1
    assert sum(bool(i["symmetries_continuous"]) for i in infos.values()) >= 1
    for p in plys:
        header = p.read_bytes()[:400].split(b"end_header")[0].decode()
        assert "format binary_little_endian" in header
        for prop in ("float x", "float nx", "uchar red", "uchar green", "uchar blue"):
            assert f"property {prop}" in header, (p.name, prop)
        assert "alpha" not in header
        assert p.stat().st_size < 1.55e6, p.name


def test_cli_regenerates_identical_bytes(tmp_path):
    out = tmp_path / "objects"
    objects_mod.main(["--out", str(out)])  # the code path of `python scripts/objects.py --out DIR`
    committed = sorted(p.name for p in ASSETS.iterdir() if p.is_file())
    assert sorted(p.name for p in out.iterdir()) == committed
    for name in committed:
        assert (out / name).read_bytes() == (ASSETS / name).read_bytes(), f"{name} differs from the committed file"


def test_meshes_are_sized_coloured_and_outward(infos, meshes):
    for obj_id, m in meshes.items():
        v = m.vertices.astype(np.float64)
        assert m.colors is not None and m.normals is not None
        assert len(v) < 40000, obj_id
        assert 80.0 <= infos[obj_id]["diameter"] <= 250.0, obj_id
        np.testing.assert_allclose(np.linalg.norm(m.normals, axis=1), 1.0, atol=1e-3)
        # the origin is the bounding-box centre
        np.testing.assert_allclose((v.min(0) + v.max(0)) / 2, 0.0, atol=1e-3)
        # not flat colours: several colours that each cover a real part of the surface, well spread
        _, counts = np.unique(m.colors, axis=0, return_counts=True)
        assert np.sum(counts > 0.02 * len(v)) >= 4 and m.colors.astype(float).std(0).max() > 25, obj_id
        # winding agrees with the stored normals
        f = m.faces
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        assert np.mean(np.einsum("ij,ij->i", fn, m.normals[f].sum(1)) > 0) > 0.999, obj_id
        # and points outward: vertices on the convex hull have normals along the hull's outward facet normals
        hull = ConvexHull(v)
        facet_n = hull.equations[:, :3]
        dots = np.einsum("ijk,ik->ij", m.normals[hull.simplices].astype(float), facet_n)
        # (box corners are shared by faces whose normals are perpendicular to a neighbour facet: dot ~ 0 there)
        assert np.mean(dots > -0.05) > 0.95, obj_id
        # outward winding encloses a positive volume (buried open ends of handles and grips barely change it)
        volume = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0
        bbox_volume = np.prod(np.ptp(v, axis=0))
        assert 0.15 * bbox_volume < volume <= 1.001 * bbox_volume, (obj_id, volume, bbox_volume)


def test_models_info_matches_vertices(infos, meshes):
    for obj_id, m in meshes.items():
        v = m.vertices.astype(np.float64)
        info = infos[obj_id]
        hull_pts = v[ConvexHull(v).vertices]
        assert info["diameter"] == pytest.approx(pdist(hull_pts).max(), rel=2e-3), obj_id
        for k, ax in enumerate("xyz"):
            assert info[f"min_{ax}"] == pytest.approx(v[:, k].min(), abs=1e-3)
            assert info[f"size_{ax}"] == pytest.approx(np.ptp(v[:, k]), abs=1e-3)


def test_declared_symmetries_are_real(infos, meshes):
    rng = np.random.default_rng(0)
    for obj_id, info in infos.items():
        m, d = meshes[obj_id], info["diameter"]
        for S in info["symmetries_discrete"]:
            assert np.allclose(S[:3, :3] @ S[:3, :3].T, np.eye(3), atol=1e-6)
            assert _match_fraction(m, S[:3, :3], S[:3, 3], d) > _SYMMETRIC, obj_id
        for s in info["symmetries_continuous"]:
            for angle in rng.uniform(0.1, 2 * np.pi - 0.1, 3):
                R = _rotation(s["axis"], angle)
                assert _match_fraction(m, R, s["offset"] - R @ s["offset"], d) > _SYMMETRIC, (obj_id, angle)


def _is_declared(info: dict, R: np.ndarray) -> bool:
    """Whether rotation R about the origin is one of the declared symmetries (or in a declared continuous family)."""
    if any(np.allclose(S[:3, :3], R, atol=1e-3) for S in info["symmetries_discrete"]):
        return True
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if np.linalg.norm(axis) < 1e-6:  # a half turn: the axis is the eigenvector of eigenvalue 1
        w, vec = np.linalg.eigh((R + np.eye(3)) / 2)
        axis = vec[:, -1]
    axis /= np.linalg.norm(axis)
    return any(abs(abs(np.dot(axis, s["axis"] / np.linalg.norm(s["axis"]))) - 1) < 1e-3 for s in info["symmetries_continuous"])


def test_no_symmetry_is_left_undeclared(infos, meshes):
    """Half turns about the principal axes of every object are declared or clearly not symmetries."""
    for obj_id, info in infos.items():
        m = meshes[obj_id]
        v = m.vertices.astype(np.float64)
        _, axes = np.linalg.eigh(np.cov(v.T))
        for axis in list(axes.T) + list(np.eye(3)):
            R = _rotation(axis, np.pi)
            if _is_declared(info, R):
                continue
            frac = _match_fraction(m, R, np.zeros(3), info["diameter"])
            assert frac < _ASYMMETRIC, f"obj {obj_id}: half turn about {axis.round(3)} matches {frac:.2f}"


def test_detector_notices_a_missing_declaration():
    """The asymmetry check would catch an undeclared symmetry (the bottle without its declaration)."""
    m = objects_mod.build_object(4)
    mesh = bop.Mesh(m.vertices, m.faces, m.colors, m.normals)
    d = bop.model_info_from_vertices(m.vertices)["diameter"]
    assert _match_fraction(mesh, _rotation([0, 0, 1], np.pi), np.zeros(3), d) > _SYMMETRIC
    assert not _is_declared({"symmetries_discrete": [], "symmetries_continuous": []}, _rotation([0, 0, 1], np.pi))


def test_software_preview_draws_the_object():
    m = objects_mod.build_object(1)
    img = objects_mod.render_preview(m.vertices, m.faces, m.colors, m.normals, objects_mod._look_at_R(-60, 25), 96)
    assert img.shape == (96, 96, 3)
    fg = np.any(img != 235, axis=2)
    assert 0.15 < fg.mean() < 0.9
    assert img[fg].std(0).max() > 20  # shaded and printed, not a silhouette
