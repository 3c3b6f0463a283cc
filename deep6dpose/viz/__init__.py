"""Visualisation: 2D overlays (:mod:`.overlay`, numpy + OpenCV), the viser 3D scene of one image
(:mod:`.viewer3d`), and the Streamlit widgets shared by the app's pages (:mod:`.ui`, imports Streamlit).

Only the overlay functions are re-exported here, so ``import deep6dpose.viz`` needs neither viser nor Streamlit.
"""

from deep6dpose.viz.overlay import draw_detections, draw_gt_vs_pred, instance_color

__all__ = ["draw_detections", "draw_gt_vs_pred", "instance_color"]
