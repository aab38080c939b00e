"""`make bench`: wall time and peak memory of every stage, per scan, as a table.

Each stage runs as a whole `facecli` process (imports included), the way make runs it, on the
files of a build of DATA (made first when missing); outputs go to a temporary folder. Per-scan
stages run on every scan (or --scans of them) and report the median; the register row is also
compared with bench/bare_register.py, the issue's yardstick (read, TPS, libigl closest point,
write; nothing else).
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / ".venv" / "bin"


def run(cmd):
    """Run cmd; returns (wall seconds, peak RSS MiB of the child). Fails loudly on error."""
    start = time.perf_counter()
    proc = subprocess.Popen([str(c) for c in cmd], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    err = proc.stderr.read().decode()
    proc.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        sys.exit(f"bench: {' '.join(map(str, cmd))} failed:\n{err}")
    return wall, usage.ru_maxrss / 1024.0


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default="sample_data")
    ap.add_argument("--out", default="build", help="an existing build of DATA (made if missing)")
    ap.add_argument("--scans", type=int, default=5, help="per-scan stages: time this many scans")
    args = ap.parse_args()
    data, out = (ROOT / args.data).resolve(), (ROOT / args.out).resolve()
    if not (out / "model.npz").exists():
        subprocess.run(["make", "-j2", "all", f"DATA={data}", f"OUT={out}"], cwd=ROOT, check=True)
    names = sorted(p.stem for p in (out / "registered").glob("*.ply"))[: args.scans]
    template = (data / "template.txt").read_text().strip() if (data / "template.txt").exists() else names[0]
    fc = VENV / "facecli"
    scans = {p.stem: p for p in (data / "scans").iterdir() if p.suffix in (".ply", ".obj")}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        per_scan = {
            "clean": lambda n: [fc, "clean", scans[n], "-o", tmp / f"{n}.ply", "-q"],
            "annotate-import": lambda n: [fc, "annotate-import",
                                          next((data / "landmarks").glob(f"{n}.*")), "--mesh",
                                          out / "clean" / f"{n}.ply", "-o", tmp / f"{n}.json", "-q"],
            "register": lambda n: [fc, "register", out / "clean" / f"{template}.ply",
                                   out / "landmarks" / f"{template}.json", out / "clean" / f"{n}.ply",
                                   out / "landmarks" / f"{n}.json", "-o", tmp / f"{n}_r.ply", "-q"],
            "register --refine 20 (make)": lambda n: [fc, "register", out / "clean" / f"{template}.ply",
                                                     out / "landmarks" / f"{template}.json",
                                                     out / "clean" / f"{n}.ply",
                                                     out / "landmarks" / f"{n}.json", "--refine", "20",
                                                     "-o", tmp / f"{n}_rr.ply", "-q"],
            "register (bare yardstick)": lambda n: [VENV / "python", ROOT / "bench" / "bare_register.py",
                                                    out / "clean" / f"{template}.ply",
                                                    out / "landmarks" / f"{template}.json",
                                                    out / "clean" / f"{n}.ply",
                                                    out / "landmarks" / f"{n}.json", tmp / f"{n}_b.ply"],
            "crop": lambda n: [fc, "crop", out / "full" / f"{n}.ply", "--template",
                               out / "template" / "template.ply", "-o", tmp / f"{n}_c.ply", "-q"],
            "texwarp (dense)": lambda n: [fc, "texwarp", out / "clean" / f"{n}.ply",
                                          out / "landmarks" / f"{n}.json", "--template",
                                          out / "template" / "template.ply", "--registered",
                                          out / "registered" / f"{n}.ply", "-o", tmp / f"{n}.exr", "-q"],
            "texwarp (tps)": lambda n: [fc, "texwarp", out / "clean" / f"{n}.ply",
                                        out / "landmarks" / f"{n}.json", "--template",
                                        out / "template" / "template.ply", "--method", "tps",
                                        "-o", tmp / f"{n}_t.exr", "-q"],
            "render registration": lambda n: [fc, "render", "registration", out / "registered" / f"{n}.ply",
                                              out / "clean" / f"{n}.ply", "-o", tmp / f"{n}.png", "-q"],
        }
        for stage, cmd in per_scan.items():
            times = [run(cmd(n)) for n in names]
            rows.append((stage, "per scan", statistics.median(t for t, _ in times),
                         max(m for _, m in times)))
        all_reg = sorted((out / "registered").glob("*.ply"))
        whole = {
            "prune": [fc, "prune", *sorted((out / "full").glob("*.ply")), "--template",
                      out / "clean" / f"{template}.ply", "--template-landmarks",
                      out / "landmarks" / f"{template}.json", "-o", tmp / "t" / "template.ply", "-q"],
            "align": [fc, "align", *all_reg, "--textures", out / "textures", "-o", tmp / "aligned.npz", "-q"],
            "pca": [fc, "pca", out / "aligned.npz", "-o", tmp / "model.npz", "-q"],
            "synth (3 modes ±3 s.d.)": [fc, "synth", out / "model.npz", "--modes", "3", "-o", tmp / "s.ply", "-q"],
            "render figures": [fc, "render", "figures", out / "model.npz", "-o", tmp / "fig", "-q"],
            "evaluate": [fc, "evaluate", out, "--data", data, "-o", tmp / "evaluation.json", "-q"],
        }
        for stage, cmd in whole.items():
            t, m = run(cmd)
            rows.append((stage, f"all {len(all_reg)} scans", t, m))
    reg = next(r for r in rows if r[0] == "register")[2]
    bare = next(r for r in rows if r[0] == "register (bare yardstick)")[2]
    print(f"facecli bench on {args.data} ({len(names)} of the scans for per-scan stages; "
          f"{os.cpu_count()} cores)\n")
    print(f"| {'stage':<28} | {'runs on':<14} | {'wall s':>7} | {'peak MiB':>8} |")
    print(f"|{'-' * 30}|{'-' * 16}|{'-' * 9}|{'-' * 10}|")
    for stage, what, t, m in rows:
        print(f"| {stage:<28} | {what:<14} | {t:7.2f} | {m:8.0f} |")
    print(f"\nregister / bare yardstick: {reg / bare:.2f}x (bound 1.5x)")
    sys.path.insert(0, str(ROOT / "bench"))
    from bench_evaluate import time_leave_one_out

    print()
    for what, t, ratio in time_leave_one_out(15, 30_000):
        print(f"leave-one-out: {what:<40} {t:7.3f} s  {ratio:5.2f}x one pca")


if __name__ == "__main__":
    main()
