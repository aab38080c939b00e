"""Option values and degenerate data are refused before anything is written: finite numbers,
seeds, sizes, a stack with no variation, texwarp's PNG preview given to project."""

import numpy as np
import pytest

from facecli.formats.archive import save_npz
from facecli.formats.mesh import Mesh, write_ply
from facecli.model import AppearanceModel, build_model

from conftest import run_cli


def _aligned(k=6, n=40, rng=None, identical=False):
    """aligned.npz arrays of k random faces of n points with a 4×5 texture mask (13 texels)."""
    rng = rng or np.random.default_rng(1)
    base = rng.normal(0, 30, (n, 3))
    shapes = np.stack([base + (0 if identical else rng.normal(0, 2, (n, 3))) for _ in range(k)])
    mask = np.zeros((4, 5), bool)
    mask.flat[:13] = True
    t0 = rng.uniform(0.2, 0.8, 39)
    tex = np.stack([t0 + (0 if identical else rng.normal(0, 0.02, 39)) for _ in range(k)])
    faces = np.array([[0, 1, 2], [1, 2, 3]])
    return {"names": np.array([f"f{i}" for i in range(k)]),
            "shapes": np.ascontiguousarray(shapes.transpose(0, 2, 1)).reshape(k, -1),
            "valid": np.ones((k, n), bool), "mean_shape": shapes.mean(0).T.ravel(),
            "faces": faces, "uv": rng.uniform(0, 1, (n, 2)), "scaled": np.array(False),
            "textures": tex, "texture_valid": np.ones((k, 13), bool),
            "mean_texture": tex.mean(0), "texture_mask": mask}


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "model.npz"
    build_model(_aligned()).save(path)
    return path


@pytest.mark.parametrize("args", [
    ["--mode", "1", "--sd", "nan"], ["--mode", "1", "--sd", "inf"],
    ["--mode", "1", "--sd", "1e308"], ["--params", "nan,1"], ["--params", "1,inf"],
    ["--bs", "1e300"], ["--random", "2", "--seed", "-1"], ["--modes", "2", "--sd", "-inf"],
])
def test_synth_refuses_non_finite_or_absurd_values_before_writing(model_path, tmp_path, args):
    out = tmp_path / "face.ply"
    res = run_cli("synth", model_path, "-o", out, *args)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr and "internal error" not in res.stderr
    assert not list(tmp_path.iterdir())


def test_synth_writes_finite_faces_for_a_large_but_valid_sd(model_path, tmp_path):
    res = run_cli("synth", model_path, "-o", tmp_path / "f.ply", "--model", "shape",
                  "--mode", "1", "--sd", "-50")
    assert res.returncode == 0, res.stderr
    from facecli.formats.mesh import read_mesh

    assert np.isfinite(read_mesh(tmp_path / "f.ply", no_texture=True).vertices).all()


@pytest.mark.parametrize("command,args", [
    ("pca", ["--variance", "nan"]), ("pca", ["--variance", "0"]), ("pca", ["--shape-weight", "inf"]),
])
def test_pca_refuses_non_finite_options(tmp_path, command, args):
    save_npz(tmp_path / "aligned.npz", "aligned", _aligned())
    res = run_cli(command, tmp_path / "aligned.npz", "-o", tmp_path / "model.npz", *args)
    assert res.returncode == 2, res.stderr
    assert not (tmp_path / "model.npz").exists()


def test_align_refuses_a_nan_coverage(tmp_path):
    res = run_cli("align", tmp_path / "a.ply", tmp_path / "b.ply", "-o", tmp_path / "x.npz",
                  "--min-coverage", "nan")
    assert res.returncode == 2 and "finite" in res.stderr, res.stderr


def test_identical_faces_give_no_model_but_one_line(tmp_path):
    a = _aligned(k=3, identical=True)
    rng = np.random.default_rng(5)  # what Procrustes leaves of three copies of one scan
    a["shapes"] = a["shapes"] + rng.normal(0, 1e-12, a["shapes"].shape)
    a["textures"] = a["textures"] + rng.normal(0, 1e-15, a["textures"].shape)
    save_npz(tmp_path / "aligned.npz", "aligned", a)
    res = run_cli("pca", tmp_path / "aligned.npz", "-o", tmp_path / "model.npz")
    assert res.returncode == 1, res.stderr
    assert "identical" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "model.npz").exists() and not (tmp_path / "model.csv").exists()


def test_nearly_identical_faces_still_give_a_model(tmp_path):
    """Real (if tiny) variation is modelled: the identical-data threshold is relative."""
    a = _aligned(k=3, identical=True)
    rng = np.random.default_rng(3)
    a["shapes"] = a["shapes"] + rng.normal(0, 1e-4, a["shapes"].shape)  # 0.1 µm
    a["textures"] = a["textures"] + rng.normal(0, 1e-5, a["textures"].shape)
    model = build_model(a)
    assert model.shape.n_modes >= 1 and np.isfinite(model.shape.basis).all()


def test_project_refuses_the_png_preview_of_a_texture(model_path, tmp_path):
    from facecli.formats.images import write_image

    model = AppearanceModel.load(model_path)
    write_ply(tmp_path / "r.ply", Mesh(np.zeros((model.n_points, 3)) + np.arange(3), model.faces))
    write_image(tmp_path / "t.png", np.zeros((4, 5, 4), np.float32))
    res = run_cli("project", model_path, tmp_path / "r.ply", tmp_path / "t.png")
    assert res.returncode == 3 and "EXR" in res.stderr, res.stderr


@pytest.mark.parametrize("size", ["800", "0x400", "800x-1", "axb", "99999x10"])
def test_texwarp_size_is_a_click_error(tmp_path, size):
    res = run_cli("texwarp", tmp_path / "s.ply", tmp_path / "s.json", "--template",
                  tmp_path / "t.ply", "--size", size, "-o", tmp_path / "o.exr")
    assert res.returncode == 2 and "--size" in res.stderr, res.stderr


def test_model_round_trips_through_its_npz_arrays(model_path):
    m = AppearanceModel.load(model_path)
    again = AppearanceModel.from_arrays(m.to_arrays())
    for part in ("shape", "texture", "combined"):
        a, b = m.part(part), again.part(part)
        assert np.array_equal(a.basis, b.basis) and np.array_equal(a.variance, b.variance)
    assert list(m.to_arrays()) == list(again.to_arrays())
    shapes, textures = m.synthesize("combined", m.combined.parameters(mode=1, sd=2))
    assert shapes.shape == (1, 3 * m.n_points) and textures.shape == (1, 39)
