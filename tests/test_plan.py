"""The plan (facecli.plan) is the one description of the pipeline: the Makefile's rules are
written from it, `facecli build` and `make bench` take their tasks from it, and the edges
between tasks follow from the files they read and write."""

import importlib.util
import shutil
import subprocess

import pytest
from click.testing import CliRunner

from facecli import plan
from facecli.formats.dataset import check_dataset

from conftest import ROOT

SAMPLE = ROOT / "sample_data"
# a stage added as a user of the plan would add one: a command per registered scan
TOY_OUT = plan.File(lambda b, d, n: b.out / "toy" / f"{n}.json")
TOY = plan.Stage("toy", ("toy-measure", plan.REGISTERED, "--template", plan.PRUNED, "-o", TOY_OUT),
                 (plan.REGISTERED, plan.PRUNED), (TOY_OUT,), "NAMES")


def test_plan_mk_is_what_the_plan_writes():
    """plan.mk (which the Makefile includes) is current: `make plan` after editing the plan."""
    assert (ROOT / "plan.mk").read_text() == plan.make_rules(), "run `make plan`"


def _closure(task, by_key):
    seen, todo = set(), list(task.deps)
    while todo:
        k = todo.pop()
        if k not in seen:
            seen.add(k)
            todo += by_key[k].deps
    return seen


@pytest.mark.parametrize("variant", ["default", "consensus", "auto", "shape"])
def test_every_file_a_command_reads_is_written_before_it_runs(variant, tmp_path):
    """The edges come from the files: a task waits (directly or through others) for every
    task that writes a file its command line names, and comes after it in the list."""
    data = SAMPLE
    if variant == "auto":  # two scans without a landmark file: landmark-prior and -auto
        data = tmp_path / "data"
        shutil.copytree(SAMPLE, data)
        for n in ("face03", "face07"):
            (data / "landmarks" / f"{n}.pp").unlink()
    kw = {"consensus": {"consensus_scans": 3}, "shape": {"textured": False}}.get(variant, {})
    tasks = plan.tasks(data, tmp_path / "out", check_dataset(data), **kw)
    by_key = {t.key: t for t in tasks}
    assert len(by_key) == len(tasks)
    writer = {p: t.key for t in tasks for p in t.outputs}
    order = {t.key: i for i, t in enumerate(tasks)}
    for t in tasks:
        assert all(order[d] < order[t.key] for d in t.deps), t.key
        needed = {writer[a] for a in t.args if a in writer and writer[a] != t.key}
        assert needed <= _closure(t, by_key), (t.key, needed - _closure(t, by_key))
    stages = {t.stage for t in tasks}
    assert ("landmark-auto" in stages) == (variant == "auto")
    assert ("landmark-consensus" in stages) == (variant == "consensus")
    assert ("texwarp" in stages) == (variant != "shape")


def _make_n(makefile, out, *variables):
    res = subprocess.run(["make", "-n", "--no-print-directory", "-f", str(makefile), "all",
                          f"DATA={SAMPLE}", f"OUT={out}", *variables], cwd=ROOT,
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return res.stdout.replace("\\\n", " ").splitlines()


def test_a_stage_added_to_the_plan_runs_in_make_build_and_bench(tmp_path, monkeypatch):
    """One Stage in a copy of the plan: make's rules, `facecli build`'s tasks and bench's
    per-scan chain all have it, for every scan, after the crop it reads."""
    stages = plan.with_stage(TOY, before="align")
    names = check_dataset(SAMPLE)["names"]
    # make: the Makefile with the plan.mk written from that plan beside it
    shutil.copy(ROOT / "Makefile", tmp_path / "Makefile")
    (tmp_path / "plan.mk").write_text(plan.make_rules(stages))
    out = tmp_path / "out"
    lines = _make_n(tmp_path / "Makefile", out)
    toy = [ln.split() for ln in lines if " toy-measure " in ln]
    assert sorted(w[2] for w in toy) == sorted(str(out / "registered" / f"{n}.ply") for n in names)
    for n in names:  # after the crop it reads (make -n prints in an order that runs)
        crop = next(i for i, ln in enumerate(lines) if f"-o {out}/registered/{n}.ply" in ln)
        assert crop < next(i for i, ln in enumerate(lines) if " toy-measure " in ln and
                           f"/registered/{n}.ply" in ln), n
    assert not any(" toy-measure " in ln for ln in _make_n(ROOT / "Makefile", out))
    # facecli build: its tasks (printed by --dry-run), after the crop of the same scan
    monkeypatch.setattr(plan, "PLAN", stages)
    from facecli.cli import main

    res = CliRunner().invoke(main, ["build", str(SAMPLE), str(out), "--dry-run"])
    assert res.exit_code == 0, res.output
    printed = [ln.split() for ln in res.output.splitlines() if ln.startswith("facecli ")]
    assert sum(w[1] == "toy-measure" for w in printed) == len(names)
    tasks = {t.key: t for t in plan.tasks(SAMPLE, out, check_dataset(SAMPLE))}
    assert {"crop-face02", "prune"} <= set(tasks["toy-face02"].deps)
    # bench: the per-scan rows and the chain it times
    spec = importlib.util.spec_from_file_location("bench_main", ROOT / "bench" / "bench.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rows = bench.per_scan_commands(SAMPLE, out, "face01", tmp_path / "tmp", stages=stages)
    assert "toy" in bench.chain(rows, stages=stages)
    argv = [str(a) for a in rows["toy"]("face02")]
    assert argv[1:3] == ["toy-measure", str(out / "registered" / "face02.ply")]
    assert str(tmp_path / "tmp") in argv[argv.index("-o") + 1]  # bench writes into its own folder


def test_build_takes_every_option_variable_of_the_plan(tmp_path):
    """`facecli build --prune-opts …` (each of make's *_OPTS) reaches its command."""
    from facecli.cli import main

    data = tmp_path / "data"  # face03 without a landmark file: landmark-auto takes AUTO_OPTS
    shutil.copytree(SAMPLE, data)
    (data / "landmarks" / "face03.pp").unlink()
    for var in plan.OPTION_VARS:
        flag = "--" + var.lower().replace("_", "-")
        res = CliRunner().invoke(main, ["build", str(data), str(tmp_path / "o"), "-n",
                                        flag, "--marker-x 7"])
        assert res.exit_code == 0, (flag, res.output)
        lines = [ln for ln in res.output.splitlines() if "--marker-x 7" in ln]
        assert lines, flag
    # and each flag variable (make's LEAVE_OUT=1: build's --leave-out) the stages that take it
    for var, words in plan.FLAG_VARS.items():
        flag = "--" + var.lower().replace("_", "-")
        res = CliRunner().invoke(main, ["build", str(data), str(tmp_path / "o"), "-n", flag])
        assert res.exit_code == 0, (flag, res.output)
        took = {ln.split()[1] for ln in res.output.splitlines() if " ".join(words) in ln}
        assert took == {s.command[0] for s in plan.PLAN
                        if any(getattr(t, "var", None) == var for t in s.command)}, took
        assert took == {"segment", "landmark-auto", "register"}
