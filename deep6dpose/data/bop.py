"""BOP dataset I/O: object models, ``models_info.json``, camera and scene files, masks, images, a dataset index.

One function per file format, field names as in the BOP format (bop_toolkit's ``inout.py``):

* ``models/obj_{obj_id:06d}.ply`` and ``models/models_info.json`` (diameters, extents, symmetries; mm);
* ``camera.json`` (fx, fy, cx, cy, width, height, depth_scale);
* per scene ``{split}/{scene_id:06d}/``: ``scene_camera.json`` (``cam_K`` row-major 9 values, ``depth_scale``),
  ``scene_gt.json`` (``obj_id``, ``cam_R_m2c`` row-major 9 values, ``cam_t_m2c`` mm), ``scene_gt_info.json``
  (``bbox_obj``, ``bbox_visib`` as x, y, w, h, pixel counts, ``visib_fract``), ``rgb/{im_id:06d}.png|jpg`` (or
  ``gray/``), ``mask/{im_id:06d}_{gt_id:06d}.png`` and ``mask_visib/...`` (0/255 uint8 PNG).

The loaders and writers live in one module per kind of file (:mod:`~deep6dpose.data.bop_json` the shared JSON
part, :mod:`~deep6dpose.data.bop_models`, :mod:`~deep6dpose.data.bop_scene`, :mod:`~deep6dpose.data.bop_images`);
this module holds the dataset index (:class:`BOPDataset`) and re-exports their public names.

Every loader validates what it reads and raises :class:`deep6dpose.errors.BOPFormatError` naming the file and
the field at fault. Every writer is atomic (temporary file in the same folder, then ``os.replace``), so a reader
never sees a half-written file.

Conventions: ``x_cam = R @ x_model + t``, ``R`` = ``cam_R_m2c``, ``t`` = ``cam_t_m2c`` in millimetres, model
vertices in millimetres. Boxes inside the library are x1, y1, x2, y2; BOP's x, y, w, h is converted here.
"""

from __future__ import annotations

import os
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from deep6dpose.fileio import user_path
from deep6dpose.errors import BOPFormatError
from deep6dpose.structures import GTInstance

# One module per kind of BOP file; their public names stay importable from here.
from deep6dpose.data.bop_json import MAX_MM, PathLike, load_json, save_json
from deep6dpose.data.bop_models import (Mesh, known_object_names, load_models_info, load_ply, model_info_from_vertices,
                                        save_models_info, save_ply)
from deep6dpose.data.bop_scene import (MAX_GT_INSTANCES, _ROTATION_TOL, bbox_xywh_to_xyxy, gt_info_from_masks,
                                       gt_instances, load_camera, load_scene_camera, load_scene_gt, load_scene_gt_info,
                                       mask_to_bbox_xywh, projected_model_box, save_camera, save_scene_camera,
                                       save_scene_gt, save_scene_gt_info)
from deep6dpose.data.bop_images import image_path, load_image, load_mask, mask_path, save_image, save_mask
from deep6dpose.geometry.symmetry import check_symmetry_count, symmetry_transformations

__all__ = [
    "BOPDataset", "MAX_MM", "PathLike", "load_json", "save_json", "check_symmetry_count",
    "Mesh", "known_object_names", "load_models_info", "load_ply", "model_info_from_vertices", "save_models_info",
    "save_ply", "symmetry_transformations",
    "MAX_GT_INSTANCES", "bbox_xywh_to_xyxy", "gt_info_from_masks", "gt_instances", "load_camera",
    "load_scene_camera", "load_scene_gt", "load_scene_gt_info", "mask_to_bbox_xywh", "projected_model_box",
    "save_camera", "save_scene_camera", "save_scene_gt", "save_scene_gt_info",
    "image_path", "load_image", "load_mask", "mask_path", "save_image", "save_mask",
]

# ----------------------------------------------------------------------------------------------------------------
# Dataset index and scene writer
# ----------------------------------------------------------------------------------------------------------------

_SCENE_DIR = re.compile(r"^\d{6}$")


