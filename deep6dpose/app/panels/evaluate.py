"""The Evaluate page's panel: the paper's metrics over a BOP folder, with progress, cancel, the worst images and
the downloadable report."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import streamlit as st

from deep6dpose.app.text import neutralize, os_error_line

from deep6dpose.app import support as sup
from deep6dpose.app import evaluation
from deep6dpose.errors import Deep6DPoseError
from deep6dpose.app.panels.ground_truth import object_names, open_dataset
from deep6dpose.app.widgets import persistent, set_kept, show_error, show_table, timed


@st.cache_resource
def evaluation_store() -> evaluation.EvaluationStore:
    """The process's last evaluations (a reloaded page finds its last result again)."""
    return evaluation.EvaluationStore()


def evaluate_panel(predictor: Any, threshold: float, checkpoint_path: Path | None,
                   objects: sup.ObjectModels | None = None) -> None:
    """Dataset folder + options, a Run button with a progress bar, an ETA and a Cancel button, then the
    paper-style table, chart, the worst images (each opens in the Ground-truth page) and downloads. The last
    result of the same inputs is shown again after a rerun or a reload of the page.

    ``objects``: the checkpoint's object models (:func:`sidebar_object_models`), for a folder without models."""
    from deep6dpose.evaluation.evaluate import evaluate_dataset, listed_images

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
    key = store.key(checkpoint_path, path, split, max_images, protocol, threshold)
    ss = st.session_state
    b1, b2 = st.columns([1, 5])
    run = b1.button("Run evaluation", type="primary", key="eval_run")
    if not run and ss.get("_eval_running") is not None:
        # Any click during a run (the Cancel button, or another widget) stops Streamlit's script at its next
        # call; the run is then over, with the images it had done.
        done, n = ss.pop("_eval_running")
        st.warning(f"Evaluation cancelled after {done} of {n} images; the last complete result is shown below.")
    if run:
        try:
            ds = open_dataset(path.strip(), predictor, objects, split.strip() or None)
            targets = evaluation.dataset_targets(ds) if protocol == evaluation.PROTOCOLS[2] else None
            problems = sup.object_set_problems(predictor.names, predictor.models_info, ds.models_info,
                                               object_names(predictor, ds), obj_ids=ds.obj_ids, where="the dataset")
            if problems:
                st.warning("The dataset's objects are not all this checkpoint's, so these cannot be found: "
                           + "; ".join(neutralize(p) for p in problems))  # names from the dataset: text
            n = min(max_images, len(ds.images) if targets is None else len(listed_images(ds.images, targets)))
            b2.button("Cancel", key="eval_cancel", help="Stops the evaluation after the image in progress")
            bar = st.progress(0.0, text=evaluation.eta_text(0, n, 0.0))
            t0 = time.perf_counter()

            def tick(i: int, total: int) -> None:
                ss["_eval_running"] = (i, total)
                bar.progress(i / total, text=evaluation.eta_text(i, total, time.perf_counter() - t0))

            ss["_eval_running"] = (0, n)
            wrapped = evaluation.ProgressDataset(ds, tick, total=n)
            report, dt = timed(evaluate_dataset, predictor, wrapped, score_threshold=threshold, max_images=n,
                               best_per_object=protocol == evaluation.PROTOCOLS[1], targets=targets,
                               progress=False)
            ss.pop("_eval_running", None)
            bar.progress(1.0, text=f"{n} / {n} images in {dt:.1f} s")
            result = (report, str(path), n, dt, str(split).strip() or None)
            ss["eval_report"] = result
            store.put(key, result)
        except Deep6DPoseError as e:
            ss.pop("_eval_running", None)
            show_error(e)
        except OSError as e:  # PermissionError, an unreadable file or folder: one line naming it
            ss.pop("_eval_running", None)
            st.error(os_error_line(e, path.strip()))
    result = ss.get("eval_report")
    stored = store.get(key)
    if stored is not None and (result is None or result is not stored):
        if result is None:
            st.caption("The last evaluation of these inputs in this app, kept across page reloads:")
        result = stored if result is None else result
    if result is None:
        return
    _evaluation_result(*result)


def _evaluation_result(report: Any, rpath: str, n: int, dt: float, split: str | None) -> None:
    """The report of one evaluation: tables, chart, worst images, downloads."""
    import pandas as pd

    st.subheader(f"{Path(rpath).name}: {n} images, {dt:.1f} s")
    st.markdown(report.to_markdown())
    rows = report.object_rows()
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


def open_in_ground_truth(folder: str, split: str | None, scene_id: int, im_id: int) -> None:
    """Switch to the Ground-truth page showing one image of a BOP folder (its "Local BOP folder" source)."""
    set_kept("gt_source", "Local BOP folder")
    set_kept("gt_path", str(folder))
    set_kept("gt_split", split or "")
    set_kept("local_scene", int(scene_id))
    set_kept("local_im", int(im_id))
    st.switch_page("pages/ground_truth.py")
