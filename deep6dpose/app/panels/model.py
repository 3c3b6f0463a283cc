"""The Model / About page's panels: what a checkpoint holds, and the method in a few lines."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import streamlit as st

from deep6dpose.app.text import md_escape, neutralize

from deep6dpose.app import support as sup
from deep6dpose.errors import Deep6DPoseError
from deep6dpose.app.sidebar import checkpoint_label
from deep6dpose.app.widgets import named


def model_panel(checkpoint_path: Path | None) -> None:
    """What a checkpoint holds, read from its metadata only (no weights): objects, training summary, loss curves,
    configuration, default camera."""
    import pandas as pd

    from deep6dpose.model.checkpoint import read_metadata

    if checkpoint_path is None:
        st.info("Choose or upload a checkpoint in the sidebar.")
        return
    label = checkpoint_label() or Path(checkpoint_path).name
    try:
        with st.spinner(f"Reading what {neutralize(label)} holds (its metadata, not its weights) ..."):
            meta = read_metadata(checkpoint_path)
    except Deep6DPoseError as e:
        st.error(neutralize(named(str(e), Path(checkpoint_path), label)))
        return
    st.subheader(neutralize(label))
    classes = meta.get("classes", [])
    info = meta.get("models_info", {})
    summary = dict(meta.get("summary") or {})
    c1, c2, c3 = st.columns(3)
    c1.metric("Objects", len(classes))
    h, w = meta.get("image_size", [0, 0])
    c2.metric("Training image size", f"{w}x{h}")
    c3.metric("File size", f"{Path(checkpoint_path).stat().st_size / 1e6:.1f} MB")
    st.dataframe([{"obj_id": c["obj_id"], "name": c["name"],
                   "diameter (mm)": round(float(info.get(str(c["obj_id"]), {}).get("diameter", float("nan"))), 1),
                   "symmetric": bool(info.get(str(c["obj_id"]), {}).get("symmetries_discrete")
                                     or info.get(str(c["obj_id"]), {}).get("symmetries_continuous"))}
                  for c in classes], hide_index=True, key="model_classes")
    hist = summary.pop("loss_history", None)
    if isinstance(hist, dict) and hist.get("iteration"):
        it = hist["iteration"]
        curves = {k: v for k, v in hist.items() if k != "iteration" and isinstance(v, list) and len(v) == len(it)}
        if curves:
            st.markdown("**Training losses**")
            st.line_chart(pd.DataFrame(curves, index=pd.Index(it, name="iteration")))
    recipe = summary.pop("recipe", None)
    if isinstance(recipe, dict) and recipe.get("name"):
        st.markdown(f"**Recipe**: made by `deep6dpose-recipe` {md_escape(recipe['name'])} (docs/training.md), "
                    f"{len(recipe.get('commands') or [])} steps")
        with st.expander("The recipe's commands", expanded=False):
            st.code("\n".join(str(c) for c in recipe.get("commands") or []), language="bash")
    rounds = sup.training_rounds(summary)
    if rounds:
        hours = sum(r["hours"] or 0.0 for r in rounds)
        st.markdown(f"**Training history**, oldest first ({hours:.1f} h of recorded training)")
        cells = [{k: "" if v is None else str(v) for k, v in r.items()} for r in rounds]  # a blank, not "None"
        st.dataframe(pd.DataFrame(cells), hide_index=True, key="model_rounds",
                     height=35 * (len(rounds) + 1) + 3)  # every row without scrolling (35 px per row)
    if summary:
        with st.expander("Training summary", expanded=False):
            st.json(summary)
    cfg = meta.get("config", {}) or {}
    pose = {k: cfg[k] for k in ("rotation", "rotation_frame", "centre", "backbone") if k in cfg}
    if pose:
        # escaped, not in a code span: a backtick in a checkpoint's value would end the span
        st.markdown("**Pose branch**: " + ", ".join(f"{k} = {md_escape(v)}" for k, v in pose.items()))
    with st.expander("Configuration"):
        st.json(cfg)
    with st.expander("Default camera K (px)"):
        st.write(np.asarray(meta.get("K", np.eye(3))).round(2))


def method_notes() -> None:
    """The method in a few lines, for the About page."""
    st.markdown(
        """
### The method
**Deep-6DPose** (Do, Cai, Pham, Reid, 2018) extends **Mask R-CNN** with a pose branch: for every region of
interest the network predicts the class, a 2D box, an instance mask and the object's **6D pose** in one pass,
from one RGB image, without refinement. In the paper the branch regresses the rotation as a Lie-algebra vector
**r in so(3)** (axis-angle, R = exp(r)) and only the depth **t_z**; with the box centre (u, v) and the intrinsics K,
**t_x = (u - c_x) t_z / f_x** and **t_y = (v - c_y) t_z / f_y**, so the pose follows the camera.
This implementation keeps that "paper" configuration and adds options (6D rotation, allocentric rotation,
a regressed offset of the projected centre, see the configuration above). It trains on synthetic renders of the
bundled objects, reads and writes the **BOP** format (`cam_R_m2c`, `cam_t_m2c` in mm, `cam_K`), and reports the
paper's metrics: detection and segmentation F1, 2D-pose (IoU of the projected boxes > 0.5), 5cm5deg and
ADD(-S) (< 10 % of the object diameter; ADD-S for symmetric objects).
"""
    )
