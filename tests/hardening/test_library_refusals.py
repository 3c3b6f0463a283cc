"""What the library refuses with its own errors, naming the field: PNG text-chunk bombs, oversized and huge
files (stat before read), non-images given to a predictor, booleans and strings as numbers, absurd magnitudes,
NaN vertices; and float TIFFs holding inf read as the finite pixels say."""

from __future__ import annotations

import io
import json
import struct
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from deep6dpose.errors import BOPFormatError, CheckpointError, InputError
from deep6dpose.images import read_image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _png_with_chunks(*chunks: tuple[bytes, bytes], h: int = 64, w: int = 64) -> bytes:
    """A valid RGB PNG with extra chunks (type, data) inserted before its image data."""
    buf = io.BytesIO()
    Image.fromarray(np.full((h, w, 3), 90, np.uint8)).save(buf, "PNG")
    png = buf.getvalue()
    at = png.index(b"IDAT") - 4
    extra = b"".join(struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
                     for t, d in chunks)
    return png[:at] + extra + png[at:]


BOMB = zlib.compress(b"\0" * 8_000_000, 9)  # 8 MB of text in 8 kB


@pytest.mark.parametrize("chunks", [
    [(b"zTXt", b"comment\0\0" + BOMB)],
    [(b"iCCP", b"profile\0\0" + BOMB)],
    [(b"zTXt", b"k%d\0\0" % i + zlib.compress(b"a" * 1_000_000, 9)) for i in range(70)],
], ids=["zTXt", "iCCP", "70 text chunks"])
def test_png_text_chunk_bombs_are_input_errors(chunks):
    data = _png_with_chunks(*chunks)
    assert len(data) < 200_000
    with pytest.raises(InputError, match=r"^bomb\.png: .*(text|metadata)"):
        read_image(data, name="bomb.png")


def test_every_too_large_image_gets_the_same_message(tmp_path):
    from deep6dpose.images import MAX_PIXELS

    header_only = tmp_path / "big.png"  # 9000 x 9000 (81 MP): above the project's 50 MP, below Pillow's bomb
    bomb = tmp_path / "bomb.png"  # 30000 x 30000 (900 MP): Pillow's decompression-bomb error
    from make_bad_inputs import _bomb_png

    for path, side in ((header_only, 9000), (bomb, 30000)):
        path.write_bytes(_bomb_png(side, side))
    messages = []
    for path in (header_only, bomb):
        with pytest.raises(InputError) as e:
            read_image(path)
        messages.append(str(e.value))
    pattern = rf"^.*\.png: the image is too large \(.* pixels; at most {MAX_PIXELS / 1e6:.0f} megapixels\)$"
    for m in messages:
        assert __import__("re").match(pattern, m), m
    assert "30000x30000" in messages[1] and "decompression" not in messages[1]


def test_image_files_are_stat_ed_before_they_are_read(tmp_path, monkeypatch):
    from deep6dpose.data.bop import load_image

    huge = tmp_path / "000000.jpg"
    with open(huge, "wb") as f:  # sparse: 6 GB on paper, nothing on disk
        f.truncate(6 << 30)
    with pytest.raises(InputError, match=r"000000\.jpg: the file is too large .*DEEP6DPOSE_MAX_IMAGE_BYTES"):
        read_image(huge)
    with pytest.raises(BOPFormatError, match=r"000000\.jpg: the file is too large .*DEEP6DPOSE_MAX_IMAGE_BYTES"):
        load_image(huge)
    small = tmp_path / "small.png"
    Image.fromarray(np.zeros((40, 40, 3), np.uint8)).save(small)
    monkeypatch.setenv("DEEP6DPOSE_MAX_IMAGE_BYTES", "10")
    with pytest.raises(InputError, match="DEEP6DPOSE_MAX_IMAGE_BYTES"):
        read_image(small)


def test_a_float_tiff_with_one_inf_pixel_keeps_its_other_pixels(tmp_path):
    a = np.full((64, 64), 100.0, np.float32)
    a[3, 5] = np.inf
    path = tmp_path / "f.tif"
    Image.fromarray(a, mode="F").save(path)
    rgb = read_image(path)
    assert rgb.shape == (64, 64, 3)
    assert int(np.median(rgb)) == 100 and rgb[3, 5, 0] == 255  # not blacked out by the inf: it is the brightest
    a[4, 5], a[5, 5] = np.nan, -np.inf
    Image.fromarray(a, mode="F").save(path)
    rgb = read_image(path)
    assert int(np.median(rgb)) == 100 and rgb[3, 5, 0] == 255 and rgb[4, 5, 0] == 0 and rgb[5, 5, 0] == 0


@pytest.mark.parametrize("image,what", [(None, "NoneType"), ([[1, 2]], "list"), (3.5, "float"),
                                        ({"a": 1}, "dict")])
