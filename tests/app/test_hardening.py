"""The app under hostile input, second pass: a Predict run bounded by its pixels (DEEP6DPOSE_MAX_BATCH_PIXELS),
the batch zip built once per result, file-system errors as one line naming the path, untrusted names shown as
text (never Markdown or HTML), folder inputs confined to the data roots."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from app_testing import (FakePredictor, _app, _rgb_png, _texts, _upload, fake, plant_checkpoint,  # noqa: E402,F401
                         plant_object_name, sample_dataset)

from deep6dpose.app import sidebar, tables, viewer_panel  # noqa: E402
from deep6dpose.app import support as sup  # noqa: E402


def test_a_predict_run_is_bounded_by_its_pixels_naming_the_setting(fake, monkeypatch):
    monkeypatch.setenv("DEEP6DPOSE_MAX_BATCH_PIXELS", str(3 * 120 * 160))
    at = _app()
    for i in range(4):  # 4 images of 160x120: above a bound of 3
        at.file_uploader(key="images").upload(f"{i}.png", _rgb_png(seed=i), "image/png")
    at.run()
    assert not at.exception
    errors = _texts(at.error)
    assert len(errors) == 1 and "DEEP6DPOSE_MAX_BATCH_PIXELS" in errors[0] and "4 images" in errors[0], errors
    assert fake.calls == 0  # refused before any image is decoded or predicted


def test_the_batch_zip_is_built_once_per_result(fake, monkeypatch):
    calls = []
    real = tables.results_zip

    def counting(batch):
        calls.append(len(batch))
        return real(batch)

    monkeypatch.setattr(tables, "results_zip", counting)
    at = _app()
    at.file_uploader(key="images").upload("a.png", _rgb_png(seed=1), "image/png")
    at.file_uploader(key="images").upload("b.png", _rgb_png(seed=2), "image/png")
    at.run()
    assert not at.exception and calls == [2]
    at.run()  # a rerun with the same result
    at.run()
    assert calls == [2], calls
    at.checkbox(key="ov_masks").uncheck().run()  # other overlays: another zip
    assert calls == [2, 2], calls


def test_the_upload_store_is_private_to_the_process_and_checks_content(tmp_path):
    import stat
    import tempfile

    d = sup.upload_dir()
    assert d == sup.upload_dir() and d.parent == Path(tempfile.gettempdir())
    assert d.name != "deep6dpose_uploads" and stat.S_IMODE(d.stat().st_mode) == 0o700
    data = b"the victim's checkpoint"
    p = sup.store_upload(data, "m.safetensors")
    assert p.parent == d and p.read_bytes() == data
    p.write_bytes(b"a planted file")  # another process put its own file at the content address
    assert sup.store_upload(data, "m.safetensors") == p and p.read_bytes() == data
    sup.discard_upload(p)
    assert not p.exists()


def test_a_stored_upload_goes_with_the_last_session_holding_it(tmp_path):
    import gc

    p = sup.store_upload(b"shared bytes", "m.safetensors")
    a, b = sup.UploadLease(p), sup.UploadLease(p)
    del a
    gc.collect()
    assert p.is_file()  # still held by the other session
    del b
    gc.collect()
    assert not p.exists()


def test_the_store_is_removed_when_the_process_exits():
    import subprocess

    code = ("from deep6dpose.app import support as s; p = s.store_upload(b'x', 'm.safetensors'); "
            "print(p.parent)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
    d = Path(out.stdout.strip().splitlines()[-1])
    assert d.name.startswith("deep6dpose_uploads_") and not d.exists()


def test_a_refused_uploaded_checkpoint_is_deleted_at_once(fake, monkeypatch):
    from deep6dpose.errors import CheckpointError

    def refuse(path, mtime, *a):
        raise CheckpointError(f"{path}: not a deep6dpose checkpoint")

    monkeypatch.setattr(sidebar, "load_predictor", refuse)
    at = _app()
    at.selectbox(key="ckpt_choice").set_value(sidebar._UPLOADED).run()
    before = set(sup.upload_dir().iterdir())
    at.file_uploader(key="ckpt_upload").upload("bad.safetensors", b"not a checkpoint" * 10, "application/octet-stream")
    at.run()
    assert not at.exception
    assert any("not a deep6dpose checkpoint" in e for e in _texts(at.error))
    assert set(sup.upload_dir().iterdir()) <= before  # nothing of it left in the store


# ---------------------------------------------------------------------------------------------------------------
# File-system errors: one line naming the path and the reason
# ---------------------------------------------------------------------------------------------------------------

def _deny(monkeypatch, where: str) -> None:
    from deep6dpose.data import bop

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied", where)

    monkeypatch.setattr(bop, "BOPDataset", denied)


def _one_line_error(at, *must: str) -> str:
    assert not at.exception, at.exception
    errors = _texts(at.error)
    assert len(errors) == 1 and "\n" not in errors[0] and all(m in errors[0] for m in must), errors
    return errors[0]


def test_ground_truth_page_file_system_errors_are_one_line(fake, monkeypatch, tmp_path, sample_dataset):
    where = str(sample_dataset / "test" / "000000" / "scene_gt.json")
    _deny(monkeypatch, where)
    folder = tmp_path / "other_copy"
    import shutil

    shutil.copytree(sample_dataset, folder)  # a folder the cache has not seen
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    at.radio(key="gt_source").set_value("Local BOP folder").run()
    at.text_input(key="gt_path").input(str(folder)).run()
    _one_line_error(at, where, "Permission denied")


def test_evaluate_page_file_system_errors_are_one_line(fake, monkeypatch, tmp_path, sample_dataset):
    import shutil

    folder = tmp_path / "eval_copy"
    shutil.copytree(sample_dataset, folder)
    _deny(monkeypatch, str(folder))
    at = _app()
    at.switch_page("pages/evaluate.py").run()
    at.text_input(key="eval_path").input(str(folder)).run()
    at.button(key="eval_run").click().run()
    _one_line_error(at, str(folder), "Permission denied")


def test_ground_truth_drawing_errors_are_inside_the_guard(fake, monkeypatch):
    from deep6dpose.errors import InputError

    def bad_mesh(*a, **k):
        raise InputError("add_mesh(8): face index 99 out of range for 8 vertices")

    monkeypatch.setattr(tables, "gt_vs_pred_image", bad_mesh)
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    _one_line_error(at, "add_mesh(8)")


# ---------------------------------------------------------------------------------------------------------------
# Untrusted strings as text: a planted Markdown image renders no <img>
# ---------------------------------------------------------------------------------------------------------------

PLANTED = "![x](http://evil.invalid/track.png)"


def _rendered_images(at) -> list[str]:
    """The <img> tags the Markdown of every text element the page emitted renders to (CommonMark + tables, as
    Streamlit's front end reads it)."""
    from markdown_it import MarkdownIt

    md = MarkdownIt("commonmark", {"html": True}).enable("table")
    found = []
    for kind in ("markdown", "warning", "error", "info", "success", "caption", "subheader", "header", "title"):
        for el in at.get(kind):
            html = md.render(str(getattr(el, "value", "") or getattr(el.proto, "body", "")))
            found += [h for h in html.split("<img")[1:] if "evil.invalid" in h]
    return found


def test_object_names_from_models_info_are_shown_as_text(fake, sample_dataset):
    plant_object_name(sample_dataset, PLANTED)
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    assert not at.exception, at.exception
    assert any("evil.invalid" in t for t in _texts(at.warning)), _texts(at.warning)  # the route was taken
    assert _rendered_images(at) == []


def test_file_names_are_shown_as_text(fake):
    at = _app()
    at.file_uploader(key="images").upload(f"{PLANTED}.png", _rgb_png(seed=3), "image/png")
    at.file_uploader(key="images").upload(f"{PLANTED}broken.png", b"no image", "image/png")
    at.run()
    assert not at.exception, at.exception
    assert any("evil.invalid" in t for t in _texts(at.error))
    assert _rendered_images(at) == []


def test_checkpoint_summary_fields_are_shown_as_text(fake, monkeypatch, tmp_path):
    folder = plant_checkpoint(tmp_path / "planted_ckpts", f"x` {PLANTED} `y")
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(folder))
    at = _app()
    at.switch_page("pages/model.py").run()
    assert not at.exception, at.exception
    assert any("Recipe" in t and "track" in t for t in _texts(at.markdown)), _texts(at.markdown)
    assert _rendered_images(at) == []


