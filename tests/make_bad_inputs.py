"""Generate ``tests/data/bad/``: the corpus of malformed, hostile and unusual inputs the library, CLIs and app
must handle with a clear message (or convert correctly), never with a traceback.

Usage::

    python tests/make_bad_inputs.py            # (re)write tests/data/bad/
    python tests/make_bad_inputs.py --check    # exit 1 when the committed corpus differs from what this writes

The output is byte-for-byte deterministic (fixed seeds, no timestamps), so ``tests/bad_inputs/test_bad_corpus.py`` checks
that the committed corpus equals what this script generates. Every file is small (the 30000 x 30000
"decompression bomb" is a PNG whose header only *declares* that size). :data:`MANIFEST` says for each file what
it is and what a reader must do with it; the tests and ``docs/reliability.md`` are driven by it.

Layout::

    images/        image files for deep6dpose.images.read_image and the app's uploaders
    intrinsics/    scene_camera.json / camera.json files with invalid cam_K
    gt/            scene_gt.json files that are malformed or wrong (metres instead of mm ...)
    checkpoints/   files offered as model checkpoints: garbage, truncated, mismatched, malicious pickles
"""

from __future__ import annotations

import argparse
import filecmp
import io
import json
import pickle
import struct
import sys
import tempfile
import zipfile
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

OUT = Path(__file__).resolve().parent / "data" / "bad"

# The malicious pickles try to create this file in the current directory when unpickled.
PICKLE_MARKER = "deep6dpose_PWNED_marker.txt"

# EXIF-rotated JPEG: the stored image is STORED_W x STORED_H with a red MARKER x MARKER block at its top-left
# corner; orientation 6 means "rotate 90 degrees clockwise to display", so a reader that applies the orientation
# returns an image STORED_H wide and STORED_W high with the red block at its top-right corner.
EXIF_STORED_W, EXIF_STORED_H, EXIF_MARKER = 96, 64, 16

# obj_ids and diameters of the bundled objects (assets/objects/models_info.json); the GT files are checked
# against them.
K_GOOD = [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0]  # LM-O's camera, 640 x 480
IMAGE_SIZE_FOR_K = (480, 640)  # (h, w) the intrinsics files are checked against
# Nesting depth of the deeply nested JSON files: 30 times Python's default recursion limit, yet under 100 KB
# (tests build 100 000 levels in temporary files).
DEEP_LEVELS = 30_000

