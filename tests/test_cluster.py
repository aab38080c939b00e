"""facecli build on a real Dask cluster (a scheduler and two worker processes on 127.0.0.1):
the model equals make's to float32 precision, also when a worker dies mid-build."""

import contextlib
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from facecli.formats.archive import load_npz
from facecli.formats.build import Build

from conftest import ROOT
from make_support import reference_build, small_dataset

DASK = str(Path(sys.executable).parent / "dask")
SAMPLE = ROOT / "sample_data"


def _make_commands(out, *variables, data=SAMPLE):
    """The facecli commands `make -n all` would run (argv after `facecli`), as tuples."""
    res = subprocess.run(["make", "-n", "--no-print-directory", "all", f"DATA={data}",
                          f"OUT={out}", *variables], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    text = res.stdout.replace("\\\n", " ")
    cmds = set()
    for line in text.splitlines():
        words = shlex.split(line)
        if words and words[0].endswith("/facecli") and words[1] != "check-data":
            cmds.add(tuple(words[1:]))
    return cmds


def test_build_runs_the_commands_make_runs(tmp_path):
    """The task graph is the Makefile's pipeline: the same commands, arguments and options
    (stage option strings passed through, make's --refine 20 default unless given)."""
    from facecli.formats.dataset import check_dataset
    from facecli.plan import tasks as pipeline

    out = tmp_path / "out"
    opts = {"REGISTER_OPTS": "--refine 5", "ALIGN_OPTS": "--scale", "PCA_OPTS": "--variance 0.9",
            "TEXWARP_OPTS": "--method tps", "CLEAN_OPTS": "--smooth-steps 3",
            "PRUNE_OPTS": "--texture-size 400x200"}
    want = _make_commands(out, *[f"{k}={v}" for k, v in opts.items()])
    tasks = pipeline(SAMPLE, out, check_dataset(SAMPLE), opts)
    got = {t.args for t in tasks}
    assert got == want
    keys = [t.key for t in tasks]
    for i, t in enumerate(tasks):  # each task after the ones it waits for
        assert set(t.deps) <= set(keys[:i]), t.key
    default = pipeline(SAMPLE, out, check_dataset(SAMPLE), {})
    assert {t.args for t in default} == _make_commands(out)  # make's --refine 20 default
    assert not any(t.args[0] == "landmark-consensus" for t in default)
    for n in (3, 20):  # make's CONSENSUS_SCANS: a first pass over the first n annotated scans
        more = pipeline(SAMPLE, out, check_dataset(SAMPLE), {}, consensus_scans=n)
        assert {t.args for t in more} == _make_commands(out, f"CONSENSUS_SCANS={n}")
        assert sum(t.args[0] == "register" for t in more) == 15 + min(n, 14)
        assert sum(t.args[0] == "landmark-consensus" for t in more) == 1
    # LEAVE_OUT=1 (build's --leave-out): --leave-out on the stages that may refuse a scan
    leave = pipeline(SAMPLE, out, check_dataset(SAMPLE), {"LEAVE_OUT": "1"})
    assert {t.args for t in leave} == _make_commands(out, "LEAVE_OUT=1")
    assert {t.args[0] for t in leave if "--leave-out" in t.args} == {"register"}  # all annotated
    shape_only = pipeline(SAMPLE, out, check_dataset(SAMPLE), {"CLEAN_OPTS": "--no-texture"},
                          textured=False)  # no texwarp, align without --textures
    assert {t.args for t in shape_only} == _make_commands(out, "CLEAN_OPTS=--no-texture")


def test_a_task_reports_a_bad_input_as_its_result_and_skips_after_a_failed_one(tmp_path):
    """A bad input is the command's own one-line error and exit code, returned (so the
    scheduler does not retry it), the output absent; a task after a failed one does not run."""
    from facecli.cli.runner import run_command
    from facecli.cluster import message

    bad = tmp_path / "scan.ply"
    bad.write_text("ply\nformat ascii 1.0\nend_header\n")
    res = run_command(["clean", bad, "-o", tmp_path / "out.ply"])
    assert res["code"] not in (0, None) and "Traceback" not in res["stderr"]
    assert message(res).startswith("facecli clean: error: ") and str(bad) in message(res)
    assert not (tmp_path / "out.ply").exists()
    skipped = run_command(["clean", bad, "-o", tmp_path / "out.ply"], {"code": 0}, res)
    assert skipped["code"] is None and skipped["stderr"] == ""
    ok = run_command(["--version"])
    assert ok["code"] == 0


def test_build_finds_landmarks_as_make_does_for_scans_without_a_landmark_file(tmp_path):
    import shutil

    from facecli.formats.dataset import check_dataset
    from facecli.plan import tasks as pipeline

    data = tmp_path / "data"
    (data / "scans").mkdir(parents=True)
    (data / "landmarks").mkdir()
    for n in ("face01", "face02", "face03", "face04"):
        for f in (SAMPLE / "scans").glob(f"{n}.*"):
            shutil.copy(f, data / "scans")
        if n != "face03":  # face03 gets make's landmark-prior + landmark-auto
            shutil.copy(SAMPLE / "landmarks" / f"{n}.pp", data / "landmarks")
    out = tmp_path / "out"
    want = _make_commands(out, "AUTO_OPTS=--max-rms 9", data=data)
    tasks = pipeline(data, out, check_dataset(data), {"AUTO_OPTS": "--max-rms 9"})
    assert {t.args for t in tasks} == want
    assert any(t.args[0] == "landmark-auto" for t in tasks)


@pytest.mark.parametrize("content", [None, b"not json\n", b"[1, 2]", b'{"address": 7}',
                                     b'{"type": "Scheduler"}', b"[" * 100_000, b"\xff\xfe{}",
                                     b" " * (2 << 20)])
def test_a_scheduler_file_missing_or_not_a_schedulers_gets_one_line_at_once(tmp_path, content):
    """--scheduler FILE.json: distributed polled for a missing file forever, and a file that is
    not JSON ended in an internal error (exit 70); facecli reads the file itself."""
    sched = tmp_path / "scheduler.json"
    if content is not None:
        sched.write_bytes(content)
    start = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "facecli", "build", str(SAMPLE),
                          str(tmp_path / "out"), "--scheduler", str(sched)],
                         capture_output=True, text=True, timeout=40)
    took = time.monotonic() - start
    lines = res.stderr.splitlines()
    assert res.returncode == 3 and len(lines) == 1, res.stderr
    assert lines[0].startswith(f"facecli build: error: {sched}: "), res.stderr
    assert ("no such scheduler file" if content is None else "not a scheduler file") in lines[0]
    assert took < 20 and not (tmp_path / "out").exists()


