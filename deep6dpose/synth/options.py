"""The generator's options (:class:`SynthOptions`, the CLI flags of the same names) and what it returns for
one image (:class:`Sample`, :class:`SampleInstance`).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deep6dpose.errors import InputError
from deep6dpose.render.renderer import MAX_LIGHTS
from deep6dpose.synth.backgrounds import _PHOTO_SUFFIXES, _is_photo_name

LMO_K = (572.4114, 573.57043, 325.2611, 242.04899)  # fx, fy, cx, cy of LM-O / LINEMOD (640 x 480)

_PROBABILITIES = ("photo_background", "blur", "noise", "color_temperature", "hsv", "motion_blur", "jpeg_artefacts",
                  "occluders", "cluster", "shadows", "confusers", "soft_light")
_OFF_VALUES: dict[str, Any] = {"backgrounds": [], "color_temperature": 0.0, "hsv": 0.0, "motion_blur": 0.0,
                               "jpeg_artefacts": 0.0, "occluders": 0.0, "decimation_iou": 0.0, "cluster": 0.0,
                               "lights": 1, "shadows": 0.0, "confusers": 0.0, "soft_light": 0.0}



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
        soft_light: probability per image of soft, even lighting with a darker exposure, as in LM-O's photos
            (docs/findings.md, "The LM-O photos against the renders": the renders were brighter and shaded about
            twice as hard): the key light's ambient is redrawn in 0.45-0.75, its diffuse in 0.25-0.55 and its
            specular in 0-0.15, and every light's colour is scaled by an exposure drawn in 0.6-1.0. With it each
            image's lights and its ``soft_light`` draw (None, or ``{"exposure": e}``) are recorded in
            ``scene_synth.json``.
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
    soft_light: float = 0.0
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
