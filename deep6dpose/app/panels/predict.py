"""The Predict page's panels: uploaded images and videos through the model, overlays, tables and downloads."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import streamlit as st

from deep6dpose.app.text import neutralize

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
                  refine: str | None = None) -> tuple[list[Detection], float]:
    """Predict with a per-session cache, so changing an overlay toggle does not run the network again.
    ``refine``: the predictor's ``refine`` argument when the poses are refined (:func:`sidebar_refine`), or None.
    With the "One detection per object" switch on, only each object's best detection is returned."""
    from deep6dpose.evaluation.evaluate import keep_best_per_object

    dets, dt = _predict_cached(predictor, image, K, threshold, (key, refine), refine)
    if st.session_state.get("one_per_object"):
        dets = keep_best_per_object(list(dets))
    return dets, dt


def predict_once(predictor: Any, image: np.ndarray, K: np.ndarray, threshold: float,
                 refine: str | None = None) -> tuple[list[Detection], float]:
    """One call of the predictor (its poses refined as ``refine`` asks, when given) and its time, s."""
    if not refine:
        return timed(predictor, image, K=K, score_threshold=threshold)
    return timed(predictor, image, K=K, score_threshold=threshold, refine=refine)


def _predict_cached(predictor: Any, image: np.ndarray, K: np.ndarray, threshold: float, key: Any,
                    refine: str | None) -> tuple[list[Detection], float]:
    cache: dict = st.session_state.setdefault("_prediction_cache", {})
    if key in cache:
        return cache[key]
    what = "Running the model" + (" and refining the poses on the image" if refine else "")
    with st.spinner(what + " ..."):
        dets, dt = predict_once(predictor, image, K, threshold, refine)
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


def batch_pixels_refusal(files: Sequence[tuple[str, bytes]]) -> str | None:
    """The message refusing a Predict run whose images hold more pixels in all than the setting
    ``DEEP6DPOSE_MAX_BATCH_PIXELS`` (:mod:`deep6dpose.limits`), from their headers (nothing is decoded); None
    when the run fits."""
    from deep6dpose import limits
    from deep6dpose.images import header_size

    from deep6dpose.images import MAX_PIXELS

    total = 0
    for _, data in files:
        size = header_size(data)
        pixels = 0 if size is None else int(size[0]) * int(size[1])
        total += pixels if pixels <= MAX_PIXELS else 0  # an image over the per-image limit gets its own message
    if total <= limits.get("MAX_BATCH_PIXELS"):
        return None
    return (f"These {len(files)} images hold {total:,} pixels in all, more than one run takes "
            f"({limits.at_most('MAX_BATCH_PIXELS')}); predict fewer or smaller images at a time")


