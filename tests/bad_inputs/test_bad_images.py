"""Bad and unusual images through the library, the dataset reader and the app pages.

Moved from tests/test_bad_inputs.py; the shared corpus tables and helpers are in ``bad_common.py``."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bad_common import (  # noqa: F401 - names and fixtures shared by the bad-input tests
    BAD, BOPFormatError, CONVERTED_IMAGES, GOOD_GT, Image, REFUSED_IMAGES, _app, _errors, _png, _run, _upload,
    bop, fake_app, json, mbi, np, pytest, read_image,
)


# ----------------------------------------------------------------------------------------------------------------
# Library
# ----------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(REFUSED_IMAGES))
def test_read_image_refuses_bad_files(name):
    exc, text = REFUSED_IMAGES[name]
    path = BAD / "images" / name
    with pytest.raises(exc, match=text) as e:
        read_image(path)
    assert str(path) in str(e.value)
    with pytest.raises(exc, match=text) as e:  # uploads arrive as bytes with a name
        read_image(path.read_bytes(), name=f"upload/{name}")
    assert str(e.value).startswith(f"upload/{name}:")


@pytest.mark.parametrize("name", ["empty.png", "random_bytes.png", "truncated.png", "truncated.jpg",
                                  "bomb_30000x30000.png"])
def test_bop_load_image_refuses_bad_dataset_images(name):
    path = BAD / "images" / name
    with pytest.raises(BOPFormatError, match=str(path).replace(".", r"\.")):
        bop.load_image(path)


def test_unusual_images_are_converted():
    gray = np.asarray(Image.open(BAD / "images/gray.png"))
    a = read_image(BAD / "images/gray.png")
    assert a.shape == gray.shape + (3,) and all(np.array_equal(a[..., c], gray) for c in range(3))

    rgba = np.asarray(Image.open(BAD / "images/rgba.png"))
    assert rgba.shape[2] == 4 and np.array_equal(read_image(BAD / "images/rgba.png"), rgba[..., :3])

    g16 = np.asarray(Image.open(BAD / "images/gray16.png")).astype(np.float64)
    assert g16.max() > 255  # really 16-bit data
    a = read_image(BAD / "images/gray16.png")
    assert a.dtype == np.uint8 and np.abs(a[..., 0].astype(float) - g16 / 65535 * 255).max() <= 0.5 + 1e-9

    with Image.open(BAD / "images/cmyk.jpg") as im:
        assert im.mode == "CMYK"
        want = np.asarray(im.convert("RGB"))
    assert np.array_equal(read_image(BAD / "images/cmyk.jpg"), want)
    assert np.array_equal(bop.load_image(BAD / "images/gray.png")[..., 1], gray)


def test_exif_orientation_is_applied():
    a = read_image(BAD / "images/exif_rotated.jpg")
    m = mbi.EXIF_MARKER
    assert a.shape == (mbi.EXIF_STORED_W, mbi.EXIF_STORED_H, 3)  # rotated: stored width became the height
    top_right = a[2:m - 2, -m + 2:-2].reshape(-1, 3).mean(0)
    assert top_right[0] > 200 and top_right[1] < 60 and top_right[2] < 60, top_right  # the red marker
    for corner in (a[2:m - 2, 2:m - 2], a[-m + 2:-2, 2:m - 2], a[-m + 2:-2, -m + 2:-2]):
        assert np.abs(corner.reshape(-1, 3).mean(0) - 128).max() < 20  # grey everywhere else
    # Dataset images keep the stored pixel grid (cam_K and masks refer to it).
    assert bop.load_image(BAD / "images/exif_rotated.jpg").shape == (mbi.EXIF_STORED_H, mbi.EXIF_STORED_W, 3)


@pytest.mark.parametrize("name", sorted(REFUSED_IMAGES))
def test_predict_page_bad_image_message_then_good_image(name, fake_app):
    at = _app()
    _upload(at, "images", name, (BAD / "images" / name).read_bytes())
    errors = _errors(at)
    assert len(errors) == 1 and errors[0].startswith(f"{name}:") and REFUSED_IMAGES[name][1] in errors[0], errors
    assert "Traceback" not in errors[0] and not at.dataframe
    _upload(at, "images", "good.png", _png())
    assert len(at.dataframe) == 1 and not at.error, _errors(at)  # the good image is predicted


@pytest.mark.parametrize("name", sorted(CONVERTED_IMAGES))
def test_predict_page_converts_unusual_images(name, fake_app):
    at = _app()
    _upload(at, "images", name, (BAD / "images" / name).read_bytes(), "image/jpeg" if name.endswith(".jpg") else "image/png")
    assert not at.error, _errors(at)
    note = CONVERTED_IMAGES[name]
    if note:
        assert any(note in str(w.value) for w in at.warning), [str(w.value) for w in at.warning]
    assert len(at.dataframe) == 1
    if name == "exif_rotated.jpg":  # the network saw the image the right way up
        assert fake_app.shapes[-1] == (mbi.EXIF_STORED_W, mbi.EXIF_STORED_H, 3)


@pytest.mark.parametrize("name", ["empty.png", "truncated.jpg", "bomb_30000x30000.png"])
def test_ground_truth_page_bad_image(name, fake_app):
    at = _app()
    at.switch_page("pages/ground_truth.py")
    _run(at)
    at.radio(key="gt_source").set_value("Upload image + BOP files")
    _run(at)
    at.file_uploader(key="gt_image").upload(name, (BAD / "images" / name).read_bytes(), "image/png")
    at.file_uploader(key="gt_scene_camera").upload("c.json", json.dumps({"0": {"cam_K": mbi.K_GOOD}}).encode(),
                                                   "application/json")
    at.file_uploader(key="gt_scene_gt").upload("scene_gt.json", GOOD_GT, "application/json")
    _run(at)
    errors = _errors(at)
    assert len(errors) == 1 and errors[0].startswith(f"{name}:") and REFUSED_IMAGES[name][1] in errors[0], errors


def test_uploads_and_dataset_images_share_the_16_bit_rule():
    """The app's reader (Pillow) and the dataset reader (OpenCV) map a 16-bit image to the same 8-bit pixels."""
    path = BAD / "images" / "gray16.png"
    up = read_image(path)
    ds = bop.load_image(path)
    assert up.dtype == ds.dtype == np.uint8 and np.array_equal(up, ds)
    raw = np.asarray(Image.open(path), np.float64)
    assert np.array_equal(ds[:, :, 0], np.clip(raw / 65535 * 255 + 0.5, 0, 255).astype(np.uint8))