# name -> (what it is, what the reader must do)
MANIFEST: dict[str, tuple[str, str]] = {
    "images/empty.png": ("0-byte file", "refused: the file is empty"),
    "images/random_bytes.png": ("1 KiB of random bytes named .png", "refused: not an image file"),
    "images/truncated.png": ("a 96x64 PNG cut after half its bytes", "refused: corrupt or truncated"),
    "images/truncated.jpg": ("a 96x64 JPEG cut after half its bytes", "refused: corrupt or truncated"),
    "images/tiny_1x1.png": ("a valid 1x1 PNG", "refused: too small"),
    "images/strip_20000x32.png": ("a valid 20000x32 PNG", "refused: too elongated for a camera image"),
    "images/strip_1500000x32.png": ("a valid 1,500,000x32 PNG (48 MP, under the pixel limit)",
                                    "refused from its header, before decoding: too elongated"),
    "images/bomb_30000x30000.png": ("PNG header declaring 30000x30000 (900 MPix), a few hundred bytes",
                                    "refused before decoding: decompression bomb / too large"),
    "images/gray.png": ("8-bit grayscale PNG", "converted to RGB (channels repeated)"),
    "images/rgba.png": ("RGBA PNG, half transparent", "converted to RGB (alpha dropped)"),
    "images/gray16.png": ("16-bit grayscale PNG", "converted to 8-bit RGB (scaled by 255/65535)"),
    "images/cmyk.jpg": ("CMYK JPEG", "converted to RGB"),
    "images/exif_rotated.jpg": ("JPEG with EXIF orientation 6 and a red marker at its stored top-left",
                                "orientation applied: 64x96 image, marker at the top-right"),
    "intrinsics/K_zero_focal.json": ("scene_camera.json with fx = 0", "refused: positive focal lengths"),
    "intrinsics/K_negative_focal.json": ("scene_camera.json with fy = -573.6", "refused: positive focal lengths"),
    "intrinsics/K_nan_focal.json": ("scene_camera.json with fx = NaN", "refused: finite numbers"),
    "intrinsics/K_inf_focal.json": ("scene_camera.json with fy = Infinity", "refused: finite numbers"),
    "intrinsics/K_far_principal_point.json": ("scene_camera.json with cx = 5000 for a 640x480 image",
                                              "refused for that image: principal point far outside"),
    "intrinsics/camera_zero_fx.json": ("camera.json with fx = 0", "refused: fx must be > 0"),
    "intrinsics/K_huge_focal.json": ("scene_camera.json with fx = 1e30", "refused: focal lengths in [1, 1e6] px"),
    "intrinsics/K_tiny_focal.json": ("scene_camera.json with fx = 1e-30", "refused: focal lengths in [1, 1e6] px"),
    "intrinsics/K_absurd_focal.json": ("scene_camera.json with fx = fy = 1e300 (an SVD failure in the viewer)",
                                       "refused: focal lengths in [1, 1e6] px"),
    "intrinsics/camera_huge_width.json": ("camera.json with width 1e30", "refused: width in [1, 65536] px"),
    "intrinsics/camera_deeply_nested.json": (f"camera.json of {DEEP_LEVELS} nested arrays",
                                             "refused: JSON nested too deeply"),
    "gt/unparsable.json": ("scene_gt.json cut in the middle", "refused: not valid JSON"),
    "gt/missing_keys.json": ("scene_gt.json without cam_t_m2c", "refused: missing key 'cam_t_m2c'"),
    "gt/not_rotation.json": ("scene_gt.json whose cam_R_m2c is diag(2, 1, 1)", "refused: not a rotation matrix"),
    "gt/reflection.json": ("scene_gt.json whose cam_R_m2c is diag(1, 1, -1) (det -1)",
                           "refused: not a rotation matrix"),
    "gt/unknown_obj_id.json": ("scene_gt.json naming obj_id 99", "refused: obj_id 99 is not in models_info"),
    "gt/t_in_metres.json": ("scene_gt.json with cam_t_m2c in metres", "refused: looks like metres"),
    "gt/deeply_nested.json": (f"scene_gt.json whose im_id 0 is {DEEP_LEVELS} nested arrays",
                              "refused: JSON nested too deeply"),
    "gt/too_many_instances.json": ("scene_gt.json with 1001 instances in one image",
                                   "refused: more than MAX_GT_INSTANCES (1000)"),
    "checkpoints/random_bytes.safetensors": ("4 KiB of random bytes", "refused: not a safetensors file"),
    "checkpoints/truncated.safetensors": ("a deep6dpose checkpoint cut inside its weights", "refused: truncated"),
    "checkpoints/wrong_classes.safetensors": ("metadata lists 2 classes, head weights are for 5",
                                              "refused: weights are for 5 classes"),
    "checkpoints/foreign.safetensors": ("a valid safetensors file that is not a deep6dpose checkpoint",
                                        "refused: not a deep6dpose checkpoint"),
    "checkpoints/malicious_pickle.pt": ("torch.save-style zip whose data.pkl creates a marker file when loaded",
                                        "refused without unpickling: PyTorch pickle"),
    "checkpoints/malicious_pickle.pkl": ("raw pickle that creates a marker file when loaded",
                                         "refused without unpickling: PyTorch pickle"),
    "checkpoints/detections_1e6.safetensors": ("config box_detections_per_img = 1000000 (drove a server past 12 GB)",
                                               "refused at load: box_detections_per_img in [1, 1000]"),
    "checkpoints/mask_roi_1024.safetensors": ("config mask_roi_size = 1024", "refused at load: mask_roi_size in [1, 64]"),
    "checkpoints/pose_roi_1024.safetensors": ("config pose_roi_size = 1024 (took 7 GB and 33 s)",
                                              "refused at load: pose_roi_size in [1, 64]"),
    "checkpoints/max_size_string.safetensors": ("config max_size = \"640\" (a string)",
                                                "refused at load: max_size must be an integer"),
    "checkpoints/image_size_zero.safetensors": ("metadata image_size = [0, 640]", "refused at load: image_size height"),
    "checkpoints/heads_over_budget.safetensors": ("every config field in range, but 1000 detections of 512x512 masks "
                                                  "of 1024 channels", "refused at load: over the head-memory budget"),
    "checkpoints/header_list.safetensors": ("safetensors header that is a JSON list", "refused: malformed header"),
    "checkpoints/header_no_offsets.safetensors": ("a tensor entry without data_offsets", "refused: malformed header"),
    "checkpoints/header_metadata_int.safetensors": ("__metadata__ is an integer", "refused: malformed header"),
    "checkpoints/header_offsets_int.safetensors": ("a tensor's data_offsets is an integer", "refused: malformed header"),
    "checkpoints/metadata_deeply_nested.safetensors": (f"the deep6dpose metadata is {DEEP_LEVELS} nested arrays",
                                                       "refused: JSON nested too deeply"),
}


