"""Peak memory and time of the steps over all scans (align, pca) as the study grows.

    python bench/bench_scale.py [--source OUT] [--sizes 50,400] [--work DIR] [--keep]

A study of N faces is simulated from a finished build (default `build`, what `make all`
writes from sample_data): its registered faces, superimposed, are mixed at random (Dirichlet
weights over three of them), posed at random and jittered (0.1 mm); its warped textures are
mixed with the same weights, given a random colour balance and 0.5 % noise; each face keeps the
missing points and texels of the face it draws most from. That shares the registration work
(400 registrations would take an hour) without changing what is measured: align and pca see N
registered PLYs of the template's topology and N EXRs of the template's texture space. Each
step runs as its own process (`facecli align`, `facecli pca`); its peak resident memory is the
kernel's (wait4 ru_maxrss), its time wall-clock and CPU.

Prints one row per N and step, then the checks of issue 10: peak at the largest N at most
1.5 GB and at most 1.5x the smallest N's, time growing no faster than k².
"""

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def simulate(source, n_faces, out, seed=0):
    """Write OUT/registered/NAME.ply and OUT/textures/NAME.exr for n_faces faces mixed from
    the build `source`."""
    from facecli.formats.build import Build
    from facecli.formats.images import read_image, write_image
    from facecli.formats.mesh import Mesh, read_mesh, write_ply
    from facecli.geometry.layout import from_paper_layout
    from facecli.stages.align import align_shapes

    src = Build(source)
    names = src.names("registered")
    meshes = [read_mesh(src.registered(n), no_texture=True) for n in names]
    k0, nv = len(meshes), len(meshes[0].vertices)
    valid = np.stack([m.props["valid"] > 0 for m in meshes])
    aligned = from_paper_layout(align_shapes([m.vertices for m in meshes], valid)["aligned"].read())
    images = np.stack([read_image(src.texture(n)) for n in names])  # (k0, H, W, 4) linear
    rng = np.random.default_rng(seed)
    faces = meshes[0].faces
    for j in range(n_faces):
        pick = rng.choice(k0, 3, replace=False)
        w = rng.dirichlet(np.ones(3))
        top = pick[np.argmax(w)]
        shape = np.einsum("i,inc->nc", w, aligned[pick]) + rng.normal(0, 0.1, (nv, 3))
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        R = q * np.sign(np.linalg.det(q))
        angle = rng.normal(0, 0.15)  # small random turn about a random axis, random shift
        axis = R[:, 0]
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rot = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
        shape = shape @ rot.T + rng.normal(0, 10, 3)
        name = f"sim{j:05d}"
        write_ply(Path(out, "registered", f"{name}.ply"),
                  Mesh(shape, faces, None, None, {"valid": valid[top].astype(np.uint8)}))
        rgb = np.einsum("i,ihwc->hwc", w, images[pick, :, :, :3])
        rgb = rgb * rng.uniform(0.85, 1.15, 3) + rng.uniform(-0.03, 0.03, 3)
        rgb = np.clip(rgb + rng.normal(0, 0.005, rgb.shape), 0.0, 1.0)
        write_image(Path(out, "textures", f"{name}.exr"),
                    np.dstack([rgb, images[top, :, :, 3]]).astype(np.float32))


def run(cmd):
    """Run cmd; returns (wall s, CPU s, peak RSS MB) of that one process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read()
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode:
        raise SystemExit(f"{' '.join(map(str, cmd[:4]))} …: exit {p.returncode}\n{err}")
    return wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024  # Linux: ru_maxrss in KiB


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--source", default="build", help="a finished build folder (make all)")
    ap.add_argument("--sizes", default="50,400", help="study sizes N, comma-separated")
    ap.add_argument("--work", help="folder for the simulated studies (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the simulated studies")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    if not Path(args.source, "registered").is_dir() or not Path(args.source, "textures").is_dir():
        raise SystemExit(f"{args.source}: not a finished build (run `make all` first, or name "
                         "one with --source)")
    work = Path(args.work or tempfile.mkdtemp(prefix="facecli-bench-scale-"))
    facecli = [sys.executable, "-m", "facecli"]
    rows = []
    try:
        for n in sizes:
            study = work / f"n{n}"
            t0 = time.perf_counter()
            if not (study / "registered").is_dir() or \
                    len(list((study / "registered").glob("*.ply"))) != n:
                shutil.rmtree(study, ignore_errors=True)
                simulate(args.source, n, study)
            print(f"N = {n}: simulated in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
            regs = sorted(str(p) for p in (study / "registered").glob("*.ply"))
            steps = [("align", [*facecli, "align", *regs, "--textures", str(study / "textures"),
                                "--template", str(Path(args.source, "template", "template.ply")),
                                "-q", "-o", str(study / "aligned.npz")]),
                     ("pca", [*facecli, "pca", str(study / "aligned.npz"), "-q",
                              "-o", str(study / "model.npz")])]
            for step, cmd in steps:
                wall, cpu, peak = run(cmd)
                rows.append((n, step, wall, cpu, peak))
                print(f"{n:6d}  {step:6s} {wall:8.1f} {cpu:8.1f} {peak:9.0f}", file=sys.stderr)
            if not args.keep:
                for sub in ("registered", "textures"):
                    shutil.rmtree(study / sub, ignore_errors=True)
    finally:
        if not args.keep and not args.work:
            shutil.rmtree(work, ignore_errors=True)
    print(f"{'N':>6}  {'step':6s} {'wall s':>8} {'CPU s':>8} {'peak MB':>9}")
    for n, step, wall, cpu, peak in rows:
        print(f"{n:6d}  {step:6s} {wall:8.1f} {cpu:8.1f} {peak:9.0f}")
    lo, hi = min(sizes), max(sizes)
    ok = True
    for step in ("align", "pca"):
        a = next(r for r in rows if r[0] == lo and r[1] == step)
        b = next(r for r in rows if r[0] == hi and r[1] == step)
        growth, k2 = b[3] / a[3], (hi / lo) ** 2  # CPU time: steadier than wall on a shared machine
        verdict = (b[4] <= 1536 and b[4] <= 1.5 * a[4] and growth <= k2)
        ok &= verdict
        print(f"{step}: peak {b[4]:.0f} MB at N = {hi} ({b[4] / a[4]:.2f}x N = {lo}; limits "
              f"1536 MB, 1.5x); CPU time {growth:.1f}x for {k2:.0f}x the Gram matrix: "
              f"{'ok' if verdict else 'NOT MET'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
