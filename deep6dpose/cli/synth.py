"""``deep6dpose-synth``: write a synthetic BOP dataset with :func:`deep6dpose.synth.generator.generate_dataset`.

``python -m deep6dpose.cli.synth --models assets/objects --out out/synth --num-images 20000 --seed 0``
(resumable: a rerun completes the split). What a scene holds: :mod:`deep6dpose.synth.generator`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from deep6dpose.cli.common import run_cli
from deep6dpose.errors import InputError
from deep6dpose.render.renderer import MAX_LIGHTS
from deep6dpose.synth.generator import SynthOptions, generate_dataset


def build_parser() -> argparse.ArgumentParser:
    d = SynthOptions()
    p = argparse.ArgumentParser(prog="python -m deep6dpose.cli.synth", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--models", required=True, help="BOP models folder (obj_XXXXXX.ply + models_info.json)")
    p.add_argument("--out", required=True, help="dataset root to write (or to complete: the run resumes)")
    p.add_argument("--num-images", type=int, required=True, help="total images of the split")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default="train_synth")
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--K", default=",".join(str(k) for k in d.K), help="fx,fy,cx,cy in pixels")
    p.add_argument("--objects-per-image", type=int, nargs=2, default=list(d.objects_per_image), metavar=("MIN", "MAX"))
    p.add_argument("--max-instances-per-object", type=int, default=d.max_instances_per_object)
    p.add_argument("--distance", type=float, nargs=2, default=list(d.distance), metavar=("MIN", "MAX"),
                   help="t_z range of targets, mm")
    p.add_argument("--elevation", type=float, nargs=2, default=list(d.elevation), metavar=("MIN", "MAX"),
                   help="view elevation above the model's xy-plane, degrees (90: from +z; -90 90: full sphere)")
    p.add_argument("--distractors", type=int, nargs=2, default=list(d.distractors), metavar=("MIN", "MAX"))
    p.add_argument("--distractor-models", default=None, metavar="DIR",
                   help="BOP models folder whose meshes also serve as unannotated distractors, at their real size")
    p.add_argument("--backgrounds", action="append", default=[], metavar="DIR",
                   help="folder of photos (read recursively; repeatable) replacing the bundled background photos")
    p.add_argument("--photo-background", type=float, default=d.photo_background,
                   help="probability of a photo background (else procedural)")
    p.add_argument("--blur", type=float, default=d.blur, help="probability of a Gaussian blur")
    p.add_argument("--noise", type=float, default=d.noise, help="probability of Gaussian sensor noise")
    p.add_argument("--color-temperature", type=float, default=d.color_temperature,
                   help="probability of a white-balance error (2500-10000 K)")
    p.add_argument("--hsv", type=float, default=d.hsv, help="probability of a hue shift and saturation gain")
    p.add_argument("--motion-blur", type=float, default=d.motion_blur, help="probability of a linear motion blur")
    p.add_argument("--jpeg-artefacts", type=float, default=d.jpeg_artefacts,
                   help="probability of a JPEG round trip at quality 25-80")
    p.add_argument("--occluders", type=float, default=d.occluders, metavar="P",
                   help="probability, per target instance, of a photo-textured occluder patch over it")
    p.add_argument("--cluster", type=float, default=d.cluster, metavar="P",
                   help="probability per image that the targets stand close together on a (not drawn) tilted plane, "
                        "occluding each other as on a table")
    p.add_argument("--lights", type=int, default=d.lights, metavar="N",
                   help=f"most lights per image (1-{MAX_LIGHTS}): the key light plus up to N-1 fill lights")
    p.add_argument("--shadows", type=float, default=d.shadows, metavar="P",
                   help="probability per image that the key light casts shadows (objects on themselves and each other)")
    p.add_argument("--soft-light", type=float, default=d.soft_light, metavar="P",
                   help="probability per image of soft, even lighting with a darker exposure (as in LM-O's photos)")
    p.add_argument("--confusers", type=float, default=d.confusers, metavar="P",
                   help="probability per primitive distractor that it wears the colours of a random target object")
    p.add_argument("--workers", type=int, default=2, help="processes (each owns an OpenGL context)")
    p.add_argument("--images-per-scene", type=int, default=d.images_per_scene)
    p.add_argument("--jpg-quality", type=int, default=d.jpg_quality)
    p.add_argument("--max-faces", type=int, default=d.max_faces, help="most triangles a mesh keeps for rendering")
    p.add_argument("--decimation-iou", type=float, default=d.decimation_iou,
                   help="decimate meshes only as far as their silhouettes keep this IoU with the full mesh's "
                        "(0: decimate to --max-faces)")
    p.add_argument("--models-symlink", action="store_true",
                   help="make OUT/models a relative link to --models instead of a copy")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    return p


def options_from_args(a: argparse.Namespace) -> SynthOptions:
    try:
        K = tuple(float(x) for x in a.K.split(","))
    except ValueError:
        raise InputError(f"--K must be fx,fy,cx,cy numbers, got {a.K!r}") from None
    if len(K) != 4:
        raise InputError(f"--K must have 4 values fx,fy,cx,cy, got {a.K!r}")
    return SynthOptions(width=a.width, height=a.height, K=K, objects_per_image=tuple(a.objects_per_image),
                        max_instances_per_object=a.max_instances_per_object, distance=tuple(a.distance),
                        elevation=tuple(a.elevation), distractors=tuple(a.distractors),
                        distractor_models=a.distractor_models, jpg_quality=a.jpg_quality,
                        max_faces=a.max_faces, decimation_iou=a.decimation_iou, images_per_scene=a.images_per_scene, backgrounds=tuple(a.backgrounds),
                        photo_background=a.photo_background, blur=a.blur, noise=a.noise,
                        color_temperature=a.color_temperature, hsv=a.hsv, motion_blur=a.motion_blur,
                        jpeg_artefacts=a.jpeg_artefacts, occluders=a.occluders, cluster=a.cluster,
                        lights=a.lights, shadows=a.shadows, confusers=a.confusers,
                        soft_light=a.soft_light)


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)

    def work() -> str:
        n = generate_dataset(a.models, a.out, a.num_images, a.seed, options_from_args(a), a.split, a.workers,
                             progress=not a.no_progress, models_symlink=a.models_symlink)
        return f"generated {n} images in {Path(a.out) / a.split}"

    return run_cli(work)


if __name__ == "__main__":
    sys.exit(main())
