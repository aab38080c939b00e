"""One OpenBLAS thread for the per-scan stages (facecli/blas.py): their small matrix products
gain nothing from a second thread, whose busy-waiting cost register 0.5–0.7 s of CPU."""

import contextlib

import pytest
from click.testing import CliRunner

import facecli.blas as blas
from facecli.cli import ONE_THREAD_COMMANDS, main


def _counts():
    return [get() for _, get in blas._openblas_setters()]


@pytest.fixture
def two_threads():
    """Every bundled OpenBLAS set to two threads (skips without one)."""
    if not blas._openblas_setters():
        pytest.skip("no bundled OpenBLAS")
    for set_threads, _ in blas._openblas_setters():
        set_threads(2)


def test_one_blas_thread_inside_the_block_and_the_counts_back_after(monkeypatch, two_threads):
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    with blas.one_blas_thread():
        assert _counts() == [1] * len(_counts())
    assert _counts() == [2] * len(_counts())


def test_the_users_choice_of_threads_is_left_alone(monkeypatch, two_threads):
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    with blas.one_blas_thread():
        assert _counts() == [2] * len(_counts())


@pytest.mark.parametrize("args, one_thread", [
    (["crop", "missing.ply", "--template", "missing.ply", "-o", "out.ply"], True),
    (["register", "t.ply", "t.json", "s.ply", "s.json", "-o", "out.ply"], True),
    (["texwarp", "s.ply", "s.json", "--template", "t.ply", "--registered", "r.ply", "-o", "o.exr"], True),
    (["render", "registration", "r.ply", "s.ply", "-o", "o.png"], True),
    (["render", "figures", "m.npz", "-o", "figs"], False),
    (["align", "missing.ply", "-o", "out.npz"], False),
])
def test_the_per_scan_stages_run_with_one_thread_and_the_all_scan_steps_keep_theirs(
        monkeypatch, tmp_path, args, one_thread):
    entered = []

    @contextlib.contextmanager
    def recording():
        entered.append(True)
        yield

    monkeypatch.setattr(blas, "one_blas_thread", recording)
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(main, args)
    assert result.exit_code != 0  # missing inputs: a one-line error, but the stage ran
    assert bool(entered) == one_thread, result.output


def test_every_one_thread_entry_names_a_command():
    # a misspelt or renamed command in COMMANDS's one-thread field would silently run threaded
    import click

    for words in ONE_THREAD_COMMANDS:
        command = main
        for word in words:
            assert isinstance(command, click.Group), words
            command = command.get_command(None, word)
            assert command is not None, words
        assert not isinstance(command, click.Group), words


@pytest.mark.parametrize("argv, expected", [
    (["crop", "a.ply"], "1"), (["render", "registration", "r.ply"], "1"),
    (["render", "figures", "m.npz"], None), (["align", "a.ply"], None), (["build", "d", "o"], None),
    ([], None),
])
def test_a_one_thread_stage_process_starts_with_one_openblas_thread(argv, expected):
    environ = {}
    assert blas.one_thread_process(argv, ONE_THREAD_COMMANDS, environ) == (expected is not None)
    assert environ.get("OPENBLAS_NUM_THREADS") == expected
    chosen = {"OPENBLAS_NUM_THREADS": "2"}
    assert not blas.one_thread_process(argv, ONE_THREAD_COMMANDS, chosen)
    assert chosen == {"OPENBLAS_NUM_THREADS": "2"}


def test_the_program_sets_it_before_the_command_imports_numpy(tmp_path):
    # the entry point not calling one_thread_process: OpenBLAS would start its threads
    import os
    import subprocess
    import sys

    code = ("import os, sys\nsys.argv = ['facecli', 'crop', '--help']\n"
            "import facecli._process as p\ndef stay(code):\n    raise SystemExit(code)\n"
            "p.exit_now = stay\n"  # a per-scan stage's process ends in exit_now: stay to look
            "from facecli.__main__ import run\ntry:\n    run()\nexcept SystemExit:\n    pass\n"
            "print('numpy' in sys.modules, os.environ.get('OPENBLAS_NUM_THREADS'))")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=tmp_path, check=True).stdout.split()
    assert out[-2:] == ["False", "1"]


EXIT_PROBE = """import atexit, sys
from facecli._process import exit_now
atexit.register(lambda: print("torn down", flush=True))
print("said", end="")  # unflushed: exit_now flushes it
if {traced}:
    sys.settrace(lambda *a: None)
exit_now({code!r})
"""


@pytest.mark.parametrize("code, status, err", [(None, 0, ""), (0, 0, ""), (3, 3, ""),
                                               ("a message", 1, "a message")])
def test_a_per_scan_stage_ends_with_its_exit_status_and_its_output_flushed(code, status, err):
    # exit_now losing the status, or the output still in its buffer: the make recipe or the
    # user would see success for an error, or nothing
    import os
    import subprocess
    import sys

    buffered = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    for traced in (False, True):
        res = subprocess.run([sys.executable, "-c", EXIT_PROBE.format(traced=traced, code=code)],
                             capture_output=True, text=True, env=buffered)
        assert res.returncode == status and res.stderr.strip() == err
        # the interpreter's tear-down (atexit) is skipped, unless a tracer or profiler needs it
        assert res.stdout == ("said" + ("torn down\n" if traced else ""))


def test_the_program_skips_the_tear_down_only_for_the_per_scan_stages(tmp_path):
    import subprocess
    import sys

    code = ("import atexit, sys\natexit.register(lambda: print('torn down'))\n"
            "sys.argv = ['facecli'] + sys.argv[1:]\nfrom facecli.__main__ import run\nrun()\n")
    for argv, torn in ((["crop", "--help"], False), (["align", "--help"], True),
                       (["render", "registration", "--help"], False),
                       (["render", "figures", "--help"], True)):
        res = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True,
                             text=True, cwd=tmp_path)
        assert res.returncode == 0 and "Usage" in res.stdout, res.stderr
        assert ("torn down" in res.stdout) == torn, argv