def predict_files(predictor: Any, files: Sequence[tuple[str, bytes]], choice: IntrinsicsChoice, threshold: float,
                  options: OverlayOptions, upload_scene_id: int = 0,
                  refine: str | None = None,
                  meshes: Mapping[int, Any] | None = None) -> list[ImageRun]:
    """Decode, predict and show each (name, bytes) file: overlay, detections table, downloads, timing.
    ``refine``: see :func:`run_predictor`; ``meshes``: the model-outline layer's (:func:`overlay_meshes`).

    ``upload_scene_id``: the BOP ``scene_id`` the CSV gives an uploaded image (a bundled sample's name holds its
    own); the ``im_id`` is read from a BOP file name (``000003.png``), else the image's place in the batch."""
    import hashlib

    from deep6dpose.viz.overlay import draw_detections

    files, repeats = uploads.unique_files(list(files))
    for first, again in repeats.items():
        st.caption(neutralize(f"{', '.join(again)}: the same image as {first}, shown once"))  # file names: text
    refusal = batch_pixels_refusal(files)
    if refusal is not None:
        st.error(refusal)
        return []
    bar = st.progress(0.0, text=f"0 / {len(files)} images") if len(files) > 1 else None
    runs = []
    zip_key: list = [repr(options), meshes is not None]
    batch: list[tables.BatchImage] = []
    for i, (name, data) in enumerate(files):
        run = ImageRun(name)
        runs.append(run)
        with st.container(border=True):
            st.subheader(neutralize(name))  # a file name: text, not Markdown
            try:
                image, notes = uploads.decode_image(data, name)
                for note in notes:
                    st.warning(neutralize(note))
                K, k_note = choice.resolve(predictor, image.shape[:2], im_id=uploads.im_id_from_name(name))
                key = (hashlib.sha256(data).hexdigest(), K.tobytes(), float(threshold), id(predictor))
                dets, dt = run_predictor(predictor, image, K, threshold, key, refine)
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
                st.error(neutralize(run.error))
            else:
                run.image, run.K, run.detections, run.time_s = image, K, dets, dt
                h, w = image.shape[:2]
                c1, c2 = st.columns([3, 2])
                c1.image(overlay, width="stretch", caption=f"{neutralize(name)}: {w}x{h} px" + (
                    "" if picked is None else f"; detection #{picked} highlighted (select its row again to clear)"))
                if options.show_coords and any(d.coords is not None for d in dets):
                    from deep6dpose.viz.overlay import draw_coords

                    c1.image(draw_coords((image * 0.35).astype(np.uint8), dets, predictor.models_info),
                             caption="Predicted object coordinates (x, y, z of the model = R, G, B)",
                             width="stretch")
                pnp = pnp_record(predictor, dets, key)
                c2.markdown(f"**{len(dets)} detection{'s' if len(dets) != 1 else ''}** in {dt * 1000:.0f} ms "
                            f"(score >= {threshold:.2f})  \nK: {neutralize(k_note)} "  # a camera file's name: text
                            f"(fx {K[0, 0]:.1f}, fy {K[1, 1]:.1f}, cx {K[0, 2]:.1f}, cy {K[1, 2]:.1f})"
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
                zip_key.append((name, key, picked, scene_id, im_id))
                c2.download_button("BOP results CSV", tables.bop_results_csv(dets, scene_id, im_id, dt),
                                   f"{stem}_bop_results.csv", "text/csv", key=f"dl_csv_{i}", on_click="ignore",
                                   help=f"scene_id {scene_id}{where}, im_id {im_id}")
                if dets:  # the whole width, so the pose columns show without scrolling sideways
                    show_table(tables.detection_rows(dets, pnp), key=f"table_{i}", column_config=DETECTION_COLUMNS,
                               on_select="rerun", selection_mode="single-row")
        if bar is not None:
            bar.progress((i + 1) / len(files), text=f"{i + 1} / {len(files)} images")
    if len(batch) > 1:
        # Built once per result: a rerun (a table click, another page and back) reuses it.
        cached = st.session_state.get("_results_zip")
        if cached is None or cached[0] != zip_key:
            cached = (zip_key, tables.results_zip(batch))
            st.session_state["_results_zip"] = cached
        st.download_button(f"All {len(batch)} images: overlays, detections and one BOP CSV (zip)",
                           cached[1], "deep6dpose_results.zip", "application/zip", key="dl_zip",
                           on_click="ignore", help="MANIFEST.txt in the zip lists every file")
    return runs


@dataclass
class VideoRun:
    """A predicted video: the uploaded file's bytes (the frames are decoded again, one at a time, to draw other
    overlay layers; none is kept), the detections and times per frame, the K used, the per-frame BOP CSV and
    the annotated WebM of the overlay layers last drawn (``webm``: {layers: bytes})."""

    name: str
    data: bytes
    n_frames: int
    fps: float
    K: np.ndarray
    detections: list[list[Detection]]
    times: list[float]
    webm: dict
    csv: str


def predict_video(predictor: Any, name: str, data: bytes, choice: IntrinsicsChoice, threshold: float,
                  options: OverlayOptions, upload_scene_id: int = 0,
                  refine: str | None = None,
                  meshes: Mapping[int, Any] | None = None) -> VideoRun | None:
    """Run the model on every frame of a short video (with a progress bar), then show the annotated video,
    each object's pose over time, and the downloads (the annotated WebM, one BOP CSV with ``im_id`` = frame).

    Streamed (:func:`deep6dpose.video.map_video`): each frame is decoded, predicted, drawn and encoded before
    the next is decoded, so memory does not grow with the clip's length; the predictor is called once per frame
    and hands its lock on between frames (other sessions interleave). The whole clip is bounded by
    ``DEEP6DPOSE_MAX_VIDEO_PIXELS``. The result (detections, not frames) is kept for the session (one video), so
    moving a toggle does not run the network again: the frames are decoded again and only drawn. Returns it,
    or None after an error message."""
    import hashlib

    from deep6dpose.video import map_video
    from deep6dpose.viz.overlay import draw_detections

    from deep6dpose.evaluation.evaluate import keep_best_per_object

    cache = st.session_state.setdefault("_video_cache", {})
    one_per_object = bool(st.session_state.get("one_per_object"))
    camera = None if choice.camera_file is None else hashlib.sha256(choice.camera_file[1]).hexdigest()
    key = (hashlib.sha256(data).hexdigest(), float(threshold), id(predictor), refine,
           choice.mode, choice.values, camera, upload_scene_id, one_per_object)
    run = cache.get(key)
    layers = (repr(options), meshes is not None)

    def draw(frame: np.ndarray, dets: list[Detection], K: np.ndarray) -> np.ndarray:
        over = draw_detections(frame, dets, K, predictor.models_info, **options.layers())
        return with_outlines(over, [(d.obj_id, d.R, d.t) for d in dets], K, meshes, outline_colors(dets))

    try:
        if run is None:
            uploads.check_upload_size(data, name, "video")
            cache.clear()  # one video per session
            bar = st.progress(0.0, text="decoding the first frame")
            t0 = time.perf_counter()
            dets_all: list[list[Detection]] = []
            times: list[float] = []
            Ks: list[np.ndarray] = []

            def predict_frame(k: int, frame: np.ndarray) -> np.ndarray:
                if k == 0:
                    Ks.append(choice.resolve(predictor, frame.shape[:2])[0])
                dets, dt = predict_once(predictor, frame, Ks[0], threshold, refine)
                dets = keep_best_per_object(list(dets)) if one_per_object else list(dets)
                dets_all.append(dets)
                times.append(dt)
                return draw(frame, dets, Ks[0])

            def progress(done: int, total: int) -> None:
                total = max(total, done)
                text = evaluation.eta_text(done, total, time.perf_counter() - t0).replace("images", "frames")
                bar.progress(min(1.0, done / total), text=text)

            webm, fps, n = map_video(data, name, predict_frame, progress=progress)
            csv = tables.bop_results_csv_many([(d, upload_scene_id, k, t) for k, (d, t) in enumerate(zip(dets_all,
                                                                                                       times))])
            run = VideoRun(name, data, n, fps, Ks[0], dets_all, times, {layers: webm}, csv)
            cache[key] = run
        if layers not in run.webm:  # the annotated video of these overlay layers (no network call)
            webm, _, _ = map_video(run.data, run.name, lambda k, frame: draw(frame, run.detections[k], run.K))
            run.webm.clear()
            run.webm[layers] = webm
        webm = run.webm[layers]
    except Deep6DPoseError as e:
        show_error(e, name)
        return None
    except Exception as e:  # a model failure must not take the page down; the log keeps the traceback
        st.error(neutralize(unexpected_error(e, f"{name}: prediction")))
        return None
    n = run.n_frames
    st.markdown(f"**{neutralize(name)}**: {n} frames"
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
