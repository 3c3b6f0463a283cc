"""The scene generator: random poses on viewing rays, placement, occlusion, lights, rendering, camera effects
and white balance, one image per global index, deterministically (:class:`SceneGenerator`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from deep6dpose.errors import InputError
from deep6dpose.geometry import allocentric_to_egocentric
from deep6dpose.render.renderer import Background, Light, Renderer
from deep6dpose.synth.backgrounds import _PhotoFolder, _load_photos, _procedural_background, scan_backgrounds
from deep6dpose.synth.decimation import _DECIMATION_LEVELS, _DECIMATION_VIEWS, _Mesh, decimate
from deep6dpose.synth.distractors import _DISTRACTOR_SEED, _N_DISTRACTOR_MESHES, _confusers, _distractor_bank
from deep6dpose.synth.options import Sample, SampleInstance, SynthOptions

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
        if o.soft_light > 0:  # off: no random draws, so images made without the option stay byte-identical
            meta["soft_light"] = None
            if rng.random() < o.soft_light:
                exposure = float(rng.uniform(0.6, 1.0))
                key = lights[0]
                lights[0] = Light(direction=key.direction, color=key.color, ambient=rng.uniform(0.45, 0.75),
                                  diffuse=rng.uniform(0.25, 0.55), specular=rng.uniform(0.0, 0.15),
                                  shininess=key.shininess)
                lights = [Light(direction=li.direction, color=li.color * exposure, ambient=li.ambient,
                                diffuse=li.diffuse, specular=li.specular, shininess=li.shininess) for li in lights]
                meta["soft_light"] = {"exposure": round(exposure, 4)}
        if o.lights > 1 or o.shadows > 0 or o.soft_light > 0:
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
