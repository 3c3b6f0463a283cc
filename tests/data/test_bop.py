"""Tests of deep6dpose.data.bop: models, BOP JSON files, masks, symmetries, BOPDataset."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.distance import pdist

from deep6dpose.data import bop
from deep6dpose.errors import BOPFormatError
from deep6dpose.geometry import so3_exp
from bop_writer import SceneWriter

from conftest import cube_mesh, rot


# ------------------------------------------------------------------------------------------------ models


def test_ply_round_trip_with_colors_and_normals(tmp_path):
    v, f = cube_mesh(40.0)
    colors = (np.arange(24).reshape(8, 3) * 10).astype(np.uint8)
    normals = (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)
    bop.save_ply(tmp_path / "m.ply", v, f, colors=colors, normals=normals)
    assert (tmp_path / "m.ply").read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    m = bop.load_ply(tmp_path / "m.ply")
    assert m.vertices.dtype == np.float32 and m.faces.dtype == np.int32
    np.testing.assert_array_equal(m.vertices, v.astype(np.float32))
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_array_equal(m.colors, colors)
    np.testing.assert_allclose(m.normals, normals)
    assert [p.name for p in tmp_path.iterdir()] == ["m.ply"]  # the atomic write left no temporary file


def test_ply_without_colors_or_normals(tmp_path):
    v, f = cube_mesh(10.0)
    bop.save_ply(tmp_path / "m.ply", v, f)
    m = bop.load_ply(tmp_path / "m.ply")
    assert m.colors is None and m.normals is None and m.vertices.shape == (8, 3)


def test_load_ply_errors(tmp_path):
    with pytest.raises(BOPFormatError, match="nope.ply: model file not found"):
        bop.load_ply(tmp_path / "nope.ply")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\ngarbage\n")
    with pytest.raises(BOPFormatError, match="bad.ply"):
        bop.load_ply(tmp_path / "bad.ply")


def test_model_info_from_vertices_matches_brute_force():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(800, 3)) * [30.0, 10.0, 5.0] + [3.0, -2.0, 1.0]
    info = bop.model_info_from_vertices(pts)
    assert info["diameter"] == pytest.approx(pdist(pts).max())
    assert info["min_x"] == pytest.approx(pts[:, 0].min())
    assert info["size_z"] == pytest.approx(np.ptp(pts[:, 2]))
    v, _ = cube_mesh(40.0)
    assert bop.model_info_from_vertices(v)["diameter"] == pytest.approx(40.0 * np.sqrt(3))
    flat = np.array([[0, 0, 0], [3, 0, 0], [0, 4, 0], [1, 1, 0]], float)  # no 3D hull
    assert bop.model_info_from_vertices(flat)["diameter"] == pytest.approx(5.0)


def test_models_info_round_trip(tmp_path):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot("z", 180), [0.5, 0.0, -1.0]
    infos = {
        3: {**bop.model_info_from_vertices(cube_mesh(20)[0]), "name": "box", "symmetries_discrete": [T]},
        1: {"diameter": 50.0, "symmetries_continuous": [{"axis": np.array([0, 0, 1.0]), "offset": np.array([0, 1.0, 0])}]},
    }
    bop.save_models_info(tmp_path / "models_info.json", infos)
    text = (tmp_path / "models_info.json").read_text()
    assert text.splitlines()[1].startswith('  "1": ')  # one entry per line, obj_ids in numeric order
    back = bop.load_models_info(tmp_path / "models_info.json")
    assert sorted(back) == [1, 3] and back[3]["name"] == "box" and "name" not in back[1]
    np.testing.assert_allclose(back[3]["symmetries_discrete"][0], T)
    assert back[3]["diameter"] == pytest.approx(infos[3]["diameter"])
    np.testing.assert_allclose(back[1]["symmetries_continuous"][0]["offset"], [0, 1, 0])
    assert back[1]["symmetries_discrete"] == []


# ------------------------------------------------------------------------------------------------ symmetries


def test_symmetry_transformations_discrete_and_identity():
    v, _ = cube_mesh(24.0)
    T = np.eye(4)
    T[:3, :3] = rot("z", 90)
    info = {**bop.model_info_from_vertices(v), "symmetries_discrete": [T]}
    syms = bop.symmetry_transformations(info)
    assert len(syms) == 2
    np.testing.assert_allclose(syms[0][0], np.eye(3))
    np.testing.assert_allclose(syms[0][1], 0)
    for R, t in syms:  # every symmetry maps the cube's vertex set onto itself
        moved = v @ R.T + t
        assert np.abs(moved[:, None] - v[None]).max(-1).min(1).max() < 1e-9
    assert len(bop.symmetry_transformations({"diameter": 10.0})) == 1


def test_symmetry_transformations_continuous_step_bound():
    d, step = 100.0, 0.01
    offset = np.array([5.0, -3.0, 0.0])
    info = {"diameter": d, "symmetries_continuous": [{"axis": np.array([0, 0, 2.0]), "offset": offset}]}
    syms = bop.symmetry_transformations(info, max_sym_disc_step=step)
    assert len(syms) == int(np.ceil(np.pi / step))
    # points on a circle of radius d/2 about the axis: consecutive steps move each by at most step * d
    a = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    pts = offset + np.stack([d / 2 * np.cos(a), d / 2 * np.sin(a), np.full_like(a, 7.0)], 1)
    moved = [pts @ R.T + t for R, t in syms]
    gaps = [np.linalg.norm(moved[k + 1] - moved[k], axis=1).max() for k in range(len(moved) - 1)]
    assert max(gaps) <= step * d + 1e-9
    np.testing.assert_allclose(moved[0], pts, atol=1e-9)  # identity first
    axis_pt = offset + [0, 0, 42.0]  # points on the axis do not move
    for R, t in syms[::37]:
        np.testing.assert_allclose(R @ axis_pt + t, axis_pt, atol=1e-9)
    # discrete x continuous: a 180 deg flip about x combined with the continuous z symmetry
    T = np.eye(4)
    T[:3, :3] = rot("x", 180)
    info["symmetries_discrete"] = [T]
    assert len(bop.symmetry_transformations(info, max_sym_disc_step=0.1)) == 2 * int(np.ceil(np.pi / 0.1))


# ------------------------------------------------------------------------------------------------ round trips


def test_scene_round_trip(tiny_bop):
    ds = bop.BOPDataset(tiny_bop.root)
    assert ds.split_dir == tiny_bop.split_dir
    assert ds.images == [(0, 0), (0, 4), (0, 7)]
    assert ds.obj_ids == [1, 2, 3] and ds.num_instances == 8
    np.testing.assert_allclose(ds.camera["K"], tiny_bop.images[0]["K"])
    for i, (_, im_id) in enumerate(ds.images):
        ref = tiny_bop.images[im_id]
        np.testing.assert_array_equal(ds.rgb(i), ref["rgb"])
        np.testing.assert_array_equal(ds.K(i), ref["K"])
        gts = ds.gt(i)
        assert [g.obj_id for g in gts] == [e["obj_id"] for e in ref["instances"]]
        for g, e, m_full, m_vis in zip(gts, ref["instances"], ref["masks"], ref["masks_visib"]):
            np.testing.assert_array_equal(g.R, e["cam_R_m2c"])  # full float64 precision survives JSON
            np.testing.assert_array_equal(g.t, e["cam_t_m2c"])
            np.testing.assert_array_equal(g.mask_visib, m_vis)
            np.testing.assert_array_equal(ds.mask(i, g.gt_id), m_full)
            assert g.visib_fract == pytest.approx(m_vis.sum() / m_full.sum())
            if m_vis.any():
                ys, xs = np.nonzero(m_vis)
                np.testing.assert_array_equal(g.box, [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
            else:
                np.testing.assert_array_equal(g.box, 0)
        infos = ds.gt_info(i)
        for info, m_full, m_vis in zip(infos, ref["masks"], ref["masks_visib"]):
            assert info["px_count_all"] == m_full.sum() and info["px_count_visib"] == m_vis.sum()
            np.testing.assert_array_equal(info["bbox_obj"], bop.mask_to_bbox_xywh(m_full))
    assert ds.model(2).vertices.shape == (8, 3)
    np.testing.assert_allclose(ds.model(2).vertices, cube_mesh(30.0)[0])
    assert ds.names[1] == "obj_000001"  # no names in models_info, not a known dataset
    assert len(bop.symmetry_transformations(ds.models_info[3])) == 2


def test_bop_json_is_one_entry_per_line(tiny_bop):
    lines = (tiny_bop.split_dir / "000000" / "scene_gt.json").read_text().splitlines()
    assert lines[0] == "{" and lines[-1] == "}" and len(lines) == 2 + 3
    assert all(re.match(r'  "\d+": \[', ln) for ln in lines[1:-1])
    json.loads("\n".join(lines))


def test_dataset_path_resolution(tiny_bop, tmp_path):
    assert bop.BOPDataset(tiny_bop.split_dir).images == bop.BOPDataset(tiny_bop.root, split="train").images
    assert bop.BOPDataset(tiny_bop.split_dir).models_info.keys() == {1, 2, 3}  # models found next to the split
    # a second split makes the root ambiguous
    w = SceneWriter(tiny_bop.root / "val", 1)
    w.add_image(0, tiny_bop.images[0]["rgb"], tiny_bop.images[0]["K"], tiny_bop.images[0]["instances"])
    w.flush()
    with pytest.raises(BOPFormatError, match=r"several splits \['train', 'val'\]"):
        bop.BOPDataset(tiny_bop.root)
    assert len(bop.BOPDataset(tiny_bop.root, split="val")) == 1
    with pytest.raises(BOPFormatError, match="split 'test' not found"):
        bop.BOPDataset(tiny_bop.root, split="test")
    with pytest.raises(BOPFormatError, match="neither a BOP split folder"):
        bop.BOPDataset(tmp_path)
    # models= given as a loaded dict works without a models folder
    ds = bop.BOPDataset(tiny_bop.split_dir, models=bop.load_models_info(tiny_bop.root / "models" / "models_info.json"))
    assert ds.obj_ids == [1, 2, 3]


def test_scene_writer_resume_and_visibility(tiny_bop):
    scene_dir = tiny_bop.split_dir / "000000"
    ref = tiny_bop.images[4]
    w = SceneWriter(tiny_bop.split_dir, 0, image_ext=".jpg")
    assert w.im_ids == {0, 4, 7}  # resumed from the existing JSON
    w.add_image(9, ref["rgb"], ref["K"], ref["instances"], masks=ref["masks"], masks_visib=ref["masks_visib"])
    assert (scene_dir / "rgb" / "000009.jpg").is_file() and (scene_dir / "mask_visib" / "000009_000002.png").is_file()
    assert "9" not in json.loads((scene_dir / "scene_gt.json").read_text())  # JSON only at flush
    assert len(bop.BOPDataset(tiny_bop.root)) == 3
    w.flush()
    ds = bop.BOPDataset(tiny_bop.root)
    assert ds.images[-1] == (0, 9) and len(ds) == 4
    i = ds.images.index((0, 9))
    assert ds.image_path(i).suffix == ".jpg" and ds.rgb(i).shape == ref["rgb"].shape
    np.testing.assert_array_equal(ds.gt(i)[1].t, ref["instances"][1]["cam_t_m2c"])
    assert not list(scene_dir.glob(".*.tmp")) and not list((scene_dir / "rgb").glob(".*"))


def test_gray_images_load_as_rgb(tiny_bop):
    scene = tiny_bop.split_dir / "000000"
    for p in (scene / "rgb").iterdir():
        gray = bop.load_image(p)[:, :, 0]
        (scene / "gray").mkdir(exist_ok=True)
        import cv2

        cv2.imwrite(str(scene / "gray" / p.name), gray)
        p.unlink()
    ds = bop.BOPDataset(tiny_bop.root)
    im = ds.rgb(0)
    assert im.shape == (120, 160, 3) and im.dtype == np.uint8
    np.testing.assert_array_equal(im[..., 0], im[..., 2])


@settings(max_examples=15, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 999999), st.integers(1, 30),
                          st.lists(st.floats(-3.14, 3.14), min_size=3, max_size=3),
                          st.lists(st.floats(-2000, 2000), min_size=2, max_size=2), st.floats(50, 5000)),
                min_size=1, max_size=6))
def test_scene_gt_json_round_trip_property(tmp_path_factory, rows):
    path = tmp_path_factory.mktemp("gt") / "scene_gt.json"
    scene_gt: dict[int, list[dict]] = {}
    for im_id, obj_id, r, txy, tz in rows:
        R = so3_exp(np.array(r))
        scene_gt.setdefault(im_id, []).append({"obj_id": obj_id, "cam_R_m2c": R, "cam_t_m2c": np.array([*txy, tz])})
    bop.save_scene_gt(path, scene_gt)
    back = bop.load_scene_gt(path)
    assert back.keys() == scene_gt.keys()
    for im_id, insts in scene_gt.items():
        assert [e["obj_id"] for e in back[im_id]] == [e["obj_id"] for e in insts]
        for a, b in zip(back[im_id], insts):
            np.testing.assert_array_equal(a["cam_R_m2c"], b["cam_R_m2c"])
            np.testing.assert_array_equal(a["cam_t_m2c"], b["cam_t_m2c"])


def test_scene_camera_and_gt_info_round_trip(tmp_path):
    K = np.array([[500.0, 0, 320.25], [0, 501.5, 240.125], [0, 0, 1]])
    cams = {3: {"cam_K": K, "depth_scale": 0.1, "cam_R_w2c": rot("y", 10), "cam_t_w2c": np.array([1.0, 2, 3])},
            1: {"cam_K": K, "depth_scale": 1.0}}
    bop.save_scene_camera(tmp_path / "scene_camera.json", cams)
    back = bop.load_scene_camera(tmp_path / "scene_camera.json")
    np.testing.assert_array_equal(back[3]["cam_K"], K)
    np.testing.assert_array_equal(back[3]["cam_R_w2c"], cams[3]["cam_R_w2c"])
    assert back[3]["depth_scale"] == 0.1 and "cam_R_w2c" not in back[1]
    info = {5: [{"bbox_obj": [1, 2, 3, 4], "bbox_visib": [-1, -1, -1, -1], "px_count_all": 10, "px_count_valid": 9,
                 "px_count_visib": 0, "visib_fract": 0.0}]}
    bop.save_scene_gt_info(tmp_path / "scene_gt_info.json", info)
    got = bop.load_scene_gt_info(tmp_path / "scene_gt_info.json")[5][0]
    assert got["bbox_obj"].tolist() == [1, 2, 3, 4] and got["px_count_valid"] == 9 and got["visib_fract"] == 0.0


def test_mask_save_load(tmp_path):
    m = np.zeros((5, 7), bool)
    m[1:3, 2:6] = True
    bop.save_mask(tmp_path / "m.png", m)
    import cv2

    raw = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint8 and set(np.unique(raw)) == {0, 255}
    np.testing.assert_array_equal(bop.load_mask(tmp_path / "m.png"), m)


# ------------------------------------------------------------------------------------------------ validation


def _edit_json(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def _set_gt(im_id: str, gt_id: int, key: str, value):
    def fn(d):
        if value is None:
            del d[im_id][gt_id][key]
        else:
            d[im_id][gt_id][key] = value
    return fn


MALFORMED = [
    ("scene_gt.json", None, r"scene_gt\.json: not valid JSON"),
    ("scene_gt.json", _set_gt("4", 1, "cam_t_m2c", None), r"scene_gt\.json: im_id 4, gt 1, missing key 'cam_t_m2c'"),
    ("scene_gt.json", _set_gt("4", 2, "cam_R_m2c", [1, 0, 0, 0, 1, 0]),
     r"scene_gt\.json: im_id 4, gt 2, cam_R_m2c must have 9 values, got 6"),
    ("scene_gt.json", _set_gt("7", 0, "cam_t_m2c", [0.0, float("nan"), 400.0]),
     r"scene_gt\.json: im_id 7, gt 0, cam_t_m2c must be finite"),
    ("scene_gt.json", _set_gt("0", 1, "cam_R_m2c", [1.1, 0, 0, 0, 1, 0, 0, 0, 1]),
     r"scene_gt\.json: im_id 0, gt 1: cam_R_m2c is not a rotation"),
    ("scene_gt.json", _set_gt("0", 1, "cam_R_m2c", [1, 0, 0, 0, 1, 0, 0, 0, -1]),
     r"scene_gt\.json: im_id 0, gt 1: cam_R_m2c is not a rotation"),  # a reflection
    ("scene_gt.json", lambda d: [e.update(cam_t_m2c=[v / 1000 for v in e["cam_t_m2c"]]) for l in d.values() for e in l],
     r"scene_gt\.json: cam_t_m2c looks like metres .* millimetres"),
    ("scene_gt.json", _set_gt("7", 1, "obj_id", 99), r"scene_gt\.json: im_id 7, gt 1: obj_id 99 is not in models_info"),
    ("scene_gt.json", lambda d: d.update({"x": []}), r"scene_gt\.json: key 'x' is not an integer im_id"),
    ("scene_camera.json", lambda d: d["4"].update(cam_K=[1, 2, 3]), r"scene_camera\.json: im_id 4, cam_K must have 9 values, got 3"),
    ("scene_camera.json", lambda d: d["4"].update(cam_K=[0, 0, 1, 0, 1, 1, 0, 0, 1]),
     r"scene_camera\.json: im_id 4, cam_K must have positive focal lengths"),
    ("scene_camera.json", lambda d: d.pop("7"), r"scene_camera\.json: im_id 7 \(in scene_gt\.json\) is missing"),
    ("scene_gt_info.json", lambda d: d["0"][2].update(bbox_visib=[1, 2, 3]),
     r"scene_gt_info\.json: im_id 0, gt 2, bbox_visib must have 4 values, got 3"),
    ("scene_gt_info.json", lambda d: d["0"][2].pop("visib_fract"), r"scene_gt_info\.json: im_id 0, gt 2, missing key 'visib_fract'"),
    ("scene_gt_info.json", lambda d: d["0"].pop(), r"scene_gt_info\.json: im_id 0 has 2 entries, scene_gt\.json has 3"),
    ("camera.json", lambda d: d.pop("fx"), r"camera\.json: missing key 'fx'"),
    ("camera.json", lambda d: d.update(height=float("inf")), r"camera\.json: height must be finite"),
    ("camera.json", lambda d: d.update(width=1e30),
     r"camera\.json: width must be an integer number of pixels in \[1, 65536\], got 1e\+30"),
    ("camera.json", lambda d: d.update(height=480.5), r"camera\.json: height must be an integer number of pixels"),
    ("camera.json", lambda d: d.update(fx=1e30), r"camera\.json: camera focal lengths must be between 1 and 1e\+06 px"),
    ("scene_camera.json", lambda d: d["4"].update(cam_K=[1e30, 0, 320, 0, 500, 240, 0, 0, 1]),
     r"scene_camera\.json: im_id 4, cam_K focal lengths must be between 1 and 1e\+06 px, got fx=1e\+30"),
    ("scene_camera.json", lambda d: d["4"].update(cam_K=[500, 0, 320, 0, 1e-30, 240, 0, 0, 1]),
     r"scene_camera\.json: im_id 4, cam_K focal lengths must be between 1 and 1e\+06 px, got fx=500, fy=1e-30"),
    ("models/models_info.json", lambda d: d["2"].pop("diameter"), r"models_info\.json: obj_id 2, missing key 'diameter'"),
    ("models/models_info.json", lambda d: d["3"].update(symmetries_discrete=[[1, 0, 0]]),
     r"models_info\.json: obj_id 3, symmetries_discrete\[0\] must have 16 values, got 3"),
    ("models/models_info.json", lambda d: d["2"].update(symmetries_continuous=[{"offset": [0, 0, 0]}]),
     r"models_info\.json: obj_id 2, symmetries_continuous\[0\], missing key 'axis'"),
]


@pytest.mark.parametrize("file,edit,message", MALFORMED, ids=[m[2][:48] for m in MALFORMED])
def test_malformed_files_raise_bop_format_error(tiny_bop, file, edit, message):
    path = (tiny_bop.root / file) if file in ("camera.json", "models/models_info.json") else tiny_bop.split_dir / "000000" / file
    if edit is None:
        path.write_text(path.read_text()[:-20])
    else:
        _edit_json(path, edit)
    with pytest.raises(BOPFormatError, match=message):
        bop.BOPDataset(tiny_bop.root)


DEEP = 100_000  # levels of nesting: far beyond Python's recursion limit


@pytest.mark.parametrize("file", ["scene_gt.json", "scene_camera.json", "scene_gt_info.json", "camera.json",
                                  "models/models_info.json"])
@pytest.mark.parametrize("opener", ["[", '{"0": ['])
def test_deeply_nested_json_is_refused_by_name(tiny_bop, file, opener):
    path = (tiny_bop.root / file) if file in ("camera.json", "models/models_info.json") else tiny_bop.split_dir / "000000" / file
    path.write_text("[" * DEEP + "]" * DEEP if opener == "[" else '{"0": ' + "[" * DEEP + "]" * DEEP + "}")
    with pytest.raises(BOPFormatError, match=r"JSON nested too deeply") as e:
        bop.BOPDataset(tiny_bop.root)
    assert str(e.value).startswith(str(path))
    with pytest.raises(BOPFormatError, match="nested too deeply"):
        bop.load_json(path)


def test_unusable_dataset_paths_get_messages(tiny_bop, tmp_path, monkeypatch):
    with pytest.raises(BOPFormatError, match=r"~nosuchuser_d6d/data: cannot expand '~nosuchuser_d6d': no such user"):
        bop.BOPDataset("~nosuchuser_d6d/data")
    long_name = tmp_path / ("d" * 300)
    with pytest.raises(BOPFormatError, match=r"a file or folder name of 300 bytes is too long \(the file system allows 255\)"):
        bop.BOPDataset(long_name)
    with pytest.raises(BOPFormatError, match="too long"):
        bop.BOPDataset(tiny_bop.root, models=long_name)
    with pytest.raises(BOPFormatError, match="too long"):
        bop.load_scene_gt(long_name / "scene_gt.json")
    with pytest.raises(BOPFormatError, match="path too long"):
        bop.BOPDataset("/".join(["x" * 200] * 30))
    with pytest.raises(BOPFormatError, match="NUL byte"):
        bop.BOPDataset(str(tiny_bop.root) + "\x00x")
    monkeypatch.setenv("HOME", str(tiny_bop.root.parent))  # "~/..." is expanded
    assert len(bop.BOPDataset(f"~/{tiny_bop.root.name}")) == len(bop.BOPDataset(tiny_bop.root))


def test_missing_image_and_mask_files(tiny_bop):
    scene = tiny_bop.split_dir / "000000"
    (scene / "mask_visib" / "000004_000001.png").unlink()
    with pytest.raises(BOPFormatError, match=r"mask_visib/000004_000001\.png: mask file not found \(im_id 4, gt 1\)"):
        bop.BOPDataset(tiny_bop.root)
    bop.save_mask(scene / "mask_visib" / "000004_000001.png", tiny_bop.images[4]["masks_visib"][1])
    assert len(bop.BOPDataset(tiny_bop.root)) == 3
    (scene / "rgb" / "000007.png").unlink()
    with pytest.raises(BOPFormatError, match=r"000000/rgb/000007\.png: image file of im_id 7 not found"):
        bop.BOPDataset(tiny_bop.root)
    with pytest.raises(BOPFormatError, match=r"scene_gt\.json: file not found"):
        bop.load_scene_gt(scene / "nope" / "scene_gt.json")


def test_rotation_tolerance_accepts_rounded_matrices(tmp_path):
    R = np.round(so3_exp(np.array([0.3, -1.2, 2.0])), 4)  # 4 decimals: |R R^T - I| ~ 1e-4
    bop.save_scene_gt(tmp_path / "scene_gt.json", {0: [{"obj_id": 1, "cam_R_m2c": R, "cam_t_m2c": [0, 0, 500.0]}]})
    np.testing.assert_array_equal(bop.load_scene_gt(tmp_path / "scene_gt.json")[0][0]["cam_R_m2c"], R)


def test_metres_check_spares_tiny_objects(tmp_path):
    gt = {0: [{"obj_id": 1, "cam_R_m2c": np.eye(3), "cam_t_m2c": [0, 0, 5.0]}]}
    bop.save_scene_gt(tmp_path / "scene_gt.json", gt)
    assert bop.load_scene_gt(tmp_path / "scene_gt.json", {1: {"diameter": 2.0}})[0][0]["cam_t_m2c"][2] == 5.0
    with pytest.raises(BOPFormatError, match="looks like metres"):
        bop.load_scene_gt(tmp_path / "scene_gt.json", {1: {"diameter": 80.0}})


# ------------------------------------------------------------------------------------------------ LM-O


def test_lmo_loads(lmo_dir):
    ds = bop.BOPDataset(lmo_dir)
    assert len(ds) == 200 and ds.num_instances == 1517
    assert ds.obj_ids == [1, 5, 6, 8, 9, 10, 11, 12] and len(ds.models_info) == 8
    assert ds.names[10] == "eggbox" and ds.names[1] == "ape"
    assert not ds.has_masks(0) and ds.gt(0)[0].mask_visib is None
    assert ds.rgb(0).shape == (480, 640, 3)
    np.testing.assert_allclose(ds.K(0), ds.camera["K"])
    for obj_id in (10, 11):
        assert len(bop.symmetry_transformations(ds.models_info[obj_id])) == 2
    for obj_id in (1, 5, 6, 8, 9, 12):
        assert len(bop.symmetry_transformations(ds.models_info[obj_id])) == 1


def test_lmo_symmetry_maps_eggbox_onto_itself(lmo_dir):
    from scipy.spatial import cKDTree

    mesh = bop.load_ply(lmo_dir / "models_eval" / "obj_000010.ply")
    info = bop.load_models_info(lmo_dir / "models_eval" / "models_info.json")[10]
    assert info["diameter"] == pytest.approx(bop.model_info_from_vertices(mesh.vertices)["diameter"], rel=1e-3)
    R, t = bop.symmetry_transformations(info)[1]
    d, _ = cKDTree(mesh.vertices).query(mesh.vertices @ R.T + t)
    assert np.median(d) < 0.02 * info["diameter"]
    full = bop.load_ply(lmo_dir / "models" / "obj_000010.ply")
    assert full.colors is not None and full.normals is not None and full.colors.dtype == np.uint8


def test_textured_ply_with_parent_relative_texture(tmp_path):
    """A texture named ``../tex/t.png`` (which trimesh alone drops) is baked to vertex colours."""
    import cv2

    (tmp_path / "tex").mkdir()
    (tmp_path / "models").mkdir()
    tex = np.zeros((4, 4, 3), np.uint8)
    tex[:, :2] = [255, 0, 0]
    tex[:, 2:] = [0, 0, 255]
    cv2.imwrite(str(tmp_path / "tex" / "t.png"), tex[..., ::-1])
    (tmp_path / "models" / "m.ply").write_text(
        "ply\nformat ascii 1.0\ncomment TextureFile ../tex/t.png\nelement vertex 3\nproperty float x\n"
        "property float y\nproperty float z\nproperty float texture_u\nproperty float texture_v\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n0 0 0 0.1 0.5\n1 0 0 0.9 0.5\n0 1 0 0.1 0.6\n3 0 1 2\n")
    m = bop.load_ply(tmp_path / "models" / "m.ply")
    assert m.colors.tolist() == [[255, 0, 0], [0, 0, 255], [255, 0, 0]]


def test_scene_writer_rejects_bad_poses(tmp_path):
    w = SceneWriter(tmp_path, 0)
    rgb = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(ValueError, match="instance 0 cam_R_m2c is not a rotation"):
        w.add_image(0, rgb, np.eye(3), [{"obj_id": 1, "cam_R_m2c": 2 * np.eye(3), "cam_t_m2c": [0, 0, 100]}])
    with pytest.raises(ValueError, match="masks_visib has 0 entries for 1 instances"):
        w.add_image(0, rgb, np.eye(3), [{"obj_id": 1, "cam_R_m2c": np.eye(3), "cam_t_m2c": [0, 0, 100]}], masks_visib=[])
    assert not (tmp_path / "000000" / "rgb").exists()  # nothing written for rejected images


def test_loaders_validate_an_already_parsed_document_named_by_path():
    """An upload is parsed once and validated by the same loaders; the path then only names it (no file read)."""
    cams = bop.load_scene_camera("upload.json", content={"0": {"cam_K": [500, 0, 320, 0, 500, 240, 0, 0, 1]}})
    assert cams[0]["cam_K"][0, 0] == 500
    cam = bop.load_camera("camera.json", content={"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": 640,
                                                  "height": 480})
    assert (cam["width"], cam["height"]) == (640, 480)
    with pytest.raises(bop.BOPFormatError, match=r"^upload\.json: im_id 0, missing key .cam_K."):
        bop.load_scene_camera("upload.json", content={"0": {}})
    with pytest.raises(bop.BOPFormatError, match=r"^gt\.json: expected an object"):
        bop.load_scene_gt("gt.json", content=[1, 2])
    with pytest.raises(bop.BOPFormatError, match=r"^info\.json: expected an object"):
        bop.load_scene_gt_info("info.json", content=None)  # JSON null is a document too, not "read the file"
