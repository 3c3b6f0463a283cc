#!/usr/bin/env bash
# Collect freely licensed photos from Debian packages into one folder, for `python -m deep6dpose.cli.synth --backgrounds`.
#
#   bash scripts/backgrounds.sh OUT
#
# Installs (apt-get, as root) the packages below, one at a time; a package that cannot be installed is reported and
# skipped. Copies their photos (jpg / jpeg / png / webp; no svg; none whose shorter side is under 256 px) into
# OUT/<package>/..., and writes OUT/LICENSES.md: each package, its version, the licenses its Debian copyright file
# declares (/usr/share/doc/<package>/copyright) and how many files came from it. The photos are third-party works
# under those licenses: keep OUT outside the repository.
#
# What is taken from each package:
#   mate-backgrounds, lomiri-wallpapers-16.04    every image
#   plasma-workspace-wallpapers                  the largest image of each wallpaper (they ship several sizes)
#   opencv-doc                                   the sample images of examples/data (not the manual's figures)
#   openarena-081-textures                       the JPEG textures inside its .pk3 (zip) archives
#
# Environment: PYTHON (default: the repository's .venv/bin/python, else python3) must have Pillow.
set -euo pipefail

if [[ $# -ne 1 ]]; then
    echo "usage: bash scripts/backgrounds.sh OUT" >&2
    exit 2
fi
OUT=$1
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PYTHON=${PYTHON:-}
if [[ -z $PYTHON ]]; then
    if [[ -x $HERE/.venv/bin/python ]]; then PYTHON=$HERE/.venv/bin/python; else PYTHON=python3; fi
fi
if ! "$PYTHON" -c "import PIL" 2>/dev/null; then
    echo "backgrounds.sh: $PYTHON lacks Pillow (set PYTHON= to a Python that has it)" >&2
    exit 2
fi
PACKAGES=(mate-backgrounds plasma-workspace-wallpapers lomiri-wallpapers-16.04 opencv-doc openarena-081-textures)

SUDO=
if [[ $(id -u) -ne 0 ]]; then SUDO=sudo; fi
updated=0
installed=()
for pkg in "${PACKAGES[@]}"; do
    if dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed"; then
        installed+=("$pkg")
        continue
    fi
    echo "backgrounds.sh: installing $pkg" >&2
    if ! DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y --no-install-recommends "$pkg" >/dev/null; then
        if [[ $updated -eq 0 ]]; then  # stale package lists: refresh once, then retry
            $SUDO apt-get update >/dev/null || true
            updated=1
        fi
        if ! DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y --no-install-recommends "$pkg" >/dev/null; then
            echo "backgrounds.sh: WARNING: could not install $pkg; skipped" >&2
            continue
        fi
    fi
    installed+=("$pkg")
done

mkdir -p "$OUT"
"$PYTHON" - "$OUT" "${PACKAGES[*]}" "${installed[*]:-}" <<'EOF'
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

from PIL import Image

out = Path(sys.argv[1])
packages = sys.argv[2].split()
installed = set(sys.argv[3].split())
SUFFIXES = (".jpg", ".jpeg", ".png", ".webp")
MIN_SIDE = 256


def size_of(path_or_file) -> tuple[int, int] | None:
    try:
        with Image.open(path_or_file) as im:
            return im.size
    except Exception:  # noqa: BLE001 - not an image PIL can read: skipped
        return None


def listed(pkg: str) -> list[Path]:
    names = subprocess.run(["dpkg", "-L", pkg], capture_output=True, text=True, check=True).stdout.split("\n")
    return [Path(n) for n in names if n.lower().endswith(SUFFIXES) and Path(n).is_file()]


def choose(pkg: str, files: list[Path]) -> list[Path]:
    if pkg == "opencv-doc":
        return [f for f in files if "/examples/data/" in f.as_posix()]
    if pkg == "plasma-workspace-wallpapers":  # one image per wallpaper: the largest of contents/images/
        best: dict[Path, tuple[int, Path]] = {}
        for f in files:
            if f.parent.name != "images":
                continue
            s = size_of(f)
            if s and (f.parent not in best or s[0] * s[1] > best[f.parent][0]):
                best[f.parent] = (s[0] * s[1], f)
        return sorted(f for _, f in best.values())
    return files


def copy_atomic(src, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=f".{dst.name}.")
    with os.fdopen(fd, "wb") as f:
        if isinstance(src, Path):
            with open(src, "rb") as g:
                shutil.copyfileobj(g, f)
        else:
            f.write(src)
    os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
    os.replace(tmp, dst)


def licenses(pkg: str) -> str:
    p = Path("/usr/share/doc") / pkg / "copyright"
    if not p.is_file():
        return "unknown (no /usr/share/doc/%s/copyright)" % pkg
    text = p.read_text(errors="replace")
    found = []
    for m in re.finditer(r"^License:\s*(\S.*)$", text, re.M):
        lic = m.group(1).strip()
        if lic not in found:
            found.append(lic)
    return ", ".join(found) if found else "see /usr/share/doc/%s/copyright (not machine-readable)" % pkg


rows = []
for pkg in packages:
    if pkg not in installed:
        rows.append((pkg, "-", "not installed", 0, 0))
        continue
    version = subprocess.run(["dpkg-query", "-W", "-f=${Version}", pkg], capture_output=True, text=True).stdout
    dest = out / pkg
    n = skipped = 0
    if pkg == "openarena-081-textures":
        pk3s = [Path(n) for n in subprocess.run(["dpkg", "-L", pkg], capture_output=True, text=True).stdout.split("\n")
                if n.lower().endswith(".pk3")]
        for pk3 in pk3s:
            with zipfile.ZipFile(pk3) as z:
                for name in sorted(z.namelist()):
                    if not name.lower().endswith(SUFFIXES):
                        continue
                    data = z.read(name)
                    import io
                    s = size_of(io.BytesIO(data))
                    if s is None or min(s) < MIN_SIDE:
                        skipped += 1
                        continue
                    copy_atomic(data, dest / name)
                    n += 1
    else:
        files = choose(pkg, listed(pkg))
        root = Path(os.path.commonpath([str(f.parent) for f in files])) if files else Path("/")
        for f in files:
            s = size_of(f)
            if s is None or min(s) < MIN_SIDE:
                skipped += 1
                continue
            copy_atomic(f, dest / f.relative_to(root))
            n += 1
    rows.append((pkg, version, licenses(pkg), n, skipped))
    print(f"backgrounds.sh: {pkg}: {n} photos ({skipped} skipped: unreadable or shorter side < {MIN_SIDE} px)",
          file=sys.stderr)

lines = ["# Background photos", "",
         "Collected by `scripts/backgrounds.sh` from Debian packages. Each file keeps the license of its package, as",
         "declared in `/usr/share/doc/<package>/copyright` (read it for the per-file authors and terms).", "",
         "| package | version | licenses (Debian copyright file) | files | skipped |", "|---|---|---|---|---|"]
lines += [f"| {p} | {v} | {lic} | {n} | {s} |" for p, v, lic, n, s in rows]
lines += ["", f"Total: {sum(r[3] for r in rows)} files.", ""]
copy_atomic("\n".join(lines).encode(), out / "LICENSES.md")
print(f"backgrounds.sh: wrote {out / 'LICENSES.md'}", file=sys.stderr)
EOF
