"""Accuracy regressions: the registration error against ground truth.

Measured (docs/accuracy.md), mean over every counted template point:
- the paper's TPS + closest point (`register --refine 0`) against the full template on
  simpop_dev (template simpop01): 2.12 mm; the issue's bound is 2.6 mm;
- the pipeline's default (`make all`: 20 Anderson-accelerated iterations of regularized
  non-rigid ICP with sampled coarse levels, from the smoothest TPS within 1 mm RMS of the
  landmark pairs, then closest point; pruned template): 1.297 mm on simpop_dev (worst scan
  1.99), 1.312 mm on sample_data (1.93); from the exact TPS (`--landmark-rms 0`) 1.36 and
  1.34 mm, with the four levels' 5 iterations each and every point pulled at every level
  1.44 and 1.40 mm, with plain iterations 1.61 and 1.56 mm.
simpop_dev's bound is the issue's 1.30 mm (the registrations are deterministic: one BLAS
thread, pinned libraries); sample_data's leaves ~1.5 %. Each fails from the exact TPS.
The second population (conftest's sfm_data: six Surrey Face Model scans of 12 000 points,
`simulate --population sfm`): 1.581 mm, worst scan 1.98; its bounds leave ~2 %.
"""

import numpy as np
import pytest

from facecli.formats.mesh import read_mesh
from facecli.synthetic.groundtruth import correspondence_error, load_gt

from conftest import SAMPLE, SIMPOP, run_cli
from oracles import build_correspondence_errors

# dataset -> (bound on the mean over all counted points, bound on each scan's mean), mm
BOUNDS = {"simpop": (1.30, 2.05), "sample": (1.33, 1.98), "sfm": (1.61, 2.03)}


def _names(data):
    return sorted(p.stem for p in (data / "scans").iterdir() if p.suffix in (".ply", ".obj"))


@pytest.fixture(params=["simpop", "sample", "sfm"])
def build(request):
    out = request.getfixturevalue(f"{request.param}_build")
    data = {"simpop": SIMPOP, "sample": SAMPLE}.get(request.param)
    return request.param, data or request.getfixturevalue("sfm_data"), out


def test_every_scan_registered_in_template_topology(build):
    _, data, out = build
    template = read_mesh(out / "template" / "template.ply", no_texture=True)
    assert np.isfinite(template.uv).all() and (template.uv >= 0).all() and (template.uv <= 1).all()
    for name in _names(data):
        reg = read_mesh(out / "registered" / f"{name}.ply", no_texture=True)
        assert len(reg.vertices) == len(template.vertices)
        assert np.array_equal(reg.faces, template.faces)
        assert np.isfinite(reg.vertices).all()
        assert set(np.unique(reg.props["valid"])) <= {0.0, 1.0}
        assert reg.props["valid"].mean() > 0.98, name


def test_pipeline_registration_error_against_ground_truth(build):
    kind, data, out = build
    results = build_correspondence_errors(data, out)
    means = {n: float(e[c].mean()) for n, (e, c) in results.items()}
    overall = float(np.concatenate([e[c] for e, c in results.values()]).mean())
    print(f"{kind}: overall {overall:.3f} mm; " + ", ".join(f"{n} {m:.2f}" for n, m in means.items()))
    bound, per_scan = BOUNDS[kind]
    assert overall <= bound
    assert max(means.values()) <= per_scan, means
    for n, (_, c) in results.items():
        assert c.mean() > 0.9, f"{n}: only {c.mean():.0%} of the template lies on the scan"
    # the issue's bounds on the triangles (measured: none flipped or degenerate on simpop_dev,
    # one flipped triangle, 0.002 %, on sample_data)
    from facecli.evaluate.registration import mesh_uniformity

    template = read_mesh(out / "template" / "template.ply", no_texture=True)
    for name in _names(data):
        reg = read_mesh(out / "registered" / f"{name}.ply", no_texture=True)
        u = mesh_uniformity(template.vertices, reg.vertices, template.faces, reg.props["valid"] > 0)
        assert u["flipped_share"] <= 0.005 and u["degenerate_share"] <= 0.01, (name, u)


