"""The refinement's Anderson acceleration (register.refine_warp): in the same iterations it
gets a registration measurably closer to the true correspondence than plain iterations, and
plain iterations (anderson=0) are what they were. face01 -> face02 of sample_data, full
template, against the simulator's ground truth (measured: 20 iterations 1.92 mm plain,
1.67 mm accelerated)."""

import numpy as np
import pytest

from facecli.formats.landmarks import read_landmarks_json
from facecli.formats.mesh import read_mesh
from facecli.stages.register import register
from facecli.synthetic.groundtruth import correspondence_error, load_gt

from conftest import SAMPLE, run_cli


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    if not (SAMPLE / "scans").is_dir():
        pytest.skip("sample_data is missing")
    d = tmp_path_factory.mktemp("refine")
    out = []
    for name in ("face01", "face02"):
        for args in (("clean", SAMPLE / f"scans/{name}.ply", "-o", d / f"{name}.ply"),
                     ("annotate-import", SAMPLE / f"landmarks/{name}.pp", "--mesh", d / f"{name}.ply",
                      "-o", d / f"{name}.json")):
            res = run_cli(*args, "-q")
            assert res.returncode == 0, res.stderr
        out += [read_mesh(d / f"{name}.ply", no_texture=True),
                read_landmarks_json(d / f"{name}.json")["points"]]
    return out


def true_error(pair, anderson, iterations=20):
    t, tl, s, sl = pair
    reg = register(t.vertices, t.faces, tl, s, sl, refine=iterations, anderson=anderson)
    e, c = correspondence_error(t.vertices, reg["vertices"], load_gt(SAMPLE / "gt/face01_gt.npz"),
                                load_gt(SAMPLE / "gt/face02_gt.npz"))
    return float(e[c].mean()), reg


def test_accelerated_refinement_gets_closer_to_the_true_correspondence(pair):
    plain, _ = true_error(pair, anderson=0)
    accelerated, reg = true_error(pair, anderson=5)
    print(f"plain {plain:.3f} mm, accelerated {accelerated:.3f} mm")
    assert accelerated <= plain - 0.15
    assert np.isfinite(reg["vertices"]).all() and reg["valid"].mean() > 0.9
