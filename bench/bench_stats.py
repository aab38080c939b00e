"""Time of `facecli stats` (Procrustes ANOVA, 42 terms, 999 RRPP permutations) on simulated
studies, and of R's vegan::adonis2 on the same data where R and vegan are installed.

    python bench/bench_stats.py [--sizes 120x24597,500x26000] [--iterations 999] [--ss I]
                                [--vegan 120] [--work DIR] [--keep]

Each size KxN is a study of K faces of N points (3N coordinates; the defaults are the issue's
120 × 73 791 and 500 × 78 000 coordinates) simulated by facecli.synthetic.study (a group and an
age effect, sex and 39 noise covariates: 42 terms) and written as aligned.npz. `facecli stats`
runs as its own process (`--no-figures`: the 42 rendered figures are not the statistics); its
time is wall-clock and CPU (user + system, the kernel's wait4). With Rscript and vegan, the
studies of --vegan faces (default: 120 only: vegan needs minutes for 500) also run through
adonis2(by = "terms", method = "euclidean", permutations = 999) on the same matrix, and its
time (adonis2 alone, not reading the data) and the largest relative difference of its SS, F and
R² from facecli's are printed beside.

Prints one row per size; checks 120 faces ≤ 10 s wall and ≤ 20 s CPU, 500 faces ≤ 60 s.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
NOISE = 39
FORMULA = "~ sex + age + group + " + " + ".join(f"noise{j + 1}" for j in range(NOISE))
LIMITS = {120: (10.0, 20.0), 500: (60.0, None)}  # faces: (wall s, CPU s)

R_SCRIPT = r"""
suppressMessages(library(vegan))
library(jsonlite)
args <- commandArgs(trailingOnly = TRUE)
k <- as.integer(args[2]); d <- as.integer(args[3])
Y <- matrix(readBin(args[1], "double", n = k * d), nrow = k, byrow = TRUE)
cov <- read.csv(args[4], stringsAsFactors = TRUE)
f <- as.formula(paste("Y", args[5]))
set.seed(1)
t <- system.time(fit <- adonis2(f, data = cov, by = "terms", method = "euclidean",
                                permutations = as.integer(args[6])))
n <- nrow(fit) - 2
writeLines(toJSON(list(seconds = t[["elapsed"]], cpu = t[["user.self"]] + t[["sys.self"]],
                       SS = fit$SumOfSqs[1:n], F = fit$F[1:n], R2 = fit$R2[1:n]),
                  digits = NA, auto_unbox = TRUE), args[7])
"""


def _grid(points):
    """nx, ny of a grid of about `points` points (≥ points)."""
    nx = int(np.ceil(np.sqrt(points)))
    return nx, int(np.ceil(points / nx))


def make_study(folder, k, points, seed=0):
    """Write a study of k faces and about `points` points; returns (aligned, csv, Y)."""
    from facecli.geometry.layout import to_paper_layout
    from facecli.synthetic.study import simulate_study, write_study

    nx, ny = _grid(points)
    s = simulate_study(k=k, nx=nx, ny=ny, n_noise=NOISE, seed=seed)
    write_study(s, folder / "aligned.npz", folder / "covariates.csv")
    return folder / "aligned.npz", folder / "covariates.csv", to_paper_layout(s["vertices"])


def run_stats(aligned, csv, out, iterations, ss):
    """Run `facecli stats` as its own process: (wall s, CPU s, stats.json document)."""
    cmd = [sys.executable, "-m", "facecli", "stats", str(aligned), "--covariates", str(csv),
           "--formula", FORMULA, "-o", str(out), "--iterations", str(iterations), "--ss", ss,
           "--no-figures", "-q"]
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    err = proc.stderr.read().decode()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise SystemExit(f"facecli stats failed: {err}")
    return wall, usage.ru_utime + usage.ru_stime, json.loads((out / "stats.json").read_text())


def run_vegan(folder, Y, csv, iterations):
    """adonis2 on Y (k, d): its document (seconds, cpu, SS, F, R2), or None without R/vegan."""
    if not shutil.which("Rscript"):
        return None
    ok = subprocess.run(["Rscript", "-e", "suppressMessages(library(vegan))"],
                        capture_output=True)
    if ok.returncode:
        return None
    (folder / "Y.f64").write_bytes(np.ascontiguousarray(Y, "<f8").tobytes())
    (folder / "adonis2.R").write_text(R_SCRIPT)
    res = subprocess.run(["Rscript", str(folder / "adonis2.R"), str(folder / "Y.f64"),
                          str(len(Y)), str(Y.shape[1]), str(csv), FORMULA, str(iterations),
                          str(folder / "vegan.json")], capture_output=True, text=True)
    if res.returncode:
        print(f"  vegan failed: {res.stderr.strip()[-300:]}")
        return None
    return json.loads((folder / "vegan.json").read_text())


def _rel(ours, ref):
    a, b = np.asarray(ours, float), np.asarray(ref, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="120x24597,500x26000",
                    help="studies as FACESxPOINTS, comma-separated")
    ap.add_argument("--iterations", type=int, default=999)
    ap.add_argument("--ss", default="I", choices=["I", "II", "III"])
    ap.add_argument("--vegan", default="120",
                    help="face counts also run through R's vegan::adonis2 ('' for none)")
    ap.add_argument("--work", type=Path, help="folder for the studies (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the studies")
    args = ap.parse_args(argv)
    vegan_sizes = {int(x) for x in args.vegan.split(",") if x.strip()}
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-stats-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"facecli stats: {FORMULA.count('+') + 1} terms, {args.iterations} permutations, "
          f"type {args.ss} SS; {os.cpu_count()} cores")
    print(f"{'faces':>6} {'coords':>8} {'wall s':>8} {'CPU s':>8} {'vegan s':>8} "
          f"{'max rel diff':>13}  check")
    failed = False
    try:
        for size in args.sizes.split(","):
            k, points = (int(x) for x in size.lower().split("x"))
            folder = work / f"study_{k}x{points}"
            folder.mkdir(exist_ok=True)
            aligned, csv, Y = make_study(folder, k, points)
            wall, cpu, doc = run_stats(aligned, csv, folder / "out", args.iterations, args.ss)
            vegan = run_vegan(folder, Y, csv, args.iterations) \
                if k in vegan_sizes and args.ss == "I" else None
            del Y
            vs, diff = "-", "-"
            if vegan is not None:
                vs = f"{vegan['seconds']:.1f}"
                diff = f"{max(_rel([t[q] for t in doc['terms']], vegan[q]) for q in ('SS', 'F', 'R2')):.1e}"
            lim = LIMITS.get(k)
            check = ""
            if lim is not None:
                good = wall <= lim[0] and (lim[1] is None or cpu <= lim[1])
                failed |= not good
                check = ("ok" if good else "TOO SLOW") + f" (≤ {lim[0]:g} s wall" + \
                    (f", ≤ {lim[1]:g} s CPU)" if lim[1] else ")")
            print(f"{k:>6} {3 * _grid(points)[0] * _grid(points)[1]:>8} {wall:>8.2f} "
                  f"{cpu:>8.2f} {vs:>8} {diff:>13}  {check}", flush=True)
    finally:
        if not args.keep and args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
