"""register does not depend on how the meshes' triangles are wound (issue 12): a scan (or
template) wound the other way gives the same registered vertices. On two cleaned sample_data
scans, with the refinement make all uses (fewer iterations: one per stiffness level exercises
every step)."""

import numpy as np
import pytest
from conftest import SAMPLE, run_cli

from facecli.formats.landmarks import read_landmarks_json
from facecli.formats.mesh import Mesh, read_mesh
from facecli.stages.register import register

REFINE = 4


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """(template Mesh, its landmarks, scan Mesh, its landmarks, paths) of face01 → face02."""
    if not (SAMPLE / "scans").is_dir():
        pytest.skip("sample_data is missing")
    d = tmp_path_factory.mktemp("inv")
    out = []
    for name in ("face01", "face02"):
        for args in (("clean", SAMPLE / f"scans/{name}.ply", "-o", d / f"{name}.ply"),
                     ("annotate-import", SAMPLE / f"landmarks/{name}.pp", "--mesh", d / f"{name}.ply",
                      "-o", d / f"{name}.json")):
            res = run_cli(*args, "-q")
            assert res.returncode == 0, res.stderr
        out += [read_mesh(d / f"{name}.ply", no_texture=True),
                read_landmarks_json(d / f"{name}.json")["points"]]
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


@pytest.mark.parametrize("flip", ["scan", "template", "both"])
def test_triangle_winding_does_not_change_the_registration(pair, base, flip):
    t, tl, s, sl, _ = pair
    tf = t.faces[:, ::-1] if flip in ("template", "both") else t.faces
    scan = moved(s, faces=s.faces[:, ::-1]) if flip in ("scan", "both") else s
    same(register(t.vertices, tf, tl, scan, sl, refine=REFINE), base, atol=1e-9)

