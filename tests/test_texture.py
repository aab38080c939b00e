"""Texture warping, texture alignment and the appearance model, against ground truth."""

import numpy as np
import pytest

from facecli.formats.archive import load_npz
from facecli.formats.images import read_image
from facecli.formats.mesh import read_mesh
from facecli.geometry.layout import from_paper_layout
from facecli.stages.align import align_textures

from conftest import SAMPLE, SIMPOP, run_cli
from oracles import evaluate_texture

# measured (docs/accuracy.md): mean error in grey levels over valid texels after a per-channel
# gain/offset — sample dense 3.99, tps 5.21; simpop dense 4.84, tps 6.94; sfm (conftest's
# sfm_data) dense 4.41, tps 6.17 (these four scans); bounds sit ~15 % above, and dense must beat
# tps on average
BOUNDS = {"sample": {"dense": 4.6, "tps": 6.0}, "simpop": {"dense": 5.6, "tps": 8.0},
          "sfm": {"dense": 5.1, "tps": 7.1}}
# the share of valid texels each warp must reach: sfm's photographs end at the face's
# silhouette and its scans have occlusion holes (measured dense 95.2-95.9 %, tps 89.2-92.3 %)
VALID = {"sample": {"dense": 0.95, "tps": 0.9}, "simpop": {"dense": 0.95, "tps": 0.9},
         "sfm": {"dense": 0.94, "tps": 0.87}}
SCANS = {"sample": ["face02", "face05", "face09", "face13"],
         "simpop": ["simpop02", "simpop05", "simpop08", "simpop11"],
         "sfm": ["sfm02", "sfm03", "sfm04", "sfm05"]}


@pytest.fixture(params=["sample", "simpop", "sfm"])
def build(request):
    out = request.getfixturevalue(f"{request.param}_build")
    data = {"sample": SAMPLE, "simpop": SIMPOP}.get(request.param)
    return request.param, data or request.getfixturevalue("sfm_data"), out


def test_texwarp_error_against_ground_truth(build, tmp_path):
    kind, data, out = build
    template = (data / "template.txt").read_text().strip()
    errors = {"dense": [], "tps": []}
    for name in SCANS[kind]:
        for method in errors:
            exr = tmp_path / f"{name}_{method}.exr"
            res = run_cli("texwarp", out / "clean" / f"{name}.ply", out / "landmarks" / f"{name}.json",
                          "--template", out / "template" / "template.ply", "--registered",
                          out / "registered" / f"{name}.ply", "--method", method, "-o", exr, "-q")
            assert res.returncode == 0, res.stderr
            err, share = evaluate_texture(data, out, name, exr, template)
            # tps samples beyond the scanned part of the image where the warp drifts
            assert share > VALID[kind][method], f"{name} {method}: {share:.1%} valid"
            errors[method].append(err)
    means = {m: float(np.mean(e)) for m, e in errors.items()}
    print(kind, {m: [round(x, 2) for x in e] for m, e in errors.items()}, means)
    for method, bound in BOUNDS[kind].items():
        assert means[method] <= bound, (method, means)
    assert means["dense"] < means["tps"]


def test_texwarp_outputs(sample_build):
    out = sample_build
    exr = read_image(out / "textures" / "face03.exr")
    png = read_image(out / "textures" / "face03.png")
    template = read_mesh(out / "template" / "template.ply")
    w, h = 800, 400
    assert exr.shape == (h, w, 4) and png.shape == (h, w, 4)
    assert set(np.unique(exr[..., 3])) <= {0.0, 1.0} and exr[..., 3].mean() > 0.2
    assert (exr[..., :3][exr[..., 3] == 0] == 0).all()
    assert template.texture.name == "template.png"


