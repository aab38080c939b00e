"""Benchmark: `facecli complete`, time per face, and its accuracy and calibration on faces left
out of the model.

    .venv/bin/python bench/bench_complete.py [--faces 60] [--held 10] [--step 3.0]

Simulated faces in dense correspondence (facecli.synthetic.population: the simulator's subjects
on one canonical grid, `--step` mm apart, 0.2 mm of noise per coordinate). For each of `--held`
faces: the shape model of the other faces (as `facecli pca` builds it, with its leave-one-out
residual), then that face completed in a random rigid pose with (a) every point within 25 mm of
the nose tip removed, (b) half the face missing (x beyond the nose tip), (c) only its nine
landmarks (0.5 mm noise given). Printed per scenario: RMS 3-D error of the predicted (not
observed) points, their RMS sd, the calibration ratio (squared error / sd², summed over every
predicted point of every face: 1 is calibrated), the observed points' movement (RMS, the
largest over the faces), and the median time of the completion (library call, one process); one
`facecli complete` process on the first face gives the command's wall time (imports, files).
From bench/bench.py: `from bench_complete import time_complete` (with bench/ on sys.path).

    .venv/bin/python bench/bench_complete.py --build OUT

measures the same on a pipeline build instead (OUT/aligned.npz, OUT/template/template.json):
each aligned face left out of a shape model of the others (pca's, with its residual), completed
from its valid points outside 25 mm of its nose tip, from the valid points on one side of the
nose tip, and from its nine landmarks where the template's landmark triangles put them on it;
the error counted over the left-out points that its registration had as valid (the
registration is the truth here).

    .venv/bin/python bench/bench_complete.py --fit OUT/model.npz SCAN [SCAN …] [--data DATA]

times `facecli fit` instead: one process per scan (imports, files, texture and figure
included), its wall time and CPU time (user + system), with the median over the scans. With
`--data DATA` (OUT a build of DATA, each SCAN one of DATA's scans) the same scan's per-scan
chain of `make all` is timed beside it (bench/bench.py's chain: the plan's per-scan stages as
whole processes), and fit / chain is the ratio of their CPU times (the issue's bound: fit
costs no more than the chain), twice: fit against the chain of a scan without a landmark file
(landmark-auto from the template's landmarks), then `fit --landmarks` (the scan's landmark
file in DATA) against the chain from that landmark file.
"""

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _rotation(rng, deg=20.0):
    from facecli.completion import _rotation as rodrigues

    return rodrigues(np.radians(rng.uniform(-deg, deg, 3)))


def time_complete(faces=60, held=10, step=3.0, seed=7):
    """Rows (scenario, rms mm, sd rms mm, ratio, moved mm, median s) and the facts (dict)."""
    from facecli.completion import complete
    from facecli.geometry.layout import to_paper_layout
    from facecli.model import AppearanceModel, build_shape_model
    from facecli.synthetic.population import face_population

    pop = face_population(faces, seed=seed, step=step)
    X, F = pop["points"], pop["faces"]
    k, n = X.shape[:2]
    L = np.zeros((9, n))
    L[np.arange(9), pop["landmark_vertex"]] = 1.0
    acc = {s: {"e2": 0.0, "sd2": 0.0, "count": 0, "moved": 0.0, "t": []}
           for s in ("nose removed", "half face", "landmarks only")}
    t_build = []
    for i in range(held):
        t = time.perf_counter()
        shape = build_shape_model(to_paper_layout(np.delete(X, i, 0)), np.zeros((k - 1, n), bool))
        t_build.append(time.perf_counter() - t)
        rng = np.random.default_rng([seed, i])
        face = X[i] @ _rotation(rng).T + rng.uniform(-50, 50, 3)
        nose = X[i][pop["nose_tip"]]
        cases = {"nose removed": (np.linalg.norm(X[i] - nose, axis=1) > 25.0, None),
                 "half face": (X[i][:, 0] <= nose[0], None),
                 "landmarks only": (np.zeros(n, bool), L @ face)}
        for name, (obs, lm) in cases.items():
            t = time.perf_counter()
            out = complete(shape, shape.residual_variance, face if obs.any() else None, obs,
                           landmarks=lm, landmark_map=L if lm is not None else None,
                           landmark_noise=0.5, length=shape.residual_length)
            a = acc[name]
            a["t"].append(time.perf_counter() - t)
            u = ~obs
            a["e2"] += float(((out["mean"] - face)[u] ** 2).sum())
            a["sd2"] += float((out["sd"][u] ** 2).sum())
            a["count"] += int(u.sum())
            a["moved"] = max(a["moved"], out["moved_rms"])
        if i == 0:
            model = AppearanceModel(shape=shape, faces=F, uv=np.zeros((n, 2)),
                                    names=np.array([f"f{j}" for j in range(k - 1)]),
                                    shape_reference=shape.mean)
            t_cli = _cli(model, face, cases["nose removed"][0], F)
    rows = [(name, np.sqrt(a["e2"] / a["count"]), np.sqrt(a["sd2"] / a["count"]),
             a["e2"] / a["sd2"], a["moved"], statistics.median(a["t"]))
            for name, a in acc.items()]
    facts = {"faces": k, "held_out": held, "points": n, "modes": shape.n_modes,
             "residual_rms_mm": float(np.sqrt(shape.residual_variance.mean())),
             "residual_length_mm": shape.residual_length,
             "model_build_s": statistics.median(t_build), "cli_s": t_cli}
    return rows, facts


