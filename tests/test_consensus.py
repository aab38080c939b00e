"""Consensus template landmarks (stages.consensus, `facecli landmark-consensus`): the mean of
where the annotated scans' own landmarks lie on the template cancels the template's annotation
error; an annotation far from the others is left out; bad input is a one-line error.

The meshes are conftest's curved patch (160 × 80 mm); each "registration" is the template moved
rigidly onto its scan (a perfect registration), so where a scan's landmarks lie on the template
is exactly known: its true landmarks plus its annotation noise."""

import json

import numpy as np

from facecli.formats.landmarks import read_landmarks_json, write_landmarks_json
from facecli.formats.mesh import Mesh, write_ply
from facecli.geometry.closest import closest_points
from facecli.stages.consensus import consensus_landmarks

from conftest import curved_patch, rotation, run_cli

NOISE_MM = 1.2


def population(k, seed=0):
    """Template (V, F), true landmarks (9, 3) on it, its manual landmarks (true + noise, on the
    surface), and k (registration vertices, scan landmarks) pairs, each scan rigidly moved."""
    rng = np.random.default_rng(seed)
    V, F, _ = curved_patch()
    true = closest_points(V, F, np.c_[rng.uniform(-50, 50, 9), rng.uniform(-30, 30, 9),
                                      np.full(9, 30.0)])[2]

    def annotate(points):
        noisy = points + rng.normal(0, NOISE_MM / np.sqrt(2), (9, 3)) * [1, 1, 0]
        return closest_points(V, F, noisy)[2]

    scans = []
    for _ in range(k):
        R, t = rotation(*rng.uniform(-180, 180, 3)), rng.uniform(-300, 300, 3)
        scans.append((V @ R.T + t, annotate(true) @ R.T + t))
    return V, F, true, annotate(true), scans


def test_the_consensus_cancels_the_template_annotators_noise():
    V, F, true, manual, scans = population(15)
    out = consensus_landmarks(V, F, manual, scans)
    manual_err = np.linalg.norm(manual - true, axis=1).mean()
    err = np.linalg.norm(out["points"] - true, axis=1).mean()
    print(f"manual {manual_err:.2f} mm, consensus {err:.2f} mm")
    assert err < 0.45 * manual_err          # ≈ 1/√16 of it, with room for chance
    assert out["use"].all() and out["located"].shape == (16, 9, 3)
    assert np.abs(out["shift"] - np.linalg.norm(out["points"] - manual, axis=1)).max() < 1e-9
    assert (closest_points(V, F, out["points"])[0] < 1e-9).all()   # on the template
    assert 0.3 * NOISE_MM < out["spread"].mean() < 1.5 * NOISE_MM


def test_an_annotation_far_from_the_others_is_left_out():
    V, F, true, manual, scans = population(8, seed=1)
    clean = consensus_landmarks(V, F, manual, scans)["points"]
    reg, lm = scans[3]
    lm = lm.copy()
    lm[[3, 6]] = lm[[6, 3]]   # nose_tip and nose_bridge swapped
    out = consensus_landmarks(V, F, manual, scans[:3] + [(reg, lm)] + scans[4:])
    assert not out["use"][4, 3] and not out["use"][4, 6] and out["use"].sum() == 9 * 9 - 2
    assert np.abs(out["points"] - clean).max() < 1.5 * NOISE_MM
    assert consensus_landmarks(V, F, manual, [])["shift"].max() < 1e-9   # alone: its own


def _files(tmp_path, k=4):
    V, F, _, manual, scans = population(k, seed=2)
    write_ply(tmp_path / "template.ply", Mesh(V, F))
    write_landmarks_json(tmp_path / "template.json", manual)
    args = []
    for i, (reg, lm) in enumerate(scans):
        write_ply(tmp_path / f"reg{i}.ply", Mesh(reg, F))
        write_landmarks_json(tmp_path / f"scan{i}.json", lm)
        args += [tmp_path / f"reg{i}.ply", tmp_path / f"scan{i}.json"]
    return V, F, manual, scans, args


def test_landmark_consensus_writes_the_library_result(tmp_path):
    V, F, manual, scans, args = _files(tmp_path)
    out = tmp_path / "consensus.json"
    res = run_cli("landmark-consensus", tmp_path / "template.ply", tmp_path / "template.json",
                  *args, "-o", out)
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    want = consensus_landmarks(V, F, manual, scans)
    assert np.abs(np.array(doc["points"]) - want["points"]).max() < 1e-5
    assert doc["source"] == "consensus" and doc["triangle"] == want["triangle"].tolist()
    # a template without texture coordinates: uv null, and register reads the file
    assert doc["uv"] == [[None, None]] * 9
    assert np.abs(read_landmarks_json(out)["points"] - want["points"]).max() < 1e-5
    mtime = out.stat().st_mtime_ns
    assert run_cli("landmark-consensus", tmp_path / "template.ply", tmp_path / "template.json",
                   *args, "-o", out).returncode == 0
    assert out.stat().st_mtime_ns == mtime   # same bytes: left as it is (make re-runs nothing)


def test_landmark_consensus_refuses_bad_input_in_one_line(tmp_path):
    args = _files(tmp_path, k=2)[-1]
    write_ply(tmp_path / "other.ply", Mesh(*curved_patch(30, 20)[:2]))
    out = tmp_path / "c.json"
    for bad, word in ((args[:3], "pairs"), ([tmp_path / "other.ply", args[1]], "topology"),
                      ([tmp_path / "missing.ply", args[1]], "missing.ply")):
        res = run_cli("landmark-consensus", tmp_path / "template.ply",
                      tmp_path / "template.json", *bad, "-o", out)
        lines = res.stderr.strip().splitlines()
        assert res.returncode != 0 and word in lines[-1], res.stderr
        assert "Traceback" not in res.stderr and not out.exists()
        if word != "pairs":  # a usage error shows the usage first, as click does
            assert len(lines) == 1, res.stderr


def test_make_refuses_a_consensus_count_that_is_not_a_number():
    import subprocess

    from conftest import ROOT

    for bad in ("x", "2 3", "-1"):
        res = subprocess.run(["make", "-n", "all", f"CONSENSUS_SCANS={bad}", "OUT=/tmp/unused"],
                             cwd=ROOT, capture_output=True, text=True)
        assert res.returncode != 0 and "CONSENSUS_SCANS" in res.stderr, res.stderr
        assert "want a number of scans" in res.stderr.strip().splitlines()[-1]
