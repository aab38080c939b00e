"""The refinement's Anderson acceleration (register.refine_warp): in the same iterations it
gets a registration measurably closer to the true correspondence than plain iterations
(anderson=0), and it stays put where there is nothing to move. face01 -> face02 of sample_data, full
template, against the simulator's ground truth (measured: 20 iterations 1.78 mm plain,
1.62 mm accelerated)."""

import numpy as np
import pytest

from facecli.stages.register import register
from facecli.synthetic.groundtruth import correspondence_error, load_gt

from conftest import SAMPLE, cleaned_sample_scans


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    if not (SAMPLE / "scans").is_dir():
        pytest.skip("sample_data is missing")
    return cleaned_sample_scans(tmp_path_factory.mktemp("refine"), ("face01", "face02"))


def true_error(pair, anderson, iterations=20):
    t, tl, s, sl = pair
    # from the exact spline, as measured: the acceleration alone (the smoothing start is
    # test_registration's, over whole datasets)
    reg = register(t.vertices, t.faces, tl, s, sl, refine=iterations, anderson=anderson,
                   landmark_rms=0.0)
    e, c = correspondence_error(t.vertices, reg["vertices"], load_gt(SAMPLE / "gt/face01_gt.npz"),
                                load_gt(SAMPLE / "gt/face02_gt.npz"))
    return float(e[c].mean()), reg


def test_accelerated_refinement_gets_closer_to_the_true_correspondence(pair):
    plain, _ = true_error(pair, anderson=0)
    accelerated, reg = true_error(pair, anderson=5)
    print(f"plain {plain:.3f} mm, accelerated {accelerated:.3f} mm")
    assert accelerated <= plain - 0.15
    assert np.isfinite(reg["vertices"]).all() and reg["valid"].mean() > 0.9



def test_a_mesh_refined_onto_itself_stays_where_it_is():
    """Every step is exactly zero (each point is its own closest point, integer coordinates):
    the acceleration has nothing to extrapolate from and must not solve with a zero matrix
    (it raised LinAlgError before)."""
    from facecli.formats.mesh import Mesh
    from facecli.geometry import meshops
    from facecli.geometry.closest import surface_tree
    from facecli.stages.register import refine_warp

    n = 30
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    a = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    F = np.r_[np.c_[a, a + 1, a + n], np.c_[a + 1, a + n + 1, a + n]]
    labels = meshops.boundary_labels(V, F)
    X = refine_warp(V.copy(), F, labels, Mesh(V, F), labels, surface_tree(V, F), 8, anderson=5)
    assert np.abs(X - V).max() == 0.0



def test_register_refines_from_the_smoothing_warp_its_option_names(pair):
    """Catches a CLI default that drifts from the library's LANDMARK_RMS (the command line
    spells it out), a register that ignores landmark_rms (warp_rms 0), and one that smooths
    the paper's method too (refine 0 must stay the exact interpolant)."""
    from facecli.cli.pipeline import register as register_command
    from facecli.stages.register import LANDMARK_RMS

    (param,) = [p for p in register_command.params if p.name == "landmark_rms"]
    assert param.default == LANDMARK_RMS
    t, tl, s, sl = pair
    for rms in (0.0, 0.7, 1.0):
        assert register(t.vertices, t.faces, tl, s, sl, refine=1,
                        landmark_rms=rms)["warp_rms"] == pytest.approx(rms, abs=0.005)
    assert register(t.vertices, t.faces, tl, s, sl, refine=0, landmark_rms=1.0)["warp_rms"] == 0


def test_a_process_factors_each_level_once_per_template(pair, monkeypatch):
    """The smoothing factorizations depend on the template alone: a second registration onto
    the same template reuses them (a `facecli build` worker registers many scans) with the
    same result, and another template is factored anew."""
    import scipy.sparse.linalg

    import facecli.stages.register as reg_module

    t, tl, s, sl = pair
    calls = []
    real = scipy.sparse.linalg.splu
    monkeypatch.setattr(scipy.sparse.linalg, "splu", lambda *a, **k: calls.append(1) or real(*a, **k))
    reg_module._FACTORS.clear()
    first = register(t.vertices, t.faces, tl, s, sl, refine=4)
    assert len(calls) == 4  # the four stiffness levels
    again = register(t.vertices, t.faces, tl, s, sl, refine=4)
    assert len(calls) == 4 and np.array_equal(first["vertices"], again["vertices"])
    # another template (here: the same points, another triangulation) is factored again
    flipped = t.faces[:, ::-1].copy()
    register(t.vertices, flipped, tl, s, sl, refine=4)
    assert len(calls) == 8 and len(reg_module._FACTORS) == 4