# ----------------------------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------------------------


def _encode(img: Image.Image, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kw)
    return buf.getvalue()


def _photo(h: int, w: int, seed: int) -> np.ndarray:
    """A smooth, JPEG-friendly (H, W, 3) uint8 test picture."""
    y, x = np.mgrid[0:h, 0:w]
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 3)
    return np.stack([127 + 100 * np.sin(x / 9.0 + y / 13.0 + p) for p in phase], -1).astype(np.uint8)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _bomb_png(width: int, height: int) -> bytes:
    """A PNG whose IHDR declares ``width`` x ``height`` (1-bit grayscale) followed by one small IDAT of zero
    rows: a reader that trusts the header would try to allocate width * height pixels."""
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    rows = zlib.compress(b"\x00" * (64 * (width // 8 + 1)), 9)  # the first 64 rows only
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", rows) + _png_chunk(b"IEND", b"")


def _flat_png(width: int, height: int) -> bytes:
    """A complete PNG of ``width`` x ``height`` black pixels, 1-bit grayscale so that it stays a few kB (Pillow's
    own PNG writer fails on a 1,500,000-pixel-wide image with "broken data stream")."""
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    comp = zlib.compressobj(9)
    row = b"\x00" * (1 + (width + 7) // 8)
    idat = b"".join(comp.compress(row) for _ in range(height)) + comp.flush()
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


def _exif_rotated_jpeg() -> bytes:
    a = np.full((EXIF_STORED_H, EXIF_STORED_W, 3), 128, np.uint8)
    a[:EXIF_MARKER, :EXIF_MARKER] = (255, 0, 0)
    img = Image.fromarray(a)
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: the 0th row is the visual right side -> rotate 90 degrees clockwise
    return _encode(img, "JPEG", quality=95, exif=exif.tobytes())


def images() -> dict[str, bytes]:
    png = _encode(Image.fromarray(_photo(64, 96, 1)), "PNG")
    jpg = _encode(Image.fromarray(_photo(64, 96, 2)), "JPEG", quality=90)
    rgba = np.dstack([_photo(64, 96, 3), np.tile(np.linspace(0, 255, 96).astype(np.uint8), (64, 1))])
    gray16 = (np.linspace(0, 65535, 64 * 96).reshape(64, 96)).astype(np.uint16)
    cmyk = Image.fromarray(_photo(64, 96, 4)).convert("CMYK")
    return {
        "images/empty.png": b"",
        "images/random_bytes.png": np.random.default_rng(0).integers(0, 256, 1024, dtype=np.uint8).tobytes(),
        "images/truncated.png": png[: len(png) // 2],
        "images/truncated.jpg": jpg[: len(jpg) // 2],
        "images/tiny_1x1.png": _encode(Image.fromarray(np.array([[[10, 20, 30]]], np.uint8)), "PNG"),
        "images/strip_20000x32.png": _encode(Image.fromarray(np.full((32, 20000, 3), 90, np.uint8)), "PNG"),
        "images/strip_1500000x32.png": _flat_png(1_500_000, 32),
        "images/bomb_30000x30000.png": _bomb_png(30000, 30000),
        "images/gray.png": _encode(Image.fromarray(_photo(64, 96, 5)[:, :, 0]), "PNG"),
        "images/rgba.png": _encode(Image.fromarray(rgba, "RGBA"), "PNG"),
        "images/gray16.png": _encode(Image.fromarray(gray16), "PNG"),
        "images/cmyk.jpg": _encode(cmyk, "JPEG", quality=90),
        "images/exif_rotated.jpg": _exif_rotated_jpeg(),
    }


# ----------------------------------------------------------------------------------------------------------------
# Intrinsics and ground truth
# ----------------------------------------------------------------------------------------------------------------


def _json(content: object) -> bytes:
    # allow_nan: Python's json writes NaN / Infinity, as a buggy exporter would; the readers must refuse them.
    return (json.dumps(content, indent=1, sort_keys=True, allow_nan=True) + "\n").encode()


def _scene_camera(K: list[float]) -> bytes:
    return _json({"0": {"cam_K": K, "depth_scale": 1.0}})


def intrinsics() -> dict[str, bytes]:
    def with_(i: int, v: float) -> list[float]:
        K = list(K_GOOD)
        K[i] = v
        return K

    return {
        "intrinsics/K_zero_focal.json": _scene_camera(with_(0, 0.0)),
        "intrinsics/K_negative_focal.json": _scene_camera(with_(4, -573.6)),
        "intrinsics/K_nan_focal.json": _scene_camera(with_(0, float("nan"))),
        "intrinsics/K_inf_focal.json": _scene_camera(with_(4, float("inf"))),
        "intrinsics/K_far_principal_point.json": _scene_camera(with_(2, 5000.0)),
        "intrinsics/camera_zero_fx.json": _json({"cx": 325.3, "cy": 242.0, "depth_scale": 1.0, "fx": 0.0,
                                                 "fy": 573.6, "height": 480, "width": 640}),
        "intrinsics/K_huge_focal.json": _scene_camera(with_(0, 1e30)),
        "intrinsics/K_tiny_focal.json": _scene_camera(with_(0, 1e-30)),
        "intrinsics/K_absurd_focal.json": _scene_camera([1e300, 0.0, 325.2611, 0.0, 1e300, 242.04899, 0.0, 0.0, 1.0]),
        "intrinsics/camera_huge_width.json": _json({"cx": 325.3, "cy": 242.0, "depth_scale": 1.0, "fx": 572.4,
                                                    "fy": 573.6, "height": 480, "width": 1e30}),
        "intrinsics/camera_deeply_nested.json": deep_json().encode(),
    }


def deep_json(levels: int = DEEP_LEVELS, prefix: str = "", suffix: str = "") -> str:
    """``prefix`` + ``levels`` nested JSON arrays + ``suffix``: valid JSON that Python's recursive parser cannot
    read (``RecursionError``)."""
    return prefix + "[" * levels + "]" * levels + suffix


def _gt(R: list[float], t: list[float], obj_id: int = 1, drop: str | None = None) -> dict:
    e = {"cam_R_m2c": R, "cam_t_m2c": t, "obj_id": obj_id}
    if drop:
        del e[drop]
    return e


def ground_truth() -> dict[str, bytes]:
    eye = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    good = _json({"0": [_gt(eye, [10.0, -20.0, 650.0], 1), _gt(eye, [-80.0, 40.0, 720.0], 2)]})
    return {
        "gt/unparsable.json": good[: len(good) // 2],
        "gt/missing_keys.json": _json({"0": [_gt(eye, [10.0, -20.0, 650.0], 1, drop="cam_t_m2c")]}),
        "gt/not_rotation.json": _json({"0": [_gt([2.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [10.0, -20.0, 650.0])]}),
        "gt/reflection.json": _json({"0": [_gt([1.0, 0, 0, 0, 1.0, 0, 0, 0, -1.0], [10.0, -20.0, 650.0])]}),
        "gt/unknown_obj_id.json": _json({"0": [_gt(eye, [10.0, -20.0, 650.0], 99)]}),
        "gt/t_in_metres.json": _json({"0": [_gt(eye, [0.01, -0.02, 0.65], 1), _gt(eye, [-0.08, 0.04, 0.72], 2)],
                                      "1": [_gt(eye, [0.0, 0.0, 0.8], 3)]}),
        "gt/deeply_nested.json": deep_json(prefix='{"0": ', suffix="}").encode(),
        "gt/too_many_instances.json": json.dumps({"0": [_gt([1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 700])] * 1001},
                                                 separators=(",", ":")).encode(),
    }


# ----------------------------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------------------------


class _OpenMarker:
    """Pickles to ``open(PICKLE_MARKER, "w")``: unpickling it creates the marker file (what an attacker's
    ``os.system`` would do, harmlessly)."""

    def __reduce__(self):
        return (open, (PICKLE_MARKER, "w"))


def _zip_entry(z: zipfile.ZipFile, name: str, data: bytes) -> None:
    info = zipfile.ZipInfo(name, date_time=(2018, 1, 1, 0, 0, 0))  # fixed: the corpus is deterministic
    info.compress_type = zipfile.ZIP_STORED
    z.writestr(info, data)


def _malicious_torch_zip(payload: bytes) -> bytes:
    """The layout ``torch.save`` writes (``<name>/data.pkl``, ``version``, ``byteorder``), with a hostile pickle:
    ``torch.load(weights_only=False)`` runs it."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        _zip_entry(z, "malicious_pickle/data.pkl", payload)
        _zip_entry(z, "malicious_pickle/byteorder", b"little")
        _zip_entry(z, "malicious_pickle/version", b"3\n")
    return buf.getvalue()


def _safetensors(tensors: dict[str, np.ndarray], metadata: dict[str, str] | None) -> bytes:
    """Serialise with the safetensors library (via a temporary file; its byte layout is deterministic)."""
    from safetensors.numpy import save_file

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.safetensors"
        save_file(tensors, str(p), metadata=metadata)
        return p.read_bytes()


def _class_head_shapes(num_classes: int) -> dict[str, tuple[int, ...]]:
    """Names and shapes of the tensors whose shape depends on the number of classes (fast preset)."""
    import torch

    from deep6dpose.model.config import fast_config
    from deep6dpose.model.network import build_model

    torch.manual_seed(0)
    cfg = fast_config().replace(backbone_weights=None)
    a = {k: tuple(v.shape) for k, v in build_model(cfg, num_classes).state_dict().items()}
    b = {k: tuple(v.shape) for k, v in build_model(cfg, num_classes + 1).state_dict().items()}
    return {k: s for k, s in a.items() if b[k] != s}


# The config fields every committed checkpoint declares: those of the fast preset when the corpus was made, so
# fields added to ModelConfig later (they take their defaults when missing) do not change the corpus bytes.
_CONFIG_FIELDS = (
    "name", "backbone", "backbone_weights", "fpn", "fpn_channels", "frozen_backbone_blocks", "max_size", "image_mean",
    "image_std", "anchor_sizes", "aspect_ratios", "rpn_pre_nms_top_n_train", "rpn_post_nms_top_n_train",
    "rpn_pre_nms_top_n_test", "rpn_post_nms_top_n_test", "rpn_batch_size_per_image", "roi_size",
    "box_batch_size_per_image", "box_positive_fraction", "box_fg_iou_thresh", "box_bg_iou_thresh", "box_head_dim",
    "box_score_thresh", "box_nms_thresh", "box_detections_per_img", "class_agnostic_nms", "mask_roi_size",
    "mask_layers", "mask_upsample", "mask_class_specific", "pose_roi_size", "pose_convs", "pose_fc", "pose_dropout",
    "pose_class_specific", "rotation", "rotation_frame", "centre", "depth", "symmetry", "f_ref", "loss_weights",
    "beta", "offset_weight",
)


def _metadata(num_classes: int, config: dict | None = None, **changes) -> dict[str, str]:
    """The ``deep6dpose`` metadata of a checkpoint for ``num_classes`` classes (fast preset); ``config`` changes
    config fields, ``changes`` top-level fields."""
    from deep6dpose.model.checkpoint import FORMAT, FORMAT_VERSION, _META_KEY
    from deep6dpose.model.config import fast_config

    info = {"diameter": 100.0, "min_x": -30.0, "min_y": -30.0, "min_z": -40.0, "size_x": 60.0, "size_y": 60.0,
            "size_z": 80.0}
    cfg = fast_config().replace(backbone_weights=None).to_dict()
    meta = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "config": {**{k: cfg[k] for k in _CONFIG_FIELDS}, **(config or {})},
        "classes": [{"obj_id": i + 1, "name": f"thing{i}"} for i in range(num_classes)],
        "models_info": {str(i + 1): info for i in range(num_classes)},
        "K": np.asarray(K_GOOD).reshape(3, 3).tolist(), "image_size": [480, 640], "summary": {"iterations": 0},
        **changes,
    }
    return {_META_KEY: json.dumps(meta, sort_keys=True)}


def _raw_safetensors(header: object, data: bytes = b"\0" * 12) -> bytes:
    """A file laid out as safetensors (8-byte little-endian header length, JSON header, data) with any header,
    as a hostile writer would make it (the safetensors library only writes valid ones)."""
    h = json.dumps(header, sort_keys=True).encode()
    assert h[:1] in (b"{", b"[") and len(h) % 256 != 0x80  # not mistaken for a pickle by its first byte
    return struct.pack("<Q", len(h)) + h + data


def checkpoints() -> dict[str, bytes]:
    rng = np.random.default_rng(1)
    raw = rng.integers(0, 256, 4096, dtype=np.uint8)
    raw[0] = 0x42  # not 0x80 (pickle) nor 'P' (zip): "random" must not look like anything known
    heads5 = {k: rng.standard_normal(s).astype(np.float16) for k, s in sorted(_class_head_shapes(5).items())}
    wrong = _safetensors(heads5, _metadata(2))
    small = {"roi_heads.box_predictor.cls_score.bias": np.zeros(3, np.float16),
             "backbone.body.0.0.weight": rng.standard_normal((32, 3, 3, 3)).astype(np.float16)}
    full = _safetensors(small, _metadata(2))
    payload = pickle.dumps(_OpenMarker(), protocol=2)
    from deep6dpose.model.checkpoint import _META_KEY

    def cfg(**config) -> bytes:
        return _safetensors(small, _metadata(2, config=config))

    tensor = {"dtype": "F32", "shape": [3], "data_offsets": [0, 12]}
    meta_ok = _metadata(2)
    return {
        "checkpoints/detections_1e6.safetensors": cfg(box_detections_per_img=1_000_000),
        "checkpoints/mask_roi_1024.safetensors": cfg(mask_roi_size=1024),
        "checkpoints/pose_roi_1024.safetensors": cfg(pose_roi_size=1024),
        "checkpoints/max_size_string.safetensors": cfg(max_size="640"),
        "checkpoints/image_size_zero.safetensors": _safetensors(small, _metadata(2, image_size=[0, 640])),
        "checkpoints/heads_over_budget.safetensors": cfg(box_detections_per_img=1000, mask_roi_size=64,
                                                         mask_upsample=8, mask_layers=[1024, 1024]),
        "checkpoints/header_list.safetensors": _raw_safetensors([tensor, meta_ok]),
        "checkpoints/header_no_offsets.safetensors": _raw_safetensors(
            {"__metadata__": meta_ok, "w": {"dtype": "F32", "shape": [3]}}),
        "checkpoints/header_metadata_int.safetensors": _raw_safetensors({"__metadata__": 5, "w": tensor}),
        "checkpoints/header_offsets_int.safetensors": _raw_safetensors(
            {"__metadata__": meta_ok, "w": {**tensor, "data_offsets": 12}}),
        "checkpoints/metadata_deeply_nested.safetensors": _safetensors(small, {_META_KEY: deep_json()}),
        "checkpoints/random_bytes.safetensors": raw.tobytes(),
        "checkpoints/truncated.safetensors": full[: len(full) - 1000],
        "checkpoints/wrong_classes.safetensors": wrong,
        "checkpoints/foreign.safetensors": _safetensors({"w": np.arange(6, dtype=np.float32)}, {"format": "pt"}),
        "checkpoints/malicious_pickle.pt": _malicious_torch_zip(payload),
        "checkpoints/malicious_pickle.pkl": payload,
    }


# ----------------------------------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------------------------------


def corpus() -> dict[str, bytes]:
    """Every corpus file: relative path -> bytes."""
    files = {**images(), **intrinsics(), **ground_truth(), **checkpoints()}
    assert set(files) == set(MANIFEST), sorted(set(files) ^ set(MANIFEST))
    return files


def write(out: Path) -> list[Path]:
    """Write the corpus under ``out`` (stale files of the corpus folders are removed); returns the paths."""
    files = corpus()
    for p in sorted(out.rglob("*")) if out.is_dir() else []:
        if p.is_file() and p.relative_to(out).as_posix() not in files and p.name != "README.md":
            p.unlink()
    written = []
    for rel, data in files.items():
        p = out / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f".{p.name}.tmp")
        tmp.write_bytes(data)
        tmp.replace(p)
        written.append(p)
    return written


def differences(out: Path) -> list[str]:
    """Corpus files that are missing under ``out`` or differ from what :func:`corpus` generates."""
    with tempfile.TemporaryDirectory() as d:
        write(Path(d))
        return [rel for rel in sorted(MANIFEST)
                if not (out / rel).is_file() or not filecmp.cmp(Path(d) / rel, out / rel, shallow=False)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=OUT, help=f"output folder (default {OUT})")
    ap.add_argument("--check", action="store_true", help="only compare the existing corpus with a fresh one")
    a = ap.parse_args(argv)
    if a.check:
        bad = differences(a.out)
        for rel in bad:
            print(f"differs or missing: {rel}", file=sys.stderr)
        return 1 if bad else 0
    paths = write(a.out)
    print(f"wrote {len(paths)} files under {a.out} ({sum(p.stat().st_size for p in paths) / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere
    raise SystemExit(main())
