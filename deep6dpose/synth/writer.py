"""Writing a generated BOP dataset: the image, mask and JSON files of each sample, worker processes, the
models copy, resuming (:func:`generate_dataset`).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import time
from pathlib import Path
from typing import Any, Iterator

from deep6dpose.errors import InputError
from deep6dpose.synth.options import Sample, SynthOptions
from deep6dpose.synth.scene import SceneGenerator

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