def time_complete_build(out, seed=7):
    """time_complete's rows and facts on the build folder `out` (leave-one-out over its faces)."""
    from facecli.cli.files import read_landmark_json
    from facecli.completion import complete, landmark_rows
    from facecli.formats.archive import load_npz
    from facecli.geometry.layout import from_paper_layout
    from facecli.model import build_shape_model

    out = Path(out)
    a = load_npz(out / "aligned.npz", "aligned", ("shapes", "valid", "faces"))
    shapes, valid, faces = np.asarray(a["shapes"]), np.asarray(a["valid"]), a["faces"]
    k, n = valid.shape
    tl = read_landmark_json(out / "template" / "template.json")
    L = landmark_rows(faces, tl["triangle"], tl["barycentric"], n)
    tip_row = L[3]  # nose_tip
    acc = {s: {"e2": 0.0, "sd2": 0.0, "count": 0, "moved": 0.0, "t": []}
           for s in ("nose removed", "half face", "landmarks only")}
    t_build, modes = [], []
    for i in range(k):
        t = time.perf_counter()
        shape = build_shape_model(np.delete(shapes, i, 0), ~np.delete(valid, i, 0))
        t_build.append(time.perf_counter() - t)
        modes.append(shape.n_modes)
        rng = np.random.default_rng([seed, i])
        R, tr = _rotation(rng), rng.uniform(-50, 50, 3)
        face = from_paper_layout(shapes[i][None])[0] @ R.T + tr
        tip = tip_row @ face
        # "half": the side of the nose tip along the face's left-right axis (the eye corners)
        side = (L[8] - L[4]) @ face
        cases = {"nose removed": valid[i] & (np.linalg.norm(face - tip, axis=1) > 25.0),
                 "half face": valid[i] & ((face - tip) @ side <= 0),
                 "landmarks only": np.zeros(n, bool)}
        for name, obs in cases.items():
            lm = L @ face if not obs.any() else None
            t = time.perf_counter()
            res = complete(shape, shape.residual_variance, face if obs.any() else None, obs,
                           landmarks=lm, landmark_map=L if lm is not None else None,
                           landmark_noise=0.5, length=shape.residual_length)
            acc[name]["t"].append(time.perf_counter() - t)
            u = ~obs & valid[i]  # predicted points whose truth the registration has
            acc[name]["e2"] += float(((res["mean"] - face)[u] ** 2).sum())
            acc[name]["sd2"] += float((res["sd"][u] ** 2).sum())
            acc[name]["count"] += int(u.sum())
            acc[name]["moved"] = max(acc[name]["moved"], res["moved_rms"])
    rows = [(name, np.sqrt(v["e2"] / v["count"]), np.sqrt(v["sd2"] / v["count"]),
             v["e2"] / v["sd2"], v["moved"], statistics.median(v["t"])) for name, v in acc.items()]
    facts = {"faces": k, "held_out": k, "points": n, "modes": int(np.median(modes)),
             "residual_rms_mm": float(np.sqrt(shape.residual_variance.mean())),
             "residual_length_mm": shape.residual_length,
             "model_build_s": statistics.median(t_build), "cli_s": float("nan")}
    return rows, facts


def _cli(model, face, observed, faces):
    """Wall time of one `facecli complete` process on `face` with `observed`."""
    from facecli.formats.mesh import Mesh, write_ply

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        model.save(d / "model.npz")
        V = np.where(observed[:, None], face, np.nan)
        write_ply(d / "partial.ply", Mesh(V, faces, None,
                                          props={"valid": observed.astype(np.uint8)}))
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "facecli", "complete", d / "model.npz",
                        d / "partial.ply", "-o", d / "out.ply", "-q"], check=True)
        return time.perf_counter() - t


def time_fit(model, scans, landmarks=None):
    """Rows (scan name, wall s, CPU s) of one `facecli fit` process per scan (landmarks: {scan
    name: its landmark file}, passed as --landmarks)."""
    import os

    rows = []
    with tempfile.TemporaryDirectory() as d:
        for i, scan in enumerate(scans):
            extra = ["--landmarks", str(landmarks[Path(scan).stem])] if landmarks else []
            t = time.perf_counter()
            proc = subprocess.Popen([sys.executable, "-m", "facecli", "fit", str(model), str(scan),
                                     *extra, "-o", str(Path(d) / f"fit{i}"), "-q"])
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
            if proc.returncode != 0:
                raise SystemExit(f"facecli fit {scan} failed ({proc.returncode})")
            rows.append((Path(scan).stem, time.perf_counter() - t,
                         usage.ru_utime + usage.ru_stime))
    return rows


