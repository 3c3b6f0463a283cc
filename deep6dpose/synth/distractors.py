"""Distractor meshes: a fixed bank of random blob meshes, and confusers (distractors coloured like a target
model).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from deep6dpose.synth.decimation import _Mesh

_DISTRACTOR_SEED = 20180917  # the distractor mesh bank is the same for every image seed
_N_DISTRACTOR_MESHES = 16

def _distractor_bank(n: int) -> list[_Mesh]:
    """Distractor meshes of unit size (largest extent 1): primitives and random blobs, vertex-coloured."""
    import trimesh

    rng = np.random.default_rng(_DISTRACTOR_SEED)
    out = []
    makers = [
        lambda: trimesh.creation.box(extents=rng.uniform(0.2, 1.0, 3)),
        lambda: trimesh.creation.icosphere(subdivisions=2),
        lambda: trimesh.creation.cylinder(radius=rng.uniform(0.1, 0.5), height=1.0, sections=24),
        lambda: trimesh.creation.cone(radius=rng.uniform(0.2, 0.5), height=1.0, sections=24),
        lambda: trimesh.creation.capsule(height=rng.uniform(0.3, 1.0), radius=rng.uniform(0.1, 0.3), count=[16, 16]),
        lambda: trimesh.creation.annulus(r_min=rng.uniform(0.1, 0.3), r_max=0.5, height=rng.uniform(0.1, 0.4)),
        lambda: trimesh.convex.convex_hull(rng.standard_normal((12, 3))),
        None,  # a smooth random blob
    ]
    for i in range(n):
        make = makers[i % len(makers)]
        if make is None:
            m = trimesh.creation.icosphere(subdivisions=3)
            d = m.vertices
            freq = rng.normal(size=(3, 3)) * 2.0
            phase = rng.uniform(0, 2 * np.pi, 3)
            bump = 1.0 + 0.35 * np.sin(d @ freq + phase).sum(1) / 3.0
            m = trimesh.Trimesh(d * bump[:, None] * rng.uniform(0.4, 1.0, 3), m.faces, process=False)
        else:
            m = make()
        v = np.asarray(m.vertices, np.float64)
        v = (v - (v.max(0) + v.min(0)) / 2) / (v.max(0) - v.min(0)).max()
        # Two-tone or textured-looking colours so distractors are not flat blobs the detector learns to ignore.
        c1, c2 = rng.integers(40, 256, 3), rng.integers(40, 256, 3)
        w = (np.sin(v @ rng.normal(size=3) * rng.uniform(3, 15)) > 0)[:, None]
        colors = np.where(w, c1, c2).astype(np.uint8) if rng.random() < 0.6 else np.tile(c1.astype(np.uint8), (len(v), 1))
        out.append(_Mesh(v.astype(np.float32), np.asarray(m.faces, np.int32), colors))
    return out


def _confusers(model: Any, bank: list[_Mesh]) -> list[_Mesh]:
    """The bank's meshes painted with ``model``'s colours (see ``SynthOptions.confusers``).

    Args:
        model: a target mesh (``vertices`` (N, 3) mm, optional ``colors`` (N, 3) uint8).
        bank: unit-size distractor meshes (:func:`_distractor_bank`).
    Returns:
        one mesh per bank mesh: its geometry, each vertex coloured as the model's vertex nearest to it after both
        are centred and scaled to a unit box.
    """
    from scipy.spatial import cKDTree

    v = np.asarray(model.vertices, np.float64)
    colors = getattr(model, "colors", None)
    colors = np.full((len(v), 3), 180, np.uint8) if colors is None else np.asarray(colors)[:, :3].astype(np.uint8)
    unit = (v - (v.max(0) + v.min(0)) / 2) / np.maximum(v.max(0) - v.min(0), 1e-9)
    tree = cKDTree(unit)
    out = []
    for m in bank:
        w = np.asarray(m.vertices, np.float64)
        _, nearest = tree.query((w - (w.max(0) + w.min(0)) / 2) / np.maximum(w.max(0) - w.min(0), 1e-9))
        out.append(_Mesh(m.vertices, m.faces, colors[nearest]))
    return out
