"""Helpers of the Makefile tests (test_make_interrupt.py, test_make_determinism.py): a small
simulated dataset, `make all` builds of it, and byte-for-byte comparison of two builds.

The dataset and the uninterrupted `make -j2 all` reference build are made once per test
run and shared by the files that use them, across pytest-xdist workers too (conftest.made_once);
each test builds again at the reference's OUT path, holding it alone (`reference_out`), and
removes its build when done.
"""

import contextlib
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import file_lock, made_once

ROOT = Path(__file__).resolve().parents[1]
FACECLI = ROOT / ".venv" / "bin" / "facecli"

# small enough for two builds in well under a minute on two cores: 3 scans (3 registrations,
# so pruning and the model have something to do), 3000 vertices, a 100×50 texture
DATASET_ARGS = ("-n", "3", "--vertices", "3000", "--texture-size", "100x50", "--seed", "7")


def facecli_command():
    return [str(FACECLI)] if FACECLI.exists() else [sys.executable, "-m", "facecli"]


def small_dataset(tmp_path_factory):
    """The simulated dataset folder (made once per run)."""
    def simulate(base):
        subprocess.run([*facecli_command(), "simulate", str(base / "data"), *DATASET_ARGS, "-q"],
                       check=True, cwd=ROOT)

    return made_once(tmp_path_factory, "make_small", simulate) / "data"


def make_command(data, out, jobs):
    return ["make", f"-j{jobs}", "all", f"DATA={data}", f"OUT={out}"]


def make_env():
    """The environment without the flags of a `make test` that runs these tests (its -j,
    jobserver and variables must not leak into the builds under test)."""
    return {k: v for k, v in os.environ.items()
            if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL", "MAKEOVERRIDES", "GNUMAKEFLAGS")}


def build(data, out, jobs=2):
    """`make -jJOBS all` from the repository root; returns the CompletedProcess (checked)."""
    res = subprocess.run(make_command(data, out, jobs), cwd=ROOT, env=make_env(),
                         capture_output=True, text=True)
    assert res.returncode == 0, f"make failed:\n{res.stderr[-3000:]}"
    return res


def reference_build(tmp_path_factory):
    """(reference, out): an uninterrupted `make -j2 all` of the small dataset, made once per
    run at path `out` and then renamed to `reference`; the tests build again at `out`
    (`reference_out`), because a few outputs name the build folder they were made in
    (evaluation.json's "build", the source line of the figures) and so differ between two OUT
    paths by design."""
    data = small_dataset(tmp_path_factory)

    def reference(base):
        build(data, base / "out", jobs=2)
        (base / "out").rename(base / "reference")

    base = made_once(tmp_path_factory, "make_builds", reference)
    return base / "reference", base / "out"


@contextlib.contextmanager
def reference_out(tmp_path_factory):
    """(reference, out) of reference_build, with `out` this test's alone (another test that
    asks waits) and removed afterwards."""
    reference, out = reference_build(tmp_path_factory)
    with file_lock(out.parent / "out.lock"):
        try:
            yield reference, out
        finally:
            shutil.rmtree(out, ignore_errors=True)


def tree(out):
    """{relative path: sha256} of every file under `out` (temporary files included: there must
    be none)."""
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(out).rglob("*")) if p.is_file()}


def assert_same_build(a, b):
    """Builds `a` and `b` hold the same files with the same bytes; names the ones that differ."""
    ta, tb = tree(a), tree(b)
    assert sorted(ta) == sorted(tb), (f"only in {a}: {sorted(set(ta) - set(tb))}; "
                                      f"only in {b}: {sorted(set(tb) - set(ta))}")
    differ = [k for k in ta if ta[k] != tb[k]]
    assert not differ, f"{len(differ)} of {len(ta)} files differ in bytes: {differ}"
    assert len(ta) > 30, f"only {len(ta)} files: not a whole build"