def test_what_is_no_image_is_an_input_error(image, what):
    with pytest.raises(InputError, match=rf"expected an image .* got {what}"):
        read_image(image)


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    from deep6dpose.inference.predictor import Predictor
    from deep6dpose.model.checkpoint import save_checkpoint
    from test_checkpoint import make_ckpt

    path = tmp_path_factory.mktemp("ck") / "m.safetensors"
    save_checkpoint(path, make_ckpt(seed=1))
    return Predictor.from_checkpoint(path, device="cpu")


@pytest.mark.parametrize("image", [None, [[1, 2]]], ids=["None", "list"])
def test_a_predictor_given_no_image_raises_input_error(predictor, image):
    with pytest.raises(InputError, match="expected an image"):
        predictor(image)


K_GOOD = [[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]]


@pytest.mark.parametrize("K", [
    [[True, False, True], [False, True, True], [False, False, True]],
    [["572.4", "0", "325.3"], ["0", "573.6", "242"], ["0", "0", "1"]],
    np.array(K_GOOD) > 0,
    [[572.4, 0.0, "325.3"], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]],
], ids=["booleans", "strings", "bool array", "one string"])
def test_cam_K_of_booleans_or_strings_is_refused_naming_the_field(K, tmp_path):
    from deep6dpose.data.bop import load_scene_camera
    from deep6dpose.geometry import check_intrinsics

    with pytest.raises(InputError, match=r"^cam_K .*numbers"):
        check_intrinsics(K, name="cam_K")
    if isinstance(K, list):
        path = tmp_path / "scene_camera.json"
        path.write_text(json.dumps({"0": {"cam_K": sum(K, []), "depth_scale": 1.0}}))
        with pytest.raises(BOPFormatError, match=r"scene_camera\.json: im_id 0, cam_K must be a list of numbers"):
            load_scene_camera(path)


def _gt(tmp_path: Path, t: list, diameter: float = 100.0) -> tuple[Path, Path]:
    gt = tmp_path / "scene_gt.json"
    gt.write_text(json.dumps({"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": t}]}))
    info = tmp_path / "models_info.json"
    info.write_text(json.dumps({"1": {"diameter": diameter, "min_x": -1, "min_y": -1, "min_z": -1,
                                      "size_x": 2, "size_y": 2, "size_z": 2}}))
    return gt, info


def test_a_translation_or_diameter_of_1e300_is_refused(tmp_path):
    from deep6dpose.data.bop import load_models_info, load_scene_gt

    gt, info = _gt(tmp_path, [0.0, 0.0, 1e300])
    with pytest.raises(BOPFormatError, match=r"scene_gt\.json: im_id 0, gt 0, cam_t_m2c .*at most"):
        load_scene_gt(gt)
    gt, info = _gt(tmp_path, [0.0, 0.0, 600.0], diameter=1e300)
    with pytest.raises(BOPFormatError, match=r"models_info\.json: obj_id 1, diameter .*at most"):
        load_models_info(info)
    gt, info = _gt(tmp_path, [0.0, 0.0, True])
    with pytest.raises(BOPFormatError, match=r"cam_t_m2c must be a list of numbers"):
        load_scene_gt(gt)


def test_a_ply_with_nan_vertices_is_refused(tmp_path):
    from deep6dpose.data.bop import load_ply

    path = tmp_path / "obj_000001.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                    "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n")
    with pytest.raises(BOPFormatError, match=r"obj_000001\.ply: .*not finite"):
        load_ply(path)


def test_ply_and_json_files_are_stat_ed_before_they_are_read(tmp_path, monkeypatch):
    from deep6dpose.data.bop import load_json, load_ply

    ply, js = tmp_path / "obj_000001.ply", tmp_path / "scene_gt.json"
    for p in (ply, js):
        with open(p, "wb") as f:
            f.truncate(2 << 30)
    with pytest.raises(BOPFormatError, match="DEEP6DPOSE_MAX_PLY_BYTES"):
        load_ply(ply)
    with pytest.raises(BOPFormatError, match="DEEP6DPOSE_MAX_JSON_BYTES"):
        load_json(js)


def test_a_checkpoint_image_size_of_65536_squared_is_refused(tmp_path):
    from make_bad_inputs import _metadata, _safetensors

    from deep6dpose.model.checkpoint import load_checkpoint

    small = {"roi_heads.box_predictor.cls_score.bias": np.zeros(3, np.float16)}
    path = tmp_path / "huge.safetensors"
    K = [[572.4 * 100, 0.0, 32768.0], [0.0, 573.6 * 100, 32768.0], [0.0, 0.0, 1.0]]
    path.write_bytes(_safetensors(small, _metadata(2, image_size=[65536, 65536], K=K)))
    with pytest.raises(CheckpointError, match=r"metadata 'image_size' 65536x65536 .*at most 50 megapixels"):
        load_checkpoint(path)
    info = {"1": {"diameter": 1e300}, "2": {"diameter": 100.0}}
    path.write_bytes(_safetensors(small, _metadata(2, models_info=info)))
    with pytest.raises(CheckpointError, match=r"models_info'\['1'\] .*diameter"):
        load_checkpoint(path)
