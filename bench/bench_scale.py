"""Peak memory and time of the steps over all scans (align, pca, evaluate, synth) as the study
grows.

    python bench/bench_scale.py [--source OUT] [--sizes 50,400] [--work DIR] [--keep]
                                [--steps align,pca,evaluate,synth] [--memory-limit MB]
                                [--cpu-limit S] [--evaluate-opts "--folds 0 ..."]

A study of N faces is simulated from a finished build (default `build`, what `make all`
writes from sample_data): its registered faces, superimposed, are mixed at random (Dirichlet
weights over three of them), posed at random and jittered (0.1 mm); its warped textures are
mixed with the same weights, given a random colour balance and 0.5 % noise; each face keeps the
missing points and texels of the face it draws most from. That shares the registration work
(400 registrations would take an hour) without changing what is measured: align and pca see N
registered PLYs of the template's topology and N EXRs of the template's texture space. Each
step runs as its own process (`facecli align`, `pca`, `evaluate` (the model measures; the study
has no registrations to measure), `synth --random 5`) under a small launcher; its peak
resident memory is the kernel's (wait4 ru_maxrss), its time wall-clock and CPU. A step whose
memory passes --memory-limit (default 4 GB) or whose CPU time passes --cpu-limit (default
1 h) is stopped and reported so (and the steps after it at that N are not run).

Prints one row per N and step, then the checks of issue 10: peak at the largest N at most
1.5 GB and at most 1.5x the smallest N's, time growing no faster than k².
"""

import argparse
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
    aligned = from_paper_layout(align_shapes([m.vertices for m in meshes], valid)["aligned"].array())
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


# A small launcher runs each step: a child forked from this process would start from this
# process's high-water mark (the kernel copies it), and it polls the step's resident memory so
# that a step far over the limit is stopped before it takes the machine's memory.
_LAUNCH = """
import os, resource, signal, subprocess, sys, time
limit_kib, cpu = int(sys.argv[1]) * 1024, int(sys.argv[2])
resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 5))
p = subprocess.Popen(sys.argv[3:], stdout=subprocess.DEVNULL)
killed = ""
while True:
    pid, status, usage = os.wait4(p.pid, os.WNOHANG)
    if pid:
        break
    try:
        with open(f"/proc/{p.pid}/status") as f:
            rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    except (OSError, StopIteration):
        rss = 0
    if rss > limit_kib and not killed:
        killed = "memory"
        os.kill(p.pid, signal.SIGKILL)
    time.sleep(0.2)
code = os.waitstatus_to_exitcode(status)
print(code, usage.ru_utime + usage.ru_stime, usage.ru_maxrss, killed or ("cpu" if code in (-signal.SIGXCPU, -signal.SIGKILL) else ""))
"""


def run(cmd, memory_mb, cpu_s):
    """Run cmd in its own launcher; returns (wall s, CPU s, peak RSS MB, how it ended: "ok",
    "over N MB" (stopped), "CPU limit" or the error)."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", _LAUNCH, str(memory_mb), str(cpu_s), *cmd],
                         capture_output=True, text=True)
    wall = time.perf_counter() - t0
    code, cpu, kib, killed = (res.stdout.split() + [""])[:4]
    end = ("ok" if code == "0" else f"stopped over {memory_mb} MB" if killed == "memory"
           else f"stopped at the {cpu_s} s CPU limit" if killed == "cpu"
           else f"exit {code}: {res.stderr.strip().splitlines()[-1:] or ''}")
    return wall, float(cpu), int(kib) / 1024, end  # Linux: ru_maxrss in KiB


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--source", default="build", help="a finished build folder (make all)")
    ap.add_argument("--sizes", default="50,400", help="study sizes N, comma-separated")
    ap.add_argument("--work", help="folder for the simulated studies (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the simulated studies")
    ap.add_argument("--steps", default="align,pca,evaluate,synth",
                    help="the steps to measure, in order (each needs the ones before)")
    ap.add_argument("--memory-limit", type=int, default=4096, metavar="MB",
                    help="stop a step whose resident memory passes this")
    ap.add_argument("--cpu-limit", type=int, default=3600, metavar="S",
                    help="stop a step after this much CPU time")
    ap.add_argument("--evaluate-opts", default="",
                    help="options of `facecli evaluate` (e.g. \"--folds 0 --dense-modes 0\": the "
                         "exact computation)")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    wanted = args.steps.split(",")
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
            steps = {"align": [*facecli, "align", *regs, "--textures", str(study / "textures"),
                               "--template", str(Path(args.source, "template", "template.ply")),
                               "-q", "-o", str(study / "aligned.npz")],
                     "pca": [*facecli, "pca", str(study / "aligned.npz"), "-q",
                             "-o", str(study / "model.npz")],
                     "evaluate": [*facecli, "evaluate", str(study), "-q",
                                  "-o", str(study / "evaluation.json"),
                                  *args.evaluate_opts.split()],
                     "synth": [*facecli, "synth", str(study / "model.npz"), "--random", "5",
                               "-q", "-o", str(study / "synth" / "face.ply")]}
            for step in wanted:
                wall, cpu, peak, end = run(steps[step], args.memory_limit, args.cpu_limit)
                rows.append((n, step, wall, cpu, peak, end))
                print(f"{n:6d}  {step:8s} {wall:8.1f} {cpu:8.1f} {peak:9.0f}  {end}",
                      file=sys.stderr)
                if end != "ok":
                    break
            if not args.keep:
                for sub in ("registered", "textures"):
                    shutil.rmtree(study / sub, ignore_errors=True)
    finally:
        if not args.keep and not args.work:
            shutil.rmtree(work, ignore_errors=True)
    print(f"{'N':>6}  {'step':8s} {'wall s':>8} {'CPU s':>8} {'peak MB':>9}")
    for n, step, wall, cpu, peak, end in rows:
        print(f"{n:6d}  {step:8s} {wall:8.1f} {cpu:8.1f} {peak:9.0f}" +
              ("" if end == "ok" else f"  ({end})"))
    lo, hi = min(sizes), max(sizes)
    ok = True
    for step in wanted:
        a = next((r for r in rows if r[0] == lo and r[1] == step), None)
        b = next((r for r in rows if r[0] == hi and r[1] == step), None)
        if a is None or b is None or a[5] != "ok" or b[5] != "ok":
            ok = False
            print(f"{step}: not measured at both N = {lo} and N = {hi}: NOT MET")
            continue
        growth, k2 = b[3] / a[3], (hi / lo) ** 2  # CPU time: steadier than wall on a shared machine
        verdict = (b[4] <= 1536 and b[4] <= 1.5 * a[4] and growth <= k2)
        ok &= verdict
        print(f"{step}: peak {b[4]:.0f} MB at N = {hi} ({b[4] / a[4]:.2f}x N = {lo}; limits "
              f"1536 MB, 1.5x); CPU time {growth:.1f}x for {k2:.0f}x the Gram matrix: "
              f"{'ok' if verdict else 'NOT MET'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
