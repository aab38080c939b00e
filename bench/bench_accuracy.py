"""`make bench`'s accuracy report: true correspondence and landmark errors of finished builds,
one row per build, so that every method and default is judged on both development
populations (docs/accuracy.md).

    .venv/bin/python bench/bench_accuracy.py --build DATA OUT [--build DATA OUT …]
        [--sfm FOLDER] [--json]

Each build is a `make all` of a dataset with ground truth (DATA/gt). The correspondence figures
are `facecli evaluate`'s (OUT/evaluation.json, registration.ground_truth: the mean over every
counted template point of every scan but the template's, its p95, the worst scan's mean); the
landmark figures compare OUT/landmarks/NAME.json (every scan but the template) with the
simulator's exact landmarks, split by their source (manual: the annotation file's, snapped;
auto: landmark-auto's): mean, largest, and the share over 5 mm.

`--sfm FOLDER` adds the second population: FOLDER/data, a dataset of `facecli simulate
--population sfm -n 12 --seed 2024` (simulated when missing), and FOLDER/build, its `make all`
(built when missing, with one job: about 5 minutes on this machine).
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SFM_DATASET = ("-n", "12", "--seed", "2024")  # docs/accuracy.md's measurements


def landmark_errors(data, out, template):
    """{"manual"|"auto": [errors mm]} of OUT/landmarks/NAME.json against DATA/gt's exact
    landmarks, every scan but the template."""
    from facecli.synthetic.groundtruth import load_gt, sidecar_path

    found = {"manual": [], "auto": []}
    for path in sorted((out / "landmarks").glob("*.json")):
        if path.stem == template:
            continue
        lm = json.loads(path.read_text())
        gt = load_gt(sidecar_path(data, path.stem), required=("landmarks_gt_posed",))
        err = np.linalg.norm(np.asarray(lm["points"]) - gt["landmarks_gt_posed"], axis=1)
        found["auto" if lm.get("source") == "auto" else "manual"] += err.tolist()
    return found


def accuracy(data, out):
    """One row (dict) of the report for the build `out` of dataset `data`."""
    ev = json.loads((out / "evaluation.json").read_text())["registration"]
    gt = ev.get("ground_truth")
    if not gt:
        raise SystemExit(f"bench_accuracy: {out}/evaluation.json has no ground truth "
                         f"({ev.get('note')}); is {data}/gt there?")
    row = {"data": str(data), "scans": len(ev["scans"]), "template": ev["template"],
           "mean": gt["mean"], "p95": gt["p95"], "worst_scan_mean": gt["worst_scan_mean"]}
    for kind, err in landmark_errors(data, out, ev["template"]).items():
        if err:
            e = np.asarray(err)
            row[kind] = {"count": len(e), "mean": float(e.mean()), "max": float(e.max()),
                         "over_5mm": float((e > 5).mean())}
    return row


def ensure_build(data, out):
    """`make all` of `data` into `out` when its evaluation.json is missing; (data, out)."""
    if not (out / "evaluation.json").exists():
        subprocess.run(["make", "all", f"DATA={data}", f"OUT={out}"], check=True, cwd=ROOT)
    return data, out


def ensure_sfm(folder):
    """(data, out) of the second population's bench build under `folder`, made when missing."""
    data = folder / "data"
    if not (data / "template.txt").exists():
        subprocess.run([sys.executable, "-m", "facecli", "simulate", data, "--population", "sfm",
                        *SFM_DATASET, "-q"], check=True, cwd=ROOT)
    return ensure_build(data, folder / "build")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", nargs=2, action="append", default=[], metavar=("DATA", "OUT"))
    ap.add_argument("--sfm", type=Path, help="the second population's bench folder")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON too")
    a = ap.parse_args()
    builds = [ensure_build(Path(d).resolve(), Path(o).resolve()) for d, o in a.build]
    labels = [Path(d).name for d, _ in a.build]
    if a.sfm is not None:
        builds.append(ensure_sfm(a.sfm.resolve()))
        labels.append("sfm (--population sfm)")
    rows = [{"label": label, **accuracy(d, o)} for label, (d, o) in zip(labels, builds)]
    print("accuracy against ground truth (true correspondence: mm over the pruned template, "
          "every scan but the template; landmarks: every scan but the template)\n")
    print(f"| {'dataset':<28} | scans | mean mm | p95 mm | worst scan | manual lm mean / max "
          f"| auto lm mean / max / > 5 mm |")
    print(f"|{'-' * 30}|-------|---------|--------|------------|----------------------"
          f"|-----------------------------|")
    for r in rows:
        m, au = r.get("manual"), r.get("auto")
        man = f"{m['mean']:.2f} / {m['max']:.2f}" if m else "-"
        aut = f"{au['mean']:.2f} / {au['max']:.2f} / {au['over_5mm']:.1%}" if au else "-"
        print(f"| {r['label']:<28} | {r['scans']:>5} | {r['mean']:>7.3f} | "
              f"{r['p95']:>6.2f} | {r['worst_scan_mean']:>10.2f} | {man:<20} | {aut:<27} |")
    if a.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
