"""Registration variants against ground truth, on a finished `make all` build (what each option
gives for the dense correspondence error; docs/accuracy.md has the numbers).

    .venv/bin/python bench/registration_study.py --data DATA --out OUT [--refine 20,40]
        [--consensus-rounds 2] [--oracle]

For every variant: the true correspondence error over the pruned template (mean over every
counted point of every scan but the template's, and the range of the per-scan means), the
share of flipped triangles and the CPU seconds per registration. Variants:
- `refine N`: register --refine N (make all's default is 20);
- `consensus round r`: the template's landmarks replaced by the mean of where the previous
  round's registrations put every scan's manual landmarks on the template (the template's own
  included), then every scan registered again with --refine N;
- `--oracle`: the template's landmarks replaced by the simulator's exact ones (a bound, not a
  method: no real dataset has them).
Reads DATA/gt (facecli.synthetic.groundtruth); writes nothing.
"""

import argparse
import time
from pathlib import Path

import numpy as np

from facecli.cli.files import read_landmark_json
from facecli.evaluate.registration import mesh_uniformity
from facecli.formats.mesh import read_mesh
from facecli.geometry.closest import closest_points, interpolate
from facecli.stages.autolandmark import locate
from facecli.stages.register import register
from facecli.synthetic.groundtruth import correspondence_error, load_gt, sidecar_path


def load(data, out):
    """Template name, {NAME: (cleaned Mesh, landmark points (9, 3), gt sidecar)}, pruned indices."""
    names = sorted(p.stem for p in (out / "clean").glob("*.ply"))
    t = data / "template.txt"
    tname = t.read_text().strip() if t.exists() else names[0]
    scans = {n: (read_mesh(out / "clean" / f"{n}.ply", no_texture=True),
                 read_landmark_json(out / "landmarks" / f"{n}.json")["points"],
                 load_gt(sidecar_path(data, n))) for n in names}
    keep = read_mesh(out / "template" / "template.ply", no_texture=True).props["full_index"]
    return tname, scans, keep.astype(np.int64)


def run(tname, scans, keep, template_landmarks, refine):
    """Register the template onto every other scan; the error report and the registrations."""
    T = scans[tname][0]
    labels = T.props["boundary"].astype(np.int8)
    regs, errors, means, flipped = {}, [], [], []
    start = time.process_time()
    for n, (mesh, points, gt) in scans.items():
        if n == tname:
            continue
        reg = register(T.vertices, T.faces, template_landmarks, mesh, points, refine=refine,
                       template_labels=labels)
        regs[n] = reg["vertices"]
        e, c = correspondence_error(T.vertices[keep], reg["vertices"][keep], scans[tname][2], gt)
        errors.append(e[c])
        means.append(e[c].mean())
        flipped.append(mesh_uniformity(T.vertices, reg["vertices"], T.faces, reg["valid"])["flipped_share"])
    cpu = (time.process_time() - start) / len(regs)
    return {"mean": float(np.concatenate(errors).mean()), "lo": min(means), "hi": max(means),
            "flipped": max(flipped), "cpu": cpu}, regs


def consensus(tname, scans, regs):
    """The template's landmarks as the mean of where every registration puts its scan's manual
    landmarks on the template (the template's own included), snapped onto it: (9, 3)."""
    T = scans[tname][0]
    located = [scans[tname][1]]
    for n, V in regs.items():
        tri, bary, _ = locate(V, T.faces, scans[n][1])
        located.append(interpolate(T.vertices, T.faces, tri, bary))
    return closest_points(T.vertices, T.faces, np.mean(located, axis=0))[2]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True, help="a finished make all build of DATA")
    ap.add_argument("--refine", default="20,40", help="comma-separated iteration counts")
    ap.add_argument("--consensus-rounds", type=int, default=0)
    ap.add_argument("--oracle", action="store_true")
    args = ap.parse_args()
    tname, scans, keep = load(args.data, args.out)
    truth = scans[tname][2]["landmarks_gt_posed"] if "landmarks_gt_posed" in scans[tname][2] else None

    def show(label, rep, landmarks=None):
        off = "" if landmarks is None or truth is None else \
            f", template landmarks {np.linalg.norm(landmarks - truth, axis=1).mean():.2f} mm off"
        print(f"{label}: {rep['mean']:.3f} mm (per scan {rep['lo']:.2f}-{rep['hi']:.2f}), "
              f"flipped <= {100 * rep['flipped']:.3f} %, {rep['cpu']:.1f} s CPU per scan{off}",
              flush=True)

    for refine in (int(r) for r in args.refine.split(",")):
        landmarks = scans[tname][1]
        rep, regs = run(tname, scans, keep, landmarks, refine)
        show(f"refine {refine}", rep, landmarks)
        for r in range(args.consensus_rounds):
            landmarks = consensus(tname, scans, regs)
            rep, regs = run(tname, scans, keep, landmarks, refine)
            show(f"refine {refine}, consensus round {r + 1}", rep, landmarks)
        if args.oracle and truth is not None:
            show(f"refine {refine}, exact template landmarks (oracle)",
                 run(tname, scans, keep, truth, refine)[0], truth)


if __name__ == "__main__":
    main()
