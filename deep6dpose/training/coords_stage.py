"""Train the object-coordinate head on cached RoI features of the frozen detector.

``python -m deep6dpose.cli.coords_stage --checkpoint IN.safetensors --data DIR [--data DIR ...] --out DIR``

The coordinate head (:class:`deep6dpose.model.network.CoordsPredictor`, a sibling of the mask head) predicts for every cell
of a box the model coordinates of the surface seen there, and the pose is solved from them by PnP
(:mod:`deep6dpose.inference.pnp`). Its input is the mask branch's pooled RoI features (``roi_heads.mask_roi_pool``), a fixed
function of the image and the box once the detector is frozen, so, as ``deep6dpose.training.pose_stage`` does for the pose
head, this stage

1. runs the frozen network of ``IN`` over every training image (photometric augmentation, full frames) and pools
   the features of ``--jitter`` perturbed boxes per visible ground-truth instance; renders the annotated objects at
   their ground-truth poses (:mod:`deep6dpose.data.coords`: model coordinates of each visible pixel, of the pose's
   canonical symmetric equivalent, :mod:`deep6dpose.geometry.symmetry`) and samples them on each box's grid of cells. Shards
   of ``--shard-images`` images go to ``OUT/cache/shard_*.npz`` (targets) beside ``shard_*.feats.npy`` (float16
   features), each written atomically; a rerun skips finished shards with the same key.
2. trains ``roi_heads.coords_head`` and ``roi_heads.coords_predictor`` (warm-started from the mask head's weights,
   which already know the object's outline) with L1 on the visible cells (:func:`deep6dpose.model.network.coords_loss`),
   AdamW with warm-up and cosine decay. The last ``--val-shards`` shards are held out: each epoch logs their loss
   and the median translation and rotation errors of PnP on the predicted coordinates (on the ground-truth visible
   cells). State goes to ``OUT/coords_stage_state.pt`` every ``--checkpoint-every-min`` minutes and after every
   epoch; ``--resume`` continues.
3. writes ``OUT/model.safetensors``: ``IN`` plus the coordinate head, with ``coords_head`` on and ``pose_source``
   set to ``--pose-source`` (default ``"pnp"``); its summary keeps ``IN``'s and adds ``coords_stage``.

Every other weight of ``IN`` is unchanged, so detections, masks and the regressed poses stay as they were.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.utils.data import DataLoader

from deep6dpose.model.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from deep6dpose.cli.common import options_record
from deep6dpose.model.config import ModelConfig
from deep6dpose.data.coords import instance_coordinates, render_depth, sample_on_boxes
from deep6dpose.data.bop import BOPDataset
from deep6dpose.data.dataset import PhotometricAugment, PoseDetectionDataset, collate_fn
from deep6dpose.errors import Deep6DPoseError, InputError
from deep6dpose.model.network import Deep6DPose, build_model, coords_loss
from deep6dpose.inference.pnp import solve_pose
from deep6dpose.training import feature_cache
from deep6dpose.training.feature_cache import (augment_name, available_memory_bytes, build_shards, images_digest,
                                              jitter_boxes, network_fingerprint)
from deep6dpose.training.cached_stage import (branch_summary, cached_samples, stage_inputs, train_branch, train_only,
                                             with_branch)
from deep6dpose.training.stage_options import CachedStageOptions
from deep6dpose.geometry.symmetry import canonical_pose

STATE_FILE = "coords_stage_state.pt"
MODEL_FILE = "model.safetensors"
CACHE_DIR = "cache"
COORDS_PREFIXES = ("roi_heads.coords_head.", "roi_heads.coords_predictor.")
_SMALL = ("boxes", "labels", "coords", "valid", "R", "t", "K")
_VERSION = 2  # of the shard layout and targets; part of every shard's key


# ----------------------------------------------------------------------------------------------- network
def coords_network(base: Checkpoint, cfg: ModelConfig, from_mask_head: bool = True, seed: int = 0) -> Deep6DPose:
    """The network of ``base`` with a coordinate head (float32, eval mode).

    ``base``'s own coordinate head is kept when it has one of the same shape (a warm start); otherwise the head is
    new, started from the mask head's convolutions and deconvolution when ``from_mask_head`` (their shapes match
    when ``coords_layers`` equals ``mask_layers``), and the object extents are set from ``base.models_info``.
    """
    torch.manual_seed(seed)
    model = build_model(cfg.replace(backbone_weights=None), num_classes=len(base.classes))
    result = model.load_state_dict(base.state_dict, strict=False)
    foreign = [k for k in result.missing_keys if not k.startswith(COORDS_PREFIXES)] + list(result.unexpected_keys)
    if foreign:
        raise Deep6DPoseError(f"checkpoint weights do not fit its config: {len(foreign)} tensors (first: {foreign[0]})")
    heads = model.roi_heads
    assert heads.coords_head is not None and heads.coords_predictor is not None
    missing = set(result.missing_keys)
    if from_mask_head:  # a part of the head that base lacks starts as the mask head's counterpart
        if any(k.startswith("roi_heads.coords_head.") for k in missing):
            mask_state = heads.mask_head.state_dict()
            own = heads.coords_head.state_dict()
            if all(k in mask_state and mask_state[k].shape == v.shape for k, v in own.items()):
                heads.coords_head.load_state_dict(mask_state)
        dec = heads.mask_predictor.deconv
        if "roi_heads.coords_predictor.deconv.weight" in missing and \
                dec.weight.shape == heads.coords_predictor.deconv.weight.shape:
            heads.coords_predictor.deconv.load_state_dict(dec.state_dict())
    if "roi_heads.coords_predictor.size" in missing:
        heads.coords_predictor.set_extents(model_extents(base))
    return model.float().eval()


def model_extents(base: Checkpoint) -> dict[int, tuple[list[float], list[float]]]:
    """Per class label: the model's bounding box ``(min (3,), size (3,))`` mm from ``models_info``.

    Raises:
        InputError: an object whose ``models_info`` lacks ``min_x .. size_z`` (named).
    """
    out = {}
    for label, (obj_id, _) in enumerate(base.classes, start=1):
        info = base.models_info.get(obj_id, {})
        try:
            lo = [float(info[f"min_{a}"]) for a in "xyz"]
            size = [float(info[f"size_{a}"]) for a in "xyz"]
        except (KeyError, TypeError, ValueError):
            raise InputError(f"models_info of obj_id {obj_id} needs min_x, min_y, min_z, size_x, size_y, size_z "
                             f"(the model's bounding box, mm) to normalise its coordinates") from None
        out[label] = (lo, size)
    return out


# ----------------------------------------------------------------------------------------------- cache
class _MeshRenderer:
    """A renderer of the datasets' models at their image size, made in the thread that uses it."""

    def __init__(self) -> None:
        self._r: Any = None
        self._size: tuple[int, int] | None = None
        self._loaded: set[tuple[int, int]] = set()

    def depth(self, dataset: BOPDataset, ds_index: int, obj_ids: list[int], R: np.ndarray, t: np.ndarray,
              K: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        from deep6dpose.render.renderer import Renderer

        if self._size != size:
            if self._r is not None:
                self._r.release()
            self._r, self._size, self._loaded = Renderer(size[1], size[0]), size, set()
        for o in obj_ids:
            if (ds_index, o) not in self._loaded:
                self._r.add_mesh((ds_index, o), dataset.model(o))
                self._loaded.add((ds_index, o))
        return render_depth(self._r, [((ds_index, o), R[k], t[k]) for k, o in enumerate(obj_ids)], K)

    def close(self) -> None:
        if self._r is not None:
            self._r.release()
            self._r = None


def shard_key(fingerprint: str, dataset: PoseDetectionDataset, indices: list[int], args: CoordsStageOptions,
              out_size: int) -> str:
    """What a shard depends on: network, images, sampling options, seed, target grid and layout version."""
    return (f"v{_VERSION} net={fingerprint[:16]} images={images_digest(dataset, indices)} jitter={args.jitter} "
            f"sigma={args.sigma_centre},{args.sigma_scale} seed={args.seed} augment={augment_name(dataset)} "
            f"grid={out_size} min_visib={dataset.min_visib_fract}")


@torch.no_grad()
def build_cache(model: Deep6DPose, dataset: PoseDetectionDataset, models_info: dict[int, dict], classes: list[int],
                cache_dir: Path, args: CoordsStageOptions, progress: Callable[[int, int], None] | None = None
                ) -> list[Path]:
    """Write the shards of features and coordinate targets (see the module docstring); returns their paths."""
    assert model.roi_heads.coords_predictor is not None
    cfg = model.cfg
    out_size = cfg.mask_roi_size * cfg.coords_upsample
    fingerprint = network_fingerprint(model)
    renderer = _MeshRenderer()

    def make(idx: list[int]) -> dict[str, np.ndarray]:
        loader = DataLoader(torch.utils.data.Subset(dataset, idx), batch_size=1, num_workers=args.workers,
                            collate_fn=collate_fn)
        parts: dict[str, list[np.ndarray]] = {f: [] for f in ("feats",) + _SMALL}
        for pos, ((image, ), (tgt, )) in enumerate(loader):
            m = len(tgt["boxes"])
            if m == 0:
                continue
            b, _ = dataset._index[idx[pos]]
            H, W = image.shape[-2:]
            obj_ids = [int(o) for o in tgt["obj_ids"]]
            R, t, K = tgt["R"].numpy(), tgt["t"].numpy(), tgt["K"].numpy().astype(np.float64)
            depth, inst = renderer.depth(dataset.bops[b], b, obj_ids, R, t, K, (H, W))
            infos = [models_info.get(o) for o in obj_ids]
            per = instance_coordinates(depth, inst, K, list(zip(R, t)), list(tgt["masks"].numpy().astype(bool)),
                                       infos)
            rng = np.random.default_rng([args.seed, int(tgt["image_id"])])
            boxes = jitter_boxes(tgt["boxes"].numpy(), args.jitter, rng, args.sigma_centre, args.sigma_scale,
                                 (H, W))
            # the transform shrinks an image over cfg.max_size as at inference, and the boxes with it
            image_list, net = model.transform([image], [{"boxes": torch.from_numpy(boxes)}])
            feats = model.roi_heads.mask_roi_pool(model.backbone(image_list.tensors), [net[0]["boxes"]],
                                                  image_list.image_sizes)
            for i, (coords, valid) in enumerate(per):
                sel = boxes[i * args.jitter:(i + 1) * args.jitter]
                tg, ok = sample_on_boxes(coords, valid, sel, out_size)
                Rc, tc = canonical_pose(R[i], t[i], infos[i])
                parts["coords"].append(tg.astype(np.float16))
                parts["valid"].append(ok)
                parts["R"].append(np.repeat(Rc[None].astype(np.float32), args.jitter, 0))
                parts["t"].append(np.repeat(tc[None].astype(np.float32), args.jitter, 0))
            parts["feats"].append(feats.numpy().astype(np.float16))
            parts["boxes"].append(boxes)
            parts["labels"].append(np.repeat(tgt["labels"].numpy(), args.jitter))
            parts["K"].append(np.repeat(K[None].astype(np.float32), m * args.jitter, 0))
        if parts["feats"]:
            arrays = {f: np.concatenate(v) for f, v in parts.items()}
        else:
            c, s = model.backbone.out_channels, cfg.mask_roi_size
            arrays = {"feats": np.zeros((0, c, s, s), np.float16), "boxes": np.zeros((0, 4), np.float32),
                      "labels": np.zeros(0, np.int64), "coords": np.zeros((0, out_size, out_size, 3), np.float16),
                      "valid": np.zeros((0, out_size, out_size), bool), "R": np.zeros((0, 3, 3), np.float32),
                      "t": np.zeros((0, 3), np.float32), "K": np.zeros((0, 3, 3), np.float32)}
        return arrays

    try:
        return build_shards(len(dataset), args.shard_images, cache_dir,
                            lambda idx: shard_key(fingerprint, dataset, idx, args, out_size), make, progress)
    finally:
        renderer.close()


def load_shards(paths: list[Path]) -> dict[str, Any]:
    """Features memory-mapped (:class:`deep6dpose.training.feature_cache.MappedRows`), the targets in memory."""
    return feature_cache.load_shards(paths, _SMALL, "coordinate")


# ----------------------------------------------------------------------------------------------- training
def _forward(model: Deep6DPose, feats: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    heads = model.roi_heads
    assert heads.coords_head is not None and heads.coords_predictor is not None
    return heads.coords_predictor(heads.coords_head(feats), labels)


def _loss(model: Deep6DPose, data: dict[str, Any], idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    feats = data["feats"][idx].float()
    labels = data["labels"][idx]
    pred = _forward(model, feats, labels)
    assert model.roi_heads.coords_predictor is not None
    target = model.roi_heads.coords_predictor.normalise(data["coords"][idx].float(), labels)
    return coords_loss(pred, target, data["valid"][idx]), pred, labels


@torch.no_grad()
def validate(model: Deep6DPose, data: dict[str, Any], batch_size: int, max_pnp: int = 600) -> dict[str, float]:
    """Mean coordinate loss, and PnP on the predicted coordinates of the ground-truth visible cells of (at most
    ``max_pnp``) held-out boxes: median translation error (mm), median rotation error (deg, against the canonical
    pose, so symmetry-aware) and the fraction of boxes PnP solved."""
    n = len(data.get("labels", []))
    if n == 0:
        return {}
    heads = model.roi_heads
    assert heads.coords_predictor is not None
    losses, te, re, solved, tried = 0.0, [], [], 0, 0
    pick = set(np.linspace(0, n - 1, min(n, max_pnp)).round().astype(int).tolist())
    for s in range(0, n, batch_size):
        idx = torch.arange(s, min(n, s + batch_size))
        loss, pred, labels = _loss(model, data, idx)
        losses += loss.item() * len(idx)
        coords = heads.coords_predictor.to_model_frame(pred, labels).numpy()
        for j, i in enumerate(idx.tolist()):
            if i not in pick:
                continue
            tried += 1
            r = solve_pose(coords[j], data["valid"][i].numpy().astype(float), data["boxes"][i].numpy(),
                           data["K"][i].numpy().astype(np.float64))
            if not r.ok:
                continue
            solved += 1
            R_gt, t_gt = data["R"][i].numpy().astype(np.float64), data["t"][i].numpy().astype(np.float64)
            te.append(float(np.linalg.norm(r.t - t_gt)))
            cos = (np.trace(r.R.T @ R_gt) - 1) / 2
            re.append(math.degrees(math.acos(min(1.0, max(-1.0, cos)))))
    return {"val_loss_coords": losses / n, "val_pnp_median_te_mm": float(np.median(te)) if te else float("nan"),
            "val_pnp_median_re_deg": float(np.median(re)) if re else float("nan"),
            "val_pnp_solved": solved / max(tried, 1)}


def train_coords(model: Deep6DPose, train: dict[str, Any], val: dict[str, Any], args: CoordsStageOptions,
                 out: Path) -> dict[str, Any]:
    """Train the coordinate head on cached samples; resumable through ``OUT/coords_stage_state.pt``
    (:func:`deep6dpose.training.cached_stage.train_branch`: AdamW, a cosine with the warm-up over its start).

    SIGTERM / SIGINT finish the current step, save and return. Returns the stage summary.
    """
    heads = model.roi_heads
    assert heads.coords_head is not None and heads.coords_predictor is not None
    n = len(train["labels"])
    st = train_branch({"coords_head": heads.coords_head, "coords_predictor": heads.coords_predictor}, n, args, out,
                      STATE_FILE, batch_loss=lambda idx: (_loss(model, train, idx)[0], {}),
                      validate=lambda: validate(model, val, args.batch_size), set_training=heads.coords_head.train,
                      loss_name="loss_coords", schedule="cosine", seed=args.seed, time_limit_min=args.time_limit_min)
    heads.coords_head.eval()
    return branch_summary(st, args, n, len(val.get("labels", [])))


# ----------------------------------------------------------------------------------------------- the stage
@dataclass
class CoordsStageOptions(CachedStageOptions):
    """The options of ``deep6dpose-coords-stage``; stored in the output checkpoint's
    ``summary["coords_stage"]["options"]``."""

    pose_source: str = "pnp"  # written into the output checkpoint: regress | pnp | auto
    coords_from: str | None = None  # start the head from this checkpoint's
    no_mask_init: bool = False
    max_images: int | None = None
    time_limit_min: float = 0.0


def run(args: CoordsStageOptions) -> Path:
    out, base, datasets, ids = stage_inputs(args)
    cfg = base.config.replace(coords_head=True)
    if not base.config.coords_head:
        cfg = cfg.replace(coords_layers=tuple(base.config.mask_layers), coords_upsample=base.config.mask_upsample,
                          coords_context=True)
    cfg = cfg.replace(pose_source=args.pose_source)
    if args.coords_from:
        donor = load_checkpoint(args.coords_from)
        if not donor.config.coords_head or donor.classes != base.classes:
            raise InputError(f"--coords-from {args.coords_from}: needs a checkpoint with a coordinate head and the "
                             f"same classes as --checkpoint")
        keep = {f: getattr(donor.config, f) for f in ("coords_layers", "coords_upsample", "coords_class_specific")}
        # a donor without global context gives the rest of its head; the context layers start at zero (no change)
        cfg = cfg.replace(**keep)
        base = dataclasses.replace(base, state_dict={
            **{k: v for k, v in base.state_dict.items() if not k.startswith(COORDS_PREFIXES)},
            **{k: v for k, v in donor.state_dict.items() if k.startswith(COORDS_PREFIXES)}})
    model = coords_network(base, cfg, from_mask_head=not args.no_mask_init, seed=args.seed)
    for ds in datasets:
        for o in ds.obj_ids:
            if not ds.model_path(o).is_file():
                raise InputError(f"--data {ds.root}: no model {ds.model_path(o)} to render coordinate targets from")
    assert model.roi_heads.coords_head is not None and model.roi_heads.coords_predictor is not None
    train_only(model, (model.roi_heads.coords_head, model.roi_heads.coords_predictor))
    dataset = PoseDetectionDataset(datasets, ids, min_visib_fract=args.min_visib_fract, min_px_visib=16,
                                   augment=None if args.no_augment else PhotometricAugment(), seed=args.seed)
    if args.max_images is not None:
        if args.max_images < 1:
            raise InputError(f"--max-images must be >= 1, got {args.max_images}")
        dataset._index = dataset._index[: args.max_images]  # the first images: shard keys stay those of a full run
    cache_dir = Path(args.cache) if args.cache else out / CACHE_DIR
    train_data, val_data = cached_samples(
        lambda progress: build_cache(model, dataset, base.models_info, ids, cache_dir, args, progress=progress),
        len(dataset), args, load_shards, available_memory_bytes())
    summary = train_coords(model, train_data, val_data, args, out)

    state = with_branch(base.state_dict, COORDS_PREFIXES, (model.roi_heads.coords_head, model.roi_heads.coords_predictor))
    record = {"from": str(args.checkpoint), **summary, "options": options_record(args)}
    if "coords_stage" in base.summary:
        record["previous"] = base.summary["coords_stage"]
    ckpt = Checkpoint(state_dict=state, config=cfg.replace(backbone_weights=base.config.backbone_weights),
                      classes=base.classes, models_info=base.models_info, K=base.K, image_size=base.image_size,
                      summary={**base.summary, "coords_stage": record})
    save_checkpoint(out / MODEL_FILE, ckpt)
    return out / MODEL_FILE
