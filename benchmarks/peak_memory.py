"""Peak memory (RSS) of hostile inputs, each in its own process: a 150-frame 4K MP4 through ``read_video``, a
12-frame 4K clip streamed through ``VideoReader``, a PNG with a 200 MB zTXt chunk through ``read_image``, and
``read_image(None)`` (what ``predictor(None)`` calls first). Prints one line per case (docs/reliability.md).

    python benchmarks/peak_memory.py
"""
import argparse
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = str(Path(__file__).resolve().parents[1])
argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args()
cases = {
 "read_video 150x4K": """
import sys; sys.path.insert(0, 'tests/hardening')
from test_video_limits import _clip
from deep6dpose.video import read_video
data = _clip(n=150, h=2160, w=3840)
try: read_video(data, '4k.mp4')
except Exception as e: print(type(e).__name__, str(e)[:160])
""",
 "stream 12x4K": """
import sys, resource; sys.path.insert(0, 'tests/hardening')
from test_video_limits import _clip
from deep6dpose.video import VideoReader
data = _clip(n=12, h=2160, w=3840)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
with VideoReader(data, '4k.mp4') as v:
    n = sum(1 for _ in v)
print(n, 'frames; peak grew', (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base)//1024, 'MB')
""",
 "png 200MB zTXt": """
import io, struct, zlib
import numpy as np
from PIL import Image
from deep6dpose.images import read_image
buf = io.BytesIO(); Image.fromarray(np.zeros((64,64,3),np.uint8)).save(buf,'PNG'); png = buf.getvalue()
at = png.index(b'IDAT') - 4
d = b'k\\0\\0' + bytes(200_000_000)
chunk = struct.pack('>I', len(d)) + b'zTXt' + d + struct.pack('>I', zlib.crc32(b'zTXt' + d) & 0xffffffff)
data = png[:at] + chunk + png[at:]
try: read_image(data, name='bomb.png')
except Exception as e: print(type(e).__name__, str(e)[:160])
""",
 "predictor(None)": """
from deep6dpose.images import read_image
try: read_image(None)
except Exception as e: print(type(e).__name__, str(e)[:160])
""",
}
for name, code in cases.items():
    code = "import resource\n" + textwrap.dedent(code) + "\nprint('peak RSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss//1024, 'MB')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": ROOT})
    print(f"{name}: {out.stdout.strip()} {out.stderr.strip()[-300:]}")
