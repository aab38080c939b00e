"""One OpenBLAS thread for the per-scan stages (facecli/blas.py): their small matrix products
gain nothing from a second thread, whose busy-waiting cost register 0.5–0.7 s of CPU."""

import contextlib

import pytest
from click.testing import CliRunner

import facecli.blas as blas
from facecli.cli import main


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
