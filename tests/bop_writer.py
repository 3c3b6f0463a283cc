"""A writer of BOP scenes image by image, for the tests' small data sets (the generator, ``deep6dpose.synth.generator``,
writes its own)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from deep6dpose.data.bop import (
    _ROTATION_TOL,
    gt_info_from_masks,
    load_scene_camera,
    load_scene_gt,
    load_scene_gt_info,
    mask_path,
    save_image,
    save_mask,
    save_scene_camera,
    save_scene_gt,
    save_scene_gt_info,
)
from deep6dpose.structures import GTInstance

PathLike = str | os.PathLike


class SceneWriter:
    """Writes one BOP scene folder ``{split_dir}/{scene_id:06d}/`` image by image (used by the synthetic generator).

    Usage::

        with SceneWriter("out/train_synth", scene_id=0) as w:
            for im_id in range(n):
                if im_id in w.im_ids:          # resume: already written
                    continue
                w.add_image(im_id, rgb, K, instances, masks=full_masks, masks_visib=visible_masks)
                if im_id % 100 == 99:
                    w.flush()                   # make progress visible to readers

    Layout written: ``rgb/{im_id:06d}.png`` (or ``.jpg`` with ``image_ext=".jpg"``), ``mask/`` and
    ``mask_visib/{im_id:06d}_{gt_id:06d}.png`` (0/255), ``scene_camera.json``, ``scene_gt.json``,
    ``scene_gt_info.json``.

    Consistency: :meth:`add_image` writes the image and mask files at once (each atomically) and only keeps the
    JSON entries in memory; :meth:`flush` (and leaving the ``with`` block without an exception) rewrites the three
    JSON files atomically, ``scene_gt_info`` and ``scene_camera`` before ``scene_gt`` (the file readers index
    by). So a reader never sees a JSON entry whose files are missing; an interrupted run leaves at most orphan
    image files that the next run overwrites. An existing scene's JSON is loaded on construction and appended to
    (re-adding an ``im_id`` replaces it).
    """

    def __init__(self, split_dir: PathLike, scene_id: int, image_ext: str = ".png") -> None:
        if image_ext not in (".png", ".jpg"):
            raise ValueError(f"image_ext must be '.png' or '.jpg', got {image_ext!r}")
        self.scene_dir = Path(split_dir) / f"{int(scene_id):06d}"
        self.scene_id = int(scene_id)
        self.image_ext = image_ext
        d = self.scene_dir
        self.scene_camera: dict[int, dict] = load_scene_camera(d / "scene_camera.json") if (d / "scene_camera.json").is_file() else {}
        self.scene_gt: dict[int, list[dict]] = load_scene_gt(d / "scene_gt.json") if (d / "scene_gt.json").is_file() else {}
        self.scene_gt_info: dict[int, list[dict]] = load_scene_gt_info(d / "scene_gt_info.json") if (d / "scene_gt_info.json").is_file() else {}
        # Entries only in scene_camera/gt_info (an interrupted flush) are dropped: scene_gt is the authority.
        self.scene_camera = {k: v for k, v in self.scene_camera.items() if k in self.scene_gt}
        self.scene_gt_info = {k: v for k, v in self.scene_gt_info.items() if k in self.scene_gt}
        self._dirty = False

    @property
    def im_ids(self) -> set[int]:
        """im_ids already in the scene (written before, or added since)."""
        return set(self.scene_gt)

    def add_image(
        self,
        im_id: int,
        rgb: np.ndarray,
        K: np.ndarray,
        instances: Sequence[Mapping | GTInstance],
        masks: Sequence[np.ndarray] | None = None,
        masks_visib: Sequence[np.ndarray] | None = None,
        gt_info: Sequence[Mapping] | None = None,
        depth_scale: float = 1.0,
    ) -> None:
        """Add one image with its ground truth; writes the image and masks now, the JSON at :meth:`flush`.

        Args:
            im_id: image id (>= 0).
            rgb: (H, W, 3) uint8 RGB.
            K: (3, 3) intrinsics in pixels (``cam_K``).
            instances: per instance ``{"obj_id": int, "cam_R_m2c": (3, 3), "cam_t_m2c": (3,) mm}`` or
                :class:`GTInstance` (``obj_id``, ``R``, ``t``); the order defines ``gt_id``.
            masks: optional per instance (H, W) bool full silhouettes (written to ``mask/``).
            masks_visib: optional per instance (H, W) bool visible masks (written to ``mask_visib/``).
            gt_info: optional per instance ``scene_gt_info`` entries; when omitted and ``masks_visib`` is given,
                they are computed from the masks (:func:`gt_info_from_masks`).
            depth_scale: ``depth_scale`` of ``scene_camera.json``.
        """
        im_id = int(im_id)
        if im_id < 0:
            raise ValueError(f"im_id must be >= 0, got {im_id}")
        rgb = np.asarray(rgb)
        H, W = rgb.shape[:2]
        K = np.asarray(K, np.float64).reshape(3, 3)
        insts = []
        for inst in instances:
            if isinstance(inst, GTInstance):
                obj_id, R, t = inst.obj_id, inst.R, inst.t
            else:
                obj_id, R, t = inst["obj_id"], inst["cam_R_m2c"], inst["cam_t_m2c"]
            insts.append({"obj_id": int(obj_id), "cam_R_m2c": np.asarray(R, np.float64).reshape(3, 3),
                          "cam_t_m2c": np.asarray(t, np.float64).reshape(3)})
        for gt_id, e in enumerate(insts):  # fail here, not when a reader later loads the scene
            R, t = e["cam_R_m2c"], e["cam_t_m2c"]
            if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
                raise ValueError(f"add_image(im_id={im_id}): instance {gt_id} has non-finite cam_R_m2c/cam_t_m2c")
            if np.abs(R @ R.T - np.eye(3)).max() > _ROTATION_TOL or np.linalg.det(R) < 0:
                raise ValueError(f"add_image(im_id={im_id}): instance {gt_id} cam_R_m2c is not a rotation matrix")
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"add_image(im_id={im_id}): rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        n = len(insts)
        for name, ms in (("masks", masks), ("masks_visib", masks_visib), ("gt_info", gt_info)):
            if ms is not None and len(ms) != n:
                raise ValueError(f"add_image(im_id={im_id}): {name} has {len(ms)} entries for {n} instances")
        for name, ms in (("masks", masks), ("masks_visib", masks_visib)):
            for m in ms or []:
                if np.shape(m) != (H, W):
                    raise ValueError(f"add_image(im_id={im_id}): {name} must be ({H}, {W}), got {np.shape(m)}")

        for other in (".png", ".jpg"):  # a resumed run may switch formats; never leave two images of one im_id
            stale = self.scene_dir / "rgb" / f"{im_id:06d}{other}"
            if other != self.image_ext and stale.exists():
                stale.unlink()
        save_image(self.scene_dir / "rgb" / f"{im_id:06d}{self.image_ext}", rgb)
        for gt_id in range(n):
            if masks is not None:
                save_mask(mask_path(self.scene_dir, im_id, gt_id, visib=False), masks[gt_id])
            if masks_visib is not None:
                save_mask(mask_path(self.scene_dir, im_id, gt_id, visib=True), masks_visib[gt_id])

        if gt_info is None and masks_visib is not None:
            gt_info = [gt_info_from_masks(None if masks is None else masks[g], masks_visib[g]) for g in range(n)]
        self.scene_camera[im_id] = {"cam_K": K, "depth_scale": float(depth_scale)}
        self.scene_gt[im_id] = insts
        if gt_info is not None:
            self.scene_gt_info[im_id] = [dict(g) for g in gt_info]
        self._dirty = True

    def flush(self) -> None:
        """Write ``scene_camera.json``, ``scene_gt_info.json`` (when every image has infos) and ``scene_gt.json``."""
        if not self._dirty:
            return
        d = self.scene_dir
        save_scene_camera(d / "scene_camera.json", self.scene_camera)
        if self.scene_gt_info and set(self.scene_gt_info) == set(self.scene_gt):
            save_scene_gt_info(d / "scene_gt_info.json", self.scene_gt_info)
        save_scene_gt(d / "scene_gt.json", self.scene_gt)
        self._dirty = False

    def __enter__(self) -> "SceneWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.flush()
