"""Opening a large BOP dataset for its first page, as the Ground-truth browser does: the time and the peak memory
of ``BOPDataset`` read up front (``lazy=False``, as Evaluate and the CLIs read) and lazily (``lazy=True``, the
browser's), each in its own process, from after the imports until the first image, its K and its ground truth
are in hand; the memory is the process's peak (VmHWM) above its size after the imports.

Plain script, not a test: writes a JSON record and a Markdown table. The dataset is made in a temporary folder:
``--scenes`` scenes of ``--images`` images, ``--instances`` objects each (scene_gt.json, scene_camera.json,
scene_gt_info.json as the BOP writers make them); every image file is a hard link to one small PNG of its scene, so making
100k of them is quick and only the shown one is decoded.

    .venv/bin/python benchmarks/bench_browse.py --scenes 40 --images 1000 \\
        --out-json out/benchmarks/bench_browse.json --out-md out/benchmarks/bench_browse.md
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

_OPEN = """
import json, sys, time
from deep6dpose.data.bop import BOPDataset
def status(key):
    return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith(key + ":"))
base = status("VmRSS")  # after the imports (torch among them): what the app holds anyway
t = time.perf_counter()
ds = BOPDataset(sys.argv[1], lazy=sys.argv[2] == "lazy")
first = (ds.scene_ids[0], ds.image_ids(ds.scene_ids[0])[0])
image, K, gts = ds.rgb(first), ds.K(first), ds.gt(first)
dt = time.perf_counter() - t
print(json.dumps({"seconds": dt, "peak_rss_mib": status("VmHWM") / 1024, "added_mib": (status("VmHWM") - base) / 1024,
                  "instances_shown": len(gts)}))
"""


def make_dataset(root: Path, scenes: int, images: int, instances: int) -> None:
    """The dataset described in the module's docstring, under ``root``."""
    from deep6dpose.data import bop

    cube = {"diameter": 138.6, "min_x": -40.0, "min_y": -40.0, "min_z": -40.0, "size_x": 80.0, "size_y": 80.0,
            "size_z": 80.0}
    bop.save_models_info(root / "models" / "models_info.json", {o: dict(cube) for o in range(1, instances + 1)})
    K = [50.0, 0.0, 16.0, 0.0, 50.0, 12.0, 0.0, 0.0, 1.0]
    gt_entry = [{"obj_id": o, "cam_R_m2c": [1.0, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0.0, 0.0, 500.0 + o]}
                for o in range(1, instances + 1)]
    info_entry = [{"bbox_obj": [1, 1, 10, 10], "bbox_visib": [1, 1, 10, 10], "px_count_all": 100,
                   "px_count_valid": 100, "px_count_visib": 100, "visib_fract": 1.0}] * instances
    for s in range(scenes):
        d = root / "test" / f"{s:06d}"
        (d / "rgb").mkdir(parents=True)
        png = d / "one.png"  # one per scene: a file system allows some 65,000 links to one file
        bop.save_image(png, np.zeros((24, 32, 3), np.uint8))
        bop.save_json(d / "scene_gt.json", {im: gt_entry for im in range(images)})
        bop.save_json(d / "scene_camera.json", {im: {"cam_K": K, "depth_scale": 1.0} for im in range(images)})
        bop.save_json(d / "scene_gt_info.json", {im: info_entry for im in range(images)})
        for im in range(images):
            os.link(png, d / "rgb" / f"{im:06d}.png")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", type=int, default=100)
    p.add_argument("--images", type=int, default=1000, help="images per scene (default 1000)")
    p.add_argument("--instances", type=int, default=5, help="objects per image (default 5)")
    p.add_argument("--out-json", default="out/bench_browse.json")
    p.add_argument("--out-md", default="out/bench_browse.md")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    cond = common.conditions()
    tmp = Path(tempfile.mkdtemp(prefix="bench_browse_"))
    try:
        make_dataset(tmp / "ds", a.scenes, a.images, a.instances)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(common.ROOT), os.environ.get("PYTHONPATH", "")]))
        rows = {}
        for mode in ("eager", "lazy"):
            out = subprocess.run([sys.executable, "-c", _OPEN, str(tmp / "ds"), mode], capture_output=True,
                                 text=True, check=True, env=env, cwd=common.ROOT)
            rows[mode] = json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n = a.scenes * a.images
    rec = {"command": common.command_line(), "conditions": cond, "scenes": a.scenes, "images_per_scene": a.images,
           "instances_per_image": a.instances, "images": n, **rows}
    md = [f"Opening a BOP dataset of {n:,} images ({a.scenes} scenes of {a.images}, {a.instances} objects each) "
          f"until its first image, K and ground truth are read, each mode in its own process; "
          f"{common.conditions_line(cond)}", "",
          "| BOPDataset | time | peak memory above the imports |", "|---|---|---|",
          *(f"| {'lazy=True (the browser)' if m == 'lazy' else 'read up front (Evaluate, the CLIs)'} | "
            f"{r['seconds']:.2f} s | {r['added_mib']:.0f} MiB |" for m, r in rows.items())]
    common.write_outputs(rec, md, a.out_json, a.out_md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
