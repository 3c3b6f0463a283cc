"""Inference API: ``Predictor.from_checkpoint(path)(image, K) -> list[Detection]`` (``K`` a
:class:`~deep6dpose.geometry.Camera` or a (3, 3) array).

The network sees images at native resolution up to ``config.max_size`` on the long side; its transform
(:class:`deep6dpose.model.transform.CameraTransform`) shrinks larger images, scales ``K`` with them and maps boxes
and masks back to the caller's pixels. Poses are physical (mm), so they need no mapping. One Predictor may be
shared between threads: calls are serialised.

The CPU fast path (``optimize=True``, the default; measured in ``benchmarks/bench_inference.py`` and
``docs/performance.md``) changes how the network is run, never what it returns above the score threshold:
the RoI heads' score threshold is the caller's, so the mask and pose branches and the mask pasting only run on
boxes that will be returned (a box below the threshold can only suppress lower-scoring boxes in the per-class
NMS, so the boxes above it are the same); the backbone's frozen batch norms are folded into its
convolutions (:func:`deep6dpose.model.network.fuse_frozen_batchnorm`, equal to float rounding); on the CPU the
convolution weights are stored channels-last (NHWC), the layout oneDNN is fastest with.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from deep6dpose import geometry
from deep6dpose import threads as _threads
from deep6dpose.model.checkpoint import Checkpoint, load_checkpoint, model_from_checkpoint
from deep6dpose.errors import InputError
from deep6dpose.images import read_image
from deep6dpose.model.network import fuse_frozen_batchnorm
from deep6dpose.inference.pnp import solve_pose
from deep6dpose.inference.refine import refine_poses, surface_points
from deep6dpose.inference.verify import ClassAlternative, VerifyOptions, refine_detections
from deep6dpose.inference.viewpoints import ViewpointModel, load_models
from deep6dpose.structures import Detection

__all__ = ["Predictor", "Detection"]


def _pick_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _test_time_config(cfg: Any, overrides: Mapping[str, Any]) -> Any:
    """``cfg`` with other values of its test-time fields, checked as a checkpoint's config is.

    Raises:
        InputError: a field outside :data:`deep6dpose.model.config.TEST_TIME_FIELDS`, or a value out of its range.
    """
    from deep6dpose.model.checkpoint import validate_config
    from deep6dpose.model.config import TEST_TIME_FIELDS
    from deep6dpose.errors import CheckpointError

    bad = sorted(set(overrides) - set(TEST_TIME_FIELDS))
    if bad:
        raise InputError(f"config_overrides: {', '.join(bad)} cannot change at test time (the weights depend on "
                         f"it); test-time fields: {', '.join(TEST_TIME_FIELDS)}")
    try:
        return validate_config(cfg.replace(**overrides))
    except CheckpointError as e:
        raise InputError(f"config_overrides: {e}") from None


def _refine_method(refine: bool | str) -> str | bool:
    """``refine`` as given by a caller -> False, ``"region"`` or ``"mask"``.

    Raises:
        InputError: any other value.
    """
    if refine is True or refine == "region":
        return "region"
    if refine is False or refine is None:
        return False
    if refine == "mask":
        return "mask"
    raise InputError(f"refine must be True / 'region', 'mask' or False, got {refine!r}")


class Predictor:
    """A loaded Deep-6DPose network ready for images.

    Attributes:
        classes: ``[(obj_id, name), ...]`` of the checkpoint.
        models_info: obj_id -> BOP models_info entry (mm).
        default_K: (3, 3) intrinsics the checkpoint was trained with; image_size: their (height, width).
        config: the :class:`~deep6dpose.model.config.ModelConfig`; summary: the training summary.
        score_threshold: detections below it are dropped (default: the config's ``box_score_thresh``).
        last_timing: seconds spent in the last call (``total``, ``network``, ``refine``).
        optimize: whether the fast path of the module docstring is on (False: the network as trained, with its
            heads run down to a score of 0.05; kept for measuring the fast path against it).
        refine: how poses are refined: False (the network's poses), ``"region"`` (the default of ``True``: each
            detection's hypotheses refined on the image's colours and verified against it,
            :mod:`deep6dpose.inference.verify`; needs the objects' models, ``models=DIR``) or ``"mask"`` (the
            silhouette fit to the predicted mask, :mod:`deep6dpose.inference.refine`; needs the objects' points,
            :meth:`set_object_points`, which ``models`` also gives); refine_options: keyword arguments of
            :func:`deep6dpose.inference.refine.refine_pose` (iterations, step sizes, ...) for ``"mask"``;
            verify_options: the :class:`~deep6dpose.inference.verify.VerifyOptions` of ``"region"``.
        object_points: obj_id -> (N, 3) model surface points (mm) the mask fit fits.
        viewpoint_models: obj_id -> :class:`~deep6dpose.inference.viewpoints.ViewpointModel` (the region
            refiner's contours, from ``models``); objects without one keep the network's pose.
    """

    def __init__(self, ckpt: Checkpoint, device: str = "auto", optimize: bool = True,
                 class_agnostic_nms: float | bool | None = None, pose_source: str | None = None,
                 refine: bool | str = False, object_points: Mapping[int, np.ndarray] | None = None,
                 config_overrides: Mapping[str, Any] | None = None,
                 models: str | os.PathLike | Mapping[int, str | os.PathLike] | None = None,
                 viewpoint_cache: str | os.PathLike | None = None, int8: str = "auto") -> None:
        """class_agnostic_nms: None keeps the checkpoint's ``config.class_agnostic_nms``; False turns NMS across
        classes off; an IoU in (0, 1] turns it on with that threshold.
        pose_source: None keeps the checkpoint's ``config.pose_source``; ``"regress"``, ``"pnp"`` or ``"auto"``
        override it (``"pnp"`` needs a checkpoint with a coordinate head).
        refine, object_points: see the class attributes; objects without points are not refined.
        models: a BOP models folder (``obj_XXXXXX.ply``, mm), or obj_id -> PLY path: the meshes of the
            checkpoint's objects for the refinement (:meth:`set_models`); viewpoint_cache: where their viewpoint
            models are cached (default :func:`deep6dpose.inference.viewpoints.default_cache_dir`).
        config_overrides: other values of the checkpoint's test-time config fields
        (:data:`deep6dpose.model.config.TEST_TIME_FIELDS`), e.g. ``{"rpn_post_nms_top_n_test": 100}``.
        int8: for a checkpoint with an int8 backbone (``config.quantization == "qat_int8"``): ``"auto"`` runs it
        in int8 where torch's int8 kernels run (the CPU) and emulates it in float32 elsewhere, with a warning;
        ``"require"`` refuses (:class:`~deep6dpose.errors.CheckpointError`) where int8 cannot run; ``"emulate"``
        always emulates (:func:`deep6dpose.model.quantize.int8_network`)."""
        self.device = _pick_device(device)
        if config_overrides:
            ckpt = dataclasses.replace(ckpt, config=_test_time_config(ckpt.config, config_overrides))
        if pose_source is not None:
            if pose_source not in ("regress", "pnp", "auto"):
                raise InputError(f"pose_source must be 'regress', 'pnp' or 'auto', got {pose_source!r}")
            if pose_source == "pnp" and not ckpt.config.coords_head:
                raise InputError("pose_source 'pnp' needs a checkpoint with a coordinate head (config.coords_head); "
                                 "this one has none")
            ckpt = dataclasses.replace(ckpt, config=ckpt.config.replace(pose_source=pose_source))
        self.model = model_from_checkpoint(ckpt, device=self.device, int8=int8).to(self.device).eval()
        if class_agnostic_nms is not None:
            iou = None if class_agnostic_nms is False else float(class_agnostic_nms)
            if iou is not None and not 0.0 < iou <= 1.0:
                raise InputError(f"class_agnostic_nms must be an IoU in (0, 1] or False, got {class_agnostic_nms!r}")
            self.model.cfg = self.model.cfg.replace(class_agnostic_nms=iou)
        self.optimize = bool(optimize)
        if self.optimize:
            fuse_frozen_batchnorm(self.model.backbone)
            if self.device.type == "cpu":
                # oneDNN's convolutions (depthwise ones above all) run about 1.5x faster on NHWC activations;
                # the output of each conv follows its weights' layout, so converting the weights is enough
                self.model.to(memory_format=torch.channels_last)
        self.config = self.model.cfg
        self.classes = list(ckpt.classes)
        self.models_info = dict(ckpt.models_info)
        self.default_K = np.asarray(ckpt.K, dtype=np.float64)
        self.image_size = ckpt.image_size
        self.summary = ckpt.summary
        self.score_threshold = float(ckpt.config.box_score_thresh)
        self.last_timing: dict[str, float] = {}
        self._lock = _threads.FairLock()  # first come, first served: sessions interleave with a video
        # the library's thread policy (deep6dpose.threads): threads per call from the cores others leave free
        self.thread_policy = _threads.ensure_configured()
        # the network's own threshold is lowered to 0.05 so a caller can ask for less than the default
        # (optimize=False; the fast path sets it to the caller's threshold on every call instead)
        self.model.roi_heads.score_thresh = min(0.05, self.score_threshold)
        self.refine = _refine_method(refine)
        self.refine_options: dict[str, Any] = {}
        self.verify_options = VerifyOptions()
        self.object_points: dict[int, np.ndarray] = {}
        self.viewpoint_models: dict[int, ViewpointModel] = {}
        self.viewpoint_cache = viewpoint_cache
        if object_points:
            self.set_object_points(object_points)
        if models is not None:
            self.set_models(models)

    def set_models(self, models: str | os.PathLike | Mapping[int, str | os.PathLike]) -> list[int]:
        """Load the objects' meshes for the refinement: their viewpoint models (built once per model file
        content and cached, :func:`deep6dpose.inference.viewpoints.load_models`) and their points for the mask fit.

        Args:
            models: a BOP models folder or obj_id -> PLY path. A folder may hold other objects too (they are not
                read); objects of the checkpoint without a model keep the network's pose.
        Returns:
            the obj_ids that have a model now.
        Raises:
            InputError: the folder or a file is missing, a mapping names an obj_id the checkpoint does not know,
                or the folder has none of the checkpoint's objects.
        """
        vms, points = load_models(models, [int(o) for o, _ in self.classes], self.viewpoint_cache)
        self.viewpoint_models.update(vms)
        self.object_points.update(self.prepare_object_points(points))
        return sorted(self.viewpoint_models)

    def set_object_points(self, points: Mapping[int, np.ndarray], n: int = 1000) -> None:
        """Give the refinement the objects' models: obj_id -> (V, 3) vertices (mm), at most ``n`` kept of each.

        Raises:
            InputError: an obj_id the checkpoint does not know, or vertices that are not a (V, 3) array.
        """
        self.object_points.update(self.prepare_object_points(points, n))

    def prepare_object_points(self, points: Mapping[int, np.ndarray], n: int = 1000) -> dict[int, np.ndarray]:
        """The ``object_points`` a call's refinement fits: at most ``n`` vertices of each model (a fixed subset).

        Raises:
            InputError: see :meth:`set_object_points`.
        """
        known = {int(o) for o, _ in self.classes}
        out = {}
        for oid, v in points.items():
            if int(oid) not in known:
                raise InputError(f"object points for obj_id {oid}: the checkpoint has no such object "
                                 f"(it knows {sorted(known)})")
            try:
                out[int(oid)] = surface_points(v, n)
            except ValueError as e:
                raise InputError(f"object points for obj_id {oid}: {e}") from None
        return out

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device: str = "auto", optimize: bool = True,
                        class_agnostic_nms: float | bool | None = None, pose_source: str | None = None,
                        refine: bool | str = False, object_points: Mapping[int, np.ndarray] | None = None,
                        config_overrides: Mapping[str, Any] | None = None,
                        models: str | os.PathLike | Mapping[int, str | os.PathLike] | None = None,
                        viewpoint_cache: str | os.PathLike | None = None, int8: str = "auto") -> "Predictor":
        """Load a checkpoint file (safetensors; pickles are refused) onto ``device`` ("auto", "cpu", "cuda");
        ``models``: the objects' BOP models folder, for ``refine=True`` (see :meth:`set_models`)."""
        return cls(load_checkpoint(path), device=device, optimize=optimize, class_agnostic_nms=class_agnostic_nms,
                   pose_source=pose_source, refine=refine, object_points=object_points,
                   config_overrides=config_overrides, models=models, viewpoint_cache=viewpoint_cache, int8=int8)

    @property
    def pose_source(self) -> str:
        """``"pnp"`` (poses from the predicted coordinates, the regressed pose where PnP fails) or ``"regress"``."""
        return self.config.resolved_pose_source

    @property
    def names(self) -> dict[int, str]:
        """obj_id -> object name."""
        return dict(self.classes)

    def camera_for(self, image_hw: tuple[int, int]) -> geometry.Camera:
        """The checkpoint's default camera scaled to an image of (height, width)."""
        return geometry.Camera(self.default_K, self.image_size).scaled_to(image_hw)

    def intrinsics_for(self, image_hw: tuple[int, int]) -> np.ndarray:
        """The checkpoint's default K (3, 3) scaled to an image of (height, width): :meth:`camera_for`'s ``K``."""
        return np.array(self.camera_for(image_hw).K)

    def __call__(self, image: Any, K: Any = None, score_threshold: float | None = None, refine: bool | None = None,
                 object_points: Mapping[int, np.ndarray] | None = None) -> list[Detection]:
        """Detect objects and their 6D poses in one image.

        Args:
            image: (H, W, 3) uint8 RGB array, a PIL image, or a path / bytes of an image file; any size.
            K: the camera of ``image``: a :class:`~deep6dpose.geometry.Camera` of its size (checked when it was
                made), or (3, 3) intrinsics in its own pixels (checked here); None uses the checkpoint's camera
                scaled to the size (:meth:`camera_for`).
            score_threshold: minimum score (default ``self.score_threshold``).
            refine: how to refine the poses (default ``self.refine``): True or ``"region"`` (on the image, with
                hypotheses and verification; needs ``models``), ``"mask"`` (on the predicted masks), False;
                object_points: obj_id -> model vertices (mm) for this call's mask fit (default ``self.object_points``).
        Returns:
            detections sorted by descending score.
        Raises:
            InputError: not an image, wrong dtype / shape, K not a valid intrinsic matrix, or ``refine`` asks for the
                region refiner and no object models were given (``models=DIR``).
        """
        return self.predict_batch([image], None if K is None else [K], score_threshold, refine, object_points)[0]

    def predict_batch(
        self, images: Sequence[Any], Ks: Sequence[Any] | None = None, score_threshold: float | None = None,
        refine: bool | str | None = None, object_points: Mapping[int, np.ndarray] | None = None,
    ) -> list[list[Detection]]:
        """:meth:`__call__` over several images in one network pass. ``Ks``: one K (or None) per image."""
        t0 = time.perf_counter()
        thr = self.score_threshold if score_threshold is None else float(score_threshold)
        if not 0.0 <= thr <= 1.0:
            raise InputError(f"score_threshold must be in [0, 1], got {thr}")
        if Ks is not None and len(Ks) != len(images):
            raise InputError(f"got {len(images)} images but {len(Ks)} intrinsic matrices")
        refine = _refine_method(self.refine if refine is None else refine)
        if refine == "region" and not self.viewpoint_models:
            raise InputError("refine=True (the region refiner) needs the objects' models, and none were given: "
                             "Predictor.from_checkpoint(path, models=DIR) with a BOP models folder "
                             "(obj_XXXXXX.ply); refine='mask' fits the predicted masks with object_points instead")
        points = self.object_points if object_points is None else self.prepare_object_points(object_points)
        rgbs, K_in, converted, network_s = self.detect(images, Ks, self.network_threshold(thr, refine))
        t3 = time.perf_counter()
        out = self.finish(refine, rgbs, K_in, converted, thr, points, copy=False)
        self.last_timing = {"total": time.perf_counter() - t0, "network": network_s,
                            "refine": time.perf_counter() - t3}
        return out

    def network_threshold(self, thr: float, refine: bool | str | None = None) -> float:
        """The score the network's heads run down to for a call at threshold ``thr``: ``thr`` itself, except for
        the region refiner with class hypotheses on (``verify_options.class_hypotheses``), whose hypotheses are
        the box's other classes down to ``verify_options.class_score`` (a slower pass of the heads)."""
        refine = _refine_method(self.refine if refine is None else refine)
        if refine == "region" and self.verify_options.class_hypotheses:
            return min(float(thr), float(self.verify_options.class_score))
        return float(thr)

    def detect(self, images: Sequence[Any], Ks: Sequence[Any] | None, thr: float
               ) -> tuple[list[np.ndarray], list[np.ndarray], list[tuple[list[Detection], list]], float]:
        """The network's part of :meth:`predict_batch`: each image's detections at or above ``thr``, unrefined.

        Returns:
            (rgbs, Ks, converted, seconds): the images as (H, W, 3) uint8, their checked (3, 3) intrinsics, per
            image (detections, their other poses) and the network's time.
        """
        rgbs = [read_image(im) for im in images]
        tensors, K_in = [], []
        for i, rgb in enumerate(rgbs):
            h, w = rgb.shape[:2]
            cam = self.camera_for((h, w)) if Ks is None or Ks[i] is None else geometry.as_camera(Ks[i], (h, w))
            K_in.append(np.array(cam.K))
            # uint8, as read: the network's transform shrinks the image before it becomes float
            tensors.append(torch.from_numpy(rgb if rgb.flags.writeable else rgb.copy()).permute(2, 0, 1)
                           .to(self.device))
        K_t = [torch.as_tensor(K, dtype=torch.float64, device=self.device) for K in K_in]
        t1 = time.perf_counter()
        with self._lock, torch.inference_mode(), self.thread_policy.call():
            if self.optimize:
                # torchvision keeps scores > score_thresh; the float32 just below thr keeps scores >= thr,
                # exactly the detections _to_detections returns
                self.model.roi_heads.score_thresh = float(np.nextafter(np.float32(thr), np.float32(-math.inf)))
            outs = self.model.predict(tensors, K_t, mask_threshold=0.5)
        t2 = time.perf_counter()
        converted = [self._to_detections(o, thr) for o in outs]
        return rgbs, K_in, converted, t2 - t1

    def finish(self, refine: str | bool, rgbs: Sequence[np.ndarray], K_in: Sequence[np.ndarray],
               converted: Sequence[tuple[list[Detection], list]], thr: float,
               points: Mapping[int, np.ndarray] | None = None, copy: bool = True) -> list[list[Detection]]:
        """The refinement's part of :meth:`predict_batch`: of :meth:`detect`'s output (at a threshold <= ``thr``)
        the detections at or above ``thr``, refined as ``refine`` (False, ``"mask"``, ``"region"``) asks; for
        ``"region"`` the lower-scored other classes of a box become its class hypotheses. With ``copy`` the input
        is not changed (the detections are copies; False refines them in place)."""
        import copy as _copy

        refine = _refine_method(refine)
        if copy:
            converted = [_copy.deepcopy(c) for c in converted]
        classes: list[list[list[ClassAlternative]]] = []
        if refine == "region":
            split = [self._split_classes(dets, alts, thr) for dets, alts in converted]
            converted, classes = [c for c, _ in split], [k for _, k in split]
        else:
            converted = [([d for d in dets if d.score >= thr], [a for d, a in zip(dets, alts) if d.score >= thr])
                         for dets, alts in converted]
        points = self.object_points if points is None else points
        if refine == "mask":
            with self._lock:  # the thread policy's per-call threads are process-wide
                for (dets, alts), K in zip(converted, K_in):
                    self._refine(dets, alts, K, points)
        elif refine == "region":
            with self._lock, self.thread_policy.call():
                for i, ((dets, alts), K) in enumerate(zip(converted, K_in)):
                    refine_detections(rgbs[i], K, dets, alts, classes[i], self.viewpoint_models,
                                      self.verify_options)
        return [dets for dets, _ in converted]

    def _split_classes(self, dets: list[Detection], alts: list[list[tuple[np.ndarray, np.ndarray]]], thr: float
                       ) -> tuple[tuple[list[Detection], list], list[list[ClassAlternative]]]:
        """The detections at or above ``thr`` (the caller's), and for each the other classes the network gave the
        same box below it (box IoU >= ``verify_options.class_iou``): their obj_id, score and pose."""
        from deep6dpose.metrics.pose_error import box_iou

        keep = [j for j, d in enumerate(dets) if d.score >= thr]
        floor = self.verify_options.class_score
        low = [d for d in dets if d.score < thr and floor > 0 and d.score >= floor]
        out_classes: list[list[ClassAlternative]] = []
        for j in keep:
            d = dets[j]
            cands = [ClassAlternative(a.obj_id, a.name, a.score, a.R, a.t) for a in low
                     if a.obj_id != d.obj_id and box_iou(a.box, d.box) >= self.verify_options.class_iou]
            best: dict[int, ClassAlternative] = {}
            for c in cands:  # one per class, the highest score
                if c.obj_id not in best or c.score > best[c.obj_id].score:
                    best[c.obj_id] = c
            out_classes.append(sorted(best.values(), key=lambda c: -c.score)[: self.verify_options.max_classes])
        return ([dets[j] for j in keep], [alts[j] for j in keep]), out_classes

    def _refine(self, dets: list[Detection], starts: list[list[tuple[np.ndarray, np.ndarray]]], K: np.ndarray,
                points: Mapping[int, np.ndarray] | None = None) -> None:
        """Refine each detection's pose on its mask in place, from its pose and its alternatives."""
        if not dets:
            return
        covered = np.zeros(dets[0].mask.shape, dtype=bool)
        for d in dets:
            covered |= d.mask
        points = self.object_points if points is None else points
        todo = [j for j, d in enumerate(dets) if d.obj_id in points and d.mask.any()]
        if not todo:
            return
        with self.thread_policy.call():
            results = refine_poses([([(dets[j].R, dets[j].t), *starts[j]], dets[j].mask,
                                     points[dets[j].obj_id], covered) for j in todo], K,
                                   **self.refine_options)
        for j, res in zip(todo, results):
            d = dets[j]
            if res.ok:
                d.silhouette_cost = res.cost_after
            if res.ok and res.accepted:
                d.R, d.t, d.refined = res.R, res.t, True
                if res.start > 0:  # the alternative won: the regressed pose where PnP had been chosen
                    d.pose_source = "regress"


    def _to_detections(self, out: dict[str, torch.Tensor], thr: float
                       ) -> tuple[list[Detection], list[list[tuple[np.ndarray, np.ndarray]]]]:
        """The detections of one image (``out``: :meth:`~deep6dpose.model.network.Deep6DPose.predict`'s dict, in
        the caller's pixels), and for each the other poses it had (the regressed one where PnP won)."""
        keep = out["scores"] >= thr
        boxes = out["boxes"][keep].cpu().numpy().astype(np.float64)
        boxes_net = out["net_boxes"][keep].cpu().numpy().astype(np.float64)
        K_net = out["net_K"].cpu().numpy().astype(np.float64)
        masks = out["masks"][keep, 0].cpu().numpy()
        coords = out["coords"][keep].cpu().numpy().astype(np.float64) if "coords" in out else None
        coords_mask = out["coords_mask"][keep].cpu().numpy().astype(np.float64) if "coords_mask" in out else None
        use_pnp = coords is not None and coords_mask is not None and self.pose_source == "pnp"
        cfg = self.config
        dets, alternatives = [], []
        for j, (lab, score) in enumerate(zip(out["labels"][keep].tolist(), out["scores"][keep].tolist())):
            obj_id, name = self.classes[lab - 1]
            R = out["R"][keep][j].cpu().numpy().astype(np.float64)
            t = out["t"][keep][j].cpu().numpy().astype(np.float64)
            source, inliers, alts = "regress", 0, []
            if use_pnp:
                # the pose is physical (mm): solved in the network's pixels with its K, it holds for the caller's
                res = solve_pose(coords[j], coords_mask[j], boxes_net[j], K_net, cfg.pnp_min_inliers,
                                 cfg.pnp_reprojection_px, min_inlier_ratio=cfg.pnp_min_inlier_ratio)
                inliers = res.inliers
                if res.ok:
                    alts = [(R, t)]
                    R, t, source = res.R, res.t, "pnp"
            alternatives.append(alts)
            dets.append(
                Detection(
                    obj_id=obj_id,
                    name=name,
                    score=float(score),
                    box=boxes[j],
                    mask=masks[j],
                    R=R,
                    t=t,
                    pose_source=source,
                    inliers=int(inliers),
                    coords=None if coords is None else coords[j],
                    coords_mask=None if coords_mask is None else coords_mask[j],
                )
            )
        return dets, alternatives
