"""Synthetic training scenes: BOP models rendered over photos and procedural backgrounds, with exact ground truth.

CLI (writes a complete, self-contained BOP dataset root; resumable)::

    python -m deep6dpose.cli.synth --models assets/objects --out out/synth --num-images 20000 --seed 0

writes ``OUT/camera.json``, ``OUT/models/`` (a copy of ``--models``), ``OUT/<split>/<scene_id:06d>/`` with
``rgb/*.jpg``, ``mask/``, ``mask_visib/``, ``scene_gt.json``, ``scene_camera.json``, ``scene_gt_info.json`` and
``OUT/synth_<split>.json`` (the options and seed, checked when a run resumes).

In memory, for on-the-fly training::

    gen = SceneGenerator("assets/objects", SynthOptions(width=320, height=240), seed=0)
    sample = gen.generate(17)   # the same image and ground truth as image 17 of the CLI with --seed 0

What a scene holds (what the network must survive on real photos): several target objects (several instances of
one object where allowed), mutual occlusions, objects partly leaving the frame, distractors (coloured primitives
and random blob meshes that are no target), a random directional key light + ambient (on request fill lights
and the key light's shadows), a photo (random crop, flip and
colour shift of scikit-image's bundled photos, or of the user's photos with ``--backgrounds DIR``, e.g. a COCO
folder or what ``scripts/backgrounds.sh`` collects) or procedural background (noise, gradients, random shapes),
then colour jitter, blur, sensor noise and JPEG compression (and, on request, colour temperature, hue and
saturation, motion blur and JPEG artefacts). Each image's random choices (background file and crop, camera
effects) are written to ``OUT/<split>/<scene_id>/scene_synth.json`` (im_id -> choices), beside BOP's files.

Pose convention: an object's view is sampled in its allocentric frame (as if it sat on the optical axis) and then
rotated onto its viewing ray, so the sampled view angle is what the camera sees wherever the object lands in the
image. The view direction has elevation ``e`` above the model's xy-plane (``e = 90``: looking down the model's
-z axis from +z, ``e = 0``: from the side, ``e < 0``: from below; ``--elevation -90 90`` is the full sphere;
``sin e`` is uniform, so views are uniform on the sphere's band), a uniform azimuth and a uniform in-plane
rotation about the optical axis. ``--distance`` bounds ``t_z`` (mm), the depth of the model origin.

Determinism: image ``g`` (global index: ``scene_id * images_per_scene + im_id``) depends only on ``(seed, g)``
and the options, never on ``--workers`` or on resuming.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from deep6dpose.errors import InputError
from deep6dpose.geometry import allocentric_to_egocentric
from deep6dpose.render.renderer import MAX_LIGHTS, Background, Light, Renderer

LMO_K = (572.4114, 573.57043, 325.2611, 242.04899)  # fx, fy, cx, cy of LM-O / LINEMOD (640 x 480)

# scikit-image's wheel ships these photos (no download); the gray ones are tinted at random.
_PHOTOS_RGB = ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry", "retina",
               "stereo_motorcycle", "cat")
_PHOTOS_GRAY = ("camera", "brick", "grass", "gravel", "moon", "coins", "cell", "clock")
_PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp")
_PROBABILITIES = ("photo_background", "blur", "noise", "color_temperature", "hsv", "motion_blur", "jpeg_artefacts",
                  "occluders", "cluster", "shadows", "confusers")
_OFF_VALUES: dict[str, Any] = {"backgrounds": [], "color_temperature": 0.0, "hsv": 0.0, "motion_blur": 0.0,
                               "jpeg_artefacts": 0.0, "occluders": 0.0, "decimation_iou": 0.0, "cluster": 0.0,
                               "lights": 1, "shadows": 0.0, "confusers": 0.0}
_DECIMATION_LEVELS = (1000, 2000, 4000, 8000, 16000, 32000, 64000, 128000)
_DECIMATION_VIEWS = 16
_DISTRACTOR_SEED = 20180917  # the distractor mesh bank is the same for every image seed
_N_DISTRACTOR_MESHES = 16


@dataclass
class SynthOptions:
    """Scene and image options of the generator (the CLI flags of the same names).

    Attributes:
        width, height: image size, pixels. K: fx, fy, cx, cy in pixels (OpenCV convention).
        objects_per_image: (min, max) target instances per image. max_instances_per_object: at most this many
            instances of one obj_id in an image (1 = LM-O's convention).
        distance: (min, max) ``t_z`` of target objects, mm. elevation: (min, max) view elevation, degrees.
        distractors: (min, max) distractor objects per image.
        distractor_models: optional BOP models folder (``obj_*.ply``) whose meshes join the distractor bank at
            their real size, unannotated: e.g. the dataset's other objects, which real test images show unlabelled
            (LM-O's photos contain the other LINEMOD objects). With it, half the distractors are such meshes.
        truncation: fraction of the image size by which object centres may lie outside the frame.
        photo_background: probability of a photo background (else procedural).
        backgrounds: folders of photos (read recursively: jpg, jpeg, png, webp, any case) that replace
            scikit-image's bundled photos as photo backgrounds, e.g. a COCO or VOC image folder, or the folders
            that ``scripts/backgrounds.sh`` fills. Each image draws a folder, then one of its files (both
            uniformly: give sets that should weigh the same as separate folders), a
            random crop of 35-100 % of its largest frame-shaped window, horizontal (p 0.5) and vertical (p 0.2)
            flips and a colour shift; the choice is recorded per image in ``scene_synth.json``.
        blur, noise: probabilities of a Gaussian blur (sigma 0.4-1.3 px) and of Gaussian sensor noise (sigma
            1-8 grey levels). jpg_quality: JPEG quality of the CLI.
        color_temperature: probability of a white-balance error: the image is tinted as a black body of
            2500-10000 K (uniform in mired) against 6500 K.
        hsv: probability of a hue shift (up to +-12 degrees) and a saturation gain (0.7-1.3).
        motion_blur: probability of a linear motion blur (3-9 px long, any direction).
        occluders: probability, per target instance, of an occluder patch cut from a photo (the
            ``backgrounds`` folders, else the bundled photos) pasted over it; ``mask_visib``, ``px_count_visib``,
            ``visib_fract`` and ``bbox_visib`` account for it. Recorded per image in ``scene_synth.json``.
        jpeg_artefacts: probability of a JPEG round trip at quality 25-80 inside the generator (before the
            CLI writes the image at ``jpg_quality``).
        cluster: probability per image that the targets stand close together, as objects on a table: a plane
            through a point projecting into the middle half of the frame (at a target distance), tilted 20-70
            degrees towards the camera, and each target's centre on it, lifted by its bounding radius along the
            plane's normal, within a disc of 1-1.5 times the radius whose area the targets' own discs would
            fill, ``sqrt(sum(r_i ** 2))`` (the non-interpenetration rule of the other placements holds; a target
            that finds no room is left out), so that they occlude each other as in LM-O. The plane is not drawn;
            distractors are placed as without it. Recorded per image in ``scene_synth.json`` (``cluster``).
        lights: the most lights per image (1 to ``render.MAX_LIGHTS``). Every image has the key light: a random
            direction on the camera's side, colour 0.85-1.15 per channel, ambient 0.15-0.5, diffuse 0.5-0.95,
            specular 0-0.5, shininess 4-64. With ``lights`` > 1 an image draws 1 to ``lights`` lights in all; each
            fill light has its own direction (camera's side), colour 0.8-1.2, no ambient, diffuse 0.15-0.5,
            specular 0-0.5 (more highlights) and shininess 4-64.
        confusers: probability, per primitive or blob distractor, that it wears the colours of a random target
            object: each bank mesh is painted, for each target, with the colour of the target's vertex nearest to
            it once both are scaled to a unit box, so that the detector cannot tell a target by its colours alone
            (real scenes hold other objects of a target's colours). Recorded per image in ``scene_synth.json``
            (``confusers``: the obj_id each one copies).
        shadows: probability per image that the key light casts shadows: the objects (targets and distractors)
            shadow themselves and each other (``Renderer.render(shadows=True)``); the background receives none.
            With ``lights`` > 1 or ``shadows`` > 0 each image's lights and shadow flag are recorded in
            ``scene_synth.json`` (``lights``, ``shadows``).
        max_faces: the most triangles a mesh keeps for rendering (rendering cost on a CPU rasteriser grows with
            triangle count); meshes with more are decimated.
        decimation_iou: with it (> 0), each mesh is decimated to the fewest triangles of 1000, 2000, 4000, ...
            (at most ``max_faces``) whose silhouettes, from 16 fixed views filling most of the frame, overlap the
            full mesh's by at least this IoU; the masks and images then keep the shape of the model that poses
            and ADD use. 0: decimate every larger mesh to ``max_faces`` triangles regardless of the error.
        images_per_scene: images per BOP scene folder (CLI).
    """

    width: int = 640
    height: int = 480
    K: tuple[float, float, float, float] = LMO_K
    objects_per_image: tuple[int, int] = (3, 8)
    max_instances_per_object: int = 2
    distance: tuple[float, float] = (400.0, 1500.0)
    elevation: tuple[float, float] = (0.0, 90.0)
    distractors: tuple[int, int] = (1, 4)
    distractor_models: str | None = None
    truncation: float = 0.1
    photo_background: float = 0.6
    backgrounds: tuple[str, ...] = ()
    blur: float = 0.4
    noise: float = 0.6
    color_temperature: float = 0.0
    hsv: float = 0.0
    motion_blur: float = 0.0
    jpeg_artefacts: float = 0.0
    occluders: float = 0.0
    cluster: float = 0.0
    lights: int = 1
    shadows: float = 0.0
    confusers: float = 0.0
    jpg_quality: int = 90
    max_faces: int = 64000
    decimation_iou: float = 0.99
    images_per_scene: int = 1000

    def __post_init__(self) -> None:
        def pair(name: str, lo_min: float | None = None, hi_max: float | None = None) -> None:
            v = getattr(self, name)
            if len(v) != 2 or v[0] > v[1] or (lo_min is not None and v[0] < lo_min) or (hi_max is not None and v[1] > hi_max):
                raise InputError(f"SynthOptions.{name} must be (min, max) with min <= max"
                                 f"{f', min >= {lo_min}' if lo_min is not None else ''}"
                                 f"{f', max <= {hi_max}' if hi_max is not None else ''}; got {tuple(v)}")
            setattr(self, name, tuple(v))

        if self.width <= 0 or self.height <= 0:
            raise InputError(f"SynthOptions: width and height must be positive, got {self.width}x{self.height}")
        if len(self.K) != 4 or min(self.K[0], self.K[1]) <= 0:
            raise InputError(f"SynthOptions.K must be fx,fy,cx,cy with positive focal lengths, got {self.K}")
        self.K = tuple(float(k) for k in self.K)
        pair("objects_per_image", 0)
        pair("distance", 1e-3)
        pair("elevation", -90, 90)
        pair("distractors", 0)
        if self.max_instances_per_object < 1:
            raise InputError(f"SynthOptions.max_instances_per_object must be >= 1, got {self.max_instances_per_object}")
        if not 1 <= self.jpg_quality <= 100:
            raise InputError(f"SynthOptions.jpg_quality must be in [1, 100], got {self.jpg_quality}")
        if not 0.0 <= self.decimation_iou < 1.0:
            raise InputError(f"SynthOptions.decimation_iou must be in [0, 1), got {self.decimation_iou}")
        if not isinstance(self.lights, (int, np.integer)) or not 1 <= self.lights <= MAX_LIGHTS:
            raise InputError(f"SynthOptions.lights must be an integer in [1, {MAX_LIGHTS}], got {self.lights!r}")
        self.lights = int(self.lights)
        if self.images_per_scene < 1:
            raise InputError(f"SynthOptions.images_per_scene must be >= 1, got {self.images_per_scene}")
        for name in _PROBABILITIES:
            v = getattr(self, name)
            if not 0.0 <= float(v) <= 1.0:
                raise InputError(f"SynthOptions.{name} is a probability in [0, 1], got {v}")
            setattr(self, name, float(v))
        if isinstance(self.backgrounds, (str, os.PathLike)):
            self.backgrounds = (self.backgrounds,)
        self.backgrounds = tuple(str(b) for b in self.backgrounds)
        for b in self.backgrounds:
            if not Path(b).is_dir():
                raise InputError(f"SynthOptions.backgrounds: {b} is not a folder")
            if not any(_is_photo_name(q) for q in Path(b).rglob("*")):
                raise InputError(f"SynthOptions.backgrounds: {b} holds no photos "
                                 f"(expected {', '.join(_PHOTO_SUFFIXES)} files, searched recursively)")
        if self.distractor_models is not None:
            self.distractor_models = str(self.distractor_models)
            if not sorted(Path(self.distractor_models).glob("obj_*.ply")):
                raise InputError(f"SynthOptions.distractor_models {self.distractor_models}: expected a BOP models "
                                 "folder with obj_XXXXXX.ply meshes")

    @property
    def K_matrix(self) -> np.ndarray:
        """(3, 3) float64 intrinsics."""
        fx, fy, cx, cy = self.K
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict:
        d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}
        # Options at their "off" value are left out, so datasets made before they existed resume unchanged.
        if d["distractor_models"] is None:
            del d["distractor_models"]
        for name, off in _OFF_VALUES.items():
            if d[name] == off:
                del d[name]
        return d


@dataclass
class SampleInstance:
    """One target instance of a generated image.

    Attributes:
        obj_id: BOP object id. R: (3, 3) ``cam_R_m2c``. t: (3,) ``cam_t_m2c``, mm.
        mask: (H, W) bool full (unoccluded) silhouette inside the frame (BOP ``mask``).
        mask_visib: (H, W) bool visible part (BOP ``mask_visib``).
        gt_info: BOP ``scene_gt_info`` entry: ``bbox_obj`` (x, y, w, h of the whole silhouette, also outside the
            frame), ``bbox_visib``, ``px_count_all`` (whole silhouette), ``px_count_valid`` (inside the frame),
            ``px_count_visib``, ``visib_fract``. Boxes use ``w = x_max - x_min + 1`` (as ``data/bop.py``).
    """

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    mask: np.ndarray
    mask_visib: np.ndarray
    gt_info: dict


@dataclass
class Sample:
    """One generated image with its ground truth.

    Attributes:
        index: global image index. rgb: (H, W, 3) uint8. K: (3, 3) intrinsics, pixels.
        instances: target instances (distractors are not listed), in ``gt_id`` order.
        meta: the per-image random choices (JSON-able): ``background`` (type; for photos the source, ``folder``
            index into :attr:`SynthOptions.backgrounds` and ``file`` relative to it, ``size_wh``, ``crop_xyxy`` in
            the photo's pixels, ``flip_h``, ``flip_v``, colour ``gain`` / ``bias``) and ``camera`` (the
            post-processing drawn; None for an effect not applied), and with ``occluders`` the pasted patches
            (``occluders``: target gt_id, shape, box, texture source). The CLI writes it to ``scene_synth.json``.
    """

    index: int
    rgb: np.ndarray
    K: np.ndarray
    instances: list[SampleInstance] = field(default_factory=list)
    meta: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------------------
# Random geometry
# --------------------------------------------------------------------------------------------------------------


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def view_rotation(elevation: float, azimuth: float, inplane: float) -> np.ndarray:
    """Allocentric ``cam_R_m2c`` of a camera on the optical axis looking at the model origin.

    Args:
        elevation: radians above the model's xy-plane (pi/2: camera on the model's +z axis).
        azimuth: radians about the model's z axis. inplane: radians about the camera's optical axis.
    Returns:
        (3, 3) rotation model -> camera (camera axes: x right, y down, z forward).
    """
    ce = math.cos(elevation)
    eye = np.array([ce * math.cos(azimuth), ce * math.sin(azimuth), math.sin(elevation)])  # camera position
    z = -eye
    up = np.array([0.0, 0.0, 1.0]) if abs(eye[2]) < 0.999 else np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    x = np.cross(z, up)  # with y = z x x pointing "down" in the image, model +z appears up
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return _rot_z(inplane) @ np.stack([x, y, z])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@dataclass
class _Mesh:
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None


def decimate(mesh: Any, max_faces: int) -> Any:
    """A mesh with at most ``max_faces`` triangles (quadric decimation), vertex colours carried over.

    Args:
        mesh: with ``vertices`` (N, 3) mm, ``faces`` (M, 3), optional ``colors`` (N, 3) uint8.
        max_faces: target triangle count; meshes already below it are returned unchanged.
    Returns:
        The mesh (decimated copy, normals recomputed by the renderer) or ``mesh`` itself.
    """
    if max_faces <= 0 or len(mesh.faces) <= max_faces:
        return mesh
    import fast_simplification
    from scipy.spatial import cKDTree

    v = np.asarray(mesh.vertices, np.float32)
    v2, f2 = fast_simplification.simplify(v, np.asarray(mesh.faces, np.int32), 1.0 - max_faces / len(mesh.faces))
    colors = None
    if getattr(mesh, "colors", None) is not None:
        _, nn = cKDTree(v).query(v2)  # decimated vertices lie on the surface: take the nearest original colour
        colors = np.asarray(mesh.colors)[nn]
    return _Mesh(np.asarray(v2, np.float32), np.asarray(f2, np.int32), colors)


def _distractor_bank(n: int) -> list[_Mesh]:
    """Distractor meshes of unit size (largest extent 1): primitives and random blobs, vertex-coloured."""
    import trimesh

    rng = np.random.default_rng(_DISTRACTOR_SEED)
    out = []
    makers = [
        lambda: trimesh.creation.box(extents=rng.uniform(0.2, 1.0, 3)),
        lambda: trimesh.creation.icosphere(subdivisions=2),
        lambda: trimesh.creation.cylinder(radius=rng.uniform(0.1, 0.5), height=1.0, sections=24),
        lambda: trimesh.creation.cone(radius=rng.uniform(0.2, 0.5), height=1.0, sections=24),
        lambda: trimesh.creation.capsule(height=rng.uniform(0.3, 1.0), radius=rng.uniform(0.1, 0.3), count=[16, 16]),
        lambda: trimesh.creation.annulus(r_min=rng.uniform(0.1, 0.3), r_max=0.5, height=rng.uniform(0.1, 0.4)),
        lambda: trimesh.convex.convex_hull(rng.standard_normal((12, 3))),
        None,  # a smooth random blob
    ]
    for i in range(n):
        make = makers[i % len(makers)]
        if make is None:
            m = trimesh.creation.icosphere(subdivisions=3)
            d = m.vertices
            freq = rng.normal(size=(3, 3)) * 2.0
            phase = rng.uniform(0, 2 * np.pi, 3)
            bump = 1.0 + 0.35 * np.sin(d @ freq + phase).sum(1) / 3.0
            m = trimesh.Trimesh(d * bump[:, None] * rng.uniform(0.4, 1.0, 3), m.faces, process=False)
        else:
            m = make()
        v = np.asarray(m.vertices, np.float64)
        v = (v - (v.max(0) + v.min(0)) / 2) / (v.max(0) - v.min(0)).max()
        # Two-tone or textured-looking colours so distractors are not flat blobs the detector learns to ignore.
        c1, c2 = rng.integers(40, 256, 3), rng.integers(40, 256, 3)
        w = (np.sin(v @ rng.normal(size=3) * rng.uniform(3, 15)) > 0)[:, None]
        colors = np.where(w, c1, c2).astype(np.uint8) if rng.random() < 0.6 else np.tile(c1.astype(np.uint8), (len(v), 1))
        out.append(_Mesh(v.astype(np.float32), np.asarray(m.faces, np.int32), colors))
    return out


def _confusers(model: Any, bank: list[_Mesh]) -> list[_Mesh]:
    """The bank's meshes painted with ``model``'s colours (see ``SynthOptions.confusers``).

    Args:
        model: a target mesh (``vertices`` (N, 3) mm, optional ``colors`` (N, 3) uint8).
        bank: unit-size distractor meshes (:func:`_distractor_bank`).
    Returns:
        one mesh per bank mesh: its geometry, each vertex coloured as the model's vertex nearest to it after both
        are centred and scaled to a unit box.
    """
    from scipy.spatial import cKDTree

    v = np.asarray(model.vertices, np.float64)
    colors = getattr(model, "colors", None)
    colors = np.full((len(v), 3), 180, np.uint8) if colors is None else np.asarray(colors)[:, :3].astype(np.uint8)
    unit = (v - (v.max(0) + v.min(0)) / 2) / np.maximum(v.max(0) - v.min(0), 1e-9)
    tree = cKDTree(unit)
    out = []
    for m in bank:
        w = np.asarray(m.vertices, np.float64)
        _, nearest = tree.query((w - (w.max(0) + w.min(0)) / 2) / np.maximum(w.max(0) - w.min(0), 1e-9))
        out.append(_Mesh(m.vertices, m.faces, colors[nearest]))
    return out


def _load_photos() -> list[tuple[str, np.ndarray]]:
    """(name, (h, w, 3) uint8 RGB) of scikit-image's bundled photos."""
    import skimage.data

    photos = []
    for name in _PHOTOS_RGB + _PHOTOS_GRAY:
        try:
            im = getattr(skimage.data, name)()
        except Exception:  # an image that would need a download in this scikit-image version: skip it
            continue
        if isinstance(im, tuple):  # stereo pairs
            im = im[0]
        im = np.asarray(im)
        if im.dtype != np.uint8:
            im = (np.clip(im, 0, 1) * 255).astype(np.uint8) if im.dtype.kind == "f" else im.astype(np.uint8)
        if im.ndim == 2:
            im = np.repeat(im[:, :, None], 3, axis=2)
        photos.append((name, np.ascontiguousarray(im[:, :, :3])))
    return photos


def _is_photo_name(path: Path) -> bool:
    return path.suffix.lower() in _PHOTO_SUFFIXES and path.is_file()


@dataclass
class _PhotoFile:
    root: int  # index into SynthOptions.backgrounds
    rel: str  # POSIX path relative to that folder
    path: Path
    width: int  # pixels of the stored image (EXIF orientation ignored, as when decoding)
    height: int


def scan_backgrounds(folders: Sequence[str | os.PathLike]) -> list[_PhotoFile]:
    """The photos of background folders, read recursively, in a fixed order (folder order, then path).

    Each file's header is read (not its pixels); files that are not readable images are skipped with a
    :class:`UserWarning` naming them.

    Args:
        folders: folders of ``.jpg`` / ``.jpeg`` / ``.png`` / ``.webp`` files (any case), searched recursively.
    Returns:
        one entry per readable photo.
    Raises:
        InputError: a folder is missing or holds no readable photo (named).
    """
    import warnings

    from PIL import Image

    out = []
    for i, folder in enumerate(folders):
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError(f"--backgrounds {folder}: not a folder")
        files = sorted((q for q in folder.rglob("*") if _is_photo_name(q)), key=lambda q: q.relative_to(folder).as_posix())
        n_before = len(out)
        for q in files:
            try:
                with Image.open(q) as im:
                    w, h = im.size
                if w < 1 or h < 1:
                    raise ValueError(f"size {w}x{h}")
            except Exception as e:  # noqa: BLE001 - PIL raises many kinds for broken files
                warnings.warn(f"--backgrounds: skipped {q}: not a readable image ({type(e).__name__}: {e})", stacklevel=2)
                continue
            out.append(_PhotoFile(i, q.relative_to(folder).as_posix(), q, int(w), int(h)))
        if len(out) == n_before:
            raise InputError(f"--backgrounds {folder}: no readable photos (expected {', '.join(_PHOTO_SUFFIXES)} "
                             "files, searched recursively)")
    return out


class _PhotoFolder:
    """Decoded background photos on demand, downscaled at decode time, kept in a memory-bounded LRU cache.

    Decoding a large photo costs far more than rendering an image (0.3-1.5 s for a 4K JPEG or PNG on a loaded
    CPU), so the cache (1 GiB by default) is sized to hold a few hundred wallpapers and textures: each is decoded
    once per process. A photo whose pixels cannot be decoded (a truncated file whose header was fine) is skipped
    with a warning and replaced by the next readable one, so the choice stays a function of the index and the
    files.
    """

    def __init__(self, files: list[_PhotoFile], min_side: int, cache_bytes: int = 1 << 30) -> None:
        from collections import OrderedDict

        self.files = files
        roots = sorted({f.root for f in files})
        self.starts = [next(i for i, f in enumerate(files) if f.root == r) for r in roots]  # files are in root order
        self.counts = [sum(f.root == r for f in files) for r in roots]
        self.min_side = int(min_side)
        self.cache_bytes = int(cache_bytes)
        self._cache: "OrderedDict[int, np.ndarray]" = OrderedDict()
        self._bytes = 0
        self._bad: set[int] = set()

    def _decode(self, k: int) -> np.ndarray | None:
        """(h, w, 3) uint8 RGB of photo ``k``, reduced at decode time by the power of two (at most 8) that keeps
        its shorter side >= ``min_side``; None when it cannot be decoded."""
        import cv2

        f = self.files[k]
        factor = 1
        while factor < 8 and min(f.width, f.height) // (2 * factor) >= self.min_side:
            factor *= 2
        flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}[factor] | cv2.IMREAD_IGNORE_ORIENTATION
        try:
            bgr = cv2.imread(str(f.path), flags)
        except cv2.error:
            bgr = None
        if bgr is None or bgr.ndim != 3 or bgr.shape[0] < 1 or bgr.shape[1] < 1:
            return None
        return np.ascontiguousarray(bgr[:, :, ::-1])

    def get(self, k: int) -> tuple[int, np.ndarray]:
        """(index actually used, (h, w, 3) uint8 RGB) for photo ``k``.

        Raises:
            InputError: no photo of the folders can be decoded.
        """
        import warnings

        for step in range(len(self.files)):
            j = (k + step) % len(self.files)
            if j in self._bad:
                continue
            if j in self._cache:
                self._cache.move_to_end(j)
                return j, self._cache[j]
            img = self._decode(j)
            if img is None:
                self._bad.add(j)
                warnings.warn(f"--backgrounds: skipped {self.files[j].path}: its pixels cannot be decoded", stacklevel=2)
                continue
            self._cache[j] = img
            self._bytes += img.nbytes
            while self._bytes > self.cache_bytes and len(self._cache) > 1:
                self._bytes -= self._cache.popitem(last=False)[1].nbytes
            return j, img
        raise InputError("--backgrounds: none of the photos can be decoded")


def _procedural_background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8: smooth noise, a gradient or a flat colour, often with random shapes on top."""
    import cv2

    kind = rng.integers(3)
    if kind == 0:  # smooth coloured noise at a random scale
        gh, gw = int(rng.integers(2, 40)), int(rng.integers(2, 40))
        img = cv2.resize(rng.integers(0, 256, (gh, gw, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    elif kind == 1:  # linear gradient between two colours
        a = rng.uniform(0, 2 * np.pi)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        s = xx * math.cos(a) / w + yy * math.sin(a) / h
        s = (s - s.min()) / max(s.max() - s.min(), 1e-6)
        c1, c2 = rng.uniform(0, 255, 3).astype(np.float32), rng.uniform(0, 255, 3).astype(np.float32)
        img = (c1 + s[..., None] * (c2 - c1)).astype(np.uint8)
    else:
        img = np.empty((h, w, 3), np.uint8)
        img[:] = rng.integers(0, 256, 3)
    if kind == 2 or rng.random() < 0.6:
        for _ in range(int(rng.integers(5, 40))):
            color = tuple(int(c) for c in rng.integers(0, 256, 3))
            shape = rng.integers(4)
            p = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            r = int(rng.integers(3, max(4, w // 4)))
            if shape == 0:
                cv2.circle(img, p, r, color, -1 if rng.random() < 0.7 else int(rng.integers(1, 6)))
            elif shape == 1:
                cv2.rectangle(img, p, (p[0] + int(rng.integers(-r, r)), p[1] + int(rng.integers(-r, r))), color, -1)
            elif shape == 2:
                pts = (np.array(p) + rng.integers(-r, r + 1, (int(rng.integers(3, 7)), 2))).astype(np.int32)
                cv2.fillPoly(img, [pts], color)
            else:
                q = (int(rng.integers(0, w)), int(rng.integers(0, h)))
                cv2.line(img, p, q, color, int(rng.integers(1, 8)))
    return img


def _apart(t: np.ndarray, radius: float, placed: Sequence[tuple[np.ndarray, float]]) -> bool:
    """Whether an object of bounding ``radius`` at ``t`` (mm) keeps clear of the ``placed`` (centre, radius) ones:
    interpenetrating objects would look impossible; 0.8 x the bounding spheres still allows close contact."""
    return all(np.linalg.norm(t - t2) > 0.8 * (radius + r2) for t2, r2 in placed)


def _bbox_xywh(mask_u8: np.ndarray, dx: int = 0, dy: int = 0) -> list[int]:
    """BOP box of a uint8 mask (``w = x_max - x_min + 1``, as ``data/bop.mask_to_bbox_xywh``); -1s when empty."""
    import cv2

    x, y, w, h = cv2.boundingRect(mask_u8)
    if w == 0 or h == 0:
        return [-1, -1, -1, -1]
    return [int(x + dx), int(y + dy), int(w), int(h)]


# --------------------------------------------------------------------------------------------------------------
# The generator
# --------------------------------------------------------------------------------------------------------------


class SceneGenerator:
    """Generates synthetic images with BOP ground truth, one per global index, deterministically.

    The OpenGL renderer is created on the first :meth:`generate` call, in the calling thread (contexts are
    thread-bound), so a generator may be built in one process and handed to data-loader workers before use.

    Args:
        models_dir: BOP models folder (``obj_XXXXXX.ply`` + ``models_info.json``).
        options: :class:`SynthOptions` (defaults: 640 x 480, LM-O intrinsics).
        seed: base seed; image ``index`` uses ``SeedSequence([seed, index])``.
        obj_ids: restrict to these object ids (default: all models of the folder).
    Raises:
        InputError: the folder has no ``obj_*.ply`` models or lacks a requested obj_id.
    """

    def __init__(self, models_dir: str | os.PathLike, options: SynthOptions | None = None, seed: int = 0,
                 obj_ids: Sequence[int] | None = None) -> None:
        self.models_dir = Path(models_dir)
        self.options = options or SynthOptions()
        self.seed = int(seed)
        found = {int(p.stem.split("_")[1]): p for p in sorted(self.models_dir.glob("obj_*.ply"))
                 if p.stem.split("_")[-1].isdigit()}
        if not found:
            raise InputError(f"{self.models_dir}: no BOP models (obj_XXXXXX.ply) found")
        if obj_ids is not None:
            missing = sorted(set(int(o) for o in obj_ids) - set(found))
            if missing:
                raise InputError(f"{self.models_dir}: no model for obj_id {missing}; found {sorted(found)}")
            found = {o: found[o] for o in sorted(set(int(o) for o in obj_ids))}
        self.model_paths = found
        self.obj_ids = sorted(found)
        self._renderer: Renderer | None = None
        self._radius: dict[Any, float] = {}
        self.render_faces: dict[int, int] = {}  # obj_id -> triangles rendered (after decimation), set up on first use
        # listed (headers read) here, so that a bad folder fails before anything is rendered or written
        self._background_files = scan_backgrounds(self.options.backgrounds) if self.options.backgrounds else []

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_renderer"] = None  # GL contexts cannot cross processes; the receiver makes its own
        state["_radius"] = {}
        return state

    def close(self) -> None:
        """Release the renderer (a later :meth:`generate` creates a new one)."""
        if self._renderer is not None:
            self._renderer.release()
            self._renderer = None

    def _fit_decimation(self, r: Renderer, mesh: Any) -> Any:
        """``mesh`` decimated as :attr:`SynthOptions.decimation_iou` and ``max_faces`` say (see there)."""
        o = self.options
        n = len(mesh.faces)
        levels = [f for f in _DECIMATION_LEVELS if f < min(n, o.max_faces)]
        chosen = None
        if o.decimation_iou > 0 and levels:
            v = np.asarray(mesh.vertices, np.float64)
            centre = (v.max(0) + v.min(0)) / 2
            radius = float(np.linalg.norm(v - centre, axis=1).max())
            K = o.K_matrix
            z = max(K[0, 0], K[1, 1]) * radius / (0.45 * min(o.width, o.height))  # the sphere fills 90 % of the frame
            rng = np.random.default_rng(_DISTRACTOR_SEED)
            poses = []
            for _ in range(_DECIMATION_VIEWS):
                R = _random_rotation(rng)
                t = np.linalg.inv(K) @ np.array([K[0, 2], K[1, 2], 1.0]) * z - R @ centre
                poses.append((R, t))
            r.add_mesh(("_fit", "full"), mesh)
            full = r.render_masks_full([(("_fit", "full"), R, t) for R, t in poses], K)
            for f in levels:
                cand = decimate(mesh, f)
                r.add_mesh(("_fit", "cand"), cand)
                sil = r.render_masks_full([(("_fit", "cand"), R, t) for R, t in poses], K)
                iou = min(float((a & b).sum()) / max(float((a | b).sum()), 1.0) for a, b in zip(full, sil))
                if iou >= o.decimation_iou:
                    chosen = cand
                    break
            r.remove_mesh(("_fit", "full"))
            r.remove_mesh(("_fit", "cand"))
        if chosen is None:
            chosen = decimate(mesh, o.max_faces)
        self._last_faces = len(chosen.faces)
        return chosen

    def _setup(self) -> Renderer:
        from deep6dpose.data.bop import load_ply

        o = self.options
        r = Renderer(o.width, o.height, near=10.0, far=max(10000.0, 4 * o.distance[1]))
        self._distractors = _distractor_bank(_N_DISTRACTOR_MESHES)
        for obj_id, path in self.model_paths.items():
            mesh = load_ply(path)
            v = np.asarray(mesh.vertices, np.float64)
            self._radius[obj_id] = float(np.linalg.norm(v - (v.max(0) + v.min(0)) / 2, axis=1).max())
            r.add_mesh(obj_id, self._fit_decimation(r, mesh))
            self.render_faces[obj_id] = self._last_faces
            if o.confusers > 0:
                for i, m in enumerate(_confusers(mesh, self._distractors)):
                    r.add_mesh(("confuser", obj_id, i), m)
        for i, m in enumerate(self._distractors):
            r.add_mesh(("distractor", i), m)
            self._radius[("distractor", i)] = float(np.linalg.norm(m.vertices, axis=1).max())
        self._model_distractors = []
        for i, path in enumerate(sorted(Path(o.distractor_models).glob("obj_*.ply")) if o.distractor_models else []):
            mesh = self._fit_decimation(r, load_ply(path))
            v = np.asarray(mesh.vertices, np.float64)
            centred = _Mesh((v - (v.max(0) + v.min(0)) / 2).astype(np.float32), np.asarray(mesh.faces, np.int32),
                            getattr(mesh, "colors", None))
            r.add_mesh(("distractor_model", i), centred)
            self._model_distractors.append(("distractor_model", i))
            self._radius[("distractor_model", i)] = float(np.linalg.norm(centred.vertices, axis=1).max())
        if o.backgrounds:  # the user's photos replace the bundled ones
            self._photo_names, self._photos = [], []
            self._folder = _PhotoFolder(self._background_files, min_side=max(o.width, o.height))
        else:
            self._folder = None
            loaded = _load_photos()
            self._photo_names = [n for n, _ in loaded]
            self._photos = [p for _, p in loaded]
            for i, p in enumerate(self._photos):
                r.add_texture(("photo", i), p)
        self._renderer = r
        return r

    # ----------------------------------------------------------------------------------------------------------
    def _place(self, rng: np.random.Generator, radius: float, placed: list[tuple[np.ndarray, float]],
               distance: tuple[float, float]) -> np.ndarray | None:
        """A translation (mm) whose projection lies in the (slightly enlarged) frame, away from placed objects."""
        o = self.options
        Kinv = np.linalg.inv(o.K_matrix)
        m = o.truncation
        for _ in range(30):
            u = rng.uniform(-m * o.width, (1 + m) * o.width)
            v = rng.uniform(-m * o.height, (1 + m) * o.height)
            tz = rng.uniform(*distance)
            t = Kinv @ np.array([u, v, 1.0]) * tz
            if _apart(t, radius, placed):
                return t
        return None

    def _table(self, rng: np.random.Generator, radii: Sequence[float]) -> dict[str, Any]:
        """The support plane of a clustered image (see ``SynthOptions.cluster``): centre (mm, camera frame), unit
        normal towards the camera, two in-plane axes and the disc's radius."""
        o = self.options
        u, v = rng.uniform(0.25, 0.75) * o.width, rng.uniform(0.25, 0.75) * o.height  # the middle of the frame
        centre = np.linalg.inv(o.K_matrix) @ np.array([u, v, 1.0]) * rng.uniform(*o.distance)
        view = -centre / np.linalg.norm(centre)  # towards the camera
        tilt = math.radians(rng.uniform(20.0, 70.0))  # the angle between the plane and the line of sight
        a = rng.normal(size=3)
        side = np.cross(view, a)
        side /= np.linalg.norm(side)
        normal = math.sin(tilt) * view + math.cos(tilt) * np.cross(side, view)
        e1 = np.cross(normal, side)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        footprint = math.sqrt(sum(r * r for r in radii))  # the disc that the objects' own discs would fill
        return {"centre": centre, "normal": normal, "axes": (e1, e2),
                "radius": float(rng.uniform(1.0, 1.5) * footprint), "tilt_deg": math.degrees(tilt)}

    def _place_on(self, rng: np.random.Generator, table: dict[str, Any], radius: float,
                  placed: list[tuple[np.ndarray, float]]) -> np.ndarray | None:
        """A centre on ``table`` (lifted by ``radius``) in the enlarged frame and apart from ``placed``."""
        o = self.options
        K, m = o.K_matrix, o.truncation
        e1, e2 = table["axes"]
        for _ in range(30):
            rho, phi = table["radius"] * math.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            t = table["centre"] + rho * (math.cos(phi) * e1 + math.sin(phi) * e2) + radius * table["normal"]
            if t[2] <= 0:
                continue
            u, v = (K @ t)[:2] / t[2]
            if (-m * o.width <= u <= (1 + m) * o.width and -m * o.height <= v <= (1 + m) * o.height
                    and _apart(t, radius, placed)):
                return t
        return None

    def generate(self, index: int) -> Sample:
        """The image of global index ``index`` with its ground truth.

        Returns:
            :class:`Sample`: rgb (H, W, 3) uint8, K (3, 3), and per target instance obj_id, R, t (mm), full and
            visible masks and the BOP ``scene_gt_info`` entry.
        """
        import cv2

        r = self._renderer or self._setup()
        o = self.options
        W, H = o.width, o.height
        K = o.K_matrix
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(index)]))

        # Targets: obj_ids with replacement, at most max_instances_per_object of each.
        n_max = len(self.obj_ids) * o.max_instances_per_object
        n = min(int(rng.integers(o.objects_per_image[0], o.objects_per_image[1] + 1)), n_max)
        pool = np.repeat(self.obj_ids, o.max_instances_per_object)
        chosen = [int(x) for x in rng.choice(pool, size=n, replace=False)] if n else []
        placed: list[tuple[np.ndarray, float]] = []
        targets = []
        meta: dict[str, Any] = {}
        table = None
        if o.cluster > 0:  # off: no random draws, so images made without the option stay byte-identical
            if chosen and rng.random() < o.cluster:
                table = self._table(rng, [self._radius[i] for i in chosen])
            meta["cluster"] = None if table is None else {
                "centre_mm": [round(float(x), 2) for x in table["centre"]],
                "normal": [round(float(x), 5) for x in table["normal"]],
                "radius_mm": round(table["radius"], 2), "tilt_deg": round(table["tilt_deg"], 2)}
        s_lo, s_hi = (math.sin(math.radians(e)) for e in o.elevation)
        for obj_id in chosen:
            t = (self._place(rng, self._radius[obj_id], placed, o.distance) if table is None
                 else self._place_on(rng, table, self._radius[obj_id], placed))
            elev = math.asin(rng.uniform(s_lo, s_hi))
            R_allo = view_rotation(elev, rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi))
            tint = rng.uniform(0.9, 1.1, 3)  # per-instance albedo jitter: real objects never match their scan
            if t is None:
                continue
            placed.append((t, self._radius[obj_id]))
            targets.append((obj_id, allocentric_to_egocentric(R_allo, t), t, tint))

        distractors = []
        confusers: list[int] = []
        for _ in range(int(rng.integers(o.distractors[0], o.distractors[1] + 1))):
            if self._model_distractors and rng.random() < 0.5:  # a real object's mesh at its own size, in mm
                key = self._model_distractors[int(rng.integers(len(self._model_distractors)))]
                scale, radius, tint_range = 1.0, self._radius[key], (0.9, 1.1)
            else:  # a unit-size primitive scaled to the size range of LINEMOD objects (mm)
                key = ("distractor", int(rng.integers(len(self._distractors))))
                scale = rng.uniform(40.0, 220.0)
                radius, tint_range = 0.6 * scale, (0.6, 1.2)
                # off: no random draws, so images made without the option stay byte-identical
                if o.confusers > 0 and rng.random() < o.confusers:
                    copied = self.obj_ids[int(rng.integers(len(self.obj_ids)))]
                    key, tint_range = ("confuser", copied, key[1]), (0.9, 1.1)
            t = self._place(rng, radius, placed, (o.distance[0], o.distance[1] * 1.2))
            R = _random_rotation(rng) * scale
            tint = rng.uniform(*tint_range, 3)
            if t is None:
                continue
            placed.append((t, radius))
            distractors.append((key, R, t, tint))
            if key[0] == "confuser":
                confusers.append(int(key[1]))
        if o.confusers > 0:
            meta["confusers"] = confusers

        d = rng.normal(size=3)
        d[2] = -abs(d[2]) - 0.3  # light on the camera's side of the scene
        lights = [Light(direction=d, color=rng.uniform(0.85, 1.15, 3), ambient=rng.uniform(0.15, 0.5),
                        diffuse=rng.uniform(0.5, 0.95), specular=rng.uniform(0.0, 0.5), shininess=rng.uniform(4, 64))]
        # off (one light, no shadows): no random draws, so images made without the options stay byte-identical
        for _ in range(int(rng.integers(0, o.lights)) if o.lights > 1 else 0):
            d = rng.normal(size=3)
            d[2] = -abs(d[2]) - 0.3
            lights.append(Light(direction=d, color=rng.uniform(0.8, 1.2, 3), ambient=0.0,
                                diffuse=rng.uniform(0.15, 0.5), specular=rng.uniform(0.0, 0.5),
                                shininess=rng.uniform(4, 64)))
        shadows = bool(rng.random() < o.shadows) if o.shadows > 0 else False
        if o.lights > 1 or o.shadows > 0:
            meta["lights"] = [{"direction": [round(float(x), 5) for x in li.direction / np.linalg.norm(li.direction)],
                               "color": [round(float(c), 4) for c in li.color], "ambient": round(float(li.ambient), 4),
                               "diffuse": round(float(li.diffuse), 4), "specular": round(float(li.specular), 4),
                               "shininess": round(float(li.shininess), 2)} for li in lights]
            meta["shadows"] = shadows

        n_photos = len(self._folder.files) if self._folder is not None else len(self._photos)
        if n_photos and rng.random() < o.photo_background:
            if self._folder is not None:  # a folder, then one of its files, uniformly
                starts, counts = self._folder.starts, self._folder.counts
                fi = int(rng.integers(len(starts))) if len(starts) > 1 else 0
                k, image = self._folder.get(starts[fi] + int(rng.integers(counts[fi])))
                f = self._folder.files[k]
                ph, pw = f.height, f.width
                source: dict[str, Any] = {"source": "folder", "folder": f.root, "file": f.rel}
            else:
                k = int(rng.integers(n_photos))
                ph, pw = self._photos[k].shape[:2]
                source = {"source": "skimage", "file": self._photo_names[k]}
            scale = rng.uniform(0.35, 1.0)
            cw = min(pw, ph * W / H) * scale
            ch = cw * H / W
            x0, y0 = rng.uniform(0, pw - cw), rng.uniform(0, ph - ch)
            crop = [x0, y0, x0 + cw, y0 + ch]
            flip_h, flip_v = bool(rng.random() < 0.5), bool(rng.random() < 0.2)
            if flip_h:
                crop[0], crop[2] = crop[2], crop[0]
            if flip_v:
                crop[1], crop[3] = crop[3], crop[1]
            gain, bias = rng.uniform(0.6, 1.3, 3), rng.uniform(-0.1, 0.1, 3)
            if self._folder is not None:  # decoded downscaled: the crop in the decoded image's pixels
                sx, sy = image.shape[1] / pw, image.shape[0] / ph
                bg = Background(image, crop=[crop[0] * sx, crop[1] * sy, crop[2] * sx, crop[3] * sy], gain=gain, bias=bias)
            else:
                bg = Background(("photo", k), crop=crop, gain=gain, bias=bias)
            meta["background"] = {"type": "photo", **source, "size_wh": [int(pw), int(ph)],
                                  "crop_xyxy": [round(float(x0), 2), round(float(y0), 2), round(float(x0 + cw), 2),
                                                round(float(y0 + ch), 2)],
                                  "flip_h": flip_h, "flip_v": flip_v,
                                  "gain": [round(float(g), 4) for g in gain], "bias": [round(float(b), 4) for b in bias]}
        else:
            # Half resolution: the GPU stretches it (cheaper to draw, and the blur hides the upscaling).
            bg = Background(_procedural_background(rng, H // 2, W // 2))
            meta["background"] = {"type": "procedural"}

        objects = targets + distractors
        out = r.render(objects, K, background=bg, light=lights, shadows=shadows)
        full = r.render_masks_full([tg[:3] for tg in targets], K) if targets else np.zeros((0, H, W), bool)
        occluded = None
        if o.occluders > 0:  # off: no random draws, so images made without the option stay byte-identical
            occluded, meta["occluders"] = self._occlude(out.rgb, out.instance, len(targets), rng)

        instances = []
        for i, (obj_id, R, t, _) in enumerate(targets):
            # the visible part lies inside the full silhouette (two rasterisations can differ at edge pixels)
            visib = (out.instance == i) & full[i]
            if occluded is not None:
                visib &= ~occluded
            m_u8 = full[i].view(np.uint8)
            v_u8 = visib.view(np.uint8)
            n_valid = int(cv2.countNonZero(m_u8))
            bbox_obj = _bbox_xywh(m_u8)
            n_all = n_valid
            x, y, bw, bh = bbox_obj
            if n_valid == 0 or x == 0 or y == 0 or x + bw == W or y + bh == H:
                # Touches the border (or is outside): count the whole silhouette as BOP does (px_count_all).
                sil, (x0, y0) = r.render_silhouette_full(obj_id, R, t, K)
                su8 = sil.view(np.uint8)
                n_all = max(n_valid, int(cv2.countNonZero(su8)))
                bbox_obj = _bbox_xywh(su8, x0, y0)
            n_visib = int(cv2.countNonZero(v_u8))
            gt_info = {"bbox_obj": bbox_obj, "bbox_visib": _bbox_xywh(v_u8), "px_count_all": n_all,
                       "px_count_valid": n_valid, "px_count_visib": n_visib,
                       "visib_fract": float(n_visib / n_all) if n_all > 0 else 0.0}
            instances.append(SampleInstance(obj_id, R, t, full[i], visib, gt_info))

        rgb, meta["camera"] = self._post_process(out.rgb, rng)
        return Sample(index=int(index), rgb=rgb, K=K, instances=instances, meta=meta)

    def _photo_patch(self, rng: np.random.Generator, w: int, h: int) -> tuple[np.ndarray, dict]:
        """A (h, w, 3) uint8 random crop of a photo (the ``--backgrounds`` folders, else the bundled photos),
        with the crop recorded in the photo's own pixels."""
        import cv2

        if self._folder is not None:
            starts, counts = self._folder.starts, self._folder.counts
            fi = int(rng.integers(len(starts))) if len(starts) > 1 else 0
            k, image = self._folder.get(starts[fi] + int(rng.integers(counts[fi])))
            f = self._folder.files[k]
            src: dict[str, Any] = {"source": "folder", "folder": f.root, "file": f.rel}
            pw, ph = f.width, f.height
        elif self._photos:
            k = int(rng.integers(len(self._photos)))
            image = self._photos[k]
            src = {"source": "skimage", "file": self._photo_names[k]}
            ph, pw = image.shape[:2]
        else:
            image = _procedural_background(rng, h, w)
            return image, {"source": "procedural"}
        cw = min(pw, ph * w / h) * rng.uniform(0.15, 1.0)
        ch = cw * h / w
        x0, y0 = rng.uniform(0, pw - cw), rng.uniform(0, ph - ch)
        sx, sy = image.shape[1] / pw, image.shape[0] / ph
        a, b = int(x0 * sx), int(y0 * sy)
        c, d = max(a + 1, int(round((x0 + cw) * sx))), max(b + 1, int(round((y0 + ch) * sy)))
        patch = cv2.resize(image[b:d, a:c], (w, h), interpolation=cv2.INTER_LINEAR)
        src["crop_xyxy"] = [round(float(x0), 2), round(float(y0), 2), round(float(x0 + cw), 2), round(float(y0 + ch), 2)]
        return patch, src

    def _occlude(self, rgb: np.ndarray, instance: np.ndarray, n_targets: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, list[dict]]:
        """Paste photo-textured occluder patches over target objects, in place.

        Each target instance whose visible part has at least 64 pixels gets, with probability
        ``options.occluders``, one patch: an ellipse, a convex polygon or a blob (union of ellipses) of 30-80 % of
        the visible part's box in each direction, centred in that box, filled with a random photo crop under a
        random brightness gradient. Patches also cover whatever else lies under them.

        Args:
            rgb: (H, W, 3) uint8 rendered image, modified in place. instance: (H, W) int32 visible target index.
        Returns:
            (H, W) bool union of the patches (pixels no target is visible in), and one record per patch:
            ``target`` (gt_id), ``shape``, ``bbox_xywh`` (inside the frame), ``texture`` (source, file, crop).
        """
        import cv2

        H, W = instance.shape
        occluded = np.zeros((H, W), bool)
        records = []
        for i in range(n_targets):
            if rng.random() >= self.options.occluders:
                continue
            vis = (instance == i).view(np.uint8)
            if cv2.countNonZero(vis) < 64:
                continue
            x, y, bw, bh = cv2.boundingRect(vis)
            pw = max(8, int(round(bw * rng.uniform(0.3, 0.8))))
            ph = max(8, int(round(bh * rng.uniform(0.3, 0.8))))
            cx, cy = x + rng.uniform(0, 1) * bw, y + rng.uniform(0, 1) * bh
            x0, y0 = int(round(cx - pw / 2)), int(round(cy - ph / 2))
            shape = ("ellipse", "polygon", "blob")[int(rng.integers(3))]
            local = np.zeros((ph, pw), np.uint8)
            if shape == "ellipse":
                cv2.ellipse(local, (pw // 2, ph // 2), (max(1, pw // 2), max(1, ph // 2)), 0, 0, 360, 1, -1)
            elif shape == "polygon":
                pts = np.stack([rng.uniform(0, pw - 1, 9), rng.uniform(0, ph - 1, 9)], 1).astype(np.float32)
                cv2.fillConvexPoly(local, cv2.convexHull(pts).round().astype(np.int32), 1)
            else:
                for _ in range(3):
                    c = (int(rng.uniform(0.25, 0.75) * pw), int(rng.uniform(0.25, 0.75) * ph))
                    ax = (max(1, int(rng.uniform(0.15, 0.3) * pw)), max(1, int(rng.uniform(0.15, 0.3) * ph)))
                    cv2.ellipse(local, c, ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
            patch, src = self._photo_patch(rng, pw, ph)
            a = rng.uniform(0, 2 * np.pi)
            yy, xx = np.mgrid[0:ph, 0:pw].astype(np.float32)
            ramp = (xx * math.cos(a) / pw + yy * math.sin(a) / ph)
            ramp = (ramp - ramp.min()) / max(float(ramp.max() - ramp.min()), 1e-6)
            lo, hi = sorted(rng.uniform(0.45, 1.25, 2))
            shade = (lo + (hi - lo) * ramp)[..., None]
            patch = np.clip(patch.astype(np.float32) * shade, 0, 255).astype(np.uint8)
            # clip the patch to the frame
            fx0, fy0, fx1, fy1 = max(x0, 0), max(y0, 0), min(x0 + pw, W), min(y0 + ph, H)
            if fx1 <= fx0 or fy1 <= fy0:
                continue
            m = local[fy0 - y0:fy1 - y0, fx0 - x0:fx1 - x0].astype(bool)
            region = rgb[fy0:fy1, fx0:fx1]
            region[m] = patch[fy0 - y0:fy1 - y0, fx0 - x0:fx1 - x0][m]
            occluded[fy0:fy1, fx0:fx1] |= m
            records.append({"target": i, "shape": shape, "bbox_xywh": [fx0, fy0, fx1 - fx0, fy1 - fy0],
                            "pixels": int(m.sum()), "texture": src})
        return occluded, records

    def _post_process(self, rgb: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
        """The camera: colour jitter (per-channel gain / bias / gamma, colour temperature, via one lookup table),
        hue and saturation, Gaussian and motion blur, sensor noise, JPEG artefacts.

        Returns:
            (H, W, 3) uint8 image and what was applied (JSON-able; None for an effect not drawn).
        """
        import cv2

        o = self.options
        gain = rng.uniform(0.75, 1.25) * rng.uniform(0.9, 1.1, 3)
        bias = rng.uniform(-20, 20) + rng.uniform(-8, 8, 3)
        gamma = rng.uniform(0.8, 1.25)
        info: dict[str, Any] = {"gamma": round(float(gamma), 4), "gain": [round(float(g), 4) for g in gain],
                                "bias": [round(float(b), 3) for b in bias]}
        # Options off draw nothing, so that images made without them stay byte-identical.
        if o.color_temperature > 0:
            kelvin = None
            if rng.random() < o.color_temperature:
                kelvin = 1e6 / rng.uniform(100.0, 400.0)  # 10000 K .. 2500 K, uniform in mired
                gain = gain * _white_balance_gains(kelvin)
            info["color_temperature_K"] = None if kelvin is None else round(float(kelvin), 1)
        x = np.arange(256, dtype=np.float64)[:, None] / 255.0
        lut = np.clip(255.0 * x ** gamma * gain + bias, 0, 255).astype(np.uint8)  # (256, 3)
        out = cv2.LUT(rgb, lut.reshape(256, 1, 3))
        if o.hsv > 0:
            hs = None
            if rng.random() < o.hsv:
                dh, gs = int(rng.integers(-6, 7)), float(rng.uniform(0.7, 1.3))  # hue in OpenCV's 0-180 units
                hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)
                lut_h = ((np.arange(256) + dh) % 180).astype(np.uint8)
                lut_s = np.clip(np.arange(256) * gs, 0, 255).astype(np.uint8)
                hsv[..., 0] = cv2.LUT(hsv[..., 0], lut_h)
                hsv[..., 1] = cv2.LUT(hsv[..., 1], lut_s)
                out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
                hs = [2 * dh, round(gs, 4)]
            info["hue_deg_saturation_gain"] = hs
        info["blur_sigma"] = None
        if rng.random() < o.blur:
            sigma = rng.uniform(0.4, 1.3)
            out = cv2.GaussianBlur(out, (0, 0), sigma)
            info["blur_sigma"] = round(float(sigma), 4)
        if o.motion_blur > 0:
            mb = None
            if rng.random() < o.motion_blur:
                length, angle = int(rng.integers(3, 10)), float(rng.uniform(0, 180))
                k = np.zeros((length, length), np.float32)
                c, d = (length - 1) / 2, (length - 1) / 2
                dx, dy = d * math.cos(math.radians(angle)), d * math.sin(math.radians(angle))
                cv2.line(k, (round(c - dx), round(c - dy)), (round(c + dx), round(c + dy)), 1.0, 1)
                out = cv2.filter2D(out, -1, k / k.sum(), borderType=cv2.BORDER_REFLECT)
                mb = [length, round(angle, 2)]
            info["motion_blur_px_deg"] = mb
        info["noise_sigma"] = None
        if rng.random() < o.noise:
            sigma = rng.uniform(1.0, 8.0)
            # cv2's RNG is fast; seeding it from our generator keeps the noise deterministic.
            cv2.setRNGSeed(int(rng.integers(2**31)))
            noise = np.empty(out.shape, np.int16)
            cv2.randn(noise, 0, sigma)
            out = cv2.add(out, noise, dtype=cv2.CV_8U)
            info["noise_sigma"] = round(float(sigma), 4)
        if o.jpeg_artefacts > 0:
            q = None
            if rng.random() < o.jpeg_artefacts:
                q = int(rng.integers(25, 81))
                _, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q])
                out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            info["jpeg_quality"] = q
        return out, info


def _white_balance_gains(kelvin: float) -> np.ndarray:
    """(3,) RGB gains that tint a 6500 K-balanced image as a black body of ``kelvin`` (mean gain 1).

    Uses Tanner Helland's fit of the black-body colour (1000-40000 K).
    """

    def rgb(k: float) -> np.ndarray:
        t = k / 100.0
        r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
        g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
        b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
        return np.clip([r, g, b], 1.0, 255.0)

    g = rgb(kelvin) / rgb(6500.0)
    return g / g.mean()


# --------------------------------------------------------------------------------------------------------------
# Writing a BOP dataset (CLI)
# --------------------------------------------------------------------------------------------------------------


def _write_files(split_dir: Path, sample: Sample, options: SynthOptions) -> tuple[int, int, dict]:
    """Write the image and masks of a sample (atomically, each file); return (scene_id, im_id, JSON entries)."""
    from deep6dpose.data import bop

    scene_id, im_id = divmod(sample.index, options.images_per_scene)
    scene_dir = split_dir / f"{scene_id:06d}"
    bop.save_image(scene_dir / "rgb" / f"{im_id:06d}.jpg", sample.rgb, jpg_quality=options.jpg_quality)
    for gt_id, inst in enumerate(sample.instances):
        bop.save_mask(bop.mask_path(scene_dir, im_id, gt_id, visib=False), inst.mask)
        bop.save_mask(bop.mask_path(scene_dir, im_id, gt_id, visib=True), inst.mask_visib)
    entries = {
        "camera": {"cam_K": sample.K, "depth_scale": 1.0},
        "gt": [{"obj_id": i.obj_id, "cam_R_m2c": i.R, "cam_t_m2c": i.t} for i in sample.instances],
        "gt_info": [i.gt_info for i in sample.instances],
        "synth": sample.meta,
    }
    return scene_id, im_id, entries


class _SceneJSON:
    """The JSON files of one scene, kept in memory and rewritten atomically, ``scene_gt.json`` last: BOP's three
    and ``scene_synth.json`` (im_id -> the image's random choices, :attr:`Sample.meta`; not a BOP file).

    (a writer of whole scenes would write each image itself as it is added; here the image files are
    written by the worker processes, so only the JSON side is needed, with the same ordering guarantee.)
    """

    def __init__(self, scene_dir: Path) -> None:
        from deep6dpose.data import bop

        self.dir = scene_dir
        self.camera, self.gt, self.gt_info, self.synth = {}, {}, {}, {}
        if (scene_dir / "scene_gt.json").is_file():
            self.gt = bop.load_scene_gt(scene_dir / "scene_gt.json")
            if (scene_dir / "scene_camera.json").is_file():
                self.camera = {k: v for k, v in bop.load_scene_camera(scene_dir / "scene_camera.json").items() if k in self.gt}
            if (scene_dir / "scene_gt_info.json").is_file():
                self.gt_info = {k: v for k, v in bop.load_scene_gt_info(scene_dir / "scene_gt_info.json").items() if k in self.gt}
            # Images lacking camera or info entries (an interrupted flush) are redone.
            self.gt = {k: v for k, v in self.gt.items() if k in self.camera and k in self.gt_info}
            if (scene_dir / "scene_synth.json").is_file():
                synth = bop.load_json(scene_dir / "scene_synth.json")
                self.synth = {int(k): v for k, v in synth.items() if int(k) in self.gt}
        self.dirty = False

    def add(self, im_id: int, entries: dict) -> None:
        self.camera[im_id], self.gt[im_id], self.gt_info[im_id] = entries["camera"], entries["gt"], entries["gt_info"]
        self.synth[im_id] = entries["synth"]
        self.dirty = True

    def flush(self) -> None:
        from deep6dpose.data import bop

        if not self.dirty:
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        bop.save_scene_camera(self.dir / "scene_camera.json", self.camera)
        bop.save_scene_gt_info(self.dir / "scene_gt_info.json", self.gt_info)
        bop.save_json(self.dir / "scene_synth.json", self.synth)
        bop.save_scene_gt(self.dir / "scene_gt.json", self.gt)  # readers index by scene_gt: it goes last
        self.dirty = False


_WORKER: dict[str, Any] = {}


def _worker_init(models_dir: str, options: SynthOptions, seed: int, split_dir: str) -> None:
    import cv2

    cv2.setNumThreads(1)  # the pool already uses every core
    _WORKER["gen"] = SceneGenerator(models_dir, options, seed)
    _WORKER["split_dir"] = Path(split_dir)


def _worker_run(index: int) -> tuple[int, int, dict]:
    gen: SceneGenerator = _WORKER["gen"]
    return _write_files(_WORKER["split_dir"], gen.generate(index), gen.options)


def _copy_models(src: Path, dst: Path, symlink: bool = False) -> None:
    """Copy the models folder (PLY, textures, models_info.json) so the dataset is self-contained, or link it
    (a relative symbolic link, for datasets kept next to their models, such as ``assets/samples``)."""
    if dst.exists() and src.resolve() == dst.resolve():
        return
    if symlink:
        if dst.is_symlink() or dst.exists():
            raise InputError(f"{dst} exists and is not a link to {src}; remove it or drop --models-symlink")
        dst.symlink_to(os.path.relpath(src.resolve(), dst.parent.resolve()), target_is_directory=True)
        return
    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.iterdir()):
        q = dst / p.name
        if p.name == "models_info.json" or not p.is_file():
            continue
        if not q.exists() or q.stat().st_size != p.stat().st_size:
            tmp = dst / f".{p.name}.tmp"
            shutil.copyfile(p, tmp)
            os.replace(tmp, q)
    from deep6dpose.data import bop

    # models_info.json gains the object names of a known source dataset (e.g. LM-O's "ape", "can", ...) so
    # that checkpoints trained on the copy can name their classes
    infos = bop.load_models_info(src / "models_info.json")
    known = bop.known_object_names(src.resolve().parent.name)
    for obj_id, info in infos.items():
        if "name" not in info and obj_id in known:
            info["name"] = known[obj_id]
    bop.save_models_info(dst / "models_info.json", infos)


def done_indices(split_dir: Path, images_per_scene: int) -> set[int]:
    """Global indices of the images already complete in a split (listed in their scene's JSON files)."""
    done: set[int] = set()
    if not split_dir.is_dir():
        return done
    for d in sorted(split_dir.iterdir()):
        if d.is_dir() and d.name.isdigit() and (d / "scene_gt.json").is_file():
            s = _SceneJSON(d)
            done.update(int(d.name) * images_per_scene + im_id for im_id in s.gt)
    return done


def generate_dataset(models_dir: str | os.PathLike, out_dir: str | os.PathLike, num_images: int, seed: int = 0,
                     options: SynthOptions | None = None, split: str = "train_synth", workers: int = 2,
                     progress: bool = True, flush_every_s: float = 20.0, models_symlink: bool = False) -> int:
    """Write (or complete) a BOP dataset of ``num_images`` synthetic images; returns the number generated now.

    Images already listed in the split's JSON files are kept; the missing indices below ``num_images`` are
    generated. Resuming requires the same seed and options as the first run (``OUT/synth_<split>.json``).
    ``OUT/models`` is a copy of ``models_dir`` (or, with ``models_symlink``, a relative link to it).

    Raises:
        InputError: the output folder was made with a different seed or options, or bad arguments.
    """
    from deep6dpose.data import bop

    options = options or SynthOptions()
    models_dir, out_dir = Path(models_dir), Path(out_dir)
    if num_images < 0:
        raise InputError(f"--num-images must be >= 0, got {num_images}")
    if not split or "/" in split or split in ("models", "."):
        raise InputError(f"--split must be a plain folder name, got {split!r}")
    SceneGenerator(models_dir, options, seed)  # validates the models folder before anything is written
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = out_dir / f"synth_{split}.json"
    cfg = {"seed": int(seed), "options": options.to_json(), "models": sorted(p.name for p in models_dir.glob("obj_*.ply"))}
    if cfg_path.is_file():
        old = bop.load_json(cfg_path)
        if old != json.loads(json.dumps(cfg)):
            raise InputError(f"{cfg_path}: this split was generated with other settings ({old}); resuming needs the "
                             f"same --seed and options, or use another --out / --split")
    else:
        bop.save_json(cfg_path, cfg)
    _copy_models(models_dir, out_dir / "models", models_symlink)
    bop.save_camera(out_dir / "camera.json", options.K_matrix, options.width, options.height)

    split_dir = out_dir / split
    todo = sorted(set(range(num_images)) - done_indices(split_dir, options.images_per_scene))
    if not todo:
        return 0
    scenes: dict[int, _SceneJSON] = {}

    def scene(sid: int) -> _SceneJSON:
        if sid not in scenes:
            scenes[sid] = _SceneJSON(split_dir / f"{sid:06d}")
        return scenes[sid]

    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc=f"synth {split}", unit="img", disable=not progress)
    last_flush = time.monotonic()
    pool = None
    try:
        if workers <= 1:
            gen = SceneGenerator(models_dir, options, seed)
            results: Iterator = (_write_files(split_dir, gen.generate(i), options) for i in todo)
        else:
            # spawn: a forked child would inherit the parent's GL / thread state; each worker owns its context.
            pool = mp.get_context("spawn").Pool(workers, _worker_init, (str(models_dir), options, seed, str(split_dir)))
            results = pool.imap(_worker_run, todo, chunksize=4)
        for scene_id, im_id, entries in results:
            scene(scene_id).add(im_id, entries)
            bar.update(1)
            if time.monotonic() - last_flush > flush_every_s:
                for s in scenes.values():
                    s.flush()
                last_flush = time.monotonic()
    finally:
        for s in scenes.values():  # on interruption too: everything reported so far is complete on disk
            s.flush()
        bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()
    return len(todo)
