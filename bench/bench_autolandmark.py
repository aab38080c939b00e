"""landmark-auto in process: its automatic landmarks' true error and its CPU time per step, on
datasets with ground truth and only the template annotated (docs/accuracy.md).

    .venv/bin/python bench/bench_autolandmark.py --set DATA PREP [--set DATA PREP …]
        [--scans N] [--json FILE]

PREP holds what make would give landmark-auto for DATA: PREP/clean/NAME.ply (`facecli clean`
of every scan), PREP/landmarks/TEMPLATE.json (`facecli annotate-import` of the template's
landmark file), PREP/prior.json (`facecli landmark-prior` over the template alone) and, for raw
scans, PREP/segments/NAME.ply (`facecli segment` without --landmarks: landmark-auto then works
on the cut, as `make all` passes `--segment`). Every scan but the template is landmarked as
`facecli landmark-auto` does (stages.autolandmark.find_landmarks, the same arguments) and its
nine landmarks compared with DATA/gt/NAME_gt.npz's `landmarks_gt_posed`. Prints per scan the
mean error, the worst landmark and the CPU seconds (time.process_time), then per set the mean,
max, share over 5 mm, the mean per landmark, the Spearman correlation of confidence and error
and the median CPU seconds per step.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as landmark-auto's process runs (facecli.blas)

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def landmark_set(data, prep, scans=None):
    """One set's rows: [{name, errors (9,), confidence (9,), cpu, timings}] over its scans."""
    from facecli.cli.auto import _texture
    from facecli.cli.files import cut_by_segment, read_scan
    from facecli.formats.prior import read_prior
    from facecli.stages import autolandmark as al
    from facecli.synthetic.groundtruth import load_gt, sidecar_path

    prep, data = Path(prep), Path(data)
    template = json.loads((prep / "prior.json").read_text())["scans"][0]
    tmesh = read_scan(prep / "clean" / f"{template}.ply")
    labels = tmesh.props.get("boundary")
    prior = read_prior(prep / "prior.json", len(tmesh.faces))
    tcolour = al.vertex_colours(tmesh, _texture(tmesh))
    rows = []
    names = sorted(p.stem for p in (prep / "clean").glob("*.ply") if p.stem != template)
    for name in names[:scans]:
        target = read_scan(prep / "clean" / f"{name}.ply")
        seg = prep / "segments" / f"{name}.ply"
        if seg.exists():
            target, _ = cut_by_segment(prep / "clean" / f"{name}.ply", target, seg)
        colour = al.colour_at(target, _texture(target))
        both = tcolour is not None and colour is not None
        start = time.process_time()
        try:
            out = al.find_landmarks(tmesh.vertices, tmesh.faces, prior["triangle"],
                                    prior["barycentric"], target, tcolour if both else None,
                                    colour if both else None,
                                    None if labels is None else labels.astype("int8"),
                                    prior["use"], None, al.PASSES, al.REFINE)
        except ValueError as e:
            print(f"  {name}: refused ({e})", flush=True)
            continue
        cpu = time.process_time() - start
        truth = load_gt(sidecar_path(data, name), required=("landmarks_gt_posed",))
        err = np.linalg.norm(out["points"] - truth["landmarks_gt_posed"], axis=1)
        rows.append({"name": name, "errors": err.tolist(),
                     "confidence": out["confidence"].tolist(), "cpu": cpu,
                     "timings": out["timings"]})
        worst = int(err.argmax())
        print(f"  {name}: mean {err.mean():.2f} mm, worst {LANDMARKS[worst]} {err[worst]:.2f} mm, "
              f"{cpu:.2f} s CPU", flush=True)
    return rows


def spearman(a, b):
    """Spearman's rank correlation of a (p,) and b (p,) (no ties expected)."""
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def summary(rows):
    """The set's figures (dict) from landmark_set's rows."""
    E = np.asarray([r["errors"] for r in rows])
    C = np.asarray([r["confidence"] for r in rows])
    steps = {}
    for r in rows:
        for k, v in r["timings"].items():
            steps.setdefault(k, []).append(v)
    return {"scans": len(rows), "mean": float(E.mean()), "max": float(E.max()),
            "over_5mm": float((E > 5).mean()),
            "per_landmark": dict(zip(LANDMARKS, E.mean(0).round(3).tolist())),
            "spearman": spearman(C.ravel(), E.ravel()),
            "cpu_median": float(np.median([r["cpu"] for r in rows])),
            "cpu_mean": float(np.mean([r["cpu"] for r in rows])),
            "steps_median": {k: float(np.median(v)) for k, v in steps.items()}}


def main(argv=None):
    global LANDMARKS
    from facecli.formats.landmarks import LANDMARK_NAMES

    LANDMARKS = list(LANDMARK_NAMES)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", nargs=2, action="append", metavar=("DATA", "PREP"), required=True)
    ap.add_argument("--scans", type=int, help="only the first N scans of each set (by name)")
    ap.add_argument("--json", type=Path, help="write every row and summary here")
    ap.add_argument("-D", dest="constants", action="append", default=[], metavar="MODULE.NAME=V",
                    help="set a module constant of facecli.stages first (a study: e.g. "
                         "-D autolandmark.PASSES=1)")
    args = ap.parse_args(argv)
    import importlib

    for c in args.constants:
        name, value = c.split("=", 1)
        module, attr = name.rsplit(".", 1)
        setattr(importlib.import_module(f"facecli.stages.{module}"), attr, json.loads(value))
    report = {}
    for data, prep in args.set:
        print(f"{prep} ({data}):", flush=True)
        rows = landmark_set(data, prep, args.scans)
        s = summary(rows)
        report[prep] = {"rows": rows, "summary": s}
        print(f"  => {s['scans']} scans: mean {s['mean']:.3f} mm, max {s['max']:.2f} mm, "
              f"{100 * s['over_5mm']:.1f} % > 5 mm, Spearman(confidence, error) "
              f"{s['spearman']:.2f}; CPU median {s['cpu_median']:.2f} s "
              f"(mean {s['cpu_mean']:.2f})", flush=True)
        print("     per landmark: " + ", ".join(f"{k} {v:.2f}" for k, v in s["per_landmark"].items()))
        print("     steps (median s): " + ", ".join(f"{k} {v:.2f}"
                                                    for k, v in s["steps_median"].items()))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


LANDMARKS = []

if __name__ == "__main__":
    main()
