"""The Streamlit app's logic, without Streamlit: decoding uploads, intrinsics, GT files, tables and downloads.

The pages under ``pages/`` only lay out widgets; everything that can go wrong with a user's file happens here and
raises :class:`deep6dpose.errors.InputError` (or ``BOPFormatError`` / ``CheckpointError``) with a message that
names the file and the problem, which the pages show with ``st.error``.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import tempfile
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import BOPFormatError, Deep6DPoseError, InputError
from ..fileio import parse_json, user_path
from ..geometry import (
    Camera,
    check_intrinsics,
    so3_log,
)
from ..structures import Detection, GTInstance

REPO_ROOT = Path(__file__).resolve().parents[2]
ASSETS = REPO_ROOT / "assets"
CHECKPOINTS_DIR = ASSETS / "checkpoints"
SAMPLES_DIR = ASSETS / "samples"
OBJECTS_DIR = ASSETS / "objects"
SHARED_DATA_DIR = REPO_ROOT.parent / "shared" / "data"  # real datasets next to the repository, when present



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
                         f"an uploaded {kind} file (deep6dpose.app.support.MAX_UPLOAD_BYTES['{kind}'])")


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

    from ..images import read_image

    check_upload_size(data, name, "image")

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


def image_size_of(data: bytes) -> tuple[int, int] | None:
    """(height, width) from an image file's header without decoding its pixels; None when unreadable."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
        return int(h), int(w)
    except Exception:  # any unreadable file: the decoder reports it properly later
        return None


def encode_png(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB to PNG bytes."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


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
    from ..data.bop import load_camera, load_scene_camera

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
    from ..data.bop import gt_instances, load_scene_gt, load_scene_gt_info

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


# ----------------------------------------------------------------------------------------------------------------
# The ground-truth figure
# ----------------------------------------------------------------------------------------------------------------


def _tag_rect(image_shape: tuple[int, ...], text: str, anchor: tuple[int, int]) -> tuple[int, int, int, int]:
    """The (x1, y1, x2, y2) pixels :func:`deep6dpose.viz.overlay.draw_label` fills for ``text`` at ``anchor``."""
    import cv2

    h, w = image_shape[:2]
    scale = max(0.4, np.hypot(h, w) / 1600)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, max(1, round(scale * 2)))
    x = int(np.clip(anchor[0], 0, max(0, w - tw - 4)))
    y = int(np.clip(anchor[1], th + base + 2, h - 1))
    return x, y - th - base - 2, x + tw + 4, y


def place_labels(image_shape: tuple[int, ...], labels: Sequence[tuple[str, tuple[int, int]]],
                 max_moves: int = 8) -> list[tuple[int, int]]:
    """Anchors for tags that do not cover one another: each tag goes to its own anchor, or, where an earlier
    tag is, one tag height lower, then higher, ... (``max_moves`` tries each way), staying inside the image.

    Args:
        image_shape: (H, W, ...) of the image drawn on. labels: (text, (x, y) bottom-left anchor) in drawing order.
    Returns:
        One (x, y) anchor per label, for :func:`deep6dpose.viz.overlay.draw_label`.
    """
    placed: list[tuple[int, int, int, int]] = []
    out = []

    def free(r: tuple[int, int, int, int]) -> bool:
        return all(r[2] <= q[0] or q[2] <= r[0] or r[3] <= q[1] or q[3] <= r[1] for q in placed)

    for text, (x, y) in labels:
        rect = _tag_rect(image_shape, text, (x, y))
        step = rect[3] - rect[1] + 1
        best = (x, y)
        for k in [0] + [s * m for m in range(1, max_moves + 1) for s in (1, -1)]:
            cand = (x, y + k * step)
            r = _tag_rect(image_shape, text, cand)
            if r[1] == rect[1] + k * step and free(r):  # not pushed back by the image edge onto another tag
                best, rect = cand, r
                break
        else:
            rect = _tag_rect(image_shape, text, best)
        placed.append(rect)
        out.append(best)
    return out


