"""Mesh decimation: a model simplified to a face budget (quadric decimation), and the levels and views the
generator's decimation check uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

_DECIMATION_LEVELS = (1000, 2000, 4000, 8000, 16000, 32000, 64000, 128000)
_DECIMATION_VIEWS = 16


@dataclass
class _Mesh:
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None


def decimate(mesh: Any, max_faces: int) -> Any:
    """A mesh with at most ``max_faces`` triangles (quadric decimation), vertex colours carried over.

    Args:
        mesh: with ``vertices`` (N, 3) mm, ``faces`` (M, 3), optional ``colors`` (N, 3) uint8.
        max_faces: target triangle count; meshes already below it are returned unchanged.
    Returns:
        The mesh (decimated copy, normals recomputed by the renderer) or ``mesh`` itself.
    """
    if max_faces <= 0 or len(mesh.faces) <= max_faces:
        return mesh
    import fast_simplification
    from scipy.spatial import cKDTree

    v = np.asarray(mesh.vertices, np.float32)
    v2, f2 = fast_simplification.simplify(v, np.asarray(mesh.faces, np.int32), 1.0 - max_faces / len(mesh.faces))
    colors = None
    if getattr(mesh, "colors", None) is not None:
        _, nn = cKDTree(v).query(v2)  # decimated vertices lie on the surface: take the nearest original colour
        colors = np.asarray(mesh.colors)[nn]
    return _Mesh(np.asarray(v2, np.float32), np.asarray(f2, np.int32), colors)
