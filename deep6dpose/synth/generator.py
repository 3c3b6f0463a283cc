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

The code lives in one module per job: :mod:`~deep6dpose.synth.options` (options and samples),
:mod:`~deep6dpose.synth.scene` (the generator), :mod:`~deep6dpose.synth.backgrounds`,
:mod:`~deep6dpose.synth.distractors`, :mod:`~deep6dpose.synth.decimation` and :mod:`~deep6dpose.synth.writer`
(the dataset on disk). This module re-exports their public names; the command is :mod:`deep6dpose.cli.synth`.

Determinism: image ``g`` (global index: ``scene_id * images_per_scene + im_id``) depends only on ``(seed, g)``
and the options, never on ``--workers`` or on resuming.
"""

from __future__ import annotations

# The generator's public names, importable from here as before the split into modules.
from deep6dpose.synth.backgrounds import scan_backgrounds
from deep6dpose.synth.decimation import decimate
from deep6dpose.synth.options import LMO_K, Sample, SampleInstance, SynthOptions
from deep6dpose.synth.scene import SceneGenerator, view_rotation
from deep6dpose.synth.writer import done_indices, generate_dataset

__all__ = ["LMO_K", "Sample", "SampleInstance", "SceneGenerator", "SynthOptions", "decimate", "done_indices",
           "generate_dataset", "scan_backgrounds", "view_rotation"]
