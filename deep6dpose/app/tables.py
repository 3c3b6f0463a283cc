"""What the pages show and offer for download, without Streamlit: detection and metric rows, JSON, BOP CSV and ZIP
downloads, video pose tracks, and the ground-truth-versus-prediction figure."""

from __future__ import annotations

import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deep6dpose.geometry import (
    so3_log,
)
from deep6dpose.structures import Detection, GTInstance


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
    from deep6dpose.viz.overlay import draw_gt_vs_pred, draw_label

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


def encode_png(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB to PNG bytes."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def axis_angle_deg(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation as axis-angle: ((3,) unit axis, angle in degrees); axis (0, 0, 1) for the identity."""
    r = np.asarray(so3_log(np.asarray(R, np.float64).reshape(3, 3)), np.float64)
    angle = float(np.linalg.norm(r))
    axis = r / angle if angle > 1e-12 else np.array([0.0, 0.0, 1.0])
    return axis, math.degrees(angle)


def pnp_outcomes(detections: Sequence[Detection], config: Any) -> list[str | None]:
    """Why each detection's pose is not PnP's, when PnP was asked for: ``None`` for a PnP pose (or a detection
    without coordinates), else the first bar of :func:`deep6dpose.inference.pnp.solve_pose` it missed, read from
    the detection (its mask cells over 0.5, its RANSAC ``inliers``) and the checkpoint's ``config``
    (``pnp_min_inliers``, ``pnp_min_inlier_ratio``): ``"too few mask cells (4 < 12)"``, ``"too few inliers
    (7 < 12)"``, ``"inlier ratio 0.05 < 0.10"``, or ``"no valid pose (RANSAC)"``."""
    need = max(6, int(getattr(config, "pnp_min_inliers", 12)))
    ratio = float(getattr(config, "pnp_min_inlier_ratio", 0.0))
    out: list[str | None] = []
    for d in detections:
        if getattr(d, "pose_source", None) == "pnp" or getattr(d, "coords_mask", None) is None:
            out.append(None)
            continue
        n = int((np.asarray(d.coords_mask) >= 0.5).sum())
        k = int(getattr(d, "inliers", 0) or 0)
        if n < need:
            out.append(f"too few mask cells ({n} < {need})")
        elif k < need:
            out.append(f"too few inliers ({k} < {need})")
        elif k < ratio * n:
            out.append(f"inlier ratio {k / n:.2f} < {ratio:.2f} ({k} of {n} cells)")
        else:
            out.append("no valid pose (RANSAC)")
    return out


def pnp_summary(detections: Sequence[Detection], outcomes: Sequence[str | None]) -> str:
    """``"Poses: 3 of 9 from PnP; 6 fell back to the regressed pose (4 too few inliers, 2 inlier ratio)"``."""
    n = len(detections)
    k = sum(getattr(d, "pose_source", None) == "pnp" for d in detections)
    text = f"Poses: {k} of {n} from PnP"
    failed = [o for o in outcomes if o is not None]
    if failed:
        from collections import Counter

        why = Counter(o.split(" (")[0].split(" 0.")[0] for o in failed)  # the reason, without its numbers
        text += (f"; {len(failed)} fell back to the regressed pose ("
                 + ", ".join(f"{c} {w}" for w, c in why.most_common()) + ")")
    return text


def detection_rows(detections: Sequence[Detection], pnp: Sequence[str | None] | None = None) -> list[dict[str, Any]]:
    """One table row per detection, the pose first: object, score, t (mm); then, when detections carry them, how
    the pose was obtained (``pose``: regress / pnp, ``"regress (PnP failed)"`` with ``pnp`` outcomes of
    :func:`pnp_outcomes`, whose reason goes in a ``PnP`` column) and the PnP ``inliers``; where any pose was
    refined on its mask, ``refined`` (yes / no) and the fit's ``silhouette px`` cost; where the region refiner ran
    (``refine=True``), ``refined``, the winning ``hypothesis`` and its ``verification`` score; then the rotation
    (axis-angle, degrees), distance (mm), obj_id. Unknown values are None (the app shows them blank)."""
    extra = [f for f in ("pose_source", "inliers") if any(hasattr(d, f) for d in detections)]
    rows = []
    for i, d in enumerate(detections):
        axis, angle = axis_angle_deg(d.R)
        t = np.asarray(d.t, np.float64).reshape(3)
        row: dict[str, Any] = {
            "#": i, "object": d.name, "score": round(float(d.score), 3),
            "t_x (mm)": round(float(t[0]), 1), "t_y (mm)": round(float(t[1]), 1), "t_z (mm)": round(float(t[2]), 1),
        }
        if "pose_source" in extra:
            row["pose"] = getattr(d, "pose_source", None) or None
            if pnp is not None and pnp[i] is not None:
                row["pose"] = "regress (PnP failed)"
        if "inliers" in extra:
            n = getattr(d, "inliers", None)
            shown = getattr(d, "pose_source", None) in (None, "pnp") or (pnp is not None and pnp[i] is not None)
            row["inliers"] = None if n is None or not shown else int(n)
        if pnp is not None and any(o is not None for o in pnp):
            row["PnP"] = pnp[i]
        if any(getattr(x, "silhouette_cost", None) is not None for x in detections):
            cost = getattr(d, "silhouette_cost", None)
            row["refined"] = None if cost is None else ("yes" if getattr(d, "refined", False) else "no")
            row["silhouette px"] = None if cost is None else round(float(cost), 2)
        if any(getattr(x, "hypothesis", None) is not None for x in detections):
            hyp = getattr(d, "hypothesis", None)
            row["refined"] = None if hyp is None else ("yes" if getattr(d, "refined", False) else "no")
            row["hypothesis"] = hyp
            v = getattr(d, "verification", None)
            row["verification"] = None if v is None else round(float(v), 3)
        row.update({"rotation angle (deg)": round(angle, 1),
                    "rotation axis": f"({axis[0]:+.2f}, {axis[1]:+.2f}, {axis[2]:+.2f})",
                    "distance (mm)": round(float(np.linalg.norm(t)), 1), "obj_id": int(d.obj_id)})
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
            "hypothesis": getattr(d, "hypothesis", None),
            "verification": getattr(d, "verification", None),
        } for d in detections],
    }
    return json.dumps(content, indent=2)


