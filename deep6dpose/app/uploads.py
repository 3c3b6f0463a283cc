"""Uploaded files to checked values, without Streamlit: images, camera K, ground-truth files, and the byte limits.

Everything that can go wrong with a user's file happens here and raises :class:`deep6dpose.errors.InputError` (or
``BOPFormatError``) with a message that names the file and the problem, which the pages show with ``st.error``.
"""

from __future__ import annotations

import io
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from deep6dpose.errors import BOPFormatError, InputError
from deep6dpose.fileio import parse_json
from deep6dpose.geometry import (
    Camera,
    check_intrinsics,
)
from deep6dpose.structures import GTInstance


# Bytes allowed per uploaded file, by kind (Streamlit's server.maxUploadSize, 200 MB, bounds them all). A kind's
# limit is checked before the file is parsed: a 199 MB scene_gt.json took 88 s and 4 GB to refuse by content.
MAX_UPLOAD_BYTES: dict[str, int] = {
    "image": 100 * 2**20,  # a 50-megapixel PNG photo is 60-100 MB
    "json": 16 * 2**20,  # a BOP scene_gt.json of 1000 images x 8 objects is about 1.5 MB
    "checkpoint": 200 * 2**20,  # the bundled ones are ~30 MB
    "video": 100 * 2**20,  # and at most deep6dpose.video.MAX_FRAMES frames
}


def check_upload_size(data: bytes, name: str, kind: str) -> None:
    """Refuse an upload larger than ``MAX_UPLOAD_BYTES[kind]``, naming the file, its size and the limit.

    Raises:
        InputError: too large. KeyError: an unknown ``kind`` (a programming error).
    """
    limit = MAX_UPLOAD_BYTES[kind]
    if len(data) > limit:
        raise InputError(f"{name}: {len(data) / 2**20:.1f} MB is more than the {limit / 2**20:.0f} MB allowed for "
                         f"an uploaded {kind} file (deep6dpose.app.uploads.MAX_UPLOAD_BYTES['{kind}'])")


# ----------------------------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------------------------


def decode_image(data: bytes, name: str) -> tuple[np.ndarray, list[str]]:
    """Decode an uploaded image file to RGB with :func:`deep6dpose.images.read_image`, saying what was converted.

    Args:
        data: the file's bytes. name: its name, for messages.
    Returns:
        (image (H, W, 3) uint8 RGB, notes: human-readable conversion notes, e.g. "alpha channel ignored").
    Raises:
        InputError: empty, not an image, corrupt or truncated, too large (decompression-bomb guard) or too small.
    """
    from PIL import Image

    from deep6dpose.images import MAX_PIXELS, read_image, too_large_message

    check_upload_size(data, name, "image")

    size = header_size(data)
    if size is not None and size[0] * size[1] > MAX_PIXELS:  # the project's limit and words, before Pillow's own
        raise InputError(too_large_message(name, f"{size[1]}x{size[0]}"))
    rgb = read_image(bytes(data), name=name)
    notes: list[str] = []
    try:  # the header was already parsed once by read_image; this second look only names the conversion
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            im = Image.open(io.BytesIO(data))
            mode, fmt, info = im.mode, im.format, im.info
    except Exception:  # noqa: BLE001 - read_image accepted the file; without a header there is no note
        return rgb, notes
    if mode.startswith("I;16") or mode in ("I", "F"):
        notes.append(f"{name}: {'16-bit' if mode.startswith('I;16') else mode + '-mode'} grayscale image "
                     "converted to 8-bit RGB")
    elif mode in ("L", "1", "LA"):
        notes.append(f"{name}: grayscale image converted to RGB")
    elif mode == "CMYK":
        notes.append(f"{name}: CMYK image converted to RGB")
    if mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in info):
        notes.append(f"{name}: transparency (alpha channel) ignored")
    if fmt not in ("PNG", "JPEG", "MPO"):
        notes.append(f"{name}: read as {fmt}")
    return rgb, notes


