"""The app under hostile input, second pass: a Predict run bounded by its pixels (DEEP6DPOSE_MAX_BATCH_PIXELS),
the batch zip built once per result, file-system errors as one line naming the path, untrusted names shown as
text (never Markdown or HTML), folder inputs confined to the data roots."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_app import FakePredictor, _app, _rgb_png, _texts, _upload, fake, sample_dataset  # noqa: E402,F401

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
