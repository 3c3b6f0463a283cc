"""Headless OpenGL renderer (moderngl on EGL): RGB, depth and instance masks of BOP models seen through ``K``.

This is the rasterizer behind the synthetic training data (:mod:`deep6dpose.synth.generator`) and anything else that needs
model silhouettes. Conventions are BOP's: a model point ``X`` (mm) maps to the camera frame as ``R @ X + t``
(``t`` in mm, camera looking along +z, y down) and to pixels with ``K`` in the OpenCV convention (the centre of
pixel (0, 0) is at coordinate (0, 0)).

Pixel exactness: the projection is built by hand from ``K``. OpenGL covers a pixel when the pixel's centre lies
inside a triangle, and pixel column ``i`` has its centre at window coordinate ``i + 0.5``; the clip-space
transform therefore maps ``u = fx x / z + cx`` to window ``u + 0.5``, so pixel ``(i, j)`` is covered exactly
when the projected surface contains the point ``(u, v) = (i, j)``. The y axis is not flipped: image row 0 is
the first row in GL memory, which is what ``fbo.read`` returns first, so no copy is needed to reorder rows.

OpenGL contexts are bound to the thread that created them; moderngl used from another thread renders black
frames without any error, so every :class:`Renderer` method checks the calling thread and raises
:class:`RendererThreadError`. Use one renderer per thread or process.

Example::

    r = Renderer(640, 480)
    r.add_mesh(1, load_ply("models/obj_000001.ply"))
    out = r.render([(1, R, t)], K, light=Light(direction=(0.3, -0.5, -1.0)))
    out.rgb, out.depth, out.instance  # (480, 640, 3) uint8, (480, 640) float32 mm, (480, 640) int32
"""

from __future__ import annotations

import importlib
import threading
from dataclasses import dataclass, field
from typing import Any, Hashable, Sequence

import numpy as np

from deep6dpose.errors import InputError

ObjectPose = tuple  # (key, R, t) or (key, R, t, tint)
"""One object to draw: (mesh key given to :meth:`Renderer.add_mesh`, R (3, 3), t (3,) mm[, tint (3,)]).

``R`` may include a uniform scale (used to size distractor meshes); the optional ``tint`` multiplies the vertex
colours (RGB, 1 = unchanged)."""

def _load_triton_before_mesa() -> None:
    """Load triton's native library, when it is installed, before Mesa's EGL driver enters the process.

    Both carry their own LLVM. torch imports triton lazily (the first ``import torchvision.ops`` does, through
    ``torch._dynamo``); when that first import comes after llvmpipe has loaded Mesa's LLVM, the process dies with
    a segmentation fault inside ``triton._C.libtriton``. Loaded in this order the two coexist.
    """
    try:
        importlib.import_module("triton._C.libtriton")
    except Exception:  # noqa: BLE001 - no triton (or an unusable one): then there is nothing to protect
        pass


_MAX_DRAW_BUFFERS = 8  # OpenGL guarantees at least 8 colour attachments; 4 masks each (RGBA) -> 32 per pass
_DEFAULT_GREY = 180  # vertex colour of meshes that have none
MAX_LIGHTS = 4  # lights per render
_SHADOW_MAP_SIZE = 1024  # texels per side of the key light's depth map


_CURRENT = threading.local()  # the Renderer whose context is current in this thread


class RendererThreadError(RuntimeError):
    """A :class:`Renderer` was used from a thread other than the one that created its OpenGL context."""


@dataclass
class Light:
    """A directional light plus ambient term, in the camera frame (OpenCV axes: x right, y down, z forward).

    Shading is Lambert diffuse plus Blinn-Phong specular on the vertex colours:
    ``c = albedo * (ambient + diffuse * max(n.L, 0)) * color + specular * max(n.h, 0)^shininess * color``.

    Attributes:
        direction: (3,) direction from the scene towards the light, camera frame; (0, 0, -1) is a head light.
        color: (3,) RGB intensity multiplier in [0, 1+].
        ambient, diffuse, specular: term weights; shininess: Blinn-Phong exponent.
    """

    direction: Sequence[float] = (0.0, 0.0, -1.0)
    color: Sequence[float] = (1.0, 1.0, 1.0)
    ambient: float = 0.35
    diffuse: float = 0.65
    specular: float = 0.15
    shininess: float = 24.0