# ---------------------------------------------------------------------------------------------------------------
# Folder inputs confined to the data roots
# ---------------------------------------------------------------------------------------------------------------

def test_folder_inputs_outside_the_data_roots_get_one_message(tmp_path, monkeypatch):
    from deep6dpose.app.roots import ROOTS_ENV, confine, data_roots
    from deep6dpose.errors import InputError

    root = tmp_path / "data"
    (root / "lmo").mkdir(parents=True)
    (tmp_path / "secret").mkdir()
    os.symlink(tmp_path / "secret", root / "link_out")
    monkeypatch.setenv(ROOTS_ENV, str(root))
    assert confine(str(root / "lmo")) == (root / "lmo").resolve()
    messages = []
    for typed in ("/root", "/etc/ssl/private", "/no/such/folder", str(root / "link_out"), str(root / ".." / "secret")):
        with pytest.raises(InputError) as e:
            confine(typed)
        messages.append(str(e.value).replace(typed, "PATH"))
    assert len(set(messages)) == 1 and ROOTS_ENV in messages[0], messages
    monkeypatch.delenv(ROOTS_ENV)
    defaults = data_roots()
    assert Path.cwd().resolve() in defaults and (sup.REPO_ROOT / "assets").resolve() in defaults


def test_ground_truth_page_refuses_a_folder_outside_the_roots(fake, monkeypatch, tmp_path):
    from deep6dpose.app.roots import ROOTS_ENV

    monkeypatch.setenv(ROOTS_ENV, str(tmp_path / "only_here"))
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    at.radio(key="gt_source").set_value("Local BOP folder").run()
    at.text_input(key="gt_path").input("/proc/1").run()
    first = _one_line_error(at, "/proc/1", ROOTS_ENV)
    at.text_input(key="gt_path").input("/no/such/folder").run()
    assert _one_line_error(at, "/no/such/folder").replace("/no/such/folder", "/proc/1") == first
