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
