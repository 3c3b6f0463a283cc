"""The Predict page's panels: uploaded images and videos through the model, overlays, tables and downloads."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import streamlit as st

from deep6dpose.app import evaluation, tables, uploads
from deep6dpose.errors import Deep6DPoseError
from deep6dpose.structures import Detection
from deep6dpose.app.sidebar import IntrinsicsChoice, OverlayOptions
from deep6dpose.app.widgets import DETECTION_COLUMNS, selected_row, show_error, show_table, timed, unexpected_error, with_outlines


@dataclass
class ImageRun:
    """One image of a Predict batch: what was decoded and predicted, or the error that stopped it."""

    name: str
    image: np.ndarray | None = None
    K: np.ndarray | None = None
    detections: list[Detection] | None = None
    time_s: float | None = None
    error: str | None = None


def run_predictor(predictor: Any, image: np.ndarray, K: np.ndarray, threshold: float, key: Any,
                  refine_points: Mapping[int, np.ndarray] | None = None) -> tuple[list[Detection], float]:
    """Predict with a per-session cache, so changing an overlay toggle does not run the network again.
    ``refine_points``: the object models' vertices when the poses are refined on the masks (:func:`sidebar_refine`).
    With the "One detection per object" switch on, only each object's best detection is returned."""
    from deep6dpose.evaluation.evaluate import keep_best_per_object

    dets, dt = _predict_cached(predictor, image, K, threshold, (key, refine_points is not None), refine_points)
    if st.session_state.get("one_per_object"):
        dets = keep_best_per_object(list(dets))
    return dets, dt


def predict_once(predictor: Any, image: np.ndarray, K: np.ndarray, threshold: float,
                 refine_points: Mapping[int, np.ndarray] | None = None) -> tuple[list[Detection], float]:
    """One call of the predictor (refined on the masks when ``refine_points`` are given) and its time, s."""
    if refine_points is None:
        return timed(predictor, image, K=K, score_threshold=threshold)
    return timed(predictor, image, K=K, score_threshold=threshold, refine=True, object_points=refine_points)


def _predict_cached(predictor: Any, image: np.ndarray, K: np.ndarray, threshold: float, key: Any,
                    refine_points: Mapping[int, np.ndarray] | None) -> tuple[list[Detection], float]:
    cache: dict = st.session_state.setdefault("_prediction_cache", {})
    if key in cache:
        return cache[key]
    what = "Running the model" + (" and refining the poses on the masks" if refine_points is not None else "")
    with st.spinner(what + " ..."):
        dets, dt = predict_once(predictor, image, K, threshold, refine_points)
    if len(cache) >= 32:
        cache.pop(next(iter(cache)))
    cache[key] = (dets, dt)
    return dets, dt


def outline_colors(dets: Sequence[Detection]) -> list[tuple[int, int, int]]:
    """The model-outline colours of detections: each its object's (:func:`deep6dpose.viz.overlay.object_color`),
    as the overlay's, so one object keeps its colour in every frame."""
    from deep6dpose.viz.overlay import object_color

    return [object_color(d.obj_id) for d in dets]


def depth_chart(tracks: Sequence[dict[str, Any]], frames: Sequence[Sequence[Detection]],
                names: Mapping[int, str]) -> Any:
    """The video's depth chart (Altair): ``t_z`` of each object over the frames (rows of
    :func:`tables.pose_tracks`), each line in its object's overlay colour, the legend below the chart with whole
    names (two columns)."""
    import altair as alt
    import pandas as pd

    from deep6dpose.viz.overlay import object_color

    ids = sorted({d.obj_id for dets in frames for d in dets})
    label = {o: (names or {}).get(o) or next(d.name for dets in frames for d in dets if d.obj_id == o) for o in ids}
    domain = list(dict.fromkeys(label[o] for o in ids))
    colors = ["#%02x%02x%02x" % object_color(next(o for o in ids if label[o] == n)) for n in domain]
    legend = alt.Legend(orient="bottom", labelLimit=0, columns=2, title=None)
    return (alt.Chart(pd.DataFrame(list(tracks))).mark_line(point=True)
            .encode(x=alt.X("frame:Q", title="frame"), y=alt.Y("t_z (mm):Q", title="t_z (mm)", scale=alt.Scale(zero=False)),
                    color=alt.Color("object:N", scale=alt.Scale(domain=domain, range=colors), legend=legend))
            .properties(height=260))


def pnp_record(predictor: Any, dets: Sequence[Detection], key: Any) -> list[str | None] | None:
    """When the predictor's poses come from PnP: each detection's reason for falling back
    (:func:`tables.pnp_outcomes`), and this image's (PnP, all) counts kept in the session, so the sidebar can say
    how often PnP gives the pose (``_pnp_counts``: {checkpoint: {image key: (pnp, n)}}). None otherwise."""
    if getattr(predictor, "pose_source", None) != "pnp":
        return None
    out = tables.pnp_outcomes(dets, getattr(predictor, "config", None))
    counts = st.session_state.setdefault("_pnp_counts", {}).setdefault(id(predictor), {})
    if len(counts) < 256:
        counts[key] = (sum(d.pose_source == "pnp" for d in dets), len(dets))
    return out


