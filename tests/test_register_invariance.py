"""register does not depend on where the meshes sit or how their triangles are wound (issue 12):
a template in a scanner's world frame 20 m away registers like one at the origin, a translated
scan gives the translated registration, and a scan (or template) wound the other way gives the
same registered vertices. On two cleaned sample_data scans, with the refinement make all uses
(two iterations exercise every step of it)."""

import numpy as np
import pytest

from facecli.formats.landmarks import read_landmarks_json
from facecli.formats.mesh import Mesh, read_mesh, write_ply
from facecli.stages.register import register

from conftest import SAMPLE, cleaned_sample_scans, run_cli

FAR = np.array([-20_000.0, 10_000.0, 20_000.0])  # mm: a scanner's world frame, 20 m off
REFINE = 8  # 6, 4, 2 and 2 iterations per stiffness level: the accelerated steps run too


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """(template Mesh, its landmarks, scan Mesh, its landmarks, paths) of face01 → face02."""
    if not (SAMPLE / "scans").is_dir():
        pytest.skip("sample_data is missing")
    d = tmp_path_factory.mktemp("inv")
    out = cleaned_sample_scans(d, ("face01", "face02"))
    return (*out, d)


@pytest.fixture(scope="module")
def base(pair):
    t, tl, s, sl, _ = pair
    return register(t.vertices, t.faces, tl, s, sl, refine=REFINE)


def moved(mesh, vertices=None, faces=None):
    return Mesh(mesh.vertices if vertices is None else vertices,
                mesh.faces if faces is None else faces, mesh.uv, None, dict(mesh.props))


def same(a, b, shift=0.0, atol=1e-6):
    assert np.abs(a["vertices"] - shift - b["vertices"]).max() <= atol
    for key in ("valid", "border"):
        assert np.array_equal(a[key], b[key]), key


def test_a_template_20_m_away_registers_like_one_at_the_origin(pair, base):
    t, tl, s, sl, _ = pair
    same(register(t.vertices + FAR, t.faces, tl + FAR, s, sl, refine=REFINE), base)


def test_a_translated_scan_gives_the_translated_registration(pair, base):
    t, tl, s, sl, _ = pair
    same(register(t.vertices, t.faces, tl, moved(s, s.vertices + FAR), sl + FAR, refine=REFINE),
         base, shift=FAR)


@pytest.mark.parametrize("flip", ["scan", "template", "both"])
def test_triangle_winding_does_not_change_the_registration(pair, base, flip):
    t, tl, s, sl, _ = pair
    tf = t.faces[:, ::-1] if flip in ("template", "both") else t.faces
    scan = moved(s, faces=s.faces[:, ::-1]) if flip in ("scan", "both") else s
    same(register(t.vertices, tf, tl, scan, sl, refine=REFINE), base, atol=1e-9)


def test_register_accepts_a_template_in_a_world_frame(pair, tmp_path):
    """Through the CLI: the offset template is not refused as "landmarks degenerate"."""
    from facecli.formats.landmarks import write_landmarks_json

    t, tl, _, _, d = pair
    write_ply(tmp_path / "far.ply", moved(t, t.vertices + FAR))
    write_landmarks_json(tmp_path / "far.json", tl + FAR)
    res = run_cli("register", tmp_path / "far.ply", tmp_path / "far.json", d / "face02.ply",
                  d / "face02.json", "-o", tmp_path / "r.ply", "--refine", "0")
    assert res.returncode == 0, res.stderr
    reg = read_mesh(tmp_path / "r.ply", no_texture=True)
    want = register(t.vertices, t.faces, tl, read_mesh(d / "face02.ply", no_texture=True),
                    read_landmarks_json(d / "face02.json")["points"])
    assert np.abs(reg.vertices - want["vertices"]).max() < 1e-6


def test_register_reports_the_cpu_time_of_each_step_covering_the_whole_call(pair):
    """The timing hook `make bench` prints: every step by name, the refine levels that ran
    (with their parts, "refine: …", inside them), and the top-level steps add up to the call."""
    import time

    t, tl, s, sl, _ = pair
    start = time.process_time()
    timings = register(t.vertices, t.faces, tl, s, sl, refine=REFINE)["timings"]
    total = time.process_time() - start
    for step in ("landmark checks", "TPS warp", "fold check", "scan tree and labels", "warp gap check",
                 "closest points", "valid/border flags", "hole fill",
                 "refine: forward closest points", "refine: backward closest points",
                 "refine: smoothing solves", "refine: acceleration"):
        assert timings[step] >= 0, step
    levels = [k for k in timings if k.startswith("refine level")]
    assert [k.split(" (")[0] for k in levels] == [f"refine level {i}" for i in (1, 2, 3, 4)]
    top = sum(v for k, v in timings.items() if not k.startswith("refine:"))
    assert 0.8 * total <= top <= total + 1e-6
    assert sum(v for k, v in timings.items() if k.startswith("refine:")) \
        <= sum(timings[k] for k in levels) + 1e-6


@pytest.mark.parametrize("refine, landmark_rms", [(0, 1.0), (REFINE, 0.0), (REFINE, 1.0)])
def test_register_queries_the_scan_once_per_iteration_and_once_for_the_closest_point_step(
        pair, monkeypatch, refine, landmark_rms):
    """The exact warp's closest points serve the warp gap check and, when the refinement starts
    from that warp (landmark_rms 0), its first iteration, or, without refinement, the
    closest-point step: no query is made twice. From the smoothing warp the first iteration
    queries that warp (every 10th point). `--refine 8` runs 6, 4, 2 and 2 iterations (the
    coarse levels get more: refine_schedule)."""
    import facecli.stages.register as reg

    t, tl, s, sl, _ = pair
    calls, query = [], reg.closest_points

    def counted(vertices, *args, **kwargs):
        calls.append(vertices is s.vertices)
        return query(vertices, *args, **kwargs)

    monkeypatch.setattr(reg, "closest_points", counted)
    register(t.vertices, t.faces, tl, s, sl, refine=refine, landmark_rms=landmark_rms)
    smoothing = refine > 0 and landmark_rms > 0
    assert sum(calls) == reg.refine_schedule(refine)[2].sum() + 1 + smoothing \
        == {0: 1, 8: 15 + smoothing}[refine]
