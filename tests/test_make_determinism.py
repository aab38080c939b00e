"""Determinism: the same inputs give byte-identical outputs across runs, with `make -j1` and
`make -j2`. Every file of OUT is compared, none excluded: outputs carry no dates or host
names (PLY/NPZ provenance records input files by folder/name and sha256, NPZ members have a
fixed date, EXR a fixed DateTime). Both builds use the same OUT path, as rebuilding `build/`
does: evaluation.json and the figures name the build folder they were made from."""

import shutil

from make_support import assert_same_build, build, reference_build, small_dataset


def test_make_j1_gives_the_bytes_of_make_j2(tmp_path_factory):
    reference, out = reference_build(tmp_path_factory)  # make -j2, uninterrupted
    try:
        build(small_dataset(tmp_path_factory), out, jobs=1)
        assert_same_build(reference, out)
    finally:
        shutil.rmtree(out, ignore_errors=True)