def header_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) read from a PNG's IHDR or a JPEG's SOF marker, without Pillow (whose decompression-bomb
    guard refuses huge images in its own words before their size can be read); None for other or broken files."""
    import struct

    b = bytes(data[:1 << 20])
    if b.startswith(b"\x89PNG\r\n\x1a\n") and len(b) >= 24 and b[12:16] == b"IHDR":
        w, h = struct.unpack(">II", b[16:24])
        return int(h), int(w)
    if b.startswith(b"\xff\xd8"):
        i = 2
        while i + 9 < len(b):
            if b[i] != 0xFF:
                return None
            marker = b[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length
                i += 2
                continue
            (length,) = struct.unpack(">H", b[i + 2:i + 4])
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # a start of frame
                h, w = struct.unpack(">HH", b[i + 5:i + 9])
                return int(h), int(w)
            i += 2 + length
    return None


def image_size_of(data: bytes) -> tuple[int, int] | None:
    """(height, width) from an image file's header without decoding its pixels; None when unreadable."""
    from PIL import Image

    size = header_size(data)  # PNG and JPEG without Pillow (and its decompression-bomb warning)
    if size is not None:
        return size

    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
        return int(h), int(w)
    except Exception:  # any unreadable file: the decoder reports it properly later
        return None


# ----------------------------------------------------------------------------------------------------------------
# Intrinsics
# ----------------------------------------------------------------------------------------------------------------


