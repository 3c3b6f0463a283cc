"""Symbolic links out of the data roots: a file inside a confined dataset or models folder that links elsewhere
is refused with a message naming it (never what it links to, never that file's content), on the pages and in
:class:`deep6dpose.data.bop.BOPDataset` with ``confine``."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from app_testing import _app, _texts, fake, sample_dataset  # noqa: E402,F401

from deep6dpose.app.roots import ROOTS_ENV, confine_file, confine_models  # noqa: E402
from deep6dpose.data.bop import BOPDataset  # noqa: E402
from deep6dpose.errors import InputError  # noqa: E402

SECRET = "api_token_SECRET123"


@pytest.fixture
def linked(sample_dataset, tmp_path, monkeypatch):
    """The sample dataset copied inside a data root, its first scene's scene_gt_info.json a link to a JSON file
    outside the root (whose first key is a secret); returns (root, dataset folder, outside folder)."""
    root = tmp_path / "root"
    ds = root / "bop"
    shutil.copytree(sample_dataset, ds)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.json").write_text(json.dumps({SECRET: [1, 2, 3]}))
    os.symlink(outside / "secret.json", ds / "test" / "000000" / "scene_gt_info.json")
    monkeypatch.setenv(ROOTS_ENV, str(root))
    return root, ds, outside


def test_confine_file_refuses_a_link_out_and_names_only_the_link(linked):
    root, ds, outside = linked
    link = ds / "test" / "000000" / "scene_gt_info.json"
    with pytest.raises(InputError) as e:
        confine_file(link)
    msg = str(e.value)
    assert msg.startswith(str(link)) and ROOTS_ENV in msg and str(outside) not in msg and "symbolic link" in msg
    os.symlink(outside / "missing.json", ds / "dangling.json")  # the same message whether the target exists
    with pytest.raises(InputError) as e2:
        confine_file(ds / "dangling.json")
    assert str(e2.value).replace(str(ds / "dangling.json"), "P") == msg.replace(str(link), "P")
    assert confine_file(ds / "camera.json") == ds / "camera.json"  # a plain file inside: kept
    inner = ds / "models_link"
    os.symlink(ds / "models", inner)  # a link that stays inside the root: fine
    confine_models(inner, [1, 2])


def test_the_dataset_refuses_linked_files_when_confined(linked):
    root, ds, outside = linked
    with pytest.raises(InputError) as e:
        BOPDataset(ds, confine=confine_file)
    assert "scene_gt_info.json" in str(e.value) and SECRET not in str(e.value)
    with pytest.raises(Exception) as e:  # without confine the link is followed: the secret key shows
        BOPDataset(ds)
    assert SECRET in str(e.value)
    (ds / "test" / "000000" / "scene_gt_info.json").unlink()
    image = ds / "test" / "000000" / "rgb" / "000001.png"
    shutil.move(image, outside / "000001.png")
    os.symlink(outside / "000001.png", image)
    confined = BOPDataset(ds, confine=confine_file)
    assert confined.rgb(0).shape[2] == 3  # image 0 is a plain file
    with pytest.raises(InputError, match="000001.png: a symbolic link out of"):
        confined.rgb(1)
    assert BOPDataset(ds).rgb(1).shape[2] == 3
    ply = ds / "models" / "obj_000002.ply"
    shutil.move(ply, outside / "obj_000002.ply")
    os.symlink(outside / "obj_000002.ply", ply)
    with pytest.raises(InputError, match="obj_000002.ply: a symbolic link out of"):
        confine_models(ds / "models", [1, 2])
    with pytest.raises(InputError, match="obj_000002.ply"):
        confined.model(2)


def test_the_pages_refuse_a_linked_dataset_file(fake, linked):
    root, ds, outside = linked
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    at.radio(key="gt_source").set_value("Local BOP folder").run()
    at.text_input(key="gt_path").input(str(ds)).run()
    assert not at.exception, at.exception
    errors = _texts(at.error)
    assert len(errors) == 1 and "scene_gt_info.json" in errors[0] and "symbolic link" in errors[0], errors
    assert all(SECRET not in t and str(outside) not in t for t in _texts(at.error) + _texts(at.markdown))
    at.switch_page("pages/evaluate.py").run()
    at.text_input(key="eval_path").input(str(ds)).run()
    at.button(key="eval_run").click().run()
    assert not at.exception, at.exception
    if "_eval_job" in at.session_state:
        assert at.session_state["_eval_job"].wait(120)
        at.run()
    assert any("symbolic link" in t and "scene_gt_info.json" in t for t in _texts(at.error)), _texts(at.error)
    assert all(SECRET not in t for t in _texts(at.error))


def test_the_sidebar_refuses_a_models_folder_with_a_link_out(fake, linked):
    root, ds, outside = linked
    shutil.move(ds / "models" / "models_info.json", outside / "models_info.json")
    os.symlink(outside / "models_info.json", ds / "models" / "models_info.json")
    at = _app()
    models_key = next(k for k in at.session_state if str(k).startswith("models_dir_"))
    at.text_input(key=models_key).input(str(ds / "models")).run()
    assert not at.exception, at.exception
    assert any("models_info.json: a symbolic link out of" in t for t in _texts(at.error)), _texts(at.error)