@dataclass
class Background:
    """A background image drawn as a full-screen textured quad in the same GL pass as the objects.

    Cropping, flipping, scaling to the frame and a per-channel colour shift happen on the GPU, which is far
    cheaper than compositing in numpy.

    Attributes:
        image: (h, w, 3) uint8 RGB of any size, or the key of a texture given to :meth:`Renderer.add_texture`.
        crop: (x0, y0, x1, y1) pixel rectangle of ``image`` stretched onto the frame; x0 > x1 flips
            horizontally, y0 > y1 vertically. None: the whole image.
        gain, bias: (3,) per-channel colour transform ``c * gain + bias`` (colours in [0, 1]).
    """

    image: np.ndarray | Hashable
    crop: Sequence[float] | None = None
    gain: Sequence[float] = (1.0, 1.0, 1.0)
    bias: Sequence[float] = (0.0, 0.0, 0.0)


@dataclass
class RenderOutput:
    """What :meth:`Renderer.render` returns.

    Attributes:
        rgb: (H, W, 3) uint8 shaded colours over the background (black when none).
        depth: (H, W) float32 camera-frame z of the visible surface, mm; 0 where no object is.
        instance: (H, W) int32 index into the rendered object list of the visible object; -1 on background.
    """

    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray


@dataclass
class _GpuMesh:
    vbo: Any
    ibo: Any
    vao_shade: Any
    vao_mask: Any
    vao_shadow: Any
    corners: np.ndarray = field(repr=False)  # (8, 3) float64 corners of the model's bounding box, mm


_VERTEX_SHADER = """
#version 330
uniform mat3 R;
uniform vec3 t;
uniform vec4 proj_xy;  // (2 fx / W, 2 fy / H, 2 (cx + 0.5) / W - 1, 2 (cy + 0.5) / H - 1)
uniform vec2 proj_z;   // clip z = proj_z.x * z + proj_z.y maps [near, far] to [-1, 1]
in vec3 in_pos;
in vec3 in_normal;
in vec4 in_color;
out vec3 v_pos;
out vec3 v_normal;
out vec3 v_color;
void main() {
    vec3 p = R * in_pos + t;
    v_pos = p;
    v_normal = R * in_normal;
    v_color = in_color.rgb;
    gl_Position = vec4(proj_xy.x * p.x + proj_xy.z * p.z,
                       proj_xy.y * p.y + proj_xy.w * p.z,
                       proj_z.x * p.z + proj_z.y,
                       p.z);
}
"""

_SHADE_FRAGMENT_SHADER = """
#version 330
#define MAX_LIGHTS %d
#define SHADOW_MAP_SIZE %d
uniform int n_lights;
uniform vec3 light_dir[MAX_LIGHTS];
uniform vec3 light_color[MAX_LIGHTS];
uniform vec4 light_terms[MAX_LIGHTS];  // ambient, diffuse, specular, shininess
uniform bool shadowed;                 // light 0 casts shadows through shadow_map
uniform sampler2DShadow shadow_map;
uniform mat3 shadow_rot;               // camera frame -> light frame (rows: the light frame's axes)
uniform vec3 shadow_centre;            // mm, camera frame
uniform float shadow_inv_radius;       // 1 / half-extent of the light's orthographic box, 1/mm
uniform float shadow_offset;           // normal offset of the lookup, mm
uniform float instance_id;  // index + 1 so that 0 means background
uniform vec3 tint;
in vec3 v_pos;
in vec3 v_normal;
in vec3 v_color;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec2 f_depth_instance;
float light_visibility(vec3 n) {
    // 3 x 3 percentage-closer filtering of the key light's depth map (each tap is itself bilinear).
    vec3 q = shadow_rot * (v_pos + shadow_offset * n - shadow_centre) * shadow_inv_radius * 0.5 + 0.5;
    float v = 0.0;
    for (int dy = -1; dy <= 1; ++dy)
        for (int dx = -1; dx <= 1; ++dx)
            v += texture(shadow_map, q + vec3(dx, dy, 0) / float(SHADOW_MAP_SIZE));
    return v / 9.0;
}
void main() {
    vec3 n = normalize(v_normal);
    vec3 V = normalize(-v_pos);
    // Two-sided lighting: scanned models have inconsistent or open faces.
    if (dot(n, V) < 0.0) n = -n;
    vec3 c = vec3(0.0);
    for (int i = 0; i < n_lights; ++i) {
        vec3 L = normalize(light_dir[i]);
        float d = max(dot(n, L), 0.0);
        float vis = (i == 0 && shadowed && d > 0.0) ? light_visibility(n) : 1.0;
        float s = d > 0.0 ? pow(max(dot(n, normalize(L + V)), 0.0), light_terms[i].w) : 0.0;
        c += v_color * tint * (light_terms[i].x + light_terms[i].y * d * vis) * light_color[i]
             + light_terms[i].z * s * vis * light_color[i];
    }
    f_color = vec4(clamp(c, 0.0, 1.0), 1.0);
    f_depth_instance = vec2(v_pos.z, instance_id);
}
""" % (MAX_LIGHTS, _SHADOW_MAP_SIZE)