def bop_results_csv(detections: Sequence[Detection], scene_id: int = 0, im_id: int = 0,
                    time_s: float | None = None) -> str:
    """Detections in the BOP results CSV format (``scene_id,im_id,obj_id,score,R,t,time``), as text."""
    return bop_results_csv_many([(detections, scene_id, im_id, time_s)])


def bop_results_csv_many(images: Sequence[tuple[Sequence[Detection], int, int, float | None]]) -> str:
    """:func:`bop_results_csv` of several images in one file: ``(detections, scene_id, im_id, time_s)`` each."""
    from deep6dpose.data.bop_results import bop_results_text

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
            rows.append({"frame": k, "object": (names or {}).get(oid, d.name), "score": fmt(d.score, 3),
                         "t_x (mm)": fmt(t[0]), "t_y (mm)": fmt(t[1]), "t_z (mm)": fmt(t[2]),
                         "angle (deg)": fmt(axis_angle_deg(d.R)[1])})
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


def fmt(v: Any, nd: int = 1) -> Any:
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
            "matched": bool(r.matched), "score": fmt(r.score, 3),
            "box IoU": fmt(r.box_iou, 3), "mask IoU": fmt(r.mask_iou, 3),
            "re (deg)": fmt(r.re), "te (mm)": fmt(r.te), "dz (mm)": fmt(r.te_z),
            "ADD(-S) (mm)": fmt(r.add_s), "metric": r.add_s_metric,
            "threshold (mm)": fmt(r.add_threshold), "ADD(-S) pass": bool(r.add_pass),
            "2D-pose IoU": fmt(r.pose2d_iou, 3), "2D-pose pass": bool(r.pose2d_pass),
            "5cm5deg pass": bool(r.cm5deg5_pass),
            "visib_fract": fmt(r.visib_fract, 2),
        } | more)
    return rows