def test_align_removes_a_known_colour_balance_change():
    rng = np.random.default_rng(3)
    base = rng.uniform(0.2, 0.8, (2000, 3))
    gains = rng.uniform(0.8, 1.2, (6, 3))
    offsets = rng.uniform(-0.08, 0.08, (6, 3))
    textures = np.stack([base * g + o for g, o in zip(gains, offsets)])
    valid = rng.random((6, 2000)) > 0.05
    res = align_textures(np.where(valid[..., None], textures, 0.0), valid)
    aligned = res["aligned"]
    for i in range(1, 6):
        ok = valid[0] & valid[i]
        assert np.abs(aligned[i][ok] - aligned[0][ok]).max() < 1e-6
    # the mean keeps the inputs' average brightness and contrast per channel
    avg = (textures * valid[..., None]).sum(0) / valid.sum(0)[:, None]
    assert np.allclose(res["mean"].mean(0), avg.mean(0), atol=1e-6)
    assert np.allclose(res["mean"].std(0), avg.std(0), atol=1e-6)


def test_model_mean_is_mean_shape_and_texture(sample_build, tmp_path):
    out = sample_build
    model = load_npz(out / "model.npz", "model")
    assert set(("combined_variance", "texture_variance", "shape_weight", "texture_mask")) <= set(model)
    assert run_cli("synth", out / "model.npz", "-o", tmp_path / "m.ply").returncode == 0
    assert np.allclose(read_mesh(tmp_path / "m.ply").vertices,
                       from_paper_layout(model["shape_mean"][None])[0], atol=1e-9)
    exr = read_image(tmp_path / "m.exr")
    mask = model["texture_mask"]
    from facecli.formats.images import linear_to_srgb

    q = int(mask.sum())
    assert np.abs(linear_to_srgb(exr[mask][:, :3]) - model["texture_mean"].reshape(3, q).T).max() < 1e-5
    r2 = float(model["shape_weight"]) ** 2
    assert r2 == pytest.approx(model["texture_params"].var(0, ddof=1).sum()
                               / model["shape_params"].var(0, ddof=1).sum())


def test_project_reconstructs_a_training_face(sample_build, tmp_path):
    out = sample_build
    full = tmp_path / "full.npz"
    assert run_cli("pca", out / "aligned.npz", "--variance", "1", "-o", full).returncode == 0
    name = "face04"
    reg = read_mesh(out / "registered" / f"{name}.ply", no_texture=True)
    res = run_cli("project", full, out / "registered" / f"{name}.ply", out / "textures" / f"{name}.exr",
                  "-o", tmp_path / "r.ply", "--json", tmp_path / "p.json")
    assert res.returncode == 0, res.stderr
    recon = read_mesh(tmp_path / "r.ply").vertices
    valid = reg.props["valid"] > 0
    assert np.abs(recon - reg.vertices)[valid].max() < 1e-3  # mm, all modes kept
    tex = read_image(out / "textures" / f"{name}.exr")
    rec = read_image(tmp_path / "r.exr")
    ok = tex[..., 3] > 0
    assert np.abs(rec[..., :3][ok] - tex[..., :3][ok]).max() < 1e-3
    import json

    doc = json.loads((tmp_path / "p.json").read_text())
    model = load_npz(full, "model")
    i = list(model["names"]).index(name)
    c_sd = model["combined_params"][i] / np.sqrt(model["combined_variance"])
    assert doc["units"] == "sd"
    assert np.allclose(doc["c"], c_sd, atol=1e-3 * np.abs(c_sd).max())
    assert doc["mahalanobis"] == pytest.approx(np.sqrt((c_sd ** 2).sum()), rel=1e-3)
    # project and synth speak the same units: synth --params c gives the projected face back
    params = ",".join(repr(x) for x in doc["c"])
    assert run_cli("synth", full, "--params", params, "-o", tmp_path / "s.ply").returncode == 0
    aligned_recon = read_mesh(tmp_path / "s.ply").vertices
    R, t = np.array(doc["rotation"]), np.array(doc["translation"])
    assert np.abs(aligned_recon - (doc["scale"] * recon @ R.T + t)).max() < 1e-6
