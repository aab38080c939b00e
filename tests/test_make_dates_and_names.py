"""Datasets make used to mishandle: a scan dated in the future, names that differ only in
case, a template without a landmark file asked for by any target, landmarks in metres."""

import os
import re
import shutil
import subprocess
import time

import pytest

from make_support import FACECLI, ROOT, facecli_command, make_env, small_dataset, tree

pytestmark = pytest.mark.build


def _make(*args):
    return subprocess.run(["make", *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          env=make_env(), timeout=300)


def _commands(res):
    """The facecli commands a make run printed (besides check-data)."""
    return [ln.split()[1] for ln in res.stdout.splitlines()
            if ln.startswith(str(FACECLI.relative_to(ROOT))) and ln.split()[1] != "check-data"]


def test_a_scan_dated_in_the_future_is_built_once_and_then_up_to_date(tmp_path_factory, tmp_path):
    """A scan's mtime an hour ahead (a camera's clock): the next `make all` re-runs that scan's
    chain and the steps over all scans once, with the same bytes, and the one after runs
    nothing (before: every run re-made the colour file and restarted, for minutes)."""
    data, out = tmp_path / "data", tmp_path / "out"
    shutil.copytree(small_dataset(tmp_path_factory), data)
    assert _make("all", f"DATA={data}", f"OUT={out}").returncode == 0
    before = tree(out)
    scan = sorted((data / "scans").glob("*.ply"))[1]
    ahead = time.time() + 3600
    os.utime(scan, (ahead, ahead))
    first = _make("all", f"DATA={data}", f"OUT={out}")
    assert first.returncode == 0, first.stderr[-2000:]
    assert "clean" in _commands(first) and "dated in the future" in first.stderr
    second = _make("all", f"DATA={data}", f"OUT={out}")
    assert second.returncode == 0, second.stderr[-2000:]
    assert _commands(second) == [], second.stdout
    assert tree(out) == before


def test_names_that_differ_only_in_case_are_refused_naming_both(tmp_path_factory, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(small_dataset(tmp_path_factory), data)
    first = sorted((data / "scans").glob("*.ply"))[0]
    shutil.copy(first, first.with_name(first.stem.upper() + ".ply"))
    res = subprocess.run([*facecli_command(), "check-data", str(data)], capture_output=True,
                         text=True)
    assert res.returncode != 0 and len(res.stderr.strip().splitlines()) == 1
    assert first.name in res.stderr and first.stem.upper() + ".ply" in res.stderr
    assert "differ only in case" in res.stderr
    made = _make("all", f"DATA={data}", f"OUT={tmp_path / 'out'}")
    assert made.returncode != 0 and "differ only in case" in made.stderr
    assert not (tmp_path / "out" / "clean").exists()


@pytest.mark.parametrize("target", ["landmarks/face01.json", "full/face01.ply", "registered/face01.ply",
                                    "textures/face01.exr", "model.npz", "no/such/file"])
def test_every_target_of_a_template_without_landmarks_gets_facecli_s_line(tmp_path_factory,
                                                                         tmp_path, target):
    data, out = tmp_path / "data", tmp_path / "out"
    (data / "scans").mkdir(parents=True)
    for f in (small_dataset(tmp_path_factory) / "scans").glob("*"):
        if f.name.startswith(sorted(p.stem for p in f.parent.glob("*.ply"))[0]):
            shutil.copy(f, data / "scans" / f.name.replace(f.stem, "face01"))
    res = _make(out / target, f"DATA={data}", f"OUT={out}")
    assert res.returncode != 0
    assert "No rule to make target" not in res.stderr
    assert "the template scan must be annotated" in res.stderr and "face01" in res.stderr


def test_a_target_no_build_makes_is_named_by_make_s_own_line(tmp_path):
    res = _make(tmp_path / "out" / "nonsense.txt", "DATA=sample_data", f"OUT={tmp_path / 'out'}")
    assert res.returncode == 2 and "No rule to make target" not in res.stderr
    assert "nonsense.txt: not a file the build of DATA=sample_data makes" in res.stderr


def test_landmarks_in_metres_on_a_millimetre_scan_name_metres_and_the_fix(tmp_path_factory, tmp_path):
    data = small_dataset(tmp_path_factory)
    scan = sorted((data / "scans").glob("*.ply"))[0]
    clean = tmp_path / "clean.ply"
    subprocess.run([*facecli_command(), "clean", str(scan), "-o", str(clean), "-q"], check=True)
    pp = (data / "landmarks" / f"{scan.stem}.pp").read_text()
    metres = tmp_path / "m.pp"
    metres.write_text(re.sub(r'\b([xyz])="([-0-9.e]+)"',
                             lambda m: f'{m.group(1)}="{float(m.group(2)) / 1000:.7f}"', pp))
    res = subprocess.run([*facecli_command(), "annotate-import", str(metres), "--mesh", str(clean),
                          "-o", str(tmp_path / "lm.json")], capture_output=True, text=True)
    assert res.returncode != 0 and len(res.stderr.strip().splitlines()) == 1
    assert "looks like metres" in res.stderr and "scan is in millimetres" in res.stderr
    assert "annotate-import's --units m" in res.stderr and "ANNOTATE_OPTS" not in res.stderr
    assert not (tmp_path / "lm.json").exists()


def test_a_scan_named_like_an_option_is_refused_before_anything_runs(tmp_path_factory, tmp_path):
    """A scan `-rf.ply` (first by name, so the template by make's rule): one line naming the
    file and how to rename it, from check-data and from make (before: make's own "No rule to
    make target 'clean/.ply'", naming neither)."""
    data = tmp_path / "data"
    shutil.copytree(small_dataset(tmp_path_factory), data)
    first = sorted((data / "scans").glob("*.ply"))[0]
    first.rename(first.with_name("-rf.ply"))
    res = _make("all", f"DATA={data}", f"OUT={tmp_path / 'out'}")
    assert res.returncode != 0 and "No rule to make target" not in res.stderr
    assert "-rf.ply" in res.stderr and "rename it" in res.stderr
    assert not (tmp_path / "out" / "clean").exists()
