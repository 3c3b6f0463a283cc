"""Cost of refusing hostile inputs: time, peak memory and the message of each library call on the corpus.

Each case runs in a fresh Python process (so peak RSS is the case's own): the library call that the app, the CLIs
and the dataset reader make on that input (``load_checkpoint``, ``BOPDataset``, ``load_scene_gt`` ...). Printed
as one Markdown table; ``--json`` writes the records too.

Usage::

    python benchmarks/bench_bad_inputs.py                 # every checkpoint / JSON / path case below
    python benchmarks/bench_bad_inputs.py --json out.json

Columns: ``time`` is the wall-clock seconds of the call alone (imports excluded); ``peak RSS`` is the process's
peak resident memory (``ru_maxrss``) after the call, and ``+RSS`` its growth over the peak before the call
(imports of torch and deep6dpose included in the first, not in the second).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BAD = ROOT / "tests" / "data" / "bad"

# One case: (label, setup code making ``target`` (may use ``tmp``), the call on ``target``).
_CKPT = "from deep6dpose.model.checkpoint import load_checkpoint as call"
_CASES: list[tuple[str, str, str]] = [
    *[(f"checkpoints/{n}", f"target = {str(BAD / 'checkpoints' / n)!r}", _CKPT) for n in (
        "detections_1e6.safetensors", "mask_roi_1024.safetensors", "pose_roi_1024.safetensors",
        "max_size_string.safetensors", "image_size_zero.safetensors", "heads_over_budget.safetensors",
        "header_list.safetensors", "header_no_offsets.safetensors", "header_metadata_int.safetensors",
        "header_offsets_int.safetensors", "metadata_deeply_nested.safetensors")],
    ("assets/checkpoints/lmo.safetensors (bundled, accepted)", f"target = {str(ROOT / 'assets/checkpoints/lmo.safetensors')!r}",
     _CKPT),
    ("scene_gt.json, 100 000 nested arrays",
     "target = tmp / 'scene_gt.json'; target.write_text('{\"0\": ' + '[' * 100000 + ']' * 100000 + '}')",
     "from deep6dpose.data.bop import load_scene_gt as call"),
    ("camera.json, 100 000 nested arrays", "target = tmp / 'camera.json'; target.write_text('[' * 100000 + ']' * 100000)",
     "from deep6dpose.data.bop import load_camera as call"),
    ("intrinsics/camera_huge_width.json", f"target = {str(BAD / 'intrinsics/camera_huge_width.json')!r}",
     "from deep6dpose.data.bop import load_camera as call"),
    ("intrinsics/K_absurd_focal.json", f"target = {str(BAD / 'intrinsics/K_absurd_focal.json')!r}",
     "from deep6dpose.data.bop import load_scene_camera as call"),
    ("BOPDataset('~nosuchuser/data')", "target = '~nosuchuser/data'", "from deep6dpose.data.bop import BOPDataset as call"),
    ("BOPDataset(300-character folder name)", "target = str(tmp / ('d' * 300))",
     "from deep6dpose.data.bop import BOPDataset as call"),
]

_RUNNER = r'''
import json, resource, sys, time
from pathlib import Path
tmp = Path(sys.argv[1])
{imp}
{setup}
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
try:
    call(target)
    outcome, message = "accepted", ""
except Exception as e:
    outcome, message = type(e).__name__, str(e).replace(str(tmp), "$TMP")
dt = time.perf_counter() - t0
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({{"outcome": outcome, "message": message, "time_s": dt, "peak_rss_mb": after / 1024,
                  "rss_growth_mb": (after - before) / 1024}}))
'''


def run_case(label: str, setup: str, imp: str) -> dict:
    with tempfile.TemporaryDirectory() as d:
        r = subprocess.run([sys.executable, "-c", _RUNNER.format(imp=imp, setup=setup), d], cwd=ROOT,
                           capture_output=True, text=True, timeout=600,
                           env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1",
                                "MKL_NUM_THREADS": "1"})
    if r.returncode != 0:
        return {"case": label, "outcome": f"process exit {r.returncode}", "message": r.stderr.strip()[-300:],
                "time_s": float("nan"), "peak_rss_mb": float("nan"), "rss_growth_mb": float("nan")}
    return {"case": label, **json.loads(r.stdout.strip().splitlines()[-1])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="also write the records here")
    a = ap.parse_args(argv)
    rows = [run_case(*case) for case in _CASES]
    print("| Input | Outcome | time | peak RSS | +RSS | Message |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        msg = r["message"].replace(str(ROOT) + "/", "").replace("|", "\\|")
        msg = msg if len(msg) <= 160 else msg[:157] + "..."
        print(f"| `{r['case']}` | {r['outcome']} | {r['time_s'] * 1000:.1f} ms | {r['peak_rss_mb']:.0f} MB | "
              f"{r['rss_growth_mb']:.0f} MB | {msg} |")
    if a.json:
        sys.path.insert(0, str(ROOT))
        from deep6dpose.fileio import atomic_write_text

        atomic_write_text(a.json, json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