def predict_files(predictor: Any, files: Sequence[tuple[str, bytes]], choice: IntrinsicsChoice, threshold: float,
                  options: OverlayOptions, upload_scene_id: int = 0,
                  refine_points: Mapping[int, np.ndarray] | None = None,
                  meshes: Mapping[int, Any] | None = None) -> list[ImageRun]:
    """Decode, predict and show each (name, bytes) file: overlay, detections table, downloads, timing.
    ``refine_points``: see :func:`run_predictor`; ``meshes``: the model-outline layer's (:func:`overlay_meshes`).

    ``upload_scene_id``: the BOP ``scene_id`` the CSV gives an uploaded image (a bundled sample's name holds its
    own); the ``im_id`` is read from a BOP file name (``000003.png``), else the image's place in the batch."""
    import hashlib

    from deep6dpose.viz.overlay import draw_detections

    files, repeats = uploads.unique_files(list(files))
    for first, again in repeats.items():
        st.caption(f"{', '.join(again)}: the same image as {first}, shown once")
    bar = st.progress(0.0, text=f"0 / {len(files)} images") if len(files) > 1 else None
    runs = []
    batch: list[tables.BatchImage] = []
    for i, (name, data) in enumerate(files):
        run = ImageRun(name)
        runs.append(run)
        with st.container(border=True):
            st.subheader(name)
            try:
                image, notes = uploads.decode_image(data, name)
                for note in notes:
                    st.warning(note)
                K, k_note = choice.resolve(predictor, image.shape[:2], im_id=uploads.im_id_from_name(name))
                key = (hashlib.sha256(data).hexdigest(), K.tobytes(), float(threshold), id(predictor))
                dets, dt = run_predictor(predictor, image, K, threshold, key, refine_points)
                picked = selected_row(f"table_{i}", len(dets))
                overlay = draw_detections(image, dets, K, predictor.models_info, highlight=picked,
                                          **options.layers())
                overlay = with_outlines(overlay, [(d.obj_id, d.R, d.t) for d in dets], K, meshes,
                                         outline_colors(dets))
            except Deep6DPoseError as e:
                run.error = str(e)
                show_error(e, name)
            except Exception as e:  # a model failure must not take the page down; the log keeps the traceback
                run.error = unexpected_error(e, f"{name}: prediction")
                st.error(run.error)
            else:
                run.image, run.K, run.detections, run.time_s = image, K, dets, dt
                h, w = image.shape[:2]
                c1, c2 = st.columns([3, 2])
                c1.image(overlay, width="stretch", caption=f"{name}: {w}x{h} px" + (
                    "" if picked is None else f"; detection #{picked} highlighted (select its row again to clear)"))
                if options.show_coords and any(d.coords is not None for d in dets):
                    from deep6dpose.viz.overlay import draw_coords

                    c1.image(draw_coords((image * 0.35).astype(np.uint8), dets, predictor.models_info),
                             caption="Predicted object coordinates (x, y, z of the model = R, G, B)",
                             width="stretch")
                pnp = pnp_record(predictor, dets, key)
                c2.markdown(f"**{len(dets)} detection{'s' if len(dets) != 1 else ''}** in {dt * 1000:.0f} ms "
                            f"(score >= {threshold:.2f})  \nK: {k_note} (fx {K[0, 0]:.1f}, fy {K[1, 1]:.1f}, "
                            f"cx {K[0, 2]:.1f}, cy {K[1, 2]:.1f})"
                            + ("" if pnp is None or not dets else "  \n" + tables.pnp_summary(dets, pnp)))
                if not dets:
                    c2.info("No object found above the score threshold.")
                stem = Path(name).stem
                scene_id = uploads.scene_id_from_name(name)
                where = ""
                if scene_id is None:
                    scene_id = upload_scene_id
                    if not upload_scene_id:
                        where = " (the sidebar's Downloads -> scene_id; the file name holds no BOP scene folder)"
                im_id = uploads.im_id_from_name(name)
                im_id = i if im_id is None else im_id  # a photo's place in the batch
                c2.download_button("Overlay PNG", tables.encode_png(overlay), f"{stem}_overlay.png", "image/png",
                                   key=f"dl_png_{i}", on_click="ignore")
                c2.download_button("Detections JSON", tables.detections_json(dets, K, name, (h, w), dt),
                                   f"{stem}_detections.json", "application/json", key=f"dl_json_{i}",
                                   on_click="ignore")
                batch.append(tables.BatchImage(name, overlay, dets, K, dt, scene_id, im_id))
                c2.download_button("BOP results CSV", tables.bop_results_csv(dets, scene_id, im_id, dt),
                                   f"{stem}_bop_results.csv", "text/csv", key=f"dl_csv_{i}", on_click="ignore",
                                   help=f"scene_id {scene_id}{where}, im_id {im_id}")
                if dets:  # the whole width, so the pose columns show without scrolling sideways
                    show_table(tables.detection_rows(dets, pnp), key=f"table_{i}", column_config=DETECTION_COLUMNS,
                               on_select="rerun", selection_mode="single-row")
        if bar is not None:
            bar.progress((i + 1) / len(files), text=f"{i + 1} / {len(files)} images")
    if len(batch) > 1:
        st.download_button(f"All {len(batch)} images: overlays, detections and one BOP CSV (zip)",
                           tables.results_zip(batch), "deep6dpose_results.zip", "application/zip", key="dl_zip",
                           on_click="ignore", help="MANIFEST.txt in the zip lists every file")
    return runs


