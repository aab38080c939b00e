"""`make bench BASELINE=REF`: the per-scan chain side by side with the code at git REF.

A shared machine's speed drifts (by 1.5x within an hour here), so a CPU time measured on
another day says little; this runs the six commands `make all` runs for one scan (clean,
annotate-import, register --refine 20, crop, texwarp, the registration figure) as whole
processes, the code at REF and the checkout's in turn, for --rounds rounds, on the files of a
build of DATA in OUT, and prints each stage's minimum CPU (user + system, os.wait4) for both,
the chains' sums and each round's ratio. Both run with this checkout's .venv (the same
libraries); REF's facecli comes from a temporary `git worktree` put first on PYTHONPATH, and
REF must take the same command lines. Outputs go to a temporary folder.
"""

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from bench import ROOT, VENV, build_template, chain, per_scan_commands, run


def imports_from(code_root, cwd):
    """The folder of the facecli package a process with PYTHONPATH=code_root imports."""
    res = subprocess.run([VENV / "python", "-c", "import facecli, os; print(os.path.dirname(facecli.__file__))"],
                         env={**os.environ, "PYTHONPATH": str(code_root)}, cwd=cwd,
                         capture_output=True, text=True, check=True)
    return Path(res.stdout.strip()).resolve()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="sample_data")
    ap.add_argument("--out", default="build", help="a finished build of DATA")
    ap.add_argument("--baseline", required=True, help="a git commit, branch or tag")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scan", help="the scan to run the chain on (default: the first that is "
                                   "not the template)")
    args = ap.parse_args()
    data, out = (ROOT / args.data).resolve(), (ROOT / args.out).resolve()
    if not (out / "full").is_dir() or not (out / "template" / "template.ply").exists():
        sys.exit(f"bench: {out} is not a finished build of {data} (make all first)")
    sha = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{args.baseline}^{{commit}}"],
                         cwd=ROOT, capture_output=True, text=True)
    if sha.returncode != 0:
        sys.exit(f"bench: BASELINE={args.baseline}: not a commit of this repository")
    sha = sha.stdout.strip()
    template, names = build_template(data, out)
    name = args.scan or next(n for n in names if n != template)
    if name not in names:
        sys.exit(f"bench: --scan {name}: not a registered scan of {out}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        tree = tmp / "baseline"
        subprocess.run(["git", "worktree", "add", "--quiet", "--detach", str(tree), sha], cwd=ROOT,
                       check=True)
        try:
            subprocess.run([VENV / "python", "-m", "compileall", "-q", tree / "facecli"], check=True)
            label = sha[:7] if sha.startswith(args.baseline) else f"{args.baseline} ({sha[:7]})"
            codes = {label: tree, "this checkout": ROOT}
            for code_root in codes.values():
                if imports_from(code_root, tmp) != (code_root / "facecli").resolve():
                    sys.exit(f"bench: PYTHONPATH={code_root} does not import its own facecli")
            commands = per_scan_commands(data, out, template, tmp)
            stages = {s: commands[s](name) for s in chain(commands)}
            cpu = {code: {s: [] for s in stages} for code in codes}
            for _ in range(args.rounds):
                for code, code_root in codes.items():
                    os.environ["PYTHONPATH"] = str(code_root)
                    for stage, cmd in stages.items():
                        cpu[code][stage].append(run(cmd)[1])
        finally:
            os.environ.pop("PYTHONPATH", None)
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT)
    base, now = codes
    print(f"\nthe per-scan chain side by side ({name}, {args.rounds} rounds, CPU s, minimum; "
          f"load average {os.getloadavg()[0]:.1f}):\n")
    w = max(len(s) for s in stages)
    print(f"| {'stage':<{w}} | {base:>22} | {now:>14} |")
    print(f"|{'-' * (w + 2)}|{'-' * 24}|{'-' * 16}|")
    for stage in stages:
        print(f"| {stage:<{w}} | {min(cpu[base][stage]):22.2f} | {min(cpu[now][stage]):14.2f} |")
    total = {code: sum(min(t) for t in cpu[code].values()) for code in codes}
    print(f"| {'the chain':<{w}} | {total[base]:22.2f} | {total[now]:14.2f} |")
    rounds = [sum(cpu[now][s][r] for s in stages) / sum(cpu[base][s][r] for s in stages)
              for r in range(args.rounds)]
    print(f"\nthis checkout / {base}: {total[now] / total[base]:.2f} (the minima), each round "
          + " ".join(f"{r:.2f}" for r in rounds))


if __name__ == "__main__":
    main()