def _is_split_dir(p: Path) -> bool:
    return p.is_dir() and any(_SCENE_DIR.match(c.name) and (c / "scene_gt.json").is_file() for c in p.iterdir())


@dataclass
class _Scene:
    scene_id: int
    dir: Path
    camera: dict[int, dict]
    gt: dict[int, list[dict]]
    gt_info: dict[int, list[dict]] | None
    has_mask_visib: bool
    has_mask: bool
    image_paths: dict[int, Path] = field(default_factory=dict)


# Scenes a lazy dataset keeps loaded at once (the least recently used one goes first).
LAZY_SCENES = 4


class BOPDataset:
    """Read-only index of a BOP dataset split: images, intrinsics, ground-truth poses, boxes, masks and models.

    All scene files are loaded and validated up front (a malformed file fails at construction with a
    :class:`BOPFormatError` naming it); images and masks are read on demand. With ``lazy``, a scene's files are
    read and validated when one of its images is first asked for (by ``(scene_id, im_id)``,
    :meth:`image_ids`), and at most :data:`LAZY_SCENES` scenes are kept: a browser of a large dataset reads what
    it shows, in bounded memory (one scene's files are bounded by the ``MAX_JSON_BYTES`` setting).

    Args:
        path: a split folder (it holds 6-digit scene folders with ``scene_gt.json``, e.g. ``lmo/test``) or a
            dataset root (then ``split`` names the subfolder; when omitted the only split folder is used).
        split: split folder name under a dataset root (``"test"``, ``"train_pbr"``, ...).
        models: the models folder (with ``models_info.json`` and ``obj_{obj_id:06d}.ply``), or an already loaded
            ``{obj_id: info}`` dict; defaults to ``<root>/models`` when it exists. When models are known, every
            ``obj_id`` of ``scene_gt.json`` must be among them.
        dataset_name: name used for :func:`known_object_names` (defaults to the root folder's name).
        confine: called with every file's path before the file is read (JSON files, models, images, masks);
            it raises to refuse the file (the app's :func:`deep6dpose.app.roots.confine_file`: a symbolic link
            out of its data folders). None: every file is read.
        lazy: read each scene when it is first used (see above). ``images``, ``len()`` and ``num_instances``
            then read every scene's ``scene_gt.json`` once (not kept); ``scene_ids`` and the per-image methods
            called with ``(scene_id, im_id)`` do not. Without known models (``obj_ids`` from the ground truth)
            the dataset is read up front.

    Attributes:
        root: dataset root; split_dir: the split folder.
        images: list of ``(scene_id, im_id)``, sorted; the index ``i`` of every per-image method.
        models_info: ``{obj_id: info}`` (:func:`load_models_info`), empty when no models are known.
        obj_ids: sorted object ids (of the models when known, else those seen in the ground truth).
        names: ``{obj_id: name}`` (``models_info`` ``name``, else the known table, else ``obj_{obj_id:06d}``).
        camera: :func:`load_camera` of ``<root>/camera.json``, or None.
        models_dir: the models folder, or None.
    """

    def __init__(self, path: PathLike, split: str | None = None, models: PathLike | Mapping[int, Mapping] | None = None,
                 dataset_name: str | None = None, confine: Callable[[Path], Any] | None = None,
                 lazy: bool = False) -> None:
        self._confine = confine
        path = user_path(path, BOPFormatError)  # "~/data", "~nosuchuser/x", over-long names: a message each
        if not path.is_dir():
            raise BOPFormatError(f"{path}: dataset folder not found")
        if split is not None:
            split_dir = path / split
            if not _is_split_dir(split_dir):
                raise BOPFormatError(f"{split_dir}: split {split!r} not found (no 6-digit scene folders with "
                                     f"scene_gt.json)")
        elif _is_split_dir(path):
            split_dir = path
        else:
            splits = sorted(c.name for c in path.iterdir() if _is_split_dir(c))
            if not splits:
                raise BOPFormatError(f"{path}: neither a BOP split folder (6-digit scene folders with scene_gt.json)"
                                     f" nor a dataset root holding one")
            if len(splits) > 1:
                raise BOPFormatError(f"{path}: several splits {splits}; pass split=")
            split_dir = path / splits[0]
        self.split_dir = split_dir
        self.root = split_dir.parent
        self.dataset_name = dataset_name or self.root.name

        self.models_dir: Path | None = None
        if models is None:
            if (self.root / "models" / "models_info.json").is_file():
                self.models_dir = self.root / "models"
            self.models_info: dict[int, dict] = (load_models_info(self._checked(self.models_dir / "models_info.json"))
                                                 if self.models_dir else {})
        elif isinstance(models, Mapping):
            self.models_info = {int(k): dict(v) for k, v in models.items()}
        else:
            self.models_dir = user_path(models, BOPFormatError)
            self.models_info = load_models_info(self._checked(self.models_dir / "models_info.json"))
        self.camera = load_camera(self._checked(self.root / "camera.json")) if (self.root / "camera.json").is_file() else None

        self._known = self.models_info or None
        self._lazy = bool(lazy and self.models_info)
        self._scene_dirs: dict[int, Path] = {
            int(d.name): d for d in sorted(c for c in split_dir.iterdir() if _SCENE_DIR.match(c.name) and c.is_dir())
            if (d / "scene_gt.json").is_file()}
        self._scenes: OrderedDict[int, _Scene] = OrderedDict()
        self._image_ids: dict[int, list[int]] = {}  # per scene, once it was read (kept when the scene goes)
        self._images: list[tuple[int, int]] | None = None
        self._lock = threading.RLock()  # one dataset serves every session of the app
        if not self._lazy:
            for scene_id in self._scene_dirs:
                self._load(scene_id)
            self._images = [(s, im) for s in self._scene_dirs for im in self._image_ids[s]]

        seen = sorted({e["obj_id"] for s in self._scenes.values() for insts in s.gt.values() for e in insts})
        self.obj_ids: list[int] = sorted(self.models_info) if self.models_info else seen
        table = known_object_names(self.dataset_name)
        self.names: dict[int, str] = {
            o: self.models_info.get(o, {}).get("name") or table.get(o) or f"obj_{o:06d}" for o in self.obj_ids}
        self._meshes: dict[int, Mesh] = {}

    def _checked(self, path: Path) -> Path:
        """``path``, after the ``confine`` check (which raises to refuse it)."""
        if self._confine is not None:
            self._confine(path)
        return path

    def __getstate__(self) -> dict:  # a DataLoader's worker processes get a copy: the lock is not pickled
        return {k: v for k, v in self.__dict__.items() if k != "_lock"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.RLock()

    def _load(self, scene_id: int) -> _Scene:
        """Scene ``scene_id``, read on first use (lazy: kept among the :data:`LAZY_SCENES` last used)."""
        with self._lock:
            scene = self._scenes.get(scene_id)
            if scene is None:
                if scene_id not in self._scene_dirs:
                    raise KeyError(f"{self.split_dir}: no scene {scene_id} (scenes: {self.scene_ids[:10]} ...)")
                scene = self._load_scene(self._scene_dirs[scene_id], self._known)
                self._image_ids[scene_id] = sorted(scene.gt)
                self._scenes[scene_id] = scene
                if self._lazy and len(self._scenes) > LAZY_SCENES:
                    self._scenes.popitem(last=False)
            elif self._lazy:
                self._scenes.move_to_end(scene_id)
            return scene

    @property
    def images(self) -> list[tuple[int, int]]:
        """``(scene_id, im_id)`` of every image, sorted (lazy: every scene is read once to list them)."""
        if self._images is None:
            self._images = [(s, im) for s in self._scene_dirs for im in self.image_ids(s)]
        return self._images

    def image_ids(self, scene_id: int) -> list[int]:
        """The sorted im_ids with ground truth of scene ``scene_id`` (lazy: reads that scene only)."""
        if scene_id not in self._image_ids:
            self._load(scene_id)
        return self._image_ids[scene_id]

    def _load_scene(self, d: Path, models_info: Mapping | None) -> _Scene:
        scene_id = int(d.name)
        gt = load_scene_gt(self._checked(d / "scene_gt.json"), models_info)
        camera = load_scene_camera(self._checked(d / "scene_camera.json"))
        info_path = d / "scene_gt_info.json"
        gt_info = load_scene_gt_info(self._checked(info_path)) if info_path.is_file() else None
        for im_id, insts in gt.items():
            if im_id not in camera:
                raise BOPFormatError(f"{d / 'scene_camera.json'}: im_id {im_id} (in scene_gt.json) is missing")
            if gt_info is not None:
                if im_id not in gt_info:
                    raise BOPFormatError(f"{d / 'scene_gt_info.json'}: im_id {im_id} (in scene_gt.json) is missing")
                if len(gt_info[im_id]) != len(insts):
                    raise BOPFormatError(f"{d / 'scene_gt_info.json'}: im_id {im_id} has {len(gt_info[im_id])} "
                                         f"entries, scene_gt.json has {len(insts)}")
        # One listing per folder instead of a stat per file: missing files fail here, with their names.
        listing = {sub: set(os.listdir(d / sub)) if (d / sub).is_dir() else set()
                   for sub in ("rgb", "gray", "mask", "mask_visib")}
        image_paths: dict[int, Path] = {}
        for im_id in sorted(gt):
            stem = f"{im_id:06d}"
            for sub, ext in (("rgb", ".png"), ("rgb", ".jpg"), ("rgb", ".jpeg"), ("gray", ".png"), ("gray", ".tif"),
                             ("gray", ".jpg")):
                if stem + ext in listing[sub]:
                    image_paths[im_id] = d / sub / (stem + ext)
                    break
            else:
                raise BOPFormatError(f"{d / 'rgb' / (stem + '.png')}: image file of im_id {im_id} not found (also looked "
                                     f"for rgb/{stem}.jpg and gray/{stem}.png|tif|jpg)")
            for sub in ("mask", "mask_visib"):
                if not listing[sub]:
                    continue
                for gt_id in range(len(gt[im_id])):
                    name = f"{stem}_{gt_id:06d}.png"
                    if name not in listing[sub]:
                        raise BOPFormatError(f"{d / sub / name}: mask file not found (im_id {im_id}, gt {gt_id})")
        return _Scene(scene_id, d, camera, gt, gt_info, bool(listing["mask_visib"]), bool(listing["mask"]), image_paths)

    def __len__(self) -> int:
        return len(self.images)

    def __repr__(self) -> str:
        return (f"BOPDataset({str(self.split_dir)!r}, {len(self._scene_dirs)} scenes, {len(self.images)} images, "
                f"{self.num_instances} instances, obj_ids={self.obj_ids})")

    @property
    def scene_ids(self) -> list[int]:
        """The scenes' ids, sorted (their folders: no scene file is read)."""
        return list(self._scene_dirs)

    @property
    def num_instances(self) -> int:
        """Number of ground-truth instances over all images (visible or not)."""
        if not self._lazy:
            return sum(len(s.gt[im]) for s in self._scenes.values() for im in s.gt)
        return sum(len(insts) for s in self._scene_dirs for insts in self._load(s).gt.values())

    def _scene(self, i: int | tuple[int, int]) -> tuple[_Scene, int]:
        """The scene and im_id of image ``i``: an index into :attr:`images`, or ``(scene_id, im_id)``."""
        scene_id, im_id = (int(i[0]), int(i[1])) if isinstance(i, tuple) else self.images[i]
        scene = self._load(scene_id)
        if im_id not in scene.gt:
            raise KeyError(f"{scene.dir / 'scene_gt.json'}: no im_id {im_id}")
        return scene, im_id

    def image_path(self, i: int | tuple[int, int]) -> Path:
        """Path of image ``i``'s RGB (or gray) file (checked by ``confine``). ``i``, here and in every per-image
        method: an index into :attr:`images`, or ``(scene_id, im_id)``."""
        scene, im_id = self._scene(i)
        return self._checked(scene.image_paths[im_id])

    def rgb(self, i: int | tuple[int, int]) -> np.ndarray:
        """Image ``i`` as (H, W, 3) uint8 RGB."""
        return load_image(self.image_path(i))

    def K(self, i: int | tuple[int, int]) -> np.ndarray:
        """Intrinsics of image ``i``: (3, 3) float64 ``cam_K`` in pixels."""
        scene, im_id = self._scene(i)
        return scene.camera[im_id]["cam_K"].copy()

    def scene_camera(self, i: int | tuple[int, int]) -> dict:
        """The full ``scene_camera.json`` entry of image ``i``."""
        scene, im_id = self._scene(i)
        return scene.camera[im_id]

    def has_masks(self, i: int | tuple[int, int]) -> bool:
        """Whether image ``i``'s scene has ``mask_visib/`` files."""
        return self._scene(i)[0].has_mask_visib

    def mask_visib(self, i: int | tuple[int, int], gt_id: int) -> np.ndarray | None:
        """(H, W) bool visible mask of instance ``gt_id`` of image ``i``, or None when the scene has no masks."""
        scene, im_id = self._scene(i)
        return load_mask(self._checked(mask_path(scene.dir, im_id, gt_id, visib=True))) if scene.has_mask_visib else None

    def mask(self, i: int | tuple[int, int], gt_id: int) -> np.ndarray | None:
        """(H, W) bool full (unoccluded) silhouette of instance ``gt_id`` of image ``i``, or None."""
        scene, im_id = self._scene(i)
        return load_mask(self._checked(mask_path(scene.dir, im_id, gt_id, visib=False))) if scene.has_mask else None

    def gt_info(self, i: int | tuple[int, int]) -> list[dict] | None:
        """The ``scene_gt_info.json`` entries of image ``i`` (aligned with :meth:`gt`), or None."""
        scene, im_id = self._scene(i)
        return None if scene.gt_info is None else scene.gt_info[im_id]

    def gt(self, i: int | tuple[int, int], load_masks: bool = True) -> list[GTInstance]:
        """Ground truth of image ``i``, one :class:`GTInstance` per ``scene_gt.json`` entry (invisible ones too).

        ``box`` is ``bbox_visib`` as x1, y1, x2, y2 (all zeros when the instance is not visible, ``bbox_visib``
        = -1s); without ``scene_gt_info.json`` it is the box of the projected 3D bounding box of the model (needs
        models_info; else zeros). ``mask_visib`` is loaded when ``load_masks`` and the scene has masks.
        ``extra`` holds ``scene_id``, ``im_id``, and when known ``bbox_obj`` (x1, y1, x2, y2) and ``px_count_visib``.
        """
        scene, im_id = self._scene(i)
        infos = scene.gt_info[im_id] if scene.gt_info is not None else None
        masks = None
        if load_masks and scene.has_mask_visib:
            masks = [load_mask(self._checked(mask_path(scene.dir, im_id, gt_id, visib=True)))
                     for gt_id in range(len(scene.gt[im_id]))]
        return gt_instances(scene.gt[im_id], infos, scene.camera[im_id]["cam_K"], self.models_info,
                            scene_id=scene.scene_id, im_id=im_id, masks_visib=masks)

    def model_path(self, obj_id: int) -> Path:
        """``models/obj_{obj_id:06d}.ply``."""
        if self.models_dir is None:
            raise BOPFormatError(f"{self.root}: no models folder known (pass models=)")
        return self._checked(self.models_dir / f"obj_{obj_id:06d}.ply")

    def model(self, obj_id: int) -> Mesh:
        """The object model of ``obj_id`` (:func:`load_ply`, cached)."""
        if obj_id not in self._meshes:
            self._meshes[obj_id] = load_ply(self.model_path(obj_id))
        return self._meshes[obj_id]