def K_from_values(fx: float, fy: float, cx: float, cy: float, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """Build and validate ``K`` from its four values (pixels); InputError names what is wrong."""
    return check_intrinsics([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], image_size, name="intrinsics (fx, fy, cx, cy)")


def _upload_json(data: bytes, name: str) -> Any:
    """An uploaded JSON file, size-checked and parsed once; BOPFormatError naming it when it is not JSON."""
    check_upload_size(data, name, "json")
    return parse_json(data, name, BOPFormatError)


def _pick_im_id(entries: Mapping[int, Any], im_id: int | None, name: str, plural: str, what: str) -> int:
    """``im_id`` when the file has it, the first entry when None; BOPFormatError naming the file otherwise."""
    if not entries:
        raise BOPFormatError(f"{name}: no {plural} in the file")
    if im_id is None:
        return min(entries)
    if im_id not in entries:
        raise BOPFormatError(f"{name}: no {what} for im_id {im_id} (file has {sorted(entries)[:10]} ...)")
    return im_id


def parse_camera_file(data: bytes, name: str, im_id: int | None = None,
                      image_size: tuple[int, int] | None = None) -> tuple[np.ndarray, str]:
    """Intrinsics from an uploaded BOP ``camera.json`` or ``scene_camera.json``.

    Args:
        data: file bytes. name: its name. im_id: which image of a ``scene_camera.json`` (default: the only or first
            entry). image_size: (h, w) of the image it is used for; ``camera.json``'s K is scaled to it when its
            width / height differ.
    Returns:
        (K (3, 3) pixels, a note saying where K came from).
    Raises:
        BOPFormatError / InputError: unparsable JSON, missing fields, invalid K.
    """
    from deep6dpose.data.bop import load_camera, load_scene_camera

    content = _upload_json(data, name)
    if isinstance(content, dict) and "fx" in content:
        cam = load_camera(name, content=content)
        K, note = cam["K"], f"{name}: camera.json ({cam['width']}x{cam['height']})"
        if image_size is not None and (cam["height"], cam["width"]) != tuple(image_size):
            K = np.array(Camera(K, (cam["height"], cam["width"])).scaled_to(image_size).K)
            note += f", scaled to {image_size[1]}x{image_size[0]}"
    else:
        cams = load_scene_camera(name, content=content)
        im_id = _pick_im_id(cams, im_id, name, "cameras", "camera")
        K, note = cams[im_id]["cam_K"], f"{name}: scene_camera.json, im_id {im_id}"
    try:
        return check_intrinsics(K, image_size, name=f"{name} cam_K"), note
    except InputError as e:
        raise InputError(str(e)) from None


# ----------------------------------------------------------------------------------------------------------------
# Ground truth from uploaded files
# ----------------------------------------------------------------------------------------------------------------


def parse_scene_gt_file(data: bytes, name: str, models_info: Mapping[int, Mapping], K: np.ndarray,
                        image_size: tuple[int, int], im_id: int | None = None, info_data: bytes | None = None,
                        info_name: str = "scene_gt_info.json") -> tuple[list[GTInstance], int]:
    """Ground truth of one image from an uploaded ``scene_gt.json`` (and optionally its ``scene_gt_info.json``).

    The instances are built as a dataset folder's are (:func:`deep6dpose.data.bop.gt_instances`), so an image
    scores the same whichever way it arrives: with ``scene_gt_info.json`` the boxes are its ``bbox_visib`` and the
    visible fractions its ``visib_fract``; without it, the boxes of the projected 3D bounding boxes.

    Args:
        data: file bytes. name: its name. models_info: {obj_id: info} of the objects the model knows; an
            ``obj_id`` outside it is an error. K: (3, 3) of the image. image_size: (h, w).
        im_id: which image; default the only or first entry. info_data, info_name: the uploaded
            ``scene_gt_info.json``, or None.
    Returns:
        (GT instances without masks, the im_id used).
    Raises:
        BOPFormatError: unparsable JSON, malformed poses, unknown objects, a missing im_id (in either file), or a
            ``scene_gt_info.json`` whose entries do not match the instances.
    """
    from deep6dpose.data.bop import gt_instances, load_scene_gt, load_scene_gt_info

    known = {int(k): v for k, v in models_info.items()}
    gt = load_scene_gt(name, known, content=_upload_json(data, name))
    im_id = _pick_im_id(gt, im_id, name, "images", "ground truth")
    infos = None
    if info_data is not None:
        all_infos = load_scene_gt_info(info_name, content=_upload_json(info_data, info_name))
        if im_id not in all_infos:
            raise BOPFormatError(f"{info_name}: no entry for im_id {im_id} (file has {sorted(all_infos)[:10]} ...)")
        infos = all_infos[im_id]
    try:
        return gt_instances(gt[im_id], infos, np.asarray(K, np.float64), known, im_id=im_id), im_id
    except BOPFormatError as e:
        raise BOPFormatError(f"{info_name}: {e}") from None


_IMAGE_FOLDERS = ("rgb", "gray")  # where a BOP scene keeps its images (the writer's rgb/<im_id>.jpg included)


def _name_parts(name: str) -> list[str]:
    """The folders and file of an upload's name, ``/`` or ``\\`` separated (a Windows path too)."""
    return [q for q in re.split(r"[\\/]+", str(name)) if q]


def im_id_from_name(name: str) -> int | None:
    """BOP image files are named by their im_id (``000003.png``, ``.../rgb/000003.jpg`` -> 3); None for other
    names."""
    parts = _name_parts(name)
    stem = Path(parts[-1]).stem if parts else ""
    return int(stem) if stem.isdigit() else None


def scene_id_from_name(name: str) -> int | None:
    """The scene of an image named as a BOP path -> 2: ``.../000002/rgb/000003.png`` (or ``gray/``, ``.jpg``,
    the files the BOP writers make), ``test/000002/000003.png`` (the bundled samples' names), ``/`` or ``\\``
    separated. None when the folder above the image (above its ``rgb`` / ``gray`` folder) is no 6-digit scene."""
    parts = _name_parts(name)[:-1]
    if parts and parts[-1] in _IMAGE_FOLDERS:
        parts = parts[:-1]
    return int(parts[-1]) if parts and parts[-1].isdigit() and len(parts[-1]) == 6 else None


def unique_files(files: list[tuple[str, bytes]]) -> tuple[list[tuple[str, bytes]], dict[str, list[str]]]:
    """The (name, bytes) files with each content once, in order: the first name of a content is kept.

    Returns:
        (the kept files, {kept name: [the names of its repeats]}).
    """
    import hashlib

    first: dict[str, str] = {}
    kept: list[tuple[str, bytes]] = []
    repeats: dict[str, list[str]] = {}
    for name, data in files:
        h = hashlib.sha256(data).hexdigest()
        if h in first:
            repeats.setdefault(first[h], []).append(name)
            continue
        first[h] = name
        kept.append((name, data))
    return kept, repeats