@pytest.mark.parametrize("how", ["file", "address"])
def test_a_scheduler_address_where_nothing_listens_gets_one_line_at_once(tmp_path, how):
    """A scheduler file left behind by a stopped scheduler (or an address of nothing): one line
    at once, where distributed retried for 30 s."""
    address = f"tcp://127.0.0.1:{_free_port()}"
    given = address
    if how == "file":
        given = str(tmp_path / "scheduler.json")
        Path(given).write_text(f'{{"type": "Scheduler", "address": "{address}"}}')
    start = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "facecli", "build", str(SAMPLE),
                          str(tmp_path / "out"), "--scheduler", given],
                         capture_output=True, text=True, timeout=60)
    took = time.monotonic() - start
    lines = res.stderr.splitlines()
    assert res.returncode == 1 and len(lines) == 1, res.stderr
    assert lines[0].startswith(f"facecli build: error: cannot reach the Dask scheduler {address}")
    assert "nothing listens there" in lines[0] and took < 20, (took, res.stderr)


distributed = pytest.importorskip("distributed")



def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def dask_cluster(tmp_path):
    """(address, [worker Popen, worker Popen]): `dask scheduler` and two `dask worker`
    processes without nannies (a killed worker stays dead), one thread each."""
    with _cluster(tmp_path) as (address, _, workers):
        yield address, workers