@pytest.mark.skipif(not (SIMPOP / "scans").is_dir(), reason="simpop_dev is not here")
def test_paper_method_on_simpop_meets_the_issue_bound(simpop_build, tmp_path):
    """The paper's TPS + closest point, full template simpop01, all eleven other scans."""
    out = simpop_build
    template = read_mesh(out / "clean" / "simpop01.ply", no_texture=True)
    gt_t = load_gt(SIMPOP / "gt" / "simpop01_gt.npz")
    errors, means = [], {}
    for name in _names(SIMPOP)[1:]:
        res = run_cli("register", out / "clean" / "simpop01.ply", out / "landmarks" / "simpop01.json",
                      out / "clean" / f"{name}.ply", out / "landmarks" / f"{name}.json",
                      "--refine", "0", "-o", tmp_path / f"{name}.ply", "-q")
        assert res.returncode == 0, res.stderr
        reg = read_mesh(tmp_path / f"{name}.ply", no_texture=True).vertices
        e, c = correspondence_error(template.vertices, reg, gt_t, load_gt(SIMPOP / "gt" / f"{name}_gt.npz"))
        errors.append(e[c])
        means[name] = round(float(e[c].mean()), 2)
    overall = float(np.concatenate(errors).mean())
    print(f"paper's method on simpop_dev: {overall:.3f} mm; {means}")
    assert overall <= 2.4  # measured 2.12; the issue asks ≤ 2.6


def test_template_pruned_to_the_common_extent(build):
    _, data, out = build
    full = read_mesh(out / "clean" / f"{_template_name(data)}.ply", no_texture=True)
    pruned = read_mesh(out / "template" / "template.ply", no_texture=True)
    assert 0.6 * len(full.vertices) < len(pruned.vertices) < len(full.vertices)


def _template_name(data):
    t = data / "template.txt"
    return t.read_text().strip() if t.exists() else _names(data)[0]


@pytest.mark.skipif(not (SIMPOP / "scans").is_dir(), reason="simpop_dev is not here")
def test_consensus_template_landmarks_cut_the_error_on_simpop(simpop_build, tmp_path):
    """make all's CONSENSUS_SCANS on simpop_dev, from the default build: the template's
    landmarks where its eleven registrations put the scans' own (landmark-consensus) are closer
    to the exact ones than the manual ones (measured 0.67 against 1.29 mm), and, registered
    from with the exact TPS (--landmark-rms 0), they cut the error of simpop03, 06 and 12
    (full template: 1.55 -> 1.41 mm). (The default's smoothing warp takes out the same template noise
    without the other scans: from it the consensus does not help, docs/accuracy.md.)"""
    from facecli.cli.files import read_landmark_json
    from facecli.stages.register import register

    out = simpop_build
    names = _names(SIMPOP)[1:]
    consensus = tmp_path / "consensus.json"
    res = run_cli("landmark-consensus", out / "clean/simpop01.ply", out / "landmarks/simpop01.json",
                  *[p for n in names for p in (out / f"full/{n}.ply", out / f"landmarks/{n}.json")],
                  "-o", consensus, "-q")
    assert res.returncode == 0, res.stderr
    gt_t = load_gt(SIMPOP / "gt" / "simpop01_gt.npz")
    exact = gt_t["landmarks_gt_posed"]
    manual = read_landmark_json(out / "landmarks/simpop01.json")["points"]
    landmarks = read_landmark_json(consensus)["points"]
    off = np.linalg.norm(landmarks - exact, axis=1).mean()
    assert off <= 1.1 and off <= np.linalg.norm(manual - exact, axis=1).mean() - 0.2
    template = read_mesh(out / "clean" / "simpop01.ply", no_texture=True)
    before, after = [], []
    for name in ("simpop03", "simpop06", "simpop12"):
        scan = read_mesh(out / "clean" / f"{name}.ply", no_texture=True)
        gt = load_gt(SIMPOP / "gt" / f"{name}_gt.npz")
        own = read_landmark_json(out / f"landmarks/{name}.json")["points"]
        for template_landmarks, errors in ((manual, before), (landmarks, after)):
            got = register(template.vertices, template.faces, template_landmarks, scan, own,
                           refine=20, landmark_rms=0.0,
                           template_labels=template.props["boundary"].astype(np.int8))["vertices"]
            e, c = correspondence_error(template.vertices, got, gt_t, gt)
            errors.append(float(e[c].mean()))
    print(f"consensus landmarks {off:.2f} mm off; {np.mean(before):.3f} -> {np.mean(after):.3f} mm")
    assert np.mean(after) <= np.mean(before) - 0.07