@dataclass
class VideoRun:
    """A predicted video: its frames, the detections and times per frame, the K used, the per-frame BOP CSV and
    the annotated WebM of the overlay layers last drawn (``webm``: {layers: bytes})."""

    name: str
    frames: list[np.ndarray]
    fps: float
    K: np.ndarray
    detections: list[list[Detection]]
    times: list[float]
    webm: dict
    csv: str


def predict_video(predictor: Any, name: str, data: bytes, choice: IntrinsicsChoice, threshold: float,
                  options: OverlayOptions, upload_scene_id: int = 0,
                  refine_points: Mapping[int, np.ndarray] | None = None,
                  meshes: Mapping[int, Any] | None = None) -> VideoRun | None:
    """Run the model on every frame of a short video (with a progress bar), then show the annotated video,
    each object's pose over time, and the downloads (the annotated WebM, one BOP CSV with ``im_id`` = frame).
    The result is kept for the session (one video), so moving the frame slider or a toggle does not run the
    network again. Returns it, or None after an error message."""
    import hashlib

    from deep6dpose.video import read_video, write_webm
    from deep6dpose.viz.overlay import draw_detections

    from deep6dpose.evaluation.evaluate import keep_best_per_object

    cache = st.session_state.setdefault("_video_cache", {})
    one_per_object = bool(st.session_state.get("one_per_object"))
    camera = None if choice.camera_file is None else hashlib.sha256(choice.camera_file[1]).hexdigest()
    key = (hashlib.sha256(data).hexdigest(), float(threshold), id(predictor), refine_points is not None,
           choice.mode, choice.values, camera, upload_scene_id, one_per_object)
    run = cache.get(key)
    try:
        if run is None:
            uploads.check_upload_size(data, name, "video")
            frames, fps = read_video(data, name)
            K, _ = choice.resolve(predictor, frames[0].shape[:2])
            bar = st.progress(0.0, text=f"0 / {len(frames)} frames")
            t0 = time.perf_counter()
            dets_all, times = [], []
            for k, frame in enumerate(frames):
                dets, dt = predict_once(predictor, frame, K, threshold, refine_points)
                dets_all.append(keep_best_per_object(list(dets)) if one_per_object else list(dets))
                times.append(dt)
                text = evaluation.eta_text(k + 1, len(frames), time.perf_counter() - t0).replace("images", "frames")
                bar.progress((k + 1) / len(frames), text=text)
            csv = tables.bop_results_csv_many([(d, upload_scene_id, k, t) for k, (d, t) in enumerate(zip(dets_all,
                                                                                                       times))])
            run = VideoRun(name, frames, fps, K, dets_all, times, {}, csv)
            cache.clear()  # one video per session: its frames take ~1 MB each
            cache[key] = run
        layers = (repr(options), meshes is not None)
        if layers not in run.webm:  # the annotated video of these overlay layers (no network call)
            annotated = []
            for frame, dets in zip(run.frames, run.detections):
                over = draw_detections(frame, dets, run.K, predictor.models_info, **options.layers())
                annotated.append(with_outlines(over, [(d.obj_id, d.R, d.t) for d in dets], run.K, meshes,
                                                outline_colors(dets)))
            run.webm.clear()
            run.webm[layers] = write_webm(annotated, run.fps)
        webm = run.webm[layers]
    except Deep6DPoseError as e:
        show_error(e, name)
        return None
    except Exception as e:  # a model failure must not take the page down; the log keeps the traceback
        st.error(unexpected_error(e, f"{name}: prediction"))
        return None
    n = len(run.frames)
    st.markdown(f"**{name}**: {n} frames"
                + (f" at {run.fps:.1f} fps" if run.fps else "")
                + f", {sum(len(d) for d in run.detections)} detections, {1000 * float(np.median(run.times)):.0f} ms "
                  f"per frame (median)")
    c1, c2 = st.columns([3, 2])
    c1.video(webm, format="video/webm")
    tracks = tables.pose_tracks(run.detections, predictor.names)
    if tracks:
        c2.markdown("**Depth t_z (mm) of each object over the frames**")
        c2.altair_chart(depth_chart(tracks, run.detections, predictor.names), width="stretch")
    stem = Path(name).stem
    c2.download_button("Annotated video (WebM)", webm, f"{stem}_annotated.webm", "video/webm",
                       key="dl_video", on_click="ignore")
    c2.download_button("BOP results CSV (im_id = frame)", run.csv, f"{stem}_bop_results.csv", "text/csv",
                       key="dl_video_csv", on_click="ignore")
    if tracks:
        with st.expander("Poses per frame"):
            show_table(tracks, key="video_tracks")
    return run
