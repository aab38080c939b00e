"""Accuracy regressions: the registration error against ground truth, on full builds.

Thresholds come from measurements (docs/accuracy.md): the paper's TPS + closest point gives
a mean of 1.99 mm over all counted template points on simpop_dev (template simpop01), the
worst scan 2.71 mm; the issue's bound is 2.6 mm overall. Per-scan bounds leave ~15 % room for
platform noise, not for regressions.
"""

import numpy as np
import pytest

from conftest import SAMPLE, SIMPOP
from facecli.formats.mesh import read_mesh
from facecli.groundtruth import evaluate_registrations

# dataset -> (bound on the mean over all counted points, bound on each scan's mean), mm
BOUNDS = {"simpop": (2.3, 3.1), "sample": (2.3, 3.1)}


def _names(data):
    return sorted(p.stem for p in (data / "scans").iterdir() if p.suffix in (".ply", ".obj"))


@pytest.fixture(params=["simpop", "sample"])
def build(request):
    fixture = {"simpop": "simpop_build", "sample": "sample_build"}[request.param]
    data = {"simpop": SIMPOP, "sample": SAMPLE}[request.param]
    return request.param, data, request.getfixturevalue(fixture)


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


def test_registration_error_against_ground_truth(build):
    kind, data, out = build
    if not (data / "gt").is_dir():
        pytest.skip("no ground truth")
    results = evaluate_registrations(data, out)
    means = {n: float(e[c].mean()) for n, (e, c) in results.items()}
    overall = float(np.concatenate([e[c] for e, c in results.values()]).mean())
    print(f"{kind}: overall {overall:.3f} mm; " + ", ".join(f"{n} {m:.2f}" for n, m in means.items()))
    bound, per_scan = BOUNDS[kind]
    assert overall <= bound
    assert max(means.values()) <= per_scan, means
    for n, (e, c) in results.items():
        assert c.mean() > 0.9, f"{n}: only {c.mean():.0%} of the template lies on the scan"


def test_template_pruned_to_the_common_extent(build):
    _, data, out = build
    full = read_mesh(out / "clean" / f"{_template_name(data, out)}.ply", no_texture=True)
    pruned = read_mesh(out / "template" / "template.ply", no_texture=True)
    assert 0.6 * len(full.vertices) < len(pruned.vertices) < len(full.vertices)


def _template_name(data, out):
    t = data / "template.txt"
    return t.read_text().strip() if t.exists() else _names(data)[0]
