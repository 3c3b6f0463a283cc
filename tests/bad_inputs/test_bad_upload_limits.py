"""Upload byte limits per kind, refused before parsing, on every route.

Moved from tests/test_bad_inputs.py; the shared corpus tables and helpers are in ``bad_common.py``."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bad_common import (  # noqa: F401 - names and fixtures shared by the bad-input tests
    BAD, GOOD_GT, InputError, OBJECTS_INFO, Path, _app, _errors, _gt_upload_case, _run, _upload, fake_app,
    good_checkpoint, mbi, np, pytest, sup, uploads,
)


# ----------------------------------------------------------------------------------------------------------------
# Upload byte limits per kind
# ----------------------------------------------------------------------------------------------------------------


def test_upload_byte_limits_refuse_before_parsing(monkeypatch):
    """Each kind's limit (``deep6dpose.app.uploads.MAX_UPLOAD_BYTES``) is checked before the file is read, and the message
    names the file, its size and the setting: a 17 MB scene_gt.json is refused at once instead of parsed."""
    big_json = b" " * (17 * 2**20) + GOOD_GT  # valid JSON, 17 MB
    K = np.asarray(mbi.K_GOOD, np.float64).reshape(3, 3)
    with pytest.raises(InputError, match=r"^scene_gt\.json: 17\.0 MB is more than the 16 MB allowed for an uploaded "
                                         r"json file \(deep6dpose\.app\.uploads\.MAX_UPLOAD_BYTES\['json'\]\)"):
        uploads.parse_scene_gt_file(big_json, "scene_gt.json", OBJECTS_INFO, K, (480, 640))
    with pytest.raises(InputError, match=r"^scene_gt_info\.json: 17\.0 MB is more than"):
        uploads.parse_scene_gt_file(GOOD_GT, "scene_gt.json", OBJECTS_INFO, K, (480, 640), info_data=big_json)
    with pytest.raises(InputError, match=r"^cam\.json: 17\.0 MB is more than"):
        uploads.parse_camera_file(big_json, "cam.json")
    # The same files under the limit are parsed (so the limit, not the content, refused them above).
    gts, _ = uploads.parse_scene_gt_file(b" " * (15 * 2**20) + GOOD_GT, "scene_gt.json", OBJECTS_INFO, K, (480, 640))
    assert len(gts) == 1

    png = (BAD / "images" / "gray.png").read_bytes()
    assert uploads.decode_image(png, "photo.png")[0].shape == (64, 96, 3)  # fine under the default limit
    monkeypatch.setitem(uploads.MAX_UPLOAD_BYTES, "image", 500)
    assert len(png) > 500
    with pytest.raises(InputError, match=r"^photo\.png: 0\.0 MB is more than the 0 MB allowed for an uploaded image"):
        uploads.decode_image(png, "photo.png")
    monkeypatch.setitem(uploads.MAX_UPLOAD_BYTES, "checkpoint", 10)
    with pytest.raises(InputError, match=r"^m\.safetensors: .* allowed for an uploaded checkpoint file"):
        sup.store_upload(b"x" * 11, "m.safetensors")


def test_app_routes_show_the_byte_limit_message(fake_app, monkeypatch):
    """The upload routes of the Ground-truth page and the checkpoint uploader show the limit's message."""
    monkeypatch.setitem(uploads.MAX_UPLOAD_BYTES, "json", 100)
    at = _app()
    at.switch_page("pages/ground_truth.py")
    _run(at)
    _gt_upload_case(at, b" " * 200 + GOOD_GT, "scene_gt.json")
    errors = _errors(at)
    assert len(errors) == 1 and errors[0].startswith("scene_gt.json:") and "allowed for an uploaded json" in errors[0]
    monkeypatch.setitem(uploads.MAX_UPLOAD_BYTES, "json", 16 * 2**20)
    _gt_upload_case(at, GOOD_GT)
    assert not at.error, _errors(at)


def test_uploaded_checkpoint_over_the_limit(monkeypatch, tmp_path, good_checkpoint):
    from deep6dpose.app import sidebar, viewer_panel

    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(tmp_path / "none"))
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.setitem(uploads.MAX_UPLOAD_BYTES, "checkpoint", 1000)
    at = _app()
    _upload(at, "ckpt_upload", "big.safetensors", Path(good_checkpoint).read_bytes(), "application/octet-stream")
    errors = [str(e.value) for e in at.sidebar.error]
    assert len(errors) == 1 and errors[0].startswith("big.safetensors:") and "allowed for an uploaded checkpoint" in \
        errors[0], errors