@contextlib.contextmanager
def _cluster(tmp_path):
    """(address, scheduler Popen, [worker Popen, worker Popen]) of dask_cluster."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    logs = tmp_path / "logs"
    logs.mkdir()
    procs = [subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL,
                              stderr=open(logs / "scheduler.log", "w"))]
    workers = [subprocess.Popen([DASK, "worker", address, "--nthreads", "1", "--no-nanny",
                                 "--no-dashboard", "--host", "127.0.0.1", "--name", f"w{i}"],
                                stdout=subprocess.DEVNULL, stderr=open(logs / f"w{i}.log", "w"))
               for i in range(2)]
    procs += workers
    from distributed import Client

    try:
        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
        yield address, procs[0], workers
    finally:
        for p in reversed(procs):  # workers killed (nothing of theirs to keep), then the scheduler
            if p.poll() is None:
                p.send_signal(signal.SIGKILL if p in workers else signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def _build(address, out, data=SAMPLE, **kw):
    return subprocess.Popen([sys.executable, "-m", "facecli", "build", str(data),
                             str(out), "--scheduler", address, "--until", "model"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _assert_same_model(got_path, want_path):
    got, want = load_npz(got_path, "model"), load_npz(want_path, "model")
    assert set(got) == set(want)
    for key, w in want.items():
        g = got[key]
        if key == "provenance":
            continue
        assert g.shape == w.shape, key
        if w.dtype.kind == "f":
            scale = max(float(np.abs(w).max()), 1e-300)
            assert float(np.abs(g - w).max()) <= 1e-5 * scale, key
        else:
            assert np.array_equal(g, w), key


def _assert_complete_layout(out, names):
    b = Build(out)
    for folder in ("clean", "landmarks", "full", "registered", "textures"):
        assert b.names(folder) == names, folder
    assert b.template.is_file() and b.template_landmarks.is_file() and b.aligned.is_file()


@pytest.mark.build
def test_build_on_a_dask_cluster_gives_makes_model(dask_cluster, sample_build, tmp_path):
    address, _ = dask_cluster
    out = tmp_path / "out"
    proc = _build(address, out)
    _, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err
    _assert_complete_layout(out, Build(sample_build).names())
    _assert_same_model(out / "model.npz", sample_build / "model.npz")


@pytest.mark.build
def test_build_survives_a_worker_killed_mid_build(dask_cluster, tmp_path_factory, tmp_path):
    # the small simulated dataset of the make tests (3 scans) and its `make all` build
    data, (reference, _) = small_dataset(tmp_path_factory), reference_build(tmp_path_factory)
    address, workers = dask_cluster
    out = tmp_path / "out"
    proc = _build(address, out, data)
    deadline = time.monotonic() + 600
    while not Build(out).names("clean"):  # the per-scan tasks under way on both workers
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
        time.sleep(0.05)
    os.kill(workers[0].pid, signal.SIGKILL)
    workers[0].wait(timeout=30)
    _, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err
    # the user is told (the build said nothing): one line, the others' progress around it
    left = [ln for ln in err.splitlines() if "left the cluster" in ln]
    assert len(left) == 1 and left[0].startswith("facecli build: 1 worker(s) left the cluster ("), err
    assert "1 remain): their tasks run again on the others" in left[0], err
    _assert_complete_layout(out, Build(reference).names())
    _assert_same_model(out / "model.npz", reference / "model.npz")


@pytest.mark.build
def test_a_scheduler_dying_mid_build_gets_facecli_line_and_no_dask_traceback(tmp_path_factory,
                                                                             tmp_path):
    """The scheduler killed while the per-scan tasks run: one line of facecli's, no lines of
    distributed's logger (its client logged a 30-line traceback first)."""
    data = small_dataset(tmp_path_factory)
    out = tmp_path / "out"
    with _cluster(tmp_path) as (address, scheduler, _):
        proc = _build(address, out, data)
        deadline = time.monotonic() + 300
        while not Build(out).names("clean"):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
        scheduler.kill()
        _, err = proc.communicate(timeout=120)
    lines = err.splitlines()
    assert proc.returncode == 1, err
    assert "Traceback" not in err and "distributed" not in err, err
    assert all(ln.startswith("build [") for ln in lines[:-1]), err
    assert lines[-1].startswith("facecli build: error: lost the connection to the Dask "
                                "scheduler"), err


@pytest.mark.build
def test_a_task_that_wrote_none_of_its_outputs_fails_as_itself(dask_cluster, tmp_path_factory,
                                                               tmp_path):
    """--register-opts --help: register prints its help and writes nothing; the build stops at
    register's task (it blamed prune, missing its input)."""
    data = small_dataset(tmp_path_factory)
    address, _ = dask_cluster
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "facecli", "build", str(data), str(out),
                           "--scheduler", address, "--until", "model", "--register-opts", "--help"],
                          capture_output=True, text=True, timeout=300)
    last = proc.stderr.splitlines()[-1]
    assert proc.returncode == 2, proc.stderr
    assert last.startswith("facecli build: error: facecli register: ran nothing (an option such "
                           "as --help in --register-opts?): wrote none of its outputs ("), last
    assert "(task register-face0" in last and "prune" not in last, last
    assert not (out / "template").exists()
