"""Draw docs/architecture.png: the pipeline data -> train -> predict -> evaluate -> app, each stage with its folders.

    python scripts/architecture_figure.py --out docs/architecture.png

The stages and their folders are those of docs/architecture.md; the shared foundation (geometry/, model/, the
top-level modules) sits under them, the console scripts (cli/) beside them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# (stage, folders, what they do)
STAGES = [
    ("data", ["synth/", "render/", "data/"], "synthetic BOP scenes\nrendered; BOP files\nread and written"),
    ("train", ["training/"], "end to end, then the\npose and coordinate\nstages; calibration"),
    ("predict", ["inference/"], "image + K ->\ndetections with\nR, t (PnP, refinement)"),
    ("evaluate", ["evaluation/ metrics/"], "the paper's metrics\nover a BOP dataset;\nerror budget"),
    ("app", ["app/", "viz/", "pages/"], "Streamlit pages:\npredict, ground truth,\nevaluate, 3D viewer"),
]
ARTEFACTS = ["BOP\nfolder", "check-\npoint", "Detec-\ntions", "report"]
FOUNDATION = [("geometry/", "camera, so3, projection, symmetry"),
              ("model/", "config, network, transform (resize + K), checkpoint"),
              ("top level", "errors, structures, fileio, images, video, threads")]


def draw(out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

    from deep6dpose.fileio import atomic_output

    fig, ax = plt.subplots(figsize=(14, 5.2), dpi=110)
    ax.set_xlim(0, 14.2)
    ax.set_ylim(0, 5.2)
    ax.axis("off")
    colours = ["#dbe9f6", "#fde4c8", "#d9f0d3", "#eadcf2", "#f9d6d5"]
    w, h, y, gap = 2.0, 2.5, 2.2, 0.9
    xs = [0.3 + i * (w + gap) for i in range(len(STAGES))]
    for x, (name, folders, what), c in zip(xs, STAGES, colours):
        ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.04,rounding_size=0.12", fc=c, ec="#444"))
        ax.text(x + w / 2, y + h - 0.3, name, ha="center", va="center", fontsize=14, weight="bold")
        ax.text(x + w / 2, y + h - 0.75, "  ".join(folders), ha="center", va="center", fontsize=9.5,
                family="monospace", color="#223")
        ax.text(x + w / 2, y + 0.85, what, ha="center", va="center", fontsize=9.5, linespacing=1.3)
    for i, label in enumerate(ARTEFACTS):
        x0, x1 = xs[i] + w + 0.03, xs[i + 1] - 0.03
        ax.add_patch(FancyArrowPatch((x0, y + h / 2), (x1, y + h / 2), arrowstyle="-|>", mutation_scale=18,
                                     lw=1.6, color="#333"))
        ax.text((x0 + x1) / 2, y + h / 2 - 0.15, label, ha="center", va="top", fontsize=8.5, color="#333",
                linespacing=1.1)
    # the app also runs predict and evaluate: a return arrow under the stages
    ax.add_patch(FancyArrowPatch((xs[4] + w / 2, y - 0.02), (xs[2] + w / 2, y - 0.02),
                                 connectionstyle="arc3,rad=-0.25", arrowstyle="-|>", mutation_scale=14, lw=1.0,
                                 color="#777", linestyle="--"))
    ax.text(xs[3] + w / 2, y - 0.22, "the app runs predict and evaluate", ha="center", fontsize=8.5,
            color="#555")
    # the foundation every stage imports
    fx, fw = 0.3, xs[-1] + w - 0.3
    ax.add_patch(FancyBboxPatch((fx, 0.25), fw, 1.05, boxstyle="round,pad=0.03,rounding_size=0.1", fc="#f2f2f2",
                                ec="#888"))
    ax.text(fx + 0.15, 1.05, "shared by every stage", fontsize=9.5, style="italic", color="#555")
    for i, (folder, what) in enumerate(FOUNDATION):
        cx = fx + fw * (i + 0.5) / len(FOUNDATION)
        ax.text(cx, 0.72, folder, ha="center", fontsize=10.5, family="monospace", weight="bold")
        ax.text(cx, 0.42, what, ha="center", fontsize=8.5, color="#333")
    ax.text(7.1, 5.0, "deep6dpose: one folder per pipeline stage; console scripts (cli/) are thin leaves over them",
            ha="center", fontsize=11)
    fig.tight_layout()
    with atomic_output(out, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "architecture.png")
    args = p.parse_args(argv)
    draw(args.out)
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
