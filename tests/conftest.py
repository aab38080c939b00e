"""Shared fixtures: small synthetic meshes for behaviour tests, full pipeline builds for the
accuracy regressions (sample_data always; ../shared/data/simpop_dev when it exists)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
SIMPOP = SHARED / "simpop_dev"
MESHMONK = SHARED / "meshmonk_reference"
SAMPLE = ROOT / "sample_data"


def run_cli(*args, cwd=None):
    """Run `python -m facecli ARGS`; returns the CompletedProcess (text)."""
    return subprocess.run([sys.executable, "-m", "facecli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True)


def make(target, data, out, *extra, jobs=2):
    """Run the Makefile's `target` on dataset `data` into `out`; fail the test on error."""
    res = subprocess.run(["make", f"-j{jobs}", target, f"DATA={data}", f"OUT={out}", *extra],
                         cwd=ROOT, capture_output=True, text=True)
    if res.returncode != 0:
        pytest.fail(f"make {target} DATA={data} failed:\n{res.stderr[-3000:]}")
    return res


def curved_patch(nx=50, ny=40, hole=None, rng=None):
    """A cylinder-like patch (nx × ny vertices, ~2 mm spacing) with texture coordinates.

    Returns (V (n, 3), F (m, 3), uv (n, 2)); `hole` = (u, v, r) removes faces near (u, v).
    """
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    theta = (u - 0.5) * 2.0
    V = np.c_[80 * np.sin(theta).ravel(), (v.ravel() - 0.5) * 80, 80 * np.cos(theta).ravel() - 60]
    if rng is not None:
        V = V + rng.normal(0, 0.1, V.shape)
    i = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    uv = np.c_[u.ravel(), v.ravel()]
    if hole is not None:
        c0 = uv[F].mean(1)
        F = F[np.hypot(c0[:, 0] - hole[0], c0[:, 1] - hole[1]) > hole[2]]
    return V, F, uv


def patch_landmarks(V, uv):
    """Nine well-spread landmark points on a curved_patch (the vertices nearest fixed uv)."""
    targets = np.array([[0.5, 0.1], [0.3, 0.3], [0.7, 0.3], [0.5, 0.5], [0.2, 0.7], [0.4, 0.7],
                        [0.5, 0.75], [0.6, 0.7], [0.8, 0.7]])
    idx = [int(np.argmin(((uv - t) ** 2).sum(1))) for t in targets]
    return V[idx]


@pytest.fixture
def patch_scan(tmp_path):
    """A small textured scan on disk: scan.ply (+ scan.png) and scan.csv landmarks."""
    from facecli.formats.images import write_image
    from facecli.formats.mesh import Mesh, write_ply

    V, F, uv = curved_patch()
    write_ply(tmp_path / "scan.ply", Mesh(V, F, uv), texture_name="scan.png")
    yy, xx = np.mgrid[0:64, 0:128] / 64.0
    write_image(tmp_path / "scan.png", np.dstack([xx / 2, yy, 0.5 + 0 * xx]))
    L = patch_landmarks(V, uv)
    (tmp_path / "scan.csv").write_text("\n".join(",".join(f"{c:.6f}" for c in p) for p in L) + "\n")
    return tmp_path


@pytest.fixture(scope="session")
def sample_build(tmp_path_factory):
    """`make all` on sample_data into a temporary OUT."""
    if not (SAMPLE / "scans").is_dir():
        pytest.skip("sample_data is missing")
    out = tmp_path_factory.mktemp("sample_build")
    make("all", SAMPLE, out)
    return out


@pytest.fixture(scope="session")
def simpop_build(tmp_path_factory):
    """The model of ../shared/data/simpop_dev (template simpop01) in a temporary OUT, by make."""
    if not (SIMPOP / "scans").is_dir():
        pytest.skip("../shared/data/simpop_dev is not here")
    out = tmp_path_factory.mktemp("simpop_build")
    make(str(out / "model.npz"), SIMPOP, out, "TEMPLATE=simpop01")  # no figures: not tested here
    return out
