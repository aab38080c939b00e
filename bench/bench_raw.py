"""Raw head-and-shoulders scans against the same faces cropped (issue 22's criteria), through
`make all`.

    bench/bench_raw.py --out DIR [--scans 5] [--vertices 30000] [--seed 11] [VAR=VALUE ...]

Simulates one dataset twice with the same seed — the cropped scans (`facecli simulate`, every
scan annotated) and the raw busts (`simulate --raw`: the template stays the cropped, annotated
scan, the others are busts without a landmark file) — and a third: the raw busts with
landmark files, the cropped scans' manual landmarks carried into each bust's pose (the same
subject, so the same annotator's points) and snapped onto it. Builds all three with `make all`
(-j2) and prints per build the true correspondence error (evaluation.json), the automatic
landmarks' error against the truth, the segments' face IoU and the share of the true face
near a landmark labelled otherwise (evaluation.json's segmentation block), and the build's
CPU (user + system of every process make ran), with the ratios the issue bounds: raw
template-only against the cropped build within 7 %, raw annotated within 5 % and 2× the CPU.
"""

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_accuracy import accuracy  # noqa: E402  (bench/ is the script's folder)

from facecli.formats.landmarks import LANDMARK_NAMES, write_pp  # noqa: E402
from facecli.formats.mesh import read_mesh  # noqa: E402
from facecli.geometry.closest import closest_points  # noqa: E402
from facecli.synthetic.groundtruth import load_gt, sidecar_path  # noqa: E402


def simulate(folder, args, raw):
    if not (folder / "scans").is_dir():
        cmd = [sys.executable, "-m", "facecli", "simulate", str(folder), "-n", str(args.scans),
               "--vertices", str(args.vertices), "--seed", str(args.seed), "-q"]
        subprocess.run(cmd + (["--raw"] if raw else []), check=True, cwd=ROOT)


def annotate_raw(raw, cropped, dst):
    """dst: the raw dataset with a landmark file per bust: the cropped scan's manual landmarks
    of the same subject, moved from the cropped scan's pose into the bust's and snapped onto
    it. Returns the names of the busts."""
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(raw, dst)
    busts = []
    for p in sorted((dst / "scans").iterdir()):
        name = p.stem
        if p.suffix not in (".ply", ".obj") or (dst / "landmarks" / f"{name}.pp").exists():
            continue
        c, r = load_gt(sidecar_path(cropped, name), required=()), load_gt(sidecar_path(raw, name), required=())
        canon = (c["landmarks_manual_posed"] - c["t"]) @ c["R"]
        truth = (c["landmarks_gt_posed"] - c["t"]) @ c["R"]
        # the same subject: the canonical true landmarks agree (else this is not the same face)
        assert np.abs(truth - (r["landmarks_gt_posed"] - r["t"]) @ r["R"]).max() < 1e-6, name
        bust = read_mesh(p, no_texture=True)
        snapped = closest_points(bust.vertices, bust.faces, canon @ r["R"].T + r["t"])[2]
        write_pp(dst / "landmarks" / f"{name}.pp", LANDMARK_NAMES, snapped)
        busts.append(name)
    return busts


def build(data, out, log, variables=()):
    """make all DATA OUT (-j2) VARIABLES from nothing: (CPU s of every process, wall s)."""
    if out.exists():
        shutil.rmtree(out)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    with open(log, "w") as f:
        res = subprocess.run(["make", "-j2", "all", f"DATA={data}", f"OUT={out}", *variables],
                             cwd=ROOT,
                             stdout=f, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        sys.exit(f"bench_raw: make all DATA={data} failed (exit {res.returncode}); see {log}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return cpu, wall


def measures(data, out):
    """{correspondence (mean, p95), landmarks (mean, share > 5 mm, their source: manual or
    auto), segmentation} of a build: bench_accuracy's row and evaluation.json's segments."""
    row = accuracy(data, out)
    source = "auto" if "auto" in row else "manual"
    ev = json.loads((out / "evaluation.json").read_text())
    return {"mean": row["mean"], "p95": row["p95"], "lm_mean": row[source]["mean"],
            "lm_over5": row[source]["over_5mm"], "lm_source": source,
            "segmentation": ev.get("segmentation")}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder of the datasets and builds")
    ap.add_argument("--scans", type=int, default=5, help="scans per dataset, the template included")
    ap.add_argument("--vertices", type=int, default=30000)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("variables", nargs="*", metavar="VAR=VALUE",
                    help="make variables of every build (e.g. CLEAN_OPTS=...)")
    args = ap.parse_args()
    root = args.out.resolve()
    root.mkdir(parents=True, exist_ok=True)
    cropped, raw = root / "cropped-data", root / "raw-data"
    simulate(cropped, args, raw=False)
    simulate(raw, args, raw=True)
    busts = annotate_raw(raw, cropped, root / "raw-annotated-data")
    rows = {}
    for label, data in (("cropped, every scan annotated", cropped),
                        ("raw, every scan annotated", root / "raw-annotated-data"),
                        ("raw, only the template annotated", raw)):
        out = root / f"{data.name.removesuffix('-data')}-build"
        cpu, wall = build(data, out, root / f"{out.name}.log", args.variables)
        rows[label] = measures(data, out) | {"cpu": cpu, "wall": wall}
    base = rows["cropped, every scan annotated"]
    print(f"raw busts against the same faces cropped: {len(busts)} busts + the cropped template, "
          f"{args.vertices} vertices, seed {args.seed}; make all -j2 {' '.join(args.variables)} "
          "from nothing")
    print(f"{'build':<34} {'corr. mm':>8} {'p95':>5} {'ratio':>6} {'landmarks mm':>12} {'>5 mm':>6} "
          f"{'face IoU (min)':>15} {'near lm':>8} {'CPU s':>6} {'ratio':>6}")
    for label, r in rows.items():
        seg = r["segmentation"]
        iou = f"{seg['face_iou']['mean']:.3f} ({seg['face_iou']['min']:.3f})" if seg else "–"
        near = f"{100 * seg['near_landmarks_not_face']['max']:.2f}%" if seg else "–"
        print(f"{label:<34} {r['mean']:>8.3f} {r['p95']:>5.2f} {r['mean'] / base['mean']:>6.3f} "
              f"{r['lm_mean']:>8.2f} {r['lm_source'][:4]:<4}{100 * r['lm_over5']:>5.1f}% "
              f"{iou:>15} {near:>8} {r['cpu']:>6.0f} {r['cpu'] / base['cpu']:>6.2f}")
    print("issue 22's bounds: raw template-only correspondence ratio <= 1.07, landmarks <= 2.0 mm "
          "and <= 2 % over 5 mm, face IoU >= 0.95 (each >= 0.90), near lm (the most of the true "
          "face within 15 mm of a landmark labelled otherwise, any bust) 0; raw annotated "
          "correspondence ratio <= 1.05 and CPU ratio <= 2")


if __name__ == "__main__":
    main()
