"""The Evaluate page's panel: the paper's metrics over a BOP folder, with progress, cancel, the worst images and
the downloadable report."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import streamlit as st

from deep6dpose.app.text import neutralize, os_error_line

from deep6dpose.app import support as sup
from deep6dpose.app import evaluation
from deep6dpose.errors import Deep6DPoseError
from deep6dpose.app.panels.ground_truth import object_names, open_dataset
from deep6dpose.app.widgets import persistent, set_kept, show_error, show_table, unexpected_error


@st.cache_resource
def evaluation_store() -> evaluation.EvaluationStore:
    """The process's last evaluations (a reloaded page finds its last result again)."""
    return evaluation.EvaluationStore()


def evaluate_panel(predictor: Any, threshold: float, checkpoint_path: Path | None,
                   objects: sup.ObjectModels | None = None, refine: str | None = None) -> None:
    """Dataset folder + options, a Run button with a progress bar, an ETA and a Cancel button, then the
    paper-style table, chart, the worst images (each opens in the Ground-truth page) and downloads. The last
    result of the same inputs is shown again after a rerun or a reload of the page.

    ``objects``: the checkpoint's object models (:func:`sidebar_object_models`), for a folder without models;
    ``refine``: how every image's poses are refined (:func:`sidebar_refine`), or None: the network's poses."""
    from deep6dpose.evaluation.evaluate import listed_images

    objects = objects or sup.ObjectModels(None, "boxes", "")
    samples = sup.sample_datasets()
    c1, c2, c3 = st.columns([3, 1, 1])
    path = c1.text_input("BOP dataset folder", **persistent("eval_path", str(samples[0]) if samples else ""))
    split = c2.text_input("Split (optional)", **persistent("eval_split", ""))
    max_images = int(c3.number_input("Max images", min_value=1, step=1, **persistent("eval_max", 20)))
    protocol = st.radio("Detections scored", evaluation.PROTOCOLS, horizontal=True,
                        **persistent("eval_protocol", evaluation.PROTOCOLS[0], valid=evaluation.PROTOCOLS.__contains__),
                        help="all of them; only each object's best per image (single-instance datasets such as "
                             "LINEMOD and LM-O: deep6dpose-evaluate --best-per-object); or BOP's 6D localisation "
                             "task, where the folder's test_targets_bop19.json names the images and the objects to "
                             "find in each, and how many (--targets)")
    store = evaluation_store()
    key = store.key(checkpoint_path, path, split, max_images, protocol, threshold, refine)
    ss = st.session_state
    job: evaluation.EvaluationJob | None = ss.get("_eval_job")
    running = job is not None and not job.finished()
    if st.button("Run evaluation", type="primary", key="eval_run", disabled=running,
                 help="Runs in the background: the other widgets can be used meanwhile; only Cancel stops it"):
        try:
            ds = open_dataset(path.strip(), predictor, objects, split.strip() or None)
            targets = evaluation.dataset_targets(ds) if protocol == evaluation.PROTOCOLS[2] else None
            problems = sup.object_set_problems(predictor.names, predictor.models_info, ds.models_info,
                                               object_names(predictor, ds), obj_ids=ds.obj_ids, where="the dataset")
            if problems:
                st.warning("The dataset's objects are not all this checkpoint's, so these cannot be found: "
                           + "; ".join(neutralize(p) for p in problems))  # names from the dataset: text
            n = min(max_images, len(ds.images) if targets is None else len(listed_images(ds.images, targets)))
            job = evaluation.EvaluationJob(predictor, ds, n, key, {"path": str(path), "split": str(split).strip() or None},
                                           score_threshold=threshold,
                                           best_per_object=protocol == evaluation.PROTOCOLS[1],
                                           targets=targets, refine=refine).start()
            ss["_eval_job"] = job
            ss.pop("eval_report", None)  # the previous result is not shown beside a new run
            running = True
        except Deep6DPoseError as e:
            show_error(e)
        except OSError as e:  # PermissionError, an unreadable file or folder: one line naming it
            st.error(os_error_line(e, path.strip()))
    if running:
        _evaluation_progress()
        return
    if job is not None:  # a run ended since the last rerun: its result (complete or partial) is the page's
        ss.pop("_eval_job", None)
        result = _finished_result(job, store)
        if result is not None:
            ss["eval_report"] = result
    result = ss.get("eval_report")
    stored = store.get(key)
    if stored is not None and (result is None or result is not stored):
        if result is None:
            st.caption("The last evaluation of these inputs in this app, kept across page reloads:")
        result = stored if result is None else result
    if result is None:
        return
    _evaluation_result(*result)