def time_chain(data, out, scans, auto=False):
    """CPU s (user + system, whole processes) of make's per-scan chain for each of `scans`
    (paths of DATA's scans; OUT a build of DATA), as bench/bench.py times it: ({name: CPU s},
    the chain's stage keys). auto: the chain of a scan without a landmark file (landmark-auto,
    its prior the template's landmarks alone, instead of annotate-import)."""
    sys.path.insert(0, str(ROOT / "bench"))
    import bench

    data, out = Path(data).resolve(), Path(out).resolve()
    template, _ = bench.build_template(data, out)
    with tempfile.TemporaryDirectory() as tmp:
        prior = Path(tmp) / "landmark_prior.json"
        if auto:
            bench.run([bench.VENV / "facecli", "landmark-prior", out / "clean" / f"{template}.ply",
                       out / "landmarks" / f"{template}.json", "-o", prior, "-q"])
        per = bench.per_scan_commands(data, out, template, Path(tmp), prior)
        keys = bench.chain(per, auto=auto)
        return {Path(s).stem: sum(bench.run(per[k](Path(s).stem))[1] for k in keys)
                for s in scans}, keys


def _fit_table(title, rows, chain):
    """Print fit's rows beside the chain's CPU s ({name: s}; empty: fit alone)."""
    print(f"{title:<28}{'wall s':>9}{'CPU s':>9}"
          + (f"{'chain CPU s':>13}{'fit/chain':>11}" if chain else ""))
    for name, wall, cpu in rows:
        print(f"{name:<28}{wall:>9.2f}{cpu:>9.2f}"
              + (f"{chain[name]:>13.2f}{cpu / chain[name]:>11.2f}" if chain else ""))
    med = statistics.median(r[2] for r in rows)
    line = f"{'median':<28}{statistics.median(r[1] for r in rows):>9.2f}{med:>9.2f}"
    if chain:
        mc = statistics.median(chain.values())
        line += f"{mc:>13.2f}{med / mc:>11.2f}"
    print(line)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--faces", type=int, default=60)
    ap.add_argument("--held", type=int, default=10)
    ap.add_argument("--step", type=float, default=3.0)
    ap.add_argument("--build", type=Path, help="leave-one-out on this pipeline build (OUT) "
                    "instead of simulated faces")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON too")
    ap.add_argument("--fit", nargs="+", type=Path, metavar="PATH",
                    help="MODEL.npz SCAN [SCAN …]: time `facecli fit` per scan instead")
    ap.add_argument("--data", type=Path, help="with --fit: DATA, whose build holds MODEL.npz: "
                    "time each scan's per-scan chain of `make all` beside its fit")
    a = ap.parse_args()
    if a.fit:
        if len(a.fit) < 2:
            ap.error("--fit wants MODEL.npz and at least one scan")
        rows = time_fit(a.fit[0], a.fit[1:])
        if not a.data:
            _fit_table("fit: scan", rows, {})
            return
        # a scan without a landmark file against the chain make runs for such a scan
        # (landmark-auto), and fit --landmarks against the chain from the landmark file
        chain_auto, keys_auto = time_chain(a.data, a.fit[0].parent, a.fit[1:], auto=True)
        _fit_table("fit: scan", rows, chain_auto)
        print(f"(the chain: {' + '.join(keys_auto)}, one process each, without a landmark file)")
        from facecli.formats.dataset import check_dataset

        files = check_dataset(a.data)["landmarks"]
        lms = {Path(s).stem: files[Path(s).stem] for s in a.fit[1:]}
        rows = time_fit(a.fit[0], a.fit[1:], lms)
        chain, keys = time_chain(a.data, a.fit[0].parent, a.fit[1:])
        _fit_table("fit --landmarks: scan", rows, chain)
        print(f"(the chain: {' + '.join(keys)}, one process each, from the scan's landmark file)")
        return
    rows, facts = (time_complete_build(a.build) if a.build else
                   time_complete(a.faces, a.held, a.step))
    print(f"complete: {facts['held_out']} faces held out of models of {facts['faces'] - 1} "
          f"({facts['points']} points, {facts['modes']} modes; LOO residual "
          f"{facts['residual_rms_mm']:.2f} mm RMS per coordinate, correlation length "
          f"{facts['residual_length_mm']:.1f} mm)")
    print(f"{'scenario':<16}{'rms mm':>9}{'sd mm':>8}{'ratio':>8}{'moved mm':>10}{'time s':>9}")
    for name, rms, sd, ratio, moved, t in rows:
        print(f"{name:<16}{rms:>9.2f}{sd:>8.2f}{ratio:>8.2f}{moved:>10.2f}{t:>9.3f}")
    print(f"model build (pca + residual) {facts['model_build_s']:.2f} s"
          + ("" if a.build else f"; one `facecli complete` process {facts['cli_s']:.2f} s"))
    if a.json:
        print(json.dumps({"rows": rows, "facts": facts}))


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