# The key light's depth map: the scene in the light's orthographic frame, depth only.
_SHADOW_VERTEX_SHADER = """
#version 330
uniform mat3 R;
uniform vec3 t;
uniform mat3 shadow_rot;
uniform vec3 shadow_centre;
uniform float shadow_inv_radius;
in vec3 in_pos;
void main() {
    gl_Position = vec4(shadow_rot * (R * in_pos + t - shadow_centre) * shadow_inv_radius, 1.0);
}
"""

_SHADOW_FRAGMENT_SHADER = """
#version 330
void main() {}
"""

# Full (unoccluded) silhouettes of many objects in one pass: object k sets channel k % 4 of colour attachment
# k // 4 to 1; MAX blending without depth test keeps every object's coverage independent of the others.
_MASK_FRAGMENT_SHADER = """
#version 330
uniform int slot;
in vec3 v_pos;
in vec3 v_normal;
in vec3 v_color;
layout(location = 0) out vec4 m0;
layout(location = 1) out vec4 m1;
layout(location = 2) out vec4 m2;
layout(location = 3) out vec4 m3;
layout(location = 4) out vec4 m4;
layout(location = 5) out vec4 m5;
layout(location = 6) out vec4 m6;
layout(location = 7) out vec4 m7;
void main() {
    int a = slot / 4;
    vec4 one = vec4(equal(ivec4(0, 1, 2, 3), ivec4(slot - 4 * a)));
    vec4 zero = vec4(0.0);
    m0 = a == 0 ? one : zero;
    m1 = a == 1 ? one : zero;
    m2 = a == 2 ? one : zero;
    m3 = a == 3 ? one : zero;
    m4 = a == 4 ? one : zero;
    m5 = a == 5 ? one : zero;
    m6 = a == 6 ? one : zero;
    m7 = a == 7 ? one : zero;
}
"""

_QUAD_VERTEX_SHADER = """
#version 330
uniform vec4 uv_rect;  // u0, v0, u1, v1 in texture coordinates; row 0 of the image is v = 0
in vec2 in_ndc;
out vec2 v_uv;
void main() {
    vec2 s = in_ndc * 0.5 + 0.5;
    v_uv = vec2(mix(uv_rect.x, uv_rect.z, s.x), mix(uv_rect.y, uv_rect.w, s.y));
    gl_Position = vec4(in_ndc, 0.0, 1.0);
}
"""

_QUAD_FRAGMENT_SHADER = """
#version 330
uniform sampler2D tex;
uniform vec3 gain;
uniform vec3 bias;
in vec2 v_uv;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec2 f_depth_instance;
void main() {
    f_color = vec4(clamp(texture(tex, v_uv).rgb * gain + bias, 0.0, 1.0), 1.0);
    f_depth_instance = vec2(0.0, 0.0);
}
"""


def _unit(v: Sequence[float]) -> np.ndarray:
    d = np.asarray(v, dtype=np.float64).reshape(3)
    return d / max(np.linalg.norm(d), 1e-12)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh.

    Args:
        vertices: (N, 3) float, mm. faces: (M, 3) int vertex indices, counter-clockwise seen from outside.
    Returns:
        (N, 3) float32 unit normals (vertices in no face get (0, 0, 1)).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 x area: area weighting for free
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 0, n / np.maximum(norm, 1e-30), np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