def gt_vs_pred_image(image: np.ndarray, detections: Sequence[Detection], gts: Sequence[GTInstance], K: np.ndarray,
                     gt_models_info: Mapping[Any, Mapping[str, Any]], models_info: Mapping[Any, Mapping[str, Any]],
                     names: Mapping[int, str] | None = None) -> np.ndarray:
    """The ground-truth figure: GT 3D boxes green, predicted red, each from its own set's ``models_info`` (the
    dataset's and the checkpoint's may share ids), labels laid out so that none covers another.

    Args:
        image: (H, W, 3) uint8 RGB. K: (3, 3) pixels. names: obj_id -> name of the GT objects.
    Returns:
        (H, W, 3) uint8 RGB, a new array.
    """
    from ..viz.overlay import draw_gt_vs_pred, draw_label

    out = draw_gt_vs_pred(image, [], gts, K, gt_models_info, show_labels=False)
    out = draw_gt_vs_pred(out, detections, [], K, models_info, show_labels=False)
    h = out.shape[0]
    labels: list[tuple[str, tuple[int, int], tuple[int, int, int]]] = []
    for g in gts:
        b = np.asarray(g.box, np.float64).reshape(4)
        if np.all(np.isfinite(b)) and b[2] > b[0]:
            anchor = (b[0], b[3]) if b[3] < h - 20 else (b[0], b[1])
            labels.append((f"GT {(names or {}).get(g.obj_id, f'obj {g.obj_id}')}",
                           (int(round(anchor[0])), int(round(anchor[1]))), (0, 140, 0)))
    for d in detections:
        b = np.asarray(d.box, np.float64).reshape(4)
        if np.all(np.isfinite(b)):
            labels.append((f"{d.name} {d.score:.2f}", (int(round(b[0])), int(round(b[1]))), (200, 0, 0)))
    for (text, _, color), anchor in zip(labels, place_labels(out.shape, [(t, a) for t, a, _ in labels])):
        draw_label(out, text, anchor, color)
    return out


# ----------------------------------------------------------------------------------------------------------------
# Tables and downloads
# ----------------------------------------------------------------------------------------------------------------