def _finished_result(job: evaluation.EvaluationJob, store: evaluation.EvaluationStore) -> tuple | None:
    """The page's result of an ended run: ``(report, folder, n, seconds, split, done)``; a complete run is also
    kept in ``store``. A failed run shows its message, with the images it scored before, if any."""
    report, done = job.snapshot(), job.done
    if job.error is not None:
        e = job.error
        if isinstance(e, Deep6DPoseError):
            show_error(e)
        else:
            st.error(unexpected_error(e, "evaluation"))
    if report is None or done == 0:
        if job.cancelled:
            st.warning(f"Evaluation cancelled before its first image was scored (0 of {job.total} images).")
        return None
    result = (report, job.meta["path"], job.total, job.elapsed, job.meta["split"], done)
    if done == job.total and job.error is None:
        store.put(job.key, result)
    elif job.cancelled:
        st.warning(f"Evaluation cancelled after {done} of {job.total} images; the partial result of those is below.")
    return result


@st.fragment(run_every=5.0)
def _evaluation_progress() -> None:
    """The running evaluation's progress bar, ETA and Cancel button; redrawn every 5 s (a redraw every second
    slowed the run down many times in a real server), and the whole page
    once the run has ended."""
    job: evaluation.EvaluationJob | None = st.session_state.get("_eval_job")
    if job is None:
        return
    if job.finished():
        st.rerun()
    done, n = job.done, job.total
    if st.button("Cancel", key="eval_cancel", disabled=job.cancelled,
                 help="Stops the evaluation after the image in progress; the images scored so far are kept"):
        job.cancel()
    text = evaluation.eta_text(done, n, job.elapsed)
    st.progress(done / n if n else 0.0, text=("Cancelling after the image in progress: " if job.cancelled
                                              else "Evaluating: ") + text)
    st.caption("The result shows here when the run ends; the previous result is cleared meanwhile.")


