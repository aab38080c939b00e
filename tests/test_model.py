"""The shape model: its spectrum, synthesis, provenance; PCA against a direct eigensolution."""

import json

import numpy as np
import pytest

from facecli.formats.archive import load_npz
from facecli.formats.mesh import read_mesh
from facecli.geometry.layout import from_paper_layout, to_paper_layout
from facecli.geometry.pca import pca

from conftest import run_cli


@pytest.fixture(params=["simpop_build", "sample_build"])
def out(request):
    return request.getfixturevalue(request.param)


def test_shape_modes_are_orthonormal_descending_sample_variances_to_the_kept_fraction(out):
    model = load_npz(out / "model.npz", "model")
    k = len(model["names"])
    var = model["shape_variance"]
    assert 1 <= len(var) <= k - 1
    assert (var > 0).all() and (np.diff(var) <= 0).all()
    assert var.sum() / model["shape_total_variance"] >= 0.98
    basis = model["shape_basis"]
    assert np.allclose(basis.T @ basis, np.eye(len(var)), atol=1e-8)
    # per-mode variances are sample variances of the training parameters (÷ k − 1)
    assert np.allclose(model["shape_params"].var(0, ddof=1), var, rtol=1e-6)


def test_synth_mean_and_mode(out, tmp_path):
    model = load_npz(out / "model.npz", "model")
    mean = from_paper_layout(model["shape_mean"][None])[0]
    assert run_cli("synth", out / "model.npz", "-o", tmp_path / "m.ply").returncode == 0
    assert np.allclose(read_mesh(tmp_path / "m.ply").vertices, mean, atol=1e-9)
    assert run_cli("synth", out / "model.npz", "--model", "shape", "--mode", 1, "--sd", 3,
                   "-o", tmp_path / "p.ply").returncode == 0
    moved = read_mesh(tmp_path / "p.ply").vertices - mean
    expected = 3 * np.sqrt(model["shape_variance"][0])
    assert np.sqrt((moved ** 2).sum()) == pytest.approx(expected, rel=1e-9)
    direction = from_paper_layout(model["shape_basis"][:, 0][None])[0]
    assert np.allclose(moved, expected * direction, atol=1e-8)


def test_combined_mode_moves_shape_and_texture(out, tmp_path):
    from facecli.model import AppearanceModel

    model = load_npz(out / "model.npz", "model")
    assert run_cli("synth", out / "model.npz", "--mode", 1, "--sd", -3, "-o", tmp_path / "c.ply").returncode == 0
    c1 = -3 * np.sqrt(model["combined_variance"][0])
    b = c1 * model["combined_basis"][:, 0]
    ms = model["shape_basis"].shape[1]
    s = model["shape_mean"] + model["shape_basis"] @ (b[:ms] / model["shape_weight"])
    t = model["texture_mean"] + model["texture_basis"] @ b[ms:]
    mesh = read_mesh(tmp_path / "c.ply")
    assert np.allclose(mesh.vertices, from_paper_layout(s[None])[0], atol=1e-9)
    assert mesh.texture == (tmp_path / "c.png").resolve()
    from facecli.formats.images import read_image

    png = read_image(tmp_path / "c.png")
    assert np.abs(png - AppearanceModel.from_arrays(model).texture_image(t)[0]).max() <= 0.5 / 255 + 1e-6
    exr = read_image(tmp_path / "c.exr")
    assert exr.shape == png.shape and np.array_equal(exr[..., 3] > 0, model["texture_mask"])


def test_synth_random_and_params(out, tmp_path):
    res = run_cli("synth", out / "model.npz", "--random", 3, "--seed", 7, "-o", tmp_path / "r.ply")
    assert res.returncode == 0, res.stderr
    files = sorted(p.name for p in tmp_path.glob("r_*.ply"))
    assert files == ["r_001.ply", "r_002.ply", "r_003.ply"]
    run_cli("synth", out / "model.npz", "--random", 3, "--seed", 7, "-o", tmp_path / "again.ply")
    assert np.array_equal(read_mesh(tmp_path / "r_002.ply").vertices,
                          read_mesh(tmp_path / "again_002.ply").vertices)
    assert (tmp_path / "r_002.exr").read_bytes() == (tmp_path / "again_002.exr").read_bytes()
    run_cli("synth", out / "model.npz", "--params", "3", "-o", tmp_path / "p.ply")
    run_cli("synth", out / "model.npz", "--mode", 1, "--sd", 3, "-o", tmp_path / "q.ply")
    assert (tmp_path / "p.png").exists()  # the combined model carries texture
    assert np.allclose(read_mesh(tmp_path / "p.ply").vertices, read_mesh(tmp_path / "q.ply").vertices)


def test_synth_refuses_a_mode_the_model_lacks_and_parameters_that_are_not_numbers(out, tmp_path):
    res = run_cli("synth", out / "model.npz", "--mode", 99, "-o", tmp_path / "x.ply")
    assert res.returncode == 1 and "modes 1.." in res.stderr and not (tmp_path / "x.ply").exists()
    res = run_cli("synth", out / "model.npz", "--params", "a,b", "-o", tmp_path / "x.ply")
    assert res.returncode == 2 and "comma-separated" in res.stderr  # a usage error (click)


def test_model_records_its_provenance(out):
    model = load_npz(out / "model.npz", "model")
    prov = json.loads(str(model["provenance"]))
    assert prov["facecli"]
    assert set(prov["stages"]) >= {"clean", "annotate-import", "register", "prune", "crop",
                                   "texwarp", "align", "pca"}
    assert prov["stages"]["texwarp"]["method"] == "dense" and prov["stages"]["register"]["refine"] == 20
    assert prov["stages"]["pca"]["variance"] == 0.98 and prov["stages"]["align"]["scale"] is False
    names = [str(n) for n in model["names"]]
    assert all(f"scans/{n}.ply" in prov["inputs"] or f"scans/{n}.obj" in prov["inputs"] for n in names)
    assert all(len(h) == 64 for h in prov["inputs"].values())


def test_aligned_stack_keeps_size(out):
    aligned = load_npz(out / "aligned.npz", "aligned")
    assert np.allclose(aligned["scales"], 1.0)
    pts = from_paper_layout(aligned["shapes"])
    assert np.allclose(to_paper_layout(pts), aligned["shapes"])
    for R in aligned["rotations"]:
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_pca_equals_covariance_eigendecomposition():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(8, 30)) @ rng.normal(size=(30, 30))
    p = pca(X, variance_fraction=1.0)
    C = np.cov(X, rowvar=False)  # the d × d covariance, fine for this tiny check only
    w, V = np.linalg.eigh(C)
    w, V = w[::-1][:7], V[:, ::-1][:, :7]
    assert np.allclose(p["variance"], w)
    assert np.allclose(np.abs(p["basis"].T @ V), np.eye(7), atol=1e-8)
    assert len(pca(X, 0.5)["variance"]) < 7


def test_pca_imputes_missing_entries_from_the_model():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(12, 2)) @ rng.normal(size=(2, 40))  # rank 2
    missing = np.zeros_like(X, bool)
    missing[3, :5] = True
    garbage = X.copy()
    garbage[missing] = 100.0
    p = pca(garbage, 0.99, missing, tol=1e-9)
    assert np.abs(p["data"][missing] - X[missing]).max() < 1e-3
