"""`make bench`: CPU time, wall time and peak memory of every stage, per scan, as a table.

Each stage runs as a whole `facecli` process (imports included), the way make runs it, on the
files of a build of DATA in OUT (made first when missing); outputs go to a temporary folder.
CPU is the child's user + system time and peak memory its ru_maxrss (os.wait4), so the numbers
hold on a busy machine better than wall time does. Per-scan stages run on --scans scans and
report the median (peak: the largest); the per-scan chain is the sum of the stages make runs
for one scan (the plan's per-scan stages, facecli.plan: clean, the landmarks, segment,
register, crop, texwarp, the registration figure), and a second row leaves out segment and the
figure (clean → landmarks → register → crop → texwarp); the warm-process rows run the same commands for every scan in ONE child process,
through facecli.cli.runner.run_command, as `facecli build`'s Dask workers do: imports are paid on
the first scan, and the row is the median CPU per scan of the chain over the other scans (CPU:
the child's time.process_time() around each scan's chain; peak: the child's ru_maxrss). The
paper's registration (--refine 0) is also compared with bench/bare_register.py (read, TPS,
libigl closest point, write; nothing else), and the registration's own steps are timed in this
process (the `timings` register returns).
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
    """Run cmd; returns (wall s, CPU s (user + system), peak RSS MiB) of the child. Fails loudly
    on error."""
    start = time.perf_counter()
    proc = subprocess.Popen([str(c) for c in cmd], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = proc.stderr.read().decode()  # before waiting: a full pipe would block the child
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    proc.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        sys.exit(f"bench: {' '.join(map(str, cmd))} failed:\n{err}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0


def build_template(data, out):
    """(the template scan's NAME, every registered NAME sorted) of the build `out` of `data`:
    DATA/template.txt by the Makefile's rule (dataset.template_name), else the first name."""
    from facecli.formats.dataset import template_name

    names = sorted(p.stem for p in (out / "registered").glob("*.ply"))
    text = (data / "template.txt").read_text(encoding="utf-8") if (data / "template.txt").exists() else ""
    return template_name(text) or names[0], names


def register_steps(out, template, names):
    """The median CPU s of each step of `register --refine 20` (the library's `timings`) over
    the scans `names` of the build `out`, in this process, with one OpenBLAS thread and its own
    smoothing factorizations as the command runs it: {step: s}."""
    from facecli.blas import one_blas_thread
    from facecli.cli.files import read_landmark_json
    from facecli.formats.mesh import read_mesh
    from facecli.stages import register as register_module
    from facecli.stages.register import register

    tmesh = read_mesh(out / "clean" / f"{template}.ply", no_texture=True)
    labels = tmesh.props.get("boundary")
    tl = read_landmark_json(out / "landmarks" / f"{template}.json")["points"]
    steps = {}
    for n in names:
        scan = read_mesh(out / "clean" / f"{n}.ply", no_texture=True)
        sl = read_landmark_json(out / "landmarks" / f"{n}.json")["points"]
        register_module._FACTORS.clear()  # factored as in a register process of its own
        register_module._LAPLACIAN.clear()
        start = time.process_time()
        with one_blas_thread():
            reg = register(tmesh.vertices, tmesh.faces, tl, scan, sl, refine=20,
                           template_labels=None if labels is None else labels.astype("int8"))
        for step, t in {**reg.get("timings", {}), "total": time.process_time() - start}.items():
            steps.setdefault(step, []).append(t)
    return {step: statistics.median(t) for step, t in steps.items()}


def scan_tasks(data, out, template, name, opts=None, auto=False, stages=None):
    """{stage key: facecli.plan.Task} of scan `name` in the plan of the build `out` of `data`
    (auto: as a scan without a landmark file, landmark-auto instead of annotate-import)."""
    from facecli import plan
    from facecli.formats.dataset import check_dataset

    dataset = check_dataset(data, template)
    if auto:
        dataset = {**dataset, "landmarks": {k: v for k, v in dataset["landmarks"].items()
                                            if k != name}}
    return {t.stage: t for t in plan.tasks(data, out, dataset, opts, stages=stages)
            if t.scan == name}


def _into(task, tmp, replace=None):
    """task's argv after `facecli` with its outputs in tmp (and `replace`'s paths swapped)."""
    swap = {p: str(tmp / f"{task.key}{Path(p).suffix}") for p in task.outputs}
    swap.update({str(k): str(v) for k, v in (replace or {}).items()})
    return [swap.get(a, a) for a in task.args]


def per_scan_commands(data, out, template, tmp, prior=None, stages=None):
    """{row: NAME -> argv} of every per-scan stage of the plan (facecli.plan: the commands make
    runs for scan NAME, reading the build `out` of `data`, writing into tmp), by the plan's
    stage keys, and the variants bench compares them with (prior: landmark-auto's)."""
    from facecli.formats.build import Build

    fc, b = VENV / "facecli", Build(out)

    def row(stage, **kw):
        return lambda n: [fc, *_into(scan_tasks(data, out, template, n, stages=stages, **kw)[stage],
                                     tmp, {b.landmark_prior: prior}), "-q"]

    rows = {key: row(key) for key in scan_tasks(data, out, template, _first_scan(data, template),
                                                 stages=stages) if key != "first"}
    rows["landmark-auto"] = row("landmark-auto", auto=True)
    rows["register (--refine 0: the paper's)"] = row("register", opts={"REGISTER_OPTS": "--refine 0"})
    rows["texwarp (--method tps)"] = row("texwarp", opts={"TEXWARP_OPTS": "--method tps"})

    def bare(n):  # the yardstick: read, TPS, libigl closest point, write; the register's files
        t = scan_tasks(data, out, template, n, stages=stages)["register"]
        return [VENV / "python", ROOT / "bench" / "bare_register.py", *t.args[1:5],
                tmp / f"{n}_bare.ply"]

    rows["register (bare yardstick)"] = bare
    return rows


def _first_scan(data, template):
    from facecli.formats.dataset import check_dataset

    return next(n for n in check_dataset(data, template)["names"] if n != template)


CORE = ("clean", "annotate-import", "landmark-auto", "register", "crop", "texwarp")


def chain(per_scan, auto=False, stages=None):
    """The rows of the per-scan chain make runs for one scan (the per-scan stages of the plan
    `stages`, default facecli.plan.PLAN, in order; auto: landmark-auto for annotate-import)."""
    from facecli.plan import PLAN

    keys = [s.key for s in (PLAN if stages is None else stages) if s.scans and s.key != "first"]
    return [k for k in keys if k in per_scan and k != ("annotate-import" if auto else "landmark-auto")]


# the child of warm_chain: reads [[argv after `facecli`, ...] per scan] as JSON on stdin, runs
# each scan's chain through facecli.cli.runner.run_command and prints [[[wall s, CPU s] per
# command] per scan]
WARM = """
import json, resource, sys, time
from facecli.cli.runner import run_command
times = []
for chain in json.load(sys.stdin):
    times.append([])
    for args in chain:
        wall, cpu = time.perf_counter(), time.process_time()
        res = run_command(args)
        if res["code"] != 0:
            sys.exit("facecli " + " ".join(args) + " failed:\\n" + res["stderr"])
        times[-1].append([time.perf_counter() - wall, time.process_time() - cpu])
print(json.dumps({"times": times, "peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def warm_chain(chains):
    """Run the per-scan chains (a list, one per scan, of argv lists after `facecli`) in one
    child process, as a `facecli build` worker runs them. Returns [[wall s, CPU s] per command]
    per scan and the child's peak RSS MiB."""
    import json

    res = subprocess.run([VENV / "python", "-c", WARM], input=json.dumps(
        [[[str(a) for a in args] for args in chain] for chain in chains]),
        capture_output=True, text=True, cwd=ROOT)
    if res.returncode != 0:
        sys.exit(f"bench: the warm-process chain failed:\n{res.stderr}")
    out = json.loads(res.stdout.strip().splitlines()[-1])
    return out["times"], out["peak"] / 1024.0


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default="sample_data")
    ap.add_argument("--out", default="build", help="an existing build of DATA (made if missing)")
    ap.add_argument("--scans", type=int, default=5, help="per-scan stages: time this many scans")
    ap.add_argument("--per-scan-only", action="store_true",
                    help="skip the steps over all scans and the leave-one-out timing")
    args = ap.parse_args()
    data, out = (ROOT / args.data).resolve(), (ROOT / args.out).resolve()
    if not (out / "model.npz").exists():
        subprocess.run(["make", "-j2", "all", f"DATA={data}", f"OUT={out}"], cwd=ROOT, check=True)
    template, all_names = build_template(data, out)
    names = [n for n in all_names if n != template][: args.scans]
    fc = VENV / "facecli"
    clean, lms = out / "clean", out / "landmarks"
    tpl, tlm = clean / f"{template}.ply", lms / f"{template}.json"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # landmark-auto needs a prior: the build's, else one from the template and two scans
        prior = out / "template" / "landmark_prior.json"
        if not prior.exists():
            prior = tmp / "landmark_prior.json"
            helpers = [n for n in all_names if n not in names and n != template][:2]
            t, c, m = run([fc, "landmark-prior", tpl, tlm,
                           *[f for n in helpers for f in (clean / f"{n}.ply", lms / f"{n}.json")],
                           "-o", prior, "-q"])
            rows.append(("landmark-prior", f"{len(helpers) + 1} scans", t, c, m))
        per_scan = per_scan_commands(data, out, template, tmp, prior)
        per = {}
        for stage, cmd in per_scan.items():
            times = [run(cmd(n)) for n in names]
            per[stage] = tuple(statistics.median(t[i] for t in times) for i in range(2)) + (
                max(t[2] for t in times),)
            rows.append((stage, "per scan", *per[stage]))
        for auto in (False, True):
            steps = [per[s] for s in chain(per_scan, auto)]
            rows.append((f"per-scan chain ({'landmark-auto' if auto else 'annotate-import'})",
                         "per scan", sum(c[0] for c in steps), sum(c[1] for c in steps),
                         max(c[2] for c in steps)))
        # clean -> landmarks -> register -> crop -> texwarp (no segment, no registration figure)
        keys = chain(per_scan)
        core = [k for k in keys if k in CORE]
        steps = [per[s] for s in core]
        rows.append(("per-scan chain without segment and figure", "per scan",
                     sum(c[0] for c in steps), sum(c[1] for c in steps), max(c[2] for c in steps)))
        # the same chain (annotate-import) for every scan in one warm process; the first scan
        # pays the imports and is left out
        times, peak = warm_chain([[per_scan[s](n)[1:] for s in keys] for n in names])
        for what, subset in (("", keys), (" without segment and figure", core)):
            if len(times) < 2:
                break
            pick = [keys.index(k) for k in subset]
            warm = [[sum(t[i][j] for i in pick) for j in range(2)] for t in times[1:]]
            rows.append((f"per-scan chain{what} in one warm process (as facecli build's workers "
                         "run it)", f"per scan, {len(warm)} warm", statistics.median(t[0] for t in warm),
                         statistics.median(t[1] for t in warm), peak))
        first_warm = sum(t[1] for t in times[0])
        all_reg = sorted((out / "registered").glob("*.ply"))
        whole = {
            "prune": [fc, "prune", *sorted((out / "full").glob("*.ply")), "--template", tpl,
                      "--template-landmarks", tlm, "-o", tmp / "t" / "template.ply", "-q"],
            "align": [fc, "align", *all_reg, "--textures", out / "textures", "--template",
                      out / "template" / "template.ply", "-o", tmp / "aligned.npz", "-q"],
            "pca": [fc, "pca", out / "aligned.npz", "-o", tmp / "model.npz", "-q"],
            "synth (3 modes ±3 s.d.)": [fc, "synth", out / "model.npz", "--modes", "3", "-o", tmp / "s.ply", "-q"],
            "render figures": [fc, "render", "figures", out / "model.npz", "-o", tmp / "fig", "-q"],
            "evaluate": [fc, "evaluate", out, "--data", data, "-o", tmp / "evaluation.json", "-q"],
        }
        for stage, cmd in ({} if args.per_scan_only else whole).items():
            rows.append((stage, f"all {len(all_reg)} scans", *run(cmd)))
    print(f"facecli bench on {args.data} ({len(names)} of the scans for per-scan stages; "
          f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f})\n")
    w, v = max(len(r[0]) for r in rows), max(14, *(len(r[1]) for r in rows))
    print(f"| {'stage':<{w}} | {'runs on':<{v}} | {'CPU s':>6} | {'wall s':>7} | {'peak MiB':>8} |")
    print(f"|{'-' * (w + 2)}|{'-' * (v + 2)}|{'-' * 8}|{'-' * 9}|{'-' * 10}|")
    for stage, what, t, c, m in rows:
        print(f"| {stage:<{w}} | {what:<{v}} | {c:6.2f} | {t:7.2f} | {m:8.0f} |")
    print(f"\n(the warm process's first scan, imports included: {first_warm:.2f} s CPU)")
    reg, bare = per["register (--refine 0: the paper's)"][1], per["register (bare yardstick)"][1]
    print(f"\nregister / bare yardstick (CPU): {reg / bare:.2f}x (bound 1.5x)")
    steps = register_steps(out, template, names)
    print(f"\nregister --refine 20, CPU s per step (median over {len(names)} scans, in-process):")
    for step, t in steps.items():
        print(f"  {step:<52} {t:6.3f}")
    if args.per_scan_only:
        return
    sys.path.insert(0, str(ROOT / "bench"))
    from bench_evaluate import time_leave_one_out

    print()
    for what, t, ratio in time_leave_one_out(15, 30_000):
        print(f"leave-one-out: {what:<40} {t:7.3f} s  {ratio:5.2f}x one pca")


if __name__ == "__main__":
    main()