def _evaluation_result(report: Any, rpath: str, n: int, dt: float, split: str | None, done: int | None = None) -> None:
    """The report of one evaluation: tables, chart, worst images, downloads. ``done`` < ``n``: a partial result
    (a cancelled run), labelled "k of n images"."""
    import pandas as pd

    done = n if done is None else int(done)
    if done < n:
        st.subheader(f"{neutralize(Path(rpath).name)}: partial result, {done} of {n} images, {dt:.1f} s")
    else:
        st.subheader(f"{neutralize(Path(rpath).name)}: {n} images, {dt:.1f} s")
    rows = report.object_rows()
    show_table(evaluation.object_table(report, rows), key="eval_objects", column_config=evaluation_columns())
    st.caption(evaluation.TABLE_NOTE + ("" if report._seg_available() else
                                        " seg F1: n/a, the dataset has no ground-truth visible masks."))
    misses, visib = report.miss_rows(), report.visibility_rows() if report.results else []
    if any(r["n_missed"] for r in misses) or visib:
        with st.expander("Missed instances by object, and results by visible fraction"):
            if misses:
                show_table(evaluation.miss_table(misses, report), key="eval_misses")
            if visib:
                show_table(evaluation.visibility_table(visib), key="eval_visib")
    if rows:  # the bars in the table's order (by obj_id), labelled as its rows are
        df = pd.DataFrame({"ADD(-S) %": [r["add_s"] for r in rows], "5cm5deg %": [r["cm5deg5"] for r in rows],
                           "2D-pose %": [r["pose2d"] for r in rows]},
                          index=pd.Index([f"{r['name']} ({r['obj_id']})" for r in rows], name="object"))
        st.bar_chart(df, stack=False, sort=False)
    worst = evaluation.image_rows(report)
    if worst:
        st.markdown("**Images, worst first** (missed + false positives, then ADD(-S) passes): pick one to see "
                    "it beside its ground truth")
        show_table(worst[:200], key="eval_worst")
        labels = [f"{r['scene_id']:06d}/{r['im_id']:06d}: {r['missed']} missed, {r['false pos.']} false pos., "
                  f"{r['ADD(-S) pass']}/{r['gt']} ADD(-S)" for r in worst]
        c1, c2 = st.columns([3, 1])
        pick = c1.selectbox("Image", range(len(worst)), format_func=lambda i: labels[i], key="eval_worst_pick")
        if c2.button("Open in Ground truth", key="eval_open"):
            r = worst[int(pick or 0)]
            open_in_ground_truth(rpath, split, r["scene_id"], r["im_id"])
    c1, c2, c3 = st.columns(3)
    c1.download_button("Report (Markdown)", report.to_markdown(), "report.md", "text/markdown", on_click="ignore",
                       key="eval_dl_md")
    c2.download_button("Report (JSON)", report.to_json(), "report.json", "application/json", on_click="ignore",
                       key="eval_dl_json")
    c3.download_button("BOP results CSV", evaluation.report_csv(report), "results.csv", "text/csv", on_click="ignore",
                       key="eval_dl_csv")


def evaluation_columns() -> dict[str, Any]:
    """The per-object table's columns: object and counts, the paper's pose metrics, then the rest (scrolls)."""
    num = st.column_config.NumberColumn
    return {
        "object": st.column_config.TextColumn("object", width=130, pinned=True,
                                              help="* symmetric: ADD-S (adi) instead of ADD"),
        "GT": num("GT", width=48, help="ground-truth instances scored"),
        "matched": num("matched", width=66, help="instances with a detection (box IoU >= 0.5)"),
        "FP": num("FP", width=44, help="false positives"),
        "ADD(-S) %": num("ADD(-S) %", width=82, format="%.1f", help="ADD(-S) < 10 % of the diameter"),
        "5cm5deg %": num("5cm5deg %", width=84, format="%.1f", help="te < 50 mm and re < 5 deg"),
        "2D-pose %": num("2D-pose %", width=80, format="%.1f", help="IoU of projected-model boxes > 0.5"),
        "proj 5px %": num("proj 5px %", width=80, format="%.1f", help="mean 2D projection error < 5 px"),
        "med re (deg)": num("med re (deg)", width=92, format="%.2f", help="median over matched instances"),
        "med te (mm)": num("med te (mm)", width=92, format="%.2f", help="median over matched instances"),
        "med dz (mm)": num("med dz (mm)", width=92, format="%.2f", help="the depth part of te, median"),
        "det F1@0.5 %": num("det F1@0.5 %", width=92, format="%.1f"),
        "det F1@0.9 %": num("det F1@0.9 %", width=92, format="%.1f"),
        "seg F1@0.5 %": num("seg F1@0.5 %", width=92, format="%.1f"),
        "seg F1@0.9 %": num("seg F1@0.9 %", width=92, format="%.1f"),
    }


def open_in_ground_truth(folder: str, split: str | None, scene_id: int, im_id: int) -> None:
    """Switch to the Ground-truth page showing one image of a BOP folder (its "Local BOP folder" source)."""
    set_kept("gt_source", "Local BOP folder")
    set_kept("gt_path", str(folder))
    set_kept("gt_split", split or "")
    set_kept("local_scene", int(scene_id))
    set_kept("local_im", int(im_id))
    st.switch_page("pages/ground_truth.py")
