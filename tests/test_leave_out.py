"""Leaving out a scan the build cannot landmark (issue 22, item 3): with LEAVE_OUT=1 (make) or
--leave-out (facecli build) a scan that segment, landmark-auto or register refuses is left out of
prune, align and pca with one warning line naming it and why, and the build finishes with a
model of the others; without it the build stops at that scan, as before. Left-out markers
(facecli.formats.leftout) stand in the scan's outputs, so that a later fix of its data rebuilds
it as any output is rebuilt.

One small simulated dataset (four scans of 3000 vertices, face04 without a landmark file);
landmark-auto is made to refuse face04 by --max-confidence 0.01 mm (its landmarks' confidence
is a few mm)."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from facecli.formats.archive import load_npz
from facecli.formats.leftout import read_left_out, write_left_out

from conftest import run_cli
from make_support import ROOT, facecli_command, make_env

REFUSE = "AUTO_OPTS=--max-confidence 0.01"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """The dataset: face01 (the template) to face04, face04 without a landmark file."""
    base = tmp_path_factory.mktemp("leave_out")
    subprocess.run([*facecli_command(), "simulate", str(base / "data"), "-n", "4", "--vertices",
                    "3000", "--texture-size", "100x50", "--seed", "7", "-q"], check=True, cwd=ROOT)
    (base / "data" / "landmarks" / "face04.pp").rename(base / "face04.pp")
    return base / "data"


def _make(data, out, *variables, goal="all"):
    return subprocess.run(["make", "-j2", goal, f"DATA={data}", f"OUT={out}", *variables],
                          cwd=ROOT, env=make_env(), capture_output=True, text=True)


def _warnings(stderr):
    return [ln for ln in stderr.splitlines() if "warning" in ln and "left out" in ln]


def test_a_marker_is_read_back_and_no_output_of_a_stage_reads_as_one(tmp_path, patch_scan):
    write_left_out(tmp_path / "full" / "face04.ply", "face04", "landmark-auto", "why: it is so")
    assert read_left_out(tmp_path / "full" / "face04.ply") == {
        "name": "face04", "stage": "landmark-auto", "reason": "why: it is so"}
    (tmp_path / "x.json").write_text(json.dumps({"names": [], "points": []}))
    for path in (patch_scan / "scan.ply", patch_scan / "scan.png", tmp_path / "x.json",
                 tmp_path / "missing.ply"):
        assert read_left_out(path) is None
    # a reader that does not know markers refuses one (one line), never reads it as a face
    res = run_cli("crop", tmp_path / "full" / "face04.ply", "--template", patch_scan / "scan.ply",
                  "-o", tmp_path / "c.ply")
    assert res.returncode == 0 and read_left_out(tmp_path / "c.ply")["stage"] == "landmark-auto"
    res = run_cli("align", tmp_path / "c.ply", patch_scan / "scan.ply", "-o", tmp_path / "a.npz")
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert "at least two" in res.stderr and "face04" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "a.npz").exists()


@pytest.mark.build
def test_make_leaves_a_refused_scan_out_and_stops_without_leave_out(data, tmp_path):
    out = tmp_path / "out"
    res = _make(data, out, REFUSE, "LEAVE_OUT=1")
    assert res.returncode == 0, res.stderr[-3000:]
    (line,) = _warnings(res.stderr)  # one warning line, naming the scan and why
    assert "face04" in line and "cannot be landmarked reliably" in line, line
    assert [str(n) for n in load_npz(out / "aligned.npz", "aligned")["names"]] == \
        ["face01", "face02", "face03"]
    report = json.loads((out / "evaluation.json").read_text())
    assert report["names"] == ["face01", "face02", "face03"]
    (gone,) = report["left_out"]  # the report says which scan was left out, and why
    assert gone["name"] == "face04" and gone["stage"] == "landmark-auto"
    assert "cannot be landmarked reliably" in gone["reason"]
    for f in ("landmarks/face04.json", "full/face04.ply", "registered/face04.ply",
              "textures/face04.exr", "figures/registration_face04.png"):
        assert read_left_out(out / f)["name"] == "face04", f
    assert read_left_out(out / "segments/face04.ply") is None  # segment found its face
    model_bytes = (out / "model.npz").read_bytes()
    # without LEAVE_OUT the build stops at face04 as before (the option is an input: its stamp
    # re-runs landmark-auto), naming it; nothing after it is rebuilt
    res = _make(data, out, REFUSE)
    assert res.returncode != 0
    assert "facecli landmark-auto: error:" in res.stderr and "face04" in res.stderr
    assert not _warnings(res.stderr) and (out / "model.npz").read_bytes() == model_bytes
    # a later fix of the scan's data (its landmark file) rebuilds it: it joins the model
    fixed = tmp_path / "data"
    shutil.copytree(data, fixed)
    shutil.copy(data.parent / "face04.pp", fixed / "landmarks")
    res = _make(fixed, out, REFUSE, "LEAVE_OUT=1", goal=str(out / "aligned.npz"))
    assert res.returncode == 0, res.stderr[-3000:]
    assert not _warnings(res.stderr)
    assert [str(n) for n in load_npz(out / "aligned.npz", "aligned")["names"]] == \
        ["face01", "face02", "face03", "face04"]
    assert read_left_out(out / "registered/face04.ply") is None


@pytest.mark.build
def test_facecli_build_leaves_a_refused_scan_out_with_leave_out(data, tmp_path):
    out = tmp_path / "out"
    args = [sys.executable, "-m", "facecli", "build", str(data), str(out), "--workers", "2",
            "--until", "model", "--auto-opts", "--max-confidence 0.01"]
    res = subprocess.run([*args, "--leave-out"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    (line,) = _warnings(res.stderr)
    assert "face04" in line and "cannot be landmarked reliably" in line, line
    aligned = load_npz(out / "aligned.npz", "aligned")
    assert [str(n) for n in aligned["names"]] == ["face01", "face02", "face03"]
    assert np.isfinite(aligned["shapes"]).all()
    assert read_left_out(out / "registered/face04.ply")["stage"] == "landmark-auto"
