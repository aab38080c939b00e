"""Measure clean and texwarp at the documented input limits (docs/formats.md, "Limits"):
a 5 M-vertex ASCII PLY, and a scan with a 16384 × 16384 texture.

    .venv/bin/python bench/bench_limits.py [WORKDIR] [--only ascii|texture]

Writes the inputs into WORKDIR (default: a temporary folder; ~1.5 GB), runs each command
under /usr/bin/time -v and prints wall time and peak memory (maximum resident set size).
Too slow for the test suite (minutes); tests/test_hostile_scans.py checks the same code paths
on small inputs.
"""

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FACECLI = [sys.executable, "-m", "facecli"]


def grid_patch(nx, ny):
    """A cylinder-like patch (nx × ny vertices, ~0.05 mm spacing at 5 M) with uv in [0, 1]."""
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    theta = (u - 0.5) * 2.0
    V = np.c_[80 * np.sin(theta).ravel(), (v.ravel() - 0.5) * 80, 80 * np.cos(theta).ravel() - 60]
    i = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    return V, F, np.c_[u.ravel(), v.ravel()]


def write_ascii_ply(path, V, F, uv, texture):
    """ASCII PLY, written in blocks (numpy formatting, no per-row Python)."""
    head = ["ply", "format ascii 1.0", f"comment TextureFile {texture}", f"element vertex {len(V)}",
            "property float x", "property float y", "property float z", "property float s",
            "property float t", f"element face {len(F)}", "property list uchar int vertex_indices",
            "end_header"]
    with open(path, "w") as f:
        f.write("\n".join(head) + "\n")
        rows = np.c_[V, uv]
        for k in range(0, len(rows), 500_000):
            np.savetxt(f, rows[k:k + 500_000], fmt="%.5f")
        for k in range(0, len(F), 1_000_000):
            np.savetxt(f, np.c_[np.full(len(F[k:k + 1_000_000]), 3), F[k:k + 1_000_000]], fmt="%d")


def write_texture(path, width, height):
    """A smooth 8-bit RGB gradient texture (a small PNG of a huge image), written in bands."""
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(width, height, 3, oiio.UINT8))
    x = np.linspace(0, 255, width).astype(np.uint8)
    for y0 in range(0, height, 1024):
        y1 = min(height, y0 + 1024)
        band = np.empty((y1 - y0, width, 3), np.uint8)
        band[:, :, 0] = x
        band[:, :, 1] = (np.arange(y0, y1) * 255 // max(1, height - 1)).astype(np.uint8)[:, None]
        band[:, :, 2] = 128
        out.write_scanlines(y0, y1, 0, band)
    out.close()


def measure(args, label):
    """Run a facecli command under /usr/bin/time -v; print and return (seconds, peak GB)."""
    t = time.time()
    res = subprocess.run(["/usr/bin/time", "-v", *FACECLI, *map(str, args)], cwd=ROOT,
                         capture_output=True, text=True)
    wall = time.time() - t
    peak = re.search(r"Maximum resident set size \(kbytes\): (\d+)", res.stderr)
    gb = int(peak.group(1)) / 2**20 if peak else float("nan")
    status = "ok" if res.returncode == 0 else f"exit {res.returncode}: {res.stderr.splitlines()[0]}"
    print(f"{label:48s} {wall:7.1f} s  peak {gb:5.2f} GB  {status}", flush=True)
    return wall, gb


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    only = sys.argv[sys.argv.index("--only") + 1] if "--only" in sys.argv else None
    work = Path(args[0]) if args else Path(tempfile.mkdtemp(prefix="facecli-limits-"))
    work.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT))
    if only in (None, "ascii"):
        V, F, uv = grid_patch(2500, 2000)  # 5 000 000 vertices, 9 991 002 faces
        scan = work / "big_ascii.ply"
        if not scan.exists():
            write_texture(work / "big_ascii.png", 1024, 1024)
            write_ascii_ply(scan, V, F, uv, "big_ascii.png")
        print(f"{scan.name}: {len(V)} vertices, {len(F)} faces, {scan.stat().st_size / 1e6:.0f} MB")
        measure(["clean", scan, "-o", work / "out" / "big_ascii.ply"], "clean 5 M-vertex ASCII PLY")
    if only in (None, "texture"):
        V, F, uv = grid_patch(250, 200)
        from facecli.formats.mesh import Mesh, write_ply

        scan = work / "big_texture.ply"
        if not scan.exists():
            write_texture(work / "big_texture.png", 16384, 16384)
            write_ply(scan, Mesh(V, F, uv), texture_name="big_texture.png")
            L = V[[int(np.argmin(((uv - t) ** 2).sum(1))) for t in
                   [[0.5, 0.1], [0.3, 0.3], [0.7, 0.3], [0.5, 0.5], [0.2, 0.7], [0.4, 0.7],
                    [0.5, 0.75], [0.6, 0.7], [0.8, 0.7]]]]
            (work / "big_texture.csv").write_text("\n".join(",".join(f"{c:.6f}" for c in p)
                                                            for p in L) + "\n")
        out = work / "out"
        measure(["clean", scan, "-o", out / "big_texture.ply"], "clean with a 16384² texture")
        subprocess.run([*FACECLI, "annotate-import", work / "big_texture.csv", "--mesh",
                        out / "big_texture.ply", "-o", out / "big_texture.json", "-q"],
                       cwd=ROOT, check=True)
        clean = out / "big_texture.ply"
        measure(["texwarp", clean, out / "big_texture.json", "--template", clean, "--registered",
                 clean, "--size", "800x400", "-o", out / "big_texture.exr"],
                "texwarp a 16384² texture (dense, 800x400)")


if __name__ == "__main__":
    main()