def axis_angle_deg(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation as axis-angle: ((3,) unit axis, angle in degrees); axis (0, 0, 1) for the identity."""
    r = np.asarray(so3_log(np.asarray(R, np.float64).reshape(3, 3)), np.float64)
    angle = float(np.linalg.norm(r))
    axis = r / angle if angle > 1e-12 else np.array([0.0, 0.0, 1.0])
    return axis, math.degrees(angle)


def detection_rows(detections: Sequence[Detection]) -> list[dict[str, Any]]:
    """One table row per detection, the pose first: object, score, t (mm), rotation (axis-angle, degrees),
    distance (mm), obj_id; and, when detections carry them, how the pose was obtained (``pose``: regress / pnp)
    and the PnP ``inliers``; where any pose was refined on its mask, ``refined`` (yes / no) and the fit's
    ``silhouette px`` cost. Unknown values are None (the app shows them blank)."""
    extra = [f for f in ("pose_source", "inliers") if any(hasattr(d, f) for d in detections)]
    rows = []
    for i, d in enumerate(detections):
        axis, angle = axis_angle_deg(d.R)
        t = np.asarray(d.t, np.float64).reshape(3)
        row: dict[str, Any] = {
            "#": i, "object": d.name, "score": round(float(d.score), 3),
            "t_x (mm)": round(float(t[0]), 1), "t_y (mm)": round(float(t[1]), 1), "t_z (mm)": round(float(t[2]), 1),
            "rotation angle (deg)": round(angle, 1),
            "rotation axis": f"({axis[0]:+.2f}, {axis[1]:+.2f}, {axis[2]:+.2f})",
            "distance (mm)": round(float(np.linalg.norm(t)), 1), "obj_id": int(d.obj_id),
        }
        if "pose_source" in extra:
            row["pose"] = getattr(d, "pose_source", None) or None
        if "inliers" in extra:
            n = getattr(d, "inliers", None)
            row["inliers"] = None if n is None or (getattr(d, "pose_source", None) not in (None, "pnp")) else int(n)
        if any(getattr(x, "silhouette_cost", None) is not None for x in detections):
            cost = getattr(d, "silhouette_cost", None)
            row["refined"] = None if cost is None else ("yes" if getattr(d, "refined", False) else "no")
            row["silhouette px"] = None if cost is None else round(float(cost), 2)
        rows.append(row)
    return rows


def detections_json(detections: Sequence[Detection], K: np.ndarray, image_name: str,
                    image_size: tuple[int, int], time_s: float | None = None) -> str:
    """Detections as JSON with BOP field names (``cam_R_m2c`` row-major, ``cam_t_m2c`` mm, boxes x1 y1 x2 y2)."""
    h, w = image_size
    content = {
        "image": image_name, "width": int(w), "height": int(h),
        "cam_K": np.asarray(K, np.float64).reshape(9).tolist(), "time": time_s,
        "detections": [{
            "obj_id": int(d.obj_id), "name": d.name, "score": float(d.score),
            "bbox": [float(v) for v in np.asarray(d.box).reshape(4)],
            "cam_R_m2c": np.asarray(d.R, np.float64).reshape(9).tolist(),
            "cam_t_m2c": np.asarray(d.t, np.float64).reshape(3).tolist(),
            "mask_area_px": int(np.asarray(d.mask).sum()) if d.mask is not None else None,
            "pose_source": getattr(d, "pose_source", None),
            "refined": bool(getattr(d, "refined", False)),
            "silhouette_cost_px": getattr(d, "silhouette_cost", None),
        } for d in detections],
    }
    return json.dumps(content, indent=2)


def bop_results_csv(detections: Sequence[Detection], scene_id: int = 0, im_id: int = 0,
                    time_s: float | None = None) -> str:
    """Detections in the BOP results CSV format (``scene_id,im_id,obj_id,score,R,t,time``), as text."""
    return bop_results_csv_many([(detections, scene_id, im_id, time_s)])


def bop_results_csv_many(images: Sequence[tuple[Sequence[Detection], int, int, float | None]]) -> str:
    """:func:`bop_results_csv` of several images in one file: ``(detections, scene_id, im_id, time_s)`` each."""
    from ..data.bop_results import bop_results_text

    return bop_results_text({"scene_id": sid, "im_id": iid, "obj_id": d.obj_id, "score": d.score, "R": d.R, "t": d.t,
                             "time": -1.0 if t is None else t} for dets, sid, iid, t in images for d in dets)


def pose_tracks(frames: Sequence[Sequence[Detection]], names: Mapping[int, str] | None = None) -> list[dict[str, Any]]:
    """Each object's pose over a video: per frame and object, the highest-scoring detection's ``t`` (mm) and
    rotation angle (deg). Rows ``frame``, ``object``, ``score``, ``t_x (mm)``, ``t_y (mm)``, ``t_z (mm)``,
    ``angle (deg)``, in frame order."""
    rows = []
    for k, dets in enumerate(frames):
        best: dict[int, Detection] = {}
        for d in dets:
            if d.obj_id not in best or d.score > best[d.obj_id].score:
                best[d.obj_id] = d
        for oid in sorted(best):
            d = best[oid]
            t = np.asarray(d.t, np.float64).reshape(3)
            rows.append({"frame": k, "object": (names or {}).get(oid, d.name), "score": _fmt(d.score, 3),
                         "t_x (mm)": _fmt(t[0]), "t_y (mm)": _fmt(t[1]), "t_z (mm)": _fmt(t[2]),
                         "angle (deg)": _fmt(axis_angle_deg(d.R)[1])})
    return rows


@dataclass
class BatchImage:
    """One predicted image as the batch download holds it.

    Attributes:
        name: the uploaded file's name; overlay: (H, W, 3) uint8 RGB picture; detections; K: (3, 3) used;
        time_s: the predictor's time; scene_id, im_id: the BOP ids its CSV rows get.
    """

    name: str
    overlay: np.ndarray
    detections: Sequence[Detection]
    K: np.ndarray
    time_s: float | None
    scene_id: int
    im_id: int


def results_zip(results: Sequence[BatchImage]) -> bytes:
    """Everything of a batch in one zip: per image ``<stem>_overlay.png`` and ``<stem>_detections.json``, one
    ``bop_results.csv`` of all images, and ``MANIFEST.txt`` listing each file with what it is (tab-separated).

    File stems are the images' names without their extension, made unique (``name_2``) where two uploads share
    one.
    """
    import zipfile

    files: dict[str, tuple[bytes, str]] = {}
    used: set[str] = set()
    for r in results:
        stem, k = Path(r.name).stem or "image", 1
        while (stem if k == 1 else f"{stem}_{k}") in used:
            k += 1
        stem = stem if k == 1 else f"{stem}_{k}"
        used.add(stem)
        h, w = r.overlay.shape[:2]
        files[f"{stem}_overlay.png"] = (encode_png(r.overlay), f"overlay of {r.name}")
        files[f"{stem}_detections.json"] = (detections_json(r.detections, r.K, r.name, (h, w), r.time_s).encode(),
                                            f"detections of {r.name} (BOP field names)")
    csv = bop_results_csv_many([(r.detections, r.scene_id, r.im_id, r.time_s) for r in results])
    files["bop_results.csv"] = (csv.encode(), "all images' poses in the BOP results format")
    manifest = "".join(f"{n}\t{what}\n" for n, (_, what) in files.items())
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for n, (data, _) in files.items():
            z.writestr(n, data)
        z.writestr("MANIFEST.txt", manifest)
    return buf.getvalue()


def _fmt(v: Any, nd: int = 1) -> Any:
    if v is None:
        return None
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (float, np.floating)):
        return round(float(v), nd)
    return v


def metrics_rows(result: Any, names: Mapping[int, str] | None = None,
                 detections: Sequence[Detection] | None = None) -> list[dict[str, Any]]:
    """Per-GT rows of a :class:`deep6dpose.metrics.ImageResult` for display: matched, IoUs, re, te, ADD(-S) + pass,
    2D-pose, 5cm5deg; dz is the depth part of te. Unknown values (an unmatched instance's errors) are None.

    ``detections``: the image's detections (``det_index`` refers to them); when they carry ``pose_source`` /
    ``inliers``, the matched one's are added as ``pose`` and ``inliers``."""
    dets = list(detections or [])
    extra = [f for f in ("pose_source", "inliers") if any(hasattr(d, f) for d in dets)]
    rows = []
    for r in result.rows:
        det = dets[r.det_index] if r.det_index is not None and r.det_index < len(dets) else None
        more: dict[str, Any] = {}
        if "pose_source" in extra:
            more["pose"] = (getattr(det, "pose_source", None) or None) if det is not None else None
        if "inliers" in extra:
            n = getattr(det, "inliers", None) if det is not None else None
            more["inliers"] = None if n is None or getattr(det, "pose_source", None) not in (None, "pnp") else int(n)
        rows.append({
            "gt": r.gt_id, "object": (names or {}).get(r.obj_id, f"obj {r.obj_id}"), "obj_id": r.obj_id,
            "matched": bool(r.matched), "score": _fmt(r.score, 3),
            "box IoU": _fmt(r.box_iou, 3), "mask IoU": _fmt(r.mask_iou, 3),
            "re (deg)": _fmt(r.re), "te (mm)": _fmt(r.te), "dz (mm)": _fmt(r.te_z),
            "ADD(-S) (mm)": _fmt(r.add_s), "metric": r.add_s_metric,
            "threshold (mm)": _fmt(r.add_threshold), "ADD(-S) pass": bool(r.add_pass),
            "2D-pose IoU": _fmt(r.pose2d_iou, 3), "2D-pose pass": bool(r.pose2d_pass),
            "5cm5deg pass": bool(r.cm5deg5_pass),
            "visib_fract": _fmt(r.visib_fract, 2),
        } | more)
    return rows


def image_rows(report: Any) -> list[dict[str, Any]]:
    """One row per image of a :class:`deep6dpose.metrics.DatasetReport`, the worst first.

    "Worst" is the most detection errors (missed instances plus false positives), then the fewest ADD(-S)
    passes among the image's instances, then the largest median translation error of the matched ones; ties keep
    the report's order. Columns: ``scene_id``, ``im_id``, ``gt``, ``found``, ``missed``, ``false pos.``,
    ``ADD(-S) pass`` (count), ``ADD(-S) %`` and ``median te (mm)`` (blank without a match), ``time (s)``.
    """
    rows = []
    for k, r in enumerate(report.results):
        matched = [g for g in r.rows if g.matched]
        passes = sum(bool(g.add_pass) for g in r.rows)
        te = float(np.median([g.te for g in matched])) if matched else None
        rows.append((
            -(len(r.rows) - len(matched) + len(r.false_positives)),
            passes / len(r.rows) if r.rows else 1.0,
            -(te if te is not None else 0.0),
            k,
            {"scene_id": int(r.scene_id), "im_id": int(r.im_id), "gt": len(r.rows), "found": len(matched),
             "missed": len(r.rows) - len(matched), "false pos.": len(r.false_positives), "ADD(-S) pass": passes,
             "ADD(-S) %": _fmt(100.0 * passes / len(r.rows)) if r.rows else None, "median te (mm)": _fmt(te),
             "time (s)": _fmt(r.time, 2)},
        ))
    rows.sort(key=lambda t: t[:4])
    return [t[4] for t in rows]


def eta_text(done: int, total: int, elapsed_s: float) -> str:
    """``"12 / 50 images, 8 s left"`` from the mean time per image so far (no estimate before the first)."""
    text = f"{done} / {total} images"
    if done <= 0 or done >= total:
        return text
    left = elapsed_s / done * (total - done)
    return text + (f", {left:.0f} s left" if left < 120 else f", {left / 60:.1f} min left")


def gallery_window(n: int, current: int, size: int = 8) -> list[int]:
    """Indices of at most ``size`` consecutive images of ``n`` around ``current`` (clamped to the ends).

    >>> gallery_window(20, 0, 5), gallery_window(20, 10, 5), gallery_window(20, 19, 5), gallery_window(3, 1, 5)
    ([0, 1, 2, 3, 4], [8, 9, 10, 11, 12], [15, 16, 17, 18, 19], [0, 1, 2])
    """
    if n <= 0:
        return []
    size = max(1, min(size, n))
    start = min(max(0, current - size // 2), n - size)
    return list(range(start, start + size))


def thumbnail(image: np.ndarray, max_side: int = 160) -> np.ndarray:
    """(h, w, 3) uint8 scaled down (area interpolation) so its longer side is at most ``max_side``."""
    import cv2

    h, w = image.shape[:2]
    s = max_side / max(h, w)
    if s >= 1.0:
        return image
    return cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


class EvaluationStore:
    """The last evaluations of this server process, keyed by what they were run on (checkpoint file version,
    folder, split, image count, options, threshold), so a reloaded page shows its last result again. Bounded:
    the oldest entries go first. Thread-safe."""

    def __init__(self, max_entries: int = 16) -> None:
        import threading
        from collections import OrderedDict

        self._items: OrderedDict[tuple, Any] = OrderedDict()
        self._lock = threading.Lock()
        self._max = int(max_entries)

    @staticmethod
    def key(checkpoint: str | os.PathLike | None, folder: str, split: str, max_images: int, best_per_object: bool,
            threshold: float) -> tuple:
        """The identity of one evaluation; the checkpoint's modification time is part of it."""
        ck = Path(checkpoint) if checkpoint else None
        stamp = ck.stat().st_mtime_ns if ck is not None and ck.is_file() else None
        return (str(ck) if ck else None, stamp, str(folder).strip(), str(split).strip(), int(max_images),
                bool(best_per_object), round(float(threshold), 4))

    def put(self, key: tuple, value: Any) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self._max:
                self._items.popitem(last=False)

    def get(self, key: tuple) -> Any | None:
        with self._lock:
            return self._items.get(key)


def _data_names(data: Any) -> str:
    """Folder names of a summary's ``data`` entry (a path or a list of paths)."""
    items = data if isinstance(data, (list, tuple)) else [data] if data else []
    return ", ".join(Path(str(d)).name for d in items)


def _oldest_first(record: Any, key: str, limit: int = 100) -> list[Mapping[str, Any]]:
    """``record``, ``record[key]``, ``record[key][key]`` ... (while they are mappings, at most ``limit``), reversed."""
    chain: list[Mapping[str, Any]] = []
    while isinstance(record, Mapping) and len(chain) < limit:
        chain.append(record)
        record = record.get(key)
    return chain[::-1]


def training_rounds(summary: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """The training history of a checkpoint, oldest first, one row per stage, for display.

    A checkpoint trained from another (``--init``) keeps that one's summary under ``init``, and that one its own
    ``init``, and so on; ``deep6dpose.pose_stage`` adds ``pose_stage`` (an earlier one moves under its
    ``previous``) and ``deep6dpose.calibrate`` adds ``score_threshold`` to the summary they copy. This walks both
    chains.

    Args:
        summary: a checkpoint's ``summary`` metadata (``read_metadata(path)["summary"]``).

    Returns:
        Rows with ``run`` (1 = the first end-to-end run; the pose stages and threshold chosen after a run share its
        number), ``stage`` (``end to end``, ``pose stage`` (``pose stage, fresh`` for one that started the pose
        branch afresh; either followed by ``(KEY=JSON, ...)``, its ``--set``), ``score threshold``), ``steps`` (iterations, or epochs
        for the pose stage), ``hours``, ``lr``, ``seed``, ``data`` (folder names) and ``result`` (what the stage
        ended with: last loss, validation median rotation error, chosen threshold; the pose stage validates on the
        last shards of its own data, which earlier rounds may have trained on). Empty for a summary without
        training records.
    """
    rows: list[dict[str, Any]] = []

    def add(n: int, stage: str, steps: str, data: Any, result: str, hours: float | None = None,
            lr: float | None = None, seed: int | None = None) -> None:
        rows.append({"run": n, "stage": stage, "steps": steps, "hours": _fmt(hours, 2), "lr": lr, "seed": seed,
                     "data": _data_names(data), "result": result})

    for n, rec in enumerate(_oldest_first(summary, "init"), start=1):
        if "iterations" in rec:
            loss = (rec.get("last_losses") or {}).get("loss")
            add(n, "end to end", f"{rec['iterations']} iterations", rec.get("data"),
                f"loss {loss:.3f}" if isinstance(loss, (int, float)) else "", rec.get("train_hours"), rec.get("lr"),
                rec.get("seed"))
        for ps in _oldest_first(rec.get("pose_stage"), "previous"):
            re_deg, seconds = ps.get("val_median_re_deg"), ps.get("seconds")
            stage = "pose stage"
            if ps.get("fresh_pose_branch"):  # started from the initialisation, maybe with other pose outputs
                stage += ", fresh"
            if ps.get("set"):  # other pose fields (a warm start: training-only fields)
                stage += f" ({', '.join(ps['set'])})"
            add(n, stage, f"{ps.get('epochs')} epochs", ps.get("data"),
                f"validation median re {re_deg:.1f} deg" if isinstance(re_deg, (int, float)) else "",
                seconds / 3600.0 if isinstance(seconds, (int, float)) else None, ps.get("lr"))
        st = rec.get("score_threshold")
        if isinstance(st, Mapping) and "value" in st:
            add(n, "score threshold", f"{st.get('num_images')} images", st.get("data"),
                f"{st['value']} (best {st.get('objective')}; was {st.get('previous')})")
    return rows


# ----------------------------------------------------------------------------------------------------------------
# Files the app offers
# ----------------------------------------------------------------------------------------------------------------


def bundled_checkpoints(folder: Path | None = None) -> list[Path]:
    """The ``*.safetensors`` checkpoints in ``folder`` (default ``assets/checkpoints``), sorted by name."""
    folder = Path(folder or CHECKPOINTS_DIR)
    return sorted(folder.glob("*.safetensors")) if folder.is_dir() else []


def store_upload(data: bytes, name: str, folder: str | os.PathLike | None = None, kind: str = "checkpoint") -> Path:
    """Write an uploaded file to a content-addressed temporary path (same bytes -> same path, so model caches
    keyed by path hit again), atomically. Returns the path.

    Raises:
        InputError: larger than ``MAX_UPLOAD_BYTES[kind]``.
    """
    check_upload_size(data, name, kind)
    digest = hashlib.sha256(data).hexdigest()[:16]
    d = Path(folder or Path(tempfile.gettempdir()) / "deep6dpose_uploads")
    d.mkdir(parents=True, exist_ok=True)
    suffix = "".join(Path(name).suffixes[-1:]) or ".bin"
    p = d / f"{digest}{suffix}"
    if not p.is_file():
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".part")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, p)
    return p


def sample_datasets(folder: Path | None = None) -> list[Path]:
    """Bundled BOP sample folders (default ``assets/samples``, those holding a split with scenes), for pickers."""
    folder = Path(folder or SAMPLES_DIR)
    if not Path(folder).is_dir():
        return []
    if (Path(folder) / "test").is_dir() or any(Path(folder).glob("*/00*/scene_gt.json")):
        return [Path(folder)]
    return sorted(p for p in Path(folder).iterdir() if p.is_dir() and any(p.glob("*/00*/scene_gt.json")))


class _ModelsFolder:
    """A BOP models folder seen as :func:`deep6dpose.evaluate.dataset_model_points` sees a dataset: its ``root`` is
    the folder's parent (where ``models_eval`` would be) and ``model(obj_id)`` reads ``obj_{obj_id:06d}.ply``."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.root = self.folder.parent

    def model(self, obj_id: int) -> Any:
        from ..data.bop import load_ply

        return load_ply(self.folder / f"obj_{int(obj_id):06d}.ply")


def evaluation_points(source: Any, obj_ids: Iterable[int]) -> tuple[dict[int, np.ndarray], list[int]]:
    """Model points (mm) for the ADD metrics, exactly as :mod:`deep6dpose.evaluate` takes them.

    Args:
        source: a :class:`deep6dpose.data.bop.BOPDataset` (its ``<root>/models_eval`` when present, else its
            models' vertices, all of them: :func:`deep6dpose.evaluate.dataset_model_points`), or a BOP models folder
            (the same rule with the folder's parent as the root).
        obj_ids: the objects needed.
    Returns:
        ({obj_id: (N, 3) float64 mm}, the obj_ids for which no model file was found).
    """
    from ..evaluate import dataset_model_points

    src = _ModelsFolder(Path(source)) if isinstance(source, (str, os.PathLike)) else source
    out: dict[int, np.ndarray] = {}
    missing: list[int] = []
    for oid in obj_ids:
        try:
            out.update(dataset_model_points(src, [int(oid)]))
        except Deep6DPoseError:  # no such file, or no models folder at all: the caller falls back
            missing.append(int(oid))
    return out, missing


# ----------------------------------------------------------------------------------------------------------------
# Each checkpoint's own object models
# ----------------------------------------------------------------------------------------------------------------


def folder_objects(folder: str | os.PathLike) -> tuple[dict[int, dict], dict[int, str]]:
    """The objects of a BOP models folder: (``models_info`` {obj_id: info}, names {obj_id: name} where known).

    Names are ``models_info``'s ``name`` fields, else those of a known dataset named as the folder's parent
    (``lmo/models`` -> the LINEMOD names); objects without a known name are left out of the names.

    Raises:
        BOPFormatError: no or a malformed ``models_info.json``.
    """
    from ..data.bop import known_object_names, load_models_info

    folder = Path(folder)
    info_path = folder / "models_info.json"
    if not info_path.is_file():
        raise BOPFormatError(f"{folder}: no models_info.json (expected a BOP models folder)")
    infos = load_models_info(info_path)
    table = known_object_names(folder.resolve().parent.name)
    names = {o: str(i.get("name") or table.get(o)) for o, i in infos.items() if i.get("name") or table.get(o)}
    return infos, names


def _norm_name(name: Any) -> str | None:
    """A comparable object name; None for unknown or placeholder names (``obj_000001``)."""
    n = " ".join(str(name or "").lower().replace("_", " ").split())
    return None if not n or (n.startswith("obj ") and n[4:].isdigit()) else n


def object_set_problems(names: Mapping[int, str], models_info: Mapping[Any, Mapping[str, Any]],
                        other_info: Mapping[Any, Mapping[str, Any]], other_names: Mapping[int, str] | None = None,
                        obj_ids: Iterable[int] | None = None, where: str = "the folder",
                        rtol: float = 0.01) -> list[str]:
    """How another object set differs from a checkpoint's, object by object: ids, names and diameters.

    Two sets that share ids can hold different objects (the bundled ``objects`` and LM-O both have ids 1-8), so a
    set counts as the checkpoint's only when every object's name (where both are known) and diameter agree.

    Args:
        names: the checkpoint's {obj_id: name}. models_info: its {obj_id: info} (``diameter`` mm; int or str keys).
        other_info: the other set's {obj_id: info}. other_names: its {obj_id: name} where known.
        obj_ids: the objects to compare (default: the checkpoint's). where: how messages name the other set.
        rtol: relative tolerance on the diameters.
    Returns:
        One line per differing object, e.g. ``"obj_id 1: 'ape', 102.1 mm in the folder; 'mug', 121.8 mm in the
        checkpoint"``; empty when the sets agree.
    """
    def get(m: Mapping[Any, Any] | None, k: int) -> Any:
        return None if m is None else m.get(k, m.get(str(k)))

    ids = sorted({int(k) for k in names} | {int(k) for k in models_info}) if obj_ids is None else sorted(obj_ids)
    problems = []
    for o in ids:
        mine, theirs = get(models_info, o), get(other_info, o)
        my_name = get(names, o) or (mine or {}).get("name")
        if theirs is None:
            problems.append(f"obj_id {o} ({my_name or 'unnamed'}): not in {where}")
            continue
        their_name = get(other_names, o) or theirs.get("name")
        d1 = float((mine or {}).get("diameter", float("nan")))
        d2 = float(theirs.get("diameter", float("nan")))
        name_differs = None not in (_norm_name(my_name), _norm_name(their_name)) and \
            _norm_name(my_name) != _norm_name(their_name)
        if mine is None:
            problems.append(f"obj_id {o} ({their_name or 'unnamed'} in {where}): not among the checkpoint's objects")
        elif name_differs or not math.isclose(d1, d2, rel_tol=rtol):
            problems.append(f"obj_id {o}: {their_name or 'unnamed'!r}, {d2:.1f} mm in {where}; "
                            f"{my_name or 'unnamed'!r}, {d1:.1f} mm in the checkpoint")
    return problems


def shown_path(p: str | os.PathLike) -> str:
    """A folder as the app shows it: relative to the repository when it is inside the repository's parent."""
    p = Path(p).resolve()
    try:
        return os.path.relpath(p, REPO_ROOT) if p.is_relative_to(REPO_ROOT.parent) else str(p)
    except ValueError:  # another drive
        return str(p)


@dataclass
class ObjectModels:
    """Where the app takes a checkpoint's object models from.

    Attributes:
        folder: a BOP models folder holding exactly the checkpoint's objects (ids, names, diameters checked), or
            None: 3D boxes from the checkpoint's ``models_info`` stand in for the meshes.
        how: ``"bundled"`` (``assets/objects``), ``"found"`` (found automatically), ``"chosen"`` (the user's
            folder) or ``"boxes"``.
        note: one line saying which and why, for the sidebar.
        problems: why a folder the user chose was refused (:func:`object_set_problems`).
    """

    folder: Path | None
    how: str
    note: str
    problems: list[str] = field(default_factory=list)


def candidate_models_folders(checkpoint_stem: str, shared_data: Path | None = None) -> list[Path]:
    """Folders searched for a checkpoint's object models, in order: ``assets/objects``, then
    ``../shared/data/<checkpoint name>/models`` and any other ``../shared/data/*/models`` next to the repository."""
    shared = Path(shared_data if shared_data is not None else SHARED_DATA_DIR)
    out = [Path(OBJECTS_DIR), shared / checkpoint_stem / "models"]
    if shared.is_dir():
        out += sorted(p for p in shared.glob("*/models") if p not in out)
    return [p for p in out if (p / "models_info.json").is_file()]


def _matching(folder: Path, names: Mapping[int, str], models_info: Mapping[Any, Mapping]) -> list[str]:
    try:
        infos, their_names = folder_objects(folder)
    except Deep6DPoseError as e:
        return [str(e)]
    problems = object_set_problems(names, models_info, infos, their_names, where=shown_path(folder))
    if not problems and not any((folder / f"obj_{int(o):06d}.ply").is_file() for o in names):
        problems.append(f"{shown_path(folder)}: no obj_*.ply mesh of the checkpoint's objects")
    return problems


def resolve_object_models(checkpoint_stem: str, names: Mapping[int, str], models_info: Mapping[Any, Mapping],
                          user_folder: str | os.PathLike | None = None,
                          shared_data: Path | None = None) -> ObjectModels:
    """The checkpoint's own object models: the user's folder when given (and it holds the checkpoint's objects),
    else the first of :func:`candidate_models_folders` that does, else none (3D boxes).

    Args:
        checkpoint_stem: the checkpoint's file name without suffix (``lmo``). names, models_info: its objects.
        user_folder: a folder the user typed (blank or None: search). shared_data: ``../shared/data`` by default.
    """
    if user_folder is not None and str(user_folder).strip():
        try:
            p = user_path(user_folder)
        except InputError as e:
            return ObjectModels(None, "boxes", f"{e}; 3D boxes from the checkpoint's models_info stand in for the "
                                               "meshes")
        if not p.is_dir():
            return ObjectModels(None, "boxes", f"{p}: not a folder; 3D boxes from the checkpoint's models_info "
                                               "stand in for the meshes")
        problems = _matching(p, names, models_info)
        if problems:
            return ObjectModels(None, "boxes", f"{shown_path(p)} does not hold this checkpoint's objects; 3D boxes "
                                               "from its models_info stand in for the meshes", problems)
        return ObjectModels(p, "chosen", f"Object models: {shown_path(p)} (your folder)")
    for p in candidate_models_folders(checkpoint_stem, shared_data):
        if not _matching(p, names, models_info):
            bundled = p.resolve() == Path(OBJECTS_DIR).resolve()
            return ObjectModels(p, "bundled" if bundled else "found",
                                f"Object models: {shown_path(p)} ({'bundled' if bundled else 'found automatically'})")
    looked = ", ".join(shown_path(p) for p in [Path(OBJECTS_DIR),
                                                Path(shared_data or SHARED_DATA_DIR) / checkpoint_stem / "models"])
    return ObjectModels(None, "boxes", f"No meshes of these objects found (looked in {looked}): 3D boxes from the "
                                       "checkpoint's models_info stand in for them")


class ProgressDataset:
    """Wrap a dataset so that reading image ``i`` reports progress: ``callback(done, total)``.

    :func:`deep6dpose.evaluate.evaluate_dataset` reads every image once, in order, so this drives a progress bar
    without changing the evaluation code.
    """

    def __init__(self, dataset: Any, callback: Callable[[int, int], None], total: int | None = None) -> None:
        self._dataset = dataset
        self._callback = callback
        self._total = total if total is not None else len(dataset.images)

    def rgb(self, i: int) -> np.ndarray:
        self._callback(i, self._total)
        return self._dataset.rgb(i)

    def __getattr__(self, name: str) -> Any:  # everything else is the wrapped dataset's
        return getattr(self._dataset, name)

    def __len__(self) -> int:
        return len(self._dataset.images)


def sample_images(folder: Path | None = None, limit: int = 24) -> dict[str, Path]:
    """Bundled sample images for the pickers: {"<split>/<scene_id>/<file>": path}, at most ``limit``."""
    folder = Path(folder or SAMPLES_DIR)
    out: dict[str, Path] = {}
    if not Path(folder).is_dir():
        return out
    for p in sorted(Path(folder).glob("*/[0-9]*/rgb/*")):
        if p.suffix.lower() in (".png", ".jpg", ".jpeg"):
            out[f"{p.parents[2].name}/{p.parents[1].name}/{p.name}"] = p
            if len(out) >= limit:
                break
    return out


def im_id_from_name(name: str) -> int | None:
    """BOP image files are named by their im_id (``000003.png`` -> 3); None for other names."""
    stem = Path(name).stem
    return int(stem) if stem.isdigit() else None


def scene_id_from_name(name: str) -> int | None:
    """The scene of an image named as a BOP path (``test/000002/000003.png`` or ``000002/rgb/000003.png``, the
    bundled samples' names) -> 2; None when the name holds no 6-digit scene folder."""
    parts = [q for q in Path(name).parts[:-1] if q != "rgb"]
    return int(parts[-1]) if parts and parts[-1].isdigit() and len(parts[-1]) == 6 else None


def report_csv(report: Any) -> str:
    """A :class:`deep6dpose.metrics.DatasetReport`'s estimates as BOP results CSV text."""
    from ..data.bop_results import bop_results_text

    return bop_results_text(report.bop_rows())
