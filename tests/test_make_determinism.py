"""Determinism: the same inputs give byte-identical outputs across runs, with `make -j1` and
`make -j2`. Every file of OUT is compared, none excluded: outputs carry no dates or host
names (PLY/NPZ provenance records input files by folder/name and sha256, NPZ members have a
fixed date, EXR a fixed DateTime). Both builds use the same OUT path, as rebuilding `build/`
does: evaluation.json and the figures name the build folder they were made from."""

import subprocess

from make_support import (
    ROOT,
    assert_same_build,
    build,
    make_env,
    reference_build,
    reference_out,
    small_dataset,
)


def test_make_j1_gives_the_bytes_of_make_j2(tmp_path_factory):
    with reference_out(tmp_path_factory) as (reference, out):  # make -j2, uninterrupted
        build(small_dataset(tmp_path_factory), out, jobs=1)
        assert_same_build(reference, out)


def test_an_up_to_date_build_has_nothing_to_run_but_check_data(tmp_path_factory):
    """Every output a rule writes is one make knows (no undeclared outputs make would miss):
    on a finished build `make all` would run check-data only."""
    reference, _ = reference_build(tmp_path_factory)
    res = subprocess.run(["make", "-n", "all", f"DATA={small_dataset(tmp_path_factory)}",
                          f"OUT={reference}"], cwd=ROOT, env=make_env(), capture_output=True,
                         text=True)
    assert res.returncode == 0, res.stderr
    commands = [line for line in res.stdout.splitlines() if "facecli" in line]
    assert len(commands) == 1 and " check-data " in commands[0], res.stdout
