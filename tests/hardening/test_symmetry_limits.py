"""Symmetries are bounded per object: discrete x continuous steps above DEEP6DPOSE_MAX_SYMMETRIES are refused
when models_info.json is loaded (and wherever the transformations are built), not after gigabytes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deep6dpose.errors import BOPFormatError, InputError

FLIP = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]


def _info(n_discrete: int, n_continuous: int) -> dict:
    return {"diameter": 100.0, "min_x": -50, "min_y": -50, "min_z": -50, "size_x": 100, "size_y": 100, "size_z": 100,
            "symmetries_discrete": [FLIP] * n_discrete,
            "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}] * n_continuous}


def test_models_info_with_6000_discrete_by_30_continuous_symmetries_is_refused_at_load(tmp_path):
    from deep6dpose.data.bop import load_models_info

    path = tmp_path / "models_info.json"
    path.write_text(json.dumps({"1": _info(1, 1), "2": _info(6000, 30)}))
    assert path.stat().st_size < 1_000_000
    with pytest.raises(BOPFormatError, match=r"models_info\.json: obj_id 2, 6000 discrete x 30 continuous "
                                             r"symmetries .*DEEP6DPOSE_MAX_SYMMETRIES"):
        load_models_info(path)


def test_the_bound_is_a_setting_and_holds_where_transformations_are_built(monkeypatch):
    from deep6dpose.data.bop import symmetry_transformations
    from deep6dpose.training.train import symmetry_rotations

    info = _info(300, 30)
    with pytest.raises(InputError, match="DEEP6DPOSE_MAX_SYMMETRIES"):
        symmetry_rotations([(7, "thing")], {7: info})
    small = _info(1, 1)
    assert len(symmetry_transformations(small)) == 2 * 315  # identity and the flip, 315 steps about the axis
    monkeypatch.setenv("DEEP6DPOSE_MAX_SYMMETRIES", "100")
    with pytest.raises(InputError, match=r"at most 100 symmetry transformations, setting DEEP6DPOSE_MAX_SYMMETRIES"):
        symmetry_transformations(small)
    steps = int(np.ceil(np.pi / np.sin(np.radians(5))))  # training's ~10 degree steps: 37
    assert len(symmetry_rotations([(7, "thing")], {7: small})[1]) == 2 * steps <= 100