def _as_pose(R: Any, t: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        R = np.asarray(R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(t, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise InputError(f"{where}: R must be (3, 3) and t (3,) mm, got {np.shape(R)} and {np.shape(t)}") from None
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise InputError(f"{where}: R and t must be finite")
    return R, t


class Renderer:
    """An offscreen OpenGL renderer of a fixed frame size that owns its EGL context.

    Args:
        width, height: frame size in pixels.
        near, far: clipping planes in mm (camera-frame z); surfaces outside [near, far] are not drawn.
    Raises:
        RuntimeError: no EGL/OpenGL 3.3 context can be created (on bare Debian install
            ``libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1``).
    """

    def __init__(self, width: int, height: int, near: float = 10.0, far: float = 10000.0) -> None:
        _load_triton_before_mesa()
        import moderngl

        if int(width) <= 0 or int(height) <= 0:
            raise InputError(f"Renderer: width and height must be positive pixels, got {width}x{height}")
        if not (0 < near < far):
            raise InputError(f"Renderer: expected 0 < near < far (mm), got near={near}, far={far}")
        self.width, self.height = int(width), int(height)
        self.near, self.far = float(near), float(far)
        self._moderngl = moderngl
        try:
            self.ctx = moderngl.create_context(standalone=True, backend="egl")
        except Exception as e:  # moderngl raises plain Exception subclasses from the EGL loader
            raise RuntimeError(
                f"cannot create a headless OpenGL context through EGL ({e}); on Debian install "
                "libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1"
            ) from e
        self._thread = threading.get_ident()
        _CURRENT.renderer = self  # a new standalone context is current in its thread
        ctx = self.ctx
        self._prog_shade = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_SHADE_FRAGMENT_SHADER)
        self._prog_mask = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_MASK_FRAGMENT_SHADER)
        self._prog_quad = ctx.program(vertex_shader=_QUAD_VERTEX_SHADER, fragment_shader=_QUAD_FRAGMENT_SHADER)
        self._prog_shadow = ctx.program(vertex_shader=_SHADOW_VERTEX_SHADER, fragment_shader=_SHADOW_FRAGMENT_SHADER)
        quad = np.array([-1, -1, 1, -1, -1, 1, 1, 1], dtype="f4")
        self._quad_vbo = ctx.buffer(quad.tobytes())
        self._vao_quad = ctx.vertex_array(self._prog_quad, [(self._quad_vbo, "2f", "in_ndc")])

        W, H = self.width, self.height
        self._color = ctx.renderbuffer((W, H), components=4)
        self._depth_inst = ctx.renderbuffer((W, H), components=2, dtype="f4")
        self._zbuf = ctx.depth_renderbuffer((W, H))
        self._fbo = ctx.framebuffer(color_attachments=[self._color, self._depth_inst], depth_attachment=self._zbuf)
        self._mask_rbs = [ctx.renderbuffer((W, H), components=4) for _ in range(_MAX_DRAW_BUFFERS)]
        self._mask_fbos: dict[int, Any] = {}
        self._scratch: tuple[int, int, Any] | None = None  # (w, h, fbo) for unclipped silhouettes
        self._meshes: dict[Hashable, _GpuMesh] = {}
        self._textures: dict[Hashable, Any] = {}
        self._frame_texture: Any = None
        self._shadow: tuple[Any, Any] | None = None  # (depth texture, framebuffer), made on the first shadowed render

    # ------------------------------------------------------------------------------------------------------------
    def _check_thread(self) -> None:
        if threading.get_ident() != self._thread:
            raise RendererThreadError(
                "this Renderer's OpenGL context belongs to another thread (moderngl would render black frames "
                "silently); create one Renderer per thread or process"
            )
        # Several renderers may share a thread: make this one's context current before any GL call (moderngl
        # does not switch by itself, and calls into another renderer's objects would crash or draw nothing).
        if getattr(_CURRENT, "renderer", None) is not self and getattr(self, "ctx", None) is not None:
            self.ctx.__enter__()
            _CURRENT.renderer = self

    def release(self) -> None:
        """Free the GPU objects and the context. The renderer cannot be used afterwards."""
        self._check_thread()
        if getattr(self, "ctx", None) is not None:
            self.ctx.release()
            self.ctx = None
            if getattr(_CURRENT, "renderer", None) is self:
                _CURRENT.renderer = None

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    @property
    def mesh_keys(self) -> list[Hashable]:
        """Keys of the meshes uploaded with :meth:`add_mesh`."""
        return list(self._meshes)

    # ------------------------------------------------------------------------------------------------------------
    def add_mesh(self, key: Hashable, mesh: Any) -> None:
        """Upload a triangle mesh once; later renders refer to it by ``key``.

        Args:
            key: any hashable (a BOP ``obj_id``, a distractor name). Re-adding a key replaces the mesh.
            mesh: an object with ``vertices`` (N, 3) mm, ``faces`` (M, 3) int, optional ``colors`` (N, 3) uint8
                (or float in [0, 1]) and ``normals`` (N, 3) (computed when missing), such as
                :class:`deep6dpose.data.bop.Mesh` or a ``trimesh.Trimesh``.
        Raises:
            InputError: malformed arrays.
        """
        self._check_thread()
        try:
            v = np.asarray(mesh.vertices, dtype=np.float32).reshape(-1, 3)
            f = np.asarray(mesh.faces, dtype=np.int32).reshape(-1, 3)
        except (AttributeError, TypeError, ValueError):
            raise InputError(f"add_mesh({key!r}): expected vertices (N, 3) and faces (M, 3)") from None
        if len(v) == 0 or len(f) == 0:
            raise InputError(f"add_mesh({key!r}): the mesh has no vertices or no faces")
        if f.min() < 0 or f.max() >= len(v):
            raise InputError(f"add_mesh({key!r}): face indices must be in [0, {len(v)}), got [{f.min()}, {f.max()}]")
        normals = getattr(mesh, "normals", None)
        if normals is None or np.shape(normals) != v.shape or not np.all(np.isfinite(normals)):
            normals = vertex_normals(v, f)
        colors = getattr(mesh, "colors", None)
        if colors is None and hasattr(mesh, "visual") and getattr(mesh.visual, "kind", None) == "vertex":
            colors = np.asarray(mesh.visual.vertex_colors)[:, :3]
        if colors is None:
            colors = np.full((len(v), 3), _DEFAULT_GREY, dtype=np.uint8)
        colors = np.asarray(colors)
        if colors.dtype != np.uint8:
            colors = np.clip(np.round(colors.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
        if colors.shape[0] != len(v):
            raise InputError(f"add_mesh({key!r}): colors must have one row per vertex ({len(v)}), got {colors.shape}")
        rgba = np.concatenate([colors[:, :3], np.full((len(v), 1), 255, np.uint8)], axis=1)
        data = np.empty(len(v), dtype=[("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 4)])
        data["p"], data["n"], data["c"] = v, np.asarray(normals, np.float32), rgba
        if key in self._meshes:
            self._release_mesh(self._meshes.pop(key))
        ctx = self.ctx
        vbo = ctx.buffer(data.tobytes())
        ibo = ctx.buffer(f.astype("<i4").tobytes())
        layout = [(vbo, "3f 3f 4f1", "in_pos", "in_normal", "in_color")]
        vao_shade = ctx.vertex_array(self._prog_shade, layout, index_buffer=ibo, index_element_size=4)
        # The mask program reads positions only (its unused attributes are optimised away): skip the other bytes.
        vao_mask = ctx.vertex_array(self._prog_mask, [(vbo, "3f 12x 4x", "in_pos")], index_buffer=ibo,
                                    index_element_size=4)
        vao_shadow = ctx.vertex_array(self._prog_shadow, [(vbo, "3f 12x 4x", "in_pos")], index_buffer=ibo,
                                      index_element_size=4)
        lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
        idx = np.arange(8)
        corners = lo + np.stack([(idx >> 0) & 1, (idx >> 1) & 1, (idx >> 2) & 1], axis=1) * (hi - lo)
        self._meshes[key] = _GpuMesh(vbo, ibo, vao_shade, vao_mask, vao_shadow, corners)

    def remove_mesh(self, key: Hashable) -> None:
        """Free the mesh uploaded under ``key`` (no error when there is none)."""
        self._check_thread()
        if key in self._meshes:
            self._release_mesh(self._meshes.pop(key))

    @staticmethod
    def _release_mesh(m: _GpuMesh) -> None:
        for o in (m.vao_shade, m.vao_mask, m.vao_shadow, m.vbo, m.ibo):
            o.release()

    def add_texture(self, key: Hashable, image: np.ndarray) -> None:
        """Upload a background image once, to be drawn later with ``Background(image=key)``.

        Args:
            key: any hashable. image: (h, w, 3) uint8 RGB.
        """
        self._check_thread()
        if key in self._textures:
            self._textures.pop(key).release()
        self._textures[key] = self._make_texture(image, "add_texture")

    def _make_texture(self, image: np.ndarray, where: str) -> Any:
        img = np.ascontiguousarray(image)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise InputError(f"{where}: background image must be (h, w, 3) uint8 RGB, got {img.shape} {img.dtype}")
        tex = self.ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes(), alignment=1)
        tex.filter = (self._moderngl.LINEAR, self._moderngl.LINEAR)
        tex.repeat_x = tex.repeat_y = False
        return tex

    # ------------------------------------------------------------------------------------------------------------
    def _set_camera(self, prog: Any, K: np.ndarray, width: int, height: int) -> None:
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        n, f = self.near, self.far
        prog["proj_xy"].value = (2 * fx / width, 2 * fy / height, 2 * (cx + 0.5) / width - 1, 2 * (cy + 0.5) / height - 1)
        prog["proj_z"].value = ((f + n) / (f - n), -2 * f * n / (f - n))

    def _check_objects(self, objects: Sequence[ObjectPose]) -> list[tuple[_GpuMesh, np.ndarray, np.ndarray, tuple]]:
        out = []
        for i, obj in enumerate(objects):
            try:
                key, R, t, *rest = obj
                tint = tuple(float(c) for c in np.asarray(rest[0], np.float64).reshape(3)) if rest else (1.0, 1.0, 1.0)
            except (TypeError, ValueError):
                raise InputError(f"objects[{i}] must be (key, R (3, 3), t (3,) mm[, tint (3,)]), got {obj!r:.80}") from None
            if key not in self._meshes:
                raise InputError(f"objects[{i}]: no mesh with key {key!r}; known keys: {list(self._meshes)[:20]}")
            R, t = _as_pose(R, t, f"objects[{i}]")
            out.append((self._meshes[key], R, t, tint))
        return out

    def _check_K(self, K: Any) -> np.ndarray:
        """The (3, 3) intrinsics of a :class:`~deep6dpose.geometry.Camera` of this frame's size (checked when it was
        made), or of a raw K checked here; the renderer needs zero skew."""
        # lazily: geometry imports torch, which rendering does not need
        from deep6dpose.geometry import Camera, check_intrinsics

        if isinstance(K, Camera):
            if K.size != (self.height, self.width):
                raise InputError(f"the camera is of a {K.width}x{K.height} image, the renderer's frame is "
                                 f"{self.width}x{self.height}")
            K = K.K
        else:
            K = check_intrinsics(K)
        if abs(K[0, 1]) > 1e-9:
            raise InputError(f"K must have zero skew for this renderer, got K[0, 1] = {K[0, 1]}")
        return K

    def render(
        self,
        objects: Sequence[ObjectPose],
        K: np.ndarray,
        background: np.ndarray | Background | None = None,
        light: Light | Sequence[Light] | None = None,
        shadows: bool = False,
    ) -> RenderOutput:
        """Render shaded objects over an optional background, with depth and visible-instance maps.

        Args:
            objects: list of (mesh key, R (3, 3) ``cam_R_m2c``, t (3,) ``cam_t_m2c`` mm).
            K: the camera of this renderer's frame: a :class:`~deep6dpose.geometry.Camera` of its size, or (3, 3)
                intrinsics in pixels (OpenCV convention).
            background: None (black), an (h, w, 3) uint8 image stretched to the frame, or a :class:`Background`.
            light: shading parameters: one :class:`Light` or up to ``MAX_LIGHTS`` of them, whose contributions
                add up (ambient terms included); None: :class:`Light` defaults (head light).
            shadows: the first light casts shadows: a 1024 x 1024 depth map of every drawn object seen along the
                light (orthographic, fitted to the objects' bounding boxes), filtered 3 x 3, darkens the diffuse and
                specular terms of that light wherever an object hides it, so objects shadow themselves and each
                other. The background receives no shadow (it has no geometry).
        Returns:
            :class:`RenderOutput` with rgb (H, W, 3) uint8, depth (H, W) float32 mm (0 = empty) and
            instance (H, W) int32 (index into ``objects``, -1 = background).
        """
        self._check_thread()
        K = self._check_K(K)
        items = self._check_objects(objects)
        lights = self._check_lights(light)
        ctx, mgl = self.ctx, self._moderngl
        if shadows and items:
            self._draw_shadow_map(items, lights[0])
        self._fbo.use()
        self._fbo.viewport = (0, 0, self.width, self.height)
        ctx.disable(mgl.BLEND | mgl.CULL_FACE)
        self._fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)

        if background is not None:
            bg = background if isinstance(background, Background) else Background(image=background)
            if isinstance(bg.image, np.ndarray):
                img = bg.image
                if self._frame_texture is not None and self._frame_texture.size == (img.shape[1], img.shape[0]):
                    tex = self._frame_texture  # reuse the texture object: re-allocating every frame is slower
                    tex.write(np.ascontiguousarray(img).tobytes())
                else:
                    if self._frame_texture is not None:
                        self._frame_texture.release()
                    tex = self._frame_texture = self._make_texture(img, "render(background=...)")
            else:
                if bg.image not in self._textures:
                    raise InputError(f"render: no background texture with key {bg.image!r} (see add_texture)")
                tex = self._textures[bg.image]
            tw, th = tex.size
            x0, y0, x1, y1 = (0.0, 0.0, float(tw), float(th)) if bg.crop is None else map(float, bg.crop)
            self._prog_quad["uv_rect"].value = (x0 / tw, y0 / th, x1 / tw, y1 / th)
            self._prog_quad["gain"].value = tuple(float(g) for g in bg.gain)
            self._prog_quad["bias"].value = tuple(float(b) for b in bg.bias)
            tex.use(0)
            self._prog_quad["tex"].value = 0
            ctx.disable(mgl.DEPTH_TEST)
            self._vao_quad.render(mgl.TRIANGLE_STRIP)

        ctx.enable(mgl.DEPTH_TEST)
        prog = self._prog_shade
        self._set_camera(prog, K, self.width, self.height)
        pad = [Light()] * (MAX_LIGHTS - len(lights))  # unused slots: n_lights stops the loop before them
        prog["n_lights"].value = len(lights)
        prog["light_dir"].value = [tuple(_unit(li.direction)) for li in lights + pad]
        prog["light_color"].value = [tuple(float(c) for c in li.color) for li in lights + pad]
        prog["light_terms"].value = [(float(li.ambient), float(li.diffuse), float(li.specular),
                                      float(max(li.shininess, 1.0))) for li in lights + pad]
        prog["shadowed"].value = bool(shadows and items)
        if shadows and items:
            self._shadow[0].use(1)
        prog["shadow_map"].value = 1
        for i, (m, R, t, tint) in enumerate(items):
            prog["R"].write(R.T.astype("f4").tobytes())  # GLSL matrices are column-major
            prog["t"].value = tuple(t)
            prog["tint"].value = tint
            prog["instance_id"].value = float(i + 1)
            m.vao_shade.render()

        W, H = self.width, self.height
        rgb = np.frombuffer(self._fbo.read(components=3, attachment=0, alignment=1), np.uint8).reshape(H, W, 3)
        di = np.frombuffer(self._fbo.read(components=2, attachment=1, dtype="f4"), np.float32).reshape(H, W, 2)
        depth = np.ascontiguousarray(di[..., 0])
        instance = di[..., 1].astype(np.int32) - 1
        return RenderOutput(rgb=rgb.copy(), depth=depth, instance=instance)

    @staticmethod
    def _check_lights(light: Light | Sequence[Light] | None) -> list[Light]:
        lights = [Light()] if light is None else [light] if isinstance(light, Light) else list(light)
        if not 1 <= len(lights) <= MAX_LIGHTS or not all(isinstance(li, Light) for li in lights):
            raise InputError(f"render: light must be a Light or a list of 1 to {MAX_LIGHTS} Lights, got {light!r:.120}")
        for i, li in enumerate(lights):
            if np.shape(li.direction) != (3,) or not np.linalg.norm(li.direction) > 0:
                raise InputError(f"render: light[{i}].direction must be a non-zero (3,) vector, got {li.direction!r}")
        return lights

    def _draw_shadow_map(self, items: list[tuple[_GpuMesh, np.ndarray, np.ndarray, tuple]], key: Light) -> None:
        """Draw the objects' depth along ``key`` into the shadow map; set the shade program's light frame."""
        ctx, mgl = self.ctx, self._moderngl
        if self._shadow is None:
            S = _SHADOW_MAP_SIZE
            tex = ctx.depth_texture((S, S))
            tex.compare_func = "<="  # sampler2DShadow: 1 where the looked-up point is not behind the stored depth
            tex.filter = (mgl.LINEAR, mgl.LINEAR)
            tex.repeat_x = tex.repeat_y = False
            self._shadow = (tex, ctx.framebuffer(depth_attachment=tex))
        tex, fbo = self._shadow
        pts = np.concatenate([(R @ m.corners.T).T + t for m, R, t, _ in items])  # (8 n, 3) mm, camera frame
        centre = 0.5 * (pts.min(0) + pts.max(0))
        radius = max(float(np.linalg.norm(pts - centre, axis=1).max()), 1e-3)
        w = -_unit(key.direction)  # the light's viewing direction
        u = np.cross(w, [0.0, 1.0, 0.0] if abs(w[1]) < 0.9 else [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        rot = np.stack([u, np.cross(w, u), w])  # rows: light frame axes; a right-handed frame
        texel = 2.0 * radius / _SHADOW_MAP_SIZE
        for prog in (self._prog_shadow, self._prog_shade):
            prog["shadow_rot"].write(rot.T.astype("f4").tobytes())  # column-major
            prog["shadow_centre"].value = tuple(centre)
            prog["shadow_inv_radius"].value = 1.0 / radius
        # normal offset of 2 texels against self-shadowing acne; the depth test compares in the same units
        self._prog_shade["shadow_offset"].value = 2.0 * texel
        fbo.use()
        fbo.viewport = (0, 0, _SHADOW_MAP_SIZE, _SHADOW_MAP_SIZE)
        fbo.clear(depth=1.0)
        ctx.enable(mgl.DEPTH_TEST)
        ctx.disable(mgl.BLEND | mgl.CULL_FACE)
        prog = self._prog_shadow
        for m, R, t, _ in items:
            prog["R"].write(R.T.astype("f4").tobytes())
            prog["t"].value = tuple(t)
            m.vao_shadow.render()

    # ------------------------------------------------------------------------------------------------------------
    def _mask_fbo(self, n_attachments: int) -> Any:
        if n_attachments not in self._mask_fbos:
            self._mask_fbos[n_attachments] = self.ctx.framebuffer(color_attachments=self._mask_rbs[:n_attachments])
        return self._mask_fbos[n_attachments]

    def _draw_masks(self, items: list[tuple[_GpuMesh, np.ndarray, np.ndarray, tuple]], K: np.ndarray, w: int, h: int) -> None:
        ctx, mgl = self.ctx, self._moderngl
        ctx.disable(mgl.DEPTH_TEST | mgl.CULL_FACE)
        ctx.enable(mgl.BLEND)
        ctx.blend_equation = mgl.MAX
        prog = self._prog_mask
        self._set_camera(prog, K, w, h)
        for slot, (m, R, t, _) in enumerate(items):
            prog["R"].write(R.T.astype("f4").tobytes())
            prog["t"].value = tuple(t)
            prog["slot"].value = slot
            m.vao_mask.render()
        ctx.blend_equation = mgl.FUNC_ADD
        ctx.disable(mgl.BLEND)

    def render_masks_full(self, objects: Sequence[ObjectPose], K: Any) -> np.ndarray:
        """Each object's full (unoccluded) silhouette inside the frame, as if it were alone in the scene.

        Args:
            objects: list of (mesh key, R (3, 3), t (3,) mm).
            K: the frame's camera (a Camera, or (3, 3) intrinsics in pixels), as :meth:`render`.
        Returns:
            (N, H, W) bool masks (BOP's ``mask``), in the order of ``objects``.
        """
        self._check_thread()
        K = self._check_K(K)
        items = self._check_objects(objects)
        W, H = self.width, self.height
        masks = np.zeros((len(items), H, W), dtype=bool)
        per_pass = 4 * _MAX_DRAW_BUFFERS
        for start in range(0, len(items), per_pass):
            chunk = items[start:start + per_pass]
            n_att = (len(chunk) + 3) // 4
            fbo = self._mask_fbo(n_att)
            fbo.use()
            fbo.viewport = (0, 0, W, H)
            fbo.clear(0.0, 0.0, 0.0, 0.0)
            self._draw_masks(chunk, K, W, H)
            for a in range(n_att):
                rgba = np.frombuffer(fbo.read(components=4, attachment=a), np.uint8).reshape(H, W, 4)
                for c in range(min(4, len(chunk) - 4 * a)):
                    masks[start + 4 * a + c] = rgba[..., c] > 127
        return masks

    def render_silhouette_full(
        self, key: Hashable, R: np.ndarray, t: np.ndarray, K: np.ndarray, max_size: int = 4096
    ) -> tuple[np.ndarray, tuple[int, int]]:
        """One object's whole silhouette, including the parts outside the frame (for BOP's ``px_count_all``
        and ``bbox_obj`` of truncated objects).

        The silhouette is rendered on a canvas around the projection of the model's bounding box, in the
        frame's pixel grid shifted by an integer offset; when part of that box is behind the near plane the
        canvas is BOP's: three frame sizes, centred on the frame.

        Args:
            key: mesh key. R: (3, 3); t: (3,) mm; K: (3, 3) intrinsics of this renderer's frame.
            max_size: largest canvas side in pixels; larger silhouettes are clipped to it.
        Returns:
            (mask, (x0, y0)): (h, w) bool silhouette whose pixel (0, 0) is frame pixel (x0, y0) (may be negative).
        """
        self._check_thread()
        K = self._check_K(K)
        ((m, R, t, tint),) = self._check_objects([(key, R, t)])
        pc = m.corners @ R.T + t
        if np.all(pc[:, 2] > self.near):
            uv = (pc @ K.T)[:, :2] / pc[:, 2:3]
            x0, y0 = (int(np.floor(v)) - 1 for v in uv.min(0))
            x1, y1 = (int(np.ceil(v)) + 1 for v in uv.max(0))
        else:
            x0, y0, x1, y1 = -self.width, -self.height, 2 * self.width - 1, 2 * self.height - 1
        w, h = min(x1 - x0 + 1, max_size), min(y1 - y0 + 1, max_size)
        if self._scratch is None or self._scratch[0] < w or self._scratch[1] < h:
            if self._scratch is not None:
                self._scratch[2].release()
                self._scratch_rb.release()
            sw = max(w, self._scratch[0] if self._scratch else 0, self.width)
            sh = max(h, self._scratch[1] if self._scratch else 0, self.height)
            self._scratch_rb = self.ctx.renderbuffer((sw, sh), components=4)
            self._scratch = (sw, sh, self.ctx.framebuffer(color_attachments=[self._scratch_rb]))
        fbo = self._scratch[2]
        fbo.use()
        fbo.viewport = (0, 0, w, h)
        fbo.clear(0.0, 0.0, 0.0, 0.0, viewport=(0, 0, w, h))
        Ks = K.copy()
        Ks[0, 2] -= x0
        Ks[1, 2] -= y0
        self._draw_masks([(m, R, t, tint)], Ks, w, h)
        red = np.frombuffer(fbo.read(viewport=(0, 0, w, h), components=1), np.uint8).reshape(h, w)
        return red > 127, (x0, y0)
