"""Tests of the headless renderer: pixel-exact projection from K, depth, instances, full masks, threads."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from deep6dpose.data.bop import Mesh
from deep6dpose.errors import InputError
from deep6dpose.geometry import project_points
from deep6dpose.render.renderer import MAX_LIGHTS, Background, Light, Renderer, RendererThreadError

W, H = 160, 120
# Off-centre principal point and fx != fy: a half-pixel or axis mix-up would show.
K = np.array([[151.0, 0.0, 83.3], [0.0, 143.0, 55.7], [0.0, 0.0, 1.0]])


def box_mesh(ex: float, ey: float, ez: float, color=(200, 100, 50)) -> Mesh:
    v = np.array([[x, y, z] for x in (-ex / 2, ex / 2) for y in (-ey / 2, ey / 2) for z in (-ez / 2, ez / 2)], np.float32)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    return Mesh(vertices=v, faces=f, colors=np.tile(np.array(color, np.uint8), (8, 1)))


def rot(ax: float, ay: float, az: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def hull_coverage(uv: np.ndarray, x0: int, y0: int, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (OpenCV centres at integer coordinates) inside the convex hull of ``uv``, and each pixel's
    signed distance to the hull boundary (positive inside)."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(uv)
    xs, ys = np.meshgrid(np.arange(x0, x0 + w), np.arange(y0, y0 + h))
    p = np.stack([xs, ys], -1).reshape(-1, 1, 2).astype(np.float64)
    # hull.equations: n . x + c <= 0 inside, n unit -> distance to each edge line
    d = -(p @ hull.equations[:, :2].T)[:, 0, :] - hull.equations[:, 2]
    dist = d.min(axis=1).reshape(h, w)
    return dist > 0, dist


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(W, H, near=10.0, far=5000.0)
    r.add_mesh("box", box_mesh(60, 40, 30))
    r.add_mesh("plate", Mesh(vertices=np.array([[-1e3, -1e3, 0], [1e3, -1e3, 0], [1e3, 1e3, 0], [-1e3, 1e3, 0]], np.float32),
                             faces=np.array([[0, 1, 2], [0, 2, 3]], np.int32)))
    yield r
    r.release()


@pytest.mark.parametrize("pose", [(0.3, -0.5, 0.2, 10.0, -5.0, 400.0), (1.1, 0.4, -2.0, -30.0, 20.0, 650.0)])
def test_silhouette_is_pixel_exact(renderer, pose):
    R, t = rot(*pose[:3]), np.array(pose[3:])
    mask = renderer.render_masks_full([("box", R, t)], K)[0]
    out = renderer.render([("box", R, t)], K)
    uv = project_points(box_mesh(60, 40, 30).vertices.astype(np.float64), R, t, K)
    inside, dist = hull_coverage(uv, 0, 0, W, H)
    # Same bbox as the projected vertices to within 1 px (exact up to pixel rounding).
    ys, xs = np.nonzero(mask)
    assert abs(xs.min() - np.ceil(uv[:, 0].min())) <= 1 and abs(xs.max() - np.floor(uv[:, 0].max())) <= 1
    assert abs(ys.min() - np.ceil(uv[:, 1].min())) <= 1 and abs(ys.max() - np.floor(uv[:, 1].max())) <= 1
    # Pixel-exact: disagreements only where a pixel centre lies (numerically) on the hull boundary. A half-pixel
    # offset in the projection would disagree on pixels up to 0.5 px inside.
    wrong = mask != inside
    assert np.all(np.abs(dist[wrong]) < 0.02), f"{wrong.sum()} pixels wrong, up to {np.abs(dist[wrong]).max():.3f} px"
    assert (mask == (out.instance == 0)).all()


def test_depth_equals_analytic_plane_depth(renderer):
    # Plane through t with normal R e_z (camera frame): n . X = n . t; a pixel's ray is K^-1 (u, v, 1) with z = 1.
    R, t = rot(0.5, -0.3, 0.1), np.array([20.0, -10.0, 800.0])
    out = renderer.render([("plate", R, t)], K)
    n = R[:, 2]
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    z = (n @ t) / (rays @ n)
    assert (out.instance == 0).all() and (out.depth > 0).all()
    np.testing.assert_allclose(out.depth, z, rtol=2e-4)


def test_instances_occlusion_and_full_masks(renderer):
    near = ("box", np.eye(3), np.array([-10.0, 0.0, 400.0]))
    far = ("box", np.eye(3), np.array([15.0, 5.0, 500.0]))
    out = renderer.render([far, near], K)
    full = renderer.render_masks_full([far, near], K)
    visib = [out.instance == i for i in range(2)]
    assert (visib[1] == full[1]).all()  # the near box is unoccluded
    assert (visib[0] <= full[0]).all() and visib[0].sum() < full[0].sum()  # the far box is partly hidden
    assert not (full[0] & ~full[1] & ~visib[0]).any()  # hidden only where the near box is
    assert np.isclose(out.depth[visib[1]], 400.0 - 15.0).all()  # front face of the 30 mm deep box
    assert (out.depth[out.instance == -1] == 0).all()
    assert (out.rgb[out.instance == -1] == 0).all()
    # More objects than one pass holds (32) still gives each its own mask.
    many = [("box", np.eye(3), np.array([x, 0.0, 900.0])) for x in np.linspace(-300, 300, 35)]
    m = renderer.render_masks_full(many, K)
    single = renderer.render_masks_full([many[34]], K)[0]
    assert m.shape == (35, H, W) and (m[34] == single).all() and m[34].any()


def test_truncated_silhouette_counts_outside_pixels(renderer):
    R, t = rot(0.2, 0.3, 0.0), np.array([-160.0, 0.0, 300.0])  # sticks out of the left border
    sil, (x0, y0) = renderer.render_silhouette_full("box", R, t, K)
    uv = project_points(box_mesh(60, 40, 30).vertices.astype(np.float64), R, t, K)
    assert x0 < 0 and uv[:, 0].min() < 0
    inside, dist = hull_coverage(uv, x0, y0, sil.shape[1], sil.shape[0])
    wrong = sil != inside
    assert np.all(np.abs(dist[wrong]) < 0.02)
    in_frame = renderer.render_masks_full([("box", R, t)], K)[0]
    assert sil.sum() > in_frame.sum()
    ys, xs = np.nonzero(sil)
    ys, xs = ys + y0, xs + x0
    keep = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
    cropped = np.zeros((H, W), bool)
    cropped[ys[keep], xs[keep]] = True
    assert (cropped == in_frame).all()  # the frame part of the whole silhouette is the in-frame mask


def test_background_orientation_crop_and_flip(renderer):
    img = np.zeros((40, 80, 3), np.uint8)
    img[:20, :40] = (255, 0, 0)  # top-left red
    img[:20, 40:] = (0, 0, 255)  # top-right blue
    img[20:] = (0, 255, 0)       # bottom green
    out = renderer.render([], K, background=img)
    assert tuple(out.rgb[5, 5]) == (255, 0, 0) and tuple(out.rgb[5, W - 5]) == (0, 0, 255)
    assert tuple(out.rgb[H - 5, W // 2]) == (0, 255, 0)
    flipped = renderer.render([], K, background=Background(img, crop=(80, 0, 0, 20), gain=(0.5, 1, 1)))
    assert tuple(flipped.rgb[5, 5]) == (0, 0, 255) and tuple(flipped.rgb[5, W - 5]) == (128, 0, 0)
    assert (out.instance == -1).all() and (out.depth == 0).all()


def test_normals_computed_and_shading_varies(renderer):
    R = rot(0.6, 0.7, 0.0)
    out = renderer.render([("box", R, np.array([0.0, 0.0, 400.0]))], K)
    colors = {tuple(c) for c in out.rgb[out.instance == 0]}
    assert len(colors) >= 2  # at least two faces, lit differently


def test_several_lights_add_up_and_one_light_in_a_list_is_that_light(renderer):
    scene = [("plate", np.eye(3), np.array([0.0, 0.0, 600.0])), ("box", rot(0.6, 0.7, 0.0), np.array([0.0, 0.0, 450.0]))]
    key = Light(direction=(0.3, -0.4, -1.0), ambient=0.2, diffuse=0.3, specular=0.1)
    fill = Light(direction=(-0.7, 0.2, -0.5), color=(0.9, 1.0, 1.1), ambient=0.05, diffuse=0.25, specular=0.15)
    a, b = renderer.render(scene, K, light=key), renderer.render(scene, K, light=fill)
    both = renderer.render(scene, K, light=[key, fill])
    assert np.array_equal(renderer.render(scene, K, light=[key]).rgb, a.rgb)
    assert np.array_equal(both.instance, a.instance)
    lit = both.instance >= 0
    total = a.rgb.astype(int) + b.rgb.astype(int)  # dim lights: no channel saturates
    assert total[lit].max() < 250
    assert np.abs(both.rgb.astype(int) - total)[lit].max() <= 1  # each image rounds to 8 bits once


def test_key_light_shadow_falls_where_the_box_hides_the_plate(renderer):
    """A box 150 mm in front of a plate, lit from +x: its shadow is the plate region whose ray towards the light
    meets the box (the hull of the box corners projected along the light onto the plate)."""
    L = np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0)  # towards the light
    key = Light(direction=L, ambient=0.25, diffuse=0.6, specular=0.2)
    box_t = np.array([0.0, 0.0, 450.0])
    wall = Mesh(vertices=np.array([[-250, -200, 0], [250, -200, 0], [250, 200, 0], [-250, 200, 0]], np.float32),
                faces=np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    renderer.add_mesh("wall", wall)  # small enough for fine shadow texels (the map fits all drawn objects)
    scene = [("wall", np.eye(3), np.array([0.0, 0.0, 600.0])), ("box", np.eye(3), box_t)]
    plain = renderer.render(scene, K, light=key)
    shadowed = renderer.render(scene, K, light=key, shadows=True)
    ambient = renderer.render(scene, K, light=Light(direction=L, ambient=0.25, diffuse=0.0, specular=0.0))
    assert np.array_equal(shadowed.instance, plain.instance) and np.array_equal(shadowed.depth, plain.depth)
    corners = np.array([[x, y, z] for x in (-30, 30) for y in (-20, 20) for z in (-15, 15)], float) + box_t
    on_plate = corners + ((600.0 - corners[:, 2]) / L[2])[:, None] * L  # along -L until z = 600
    _, dist = hull_coverage(project_points(on_plate, np.eye(3), np.zeros(3), K), 0, 0, W, H)
    plate = plain.instance == 0
    inside, outside = plate & (dist > 1.5), plate & (dist < -1.5)
    assert inside.sum() >= 100 and outside.sum() >= 1000
    assert np.abs(shadowed.rgb.astype(int) - ambient.rgb.astype(int))[inside].max() <= 1  # only the ambient term
    assert np.array_equal(shadowed.rgb[outside], plain.rgb[outside])  # no acne on the lit plate
    box = plain.instance == 1
    same = np.all(np.abs(shadowed.rgb.astype(int) - plain.rgb.astype(int)) <= 1, axis=2)
    assert same[box].mean() >= 0.98  # the box's lit faces do not shadow themselves
    assert not np.array_equal(shadowed.rgb, plain.rgb)


def test_other_thread_raises(renderer):
    errors = []

    def use():
        try:
            renderer.render([], K)
        except RendererThreadError as e:
            errors.append(e)

    th = threading.Thread(target=use)
    th.start()
    th.join()
    assert len(errors) == 1 and "thread" in str(errors[0])


def test_bad_inputs(renderer):
    with pytest.raises(InputError, match="no mesh with key"):
        renderer.render([("nope", np.eye(3), np.zeros(3))], K)
    with pytest.raises(InputError, match="K must"):
        renderer.render([], np.zeros((3, 3)))
    with pytest.raises(InputError, match="list of 1 to"):
        renderer.render([], K, light=[Light()] * (MAX_LIGHTS + 1))
    with pytest.raises(InputError, match=r"light\[1\]\.direction"):
        renderer.render([], K, light=[Light(), Light(direction=(0, 0, 0))])
    with pytest.raises(InputError, match="face indices"):
        renderer.add_mesh("bad", Mesh(vertices=np.zeros((3, 3), np.float32), faces=np.array([[0, 1, 5]], np.int32)))


def test_torchvision_can_be_imported_after_a_renderer_exists():
    """Mesa's LLVM (llvmpipe) loaded before triton's used to kill the process at torch's lazy triton import."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("from deep6dpose.render.renderer import Renderer\n"
            "r = Renderer(32, 24)\n"
            "import torchvision.ops\n"
            "print('imported')\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          cwd=Path(__file__).resolve().parents[2])
    assert proc.returncode == 0 and "imported" in proc.stdout, proc.stderr[-2000:]



def test_two_renderers_in_one_thread_take_turns():
    """Each call makes its own renderer's context current, so interleaved renderers draw their own meshes."""
    a, b = Renderer(W, H), Renderer(W, H)
    a.add_mesh("box", box_mesh(60, 40, 30))
    b.add_mesh("box", box_mesh(20, 20, 20))
    R, t = rot(0.3, 0.2, 0.1), np.array([0.0, 0.0, 400.0])
    for _ in range(2):
        ma = a.render_masks_full([("box", R, t)], K)[0]
        mb = b.render_masks_full([("box", R, t)], K)[0]
        ra = a.render([("box", R, t)], K).instance >= 0
        assert np.array_equal(ma, ra) and mb.sum() < 0.5 * ma.sum() and (mb & ~ma).sum() == 0
    a.release()
    b.release()
