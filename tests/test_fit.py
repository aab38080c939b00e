"""facecli fit: an unseen scan registered with the model as the prior (facecli.fit), its files
and keys, its accuracy against make's own registration of the same face, and its refusals.

One tiny simulated dataset per module (5 faces of 5 000 points): a model of four made by
`make`, the fifth held out — registered by make's per-scan chain (clean, annotate-import,
register --refine 20, crop) from its manual landmarks and fitted by `facecli fit` without
them; the ground-truth sidecars give both registrations' true correspondence error."""

import json
import shutil

import numpy as np
import pytest

from facecli.formats.images import read_image
from facecli.formats.mesh import Mesh, read_mesh, write_ply
from facecli.geometry.closest import closest_points
from facecli.synthetic.groundtruth import correspondence_error, load_gt

from conftest import fake_model, make, one_line_error, rotation, run_cli, toy_face

HELD = "face05"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """{data, held, out, chain, fit}: the dataset without HELD, HELD's own files, make's model
    of the rest, make's chain's registration of HELD (chain/reg.ply) and fit's folder."""
    base = tmp_path_factory.mktemp("fit")
    res = run_cli("simulate", base / "data", "-n", "5", "--vertices", "5000",
                  "--texture-size", "160x80", "--seed", "5", "-q")
    assert res.returncode == 0, res.stderr
    held = base / "held"
    for sub, pattern in (("scans", f"{HELD}.*"), ("landmarks", f"{HELD}.*"),
                         ("gt", f"{HELD}_*")):
        (held / sub).mkdir(parents=True)
        for f in (base / "data" / sub).glob(pattern):
            shutil.move(f, held / sub / f.name)
    out = base / "out"
    make(str(out / "model.npz"), base / "data", out)
    chain = base / "chain"
    chain.mkdir()
    for args in (("clean", held / "scans" / f"{HELD}.ply", "-o", chain / "clean.ply"),
                 ("annotate-import", held / "landmarks" / f"{HELD}.pp", "--mesh",
                  chain / "clean.ply", "-o", chain / "lm.json"),
                 ("register", out / "clean/face01.ply", out / "landmarks/face01.json",
                  chain / "clean.ply", chain / "lm.json", "-o", chain / "full.ply",
                  "--refine", "20"),
                 ("crop", chain / "full.ply", "--template", out / "template/template.ply",
                  "-o", chain / "reg.ply")):
        res = run_cli(*args, "-q")
        assert res.returncode == 0, res.stderr
    res = run_cli("fit", out / "model.npz", held / "scans" / f"{HELD}.ply", "-o", base / "fit")
    assert res.returncode == 0, res.stderr
    return {"data": base / "data", "held": held, "out": out, "chain": chain,
            "fit": base / "fit", "base": base}


def _error(tiny, registered):
    """The true correspondence error (mean mm over the counted points) of a registration of
    HELD in the pruned template's topology."""
    template = read_mesh(tiny["out"] / "template/template.ply", no_texture=True)
    gt_t = load_gt(tiny["data"] / "gt/face01_gt.npz")
    gt_s = load_gt(tiny["held"] / "gt" / f"{HELD}_gt.npz")
    e, counted = correspondence_error(template.vertices, registered, gt_t, gt_s)
    return float(e[counted].mean())


@pytest.mark.build
def test_fit_writes_its_files_with_their_keys(tiny):
    # catches: registered.ply in the model's frame instead of the scan's, valid or sd dropped,
    # another topology, scores without a part or with the wrong number of modes, no texture
    # or figure for a scan with colour
    from facecli.model import AppearanceModel

    model = AppearanceModel.load(tiny["out"] / "model.npz")
    assert model.landmark_triangle is not None  # make's pca passed the template's landmarks
    reg = read_mesh(tiny["fit"] / "registered.ply", no_texture=True)
    assert len(reg.vertices) == model.n_points
    np.testing.assert_array_equal(reg.faces, model.faces)
    valid = reg.props["valid"] > 0
    sd = reg.props["sd"]
    assert 0.9 < valid.mean() <= 1.0
    assert np.isfinite(reg.vertices).all() and np.isfinite(sd).all() and (sd > 0).all()
    # the observed points' sd is about sqrt(3) × the noise, the unobserved ones' larger
    assert np.median(sd[valid]) < 0.6 < np.median(sd[~valid])
    scan = read_mesh(tiny["chain"] / "clean.ply", no_texture=True)  # the same cleaning
    d = closest_points(scan.vertices, scan.faces, reg.vertices[valid])[0]
    assert np.percentile(d, 99) < 0.01, "valid points are not on the scan (wrong frame?)"

    s = json.loads((tiny["fit"] / "scores.json").read_text())
    for part in ("shape", "texture", "combined"):
        p = s[part]
        assert len(p["scores_sd"]) == model.part(part).n_modes, part
        assert p["mahalanobis"] == pytest.approx(np.sqrt(np.sum(np.square(p["scores_sd"]))))
        assert p["training_faces"] == 4 and 0 <= p["training_below"] <= 4 and 0 <= p["p"] <= 1
    assert s["mahalanobis_part"] == "combined"
    assert s["mahalanobis"] == s["combined"]["mahalanobis"]
    assert s["residual"]["rms_mm"] > 0 and s["residual"]["expected_rms_mm"] > 0
    assert s["outlier"] is False and s["outlier_reasons"] == []
    tex = read_image(tiny["fit"] / "texture.exr")
    assert tex.shape == (*model.texture_mask.shape, 4)
    alpha = tex[:, :, 3] > 0
    assert alpha[model.texture_mask].mean() > 0.8 and not alpha[~model.texture_mask].any()
    png = read_image(tiny["fit"] / "fit.png")
    assert png.shape[0] > 500 and png.shape[1] > 800


@pytest.mark.build
def test_fit_is_as_accurate_as_make_on_a_face_left_out_of_the_model(tiny):
    # catches: a fit that is not registered on to the scan afterwards (the model's face
    # alone), a wrong rigid start or pose applied the wrong way, points taken from the wrong
    # template vertices
    fit = _error(tiny, read_mesh(tiny["fit"] / "registered.ply", no_texture=True).vertices)
    chain = _error(tiny, read_mesh(tiny["chain"] / "reg.ply", no_texture=True).vertices)
    assert fit <= 1.1 * chain, (fit, chain)


@pytest.mark.build
def test_fit_does_not_depend_on_the_scans_pose(tiny):
    # catches: a start that assumes the scan's axes (no pose search), the output not in the
    # scan's own frame
    scan = read_mesh(tiny["held"] / "scans" / f"{HELD}.ply")
    R, t = rotation(70, -120, 35), np.array([300.0, -50.0, 80.0])
    moved = tiny["held"] / "scans" / "moved.ply"
    write_ply(moved, Mesh(scan.vertices @ R.T + t, scan.faces, scan.uv),
              texture_name=scan.texture.name)
    out = tiny["base"] / "fit_moved"
    res = run_cli("fit", tiny["out"] / "model.npz", moved, "-o", out, "-q")
    assert res.returncode == 0, res.stderr
    a = read_mesh(tiny["fit"] / "registered.ply", no_texture=True).vertices
    b = (read_mesh(out / "registered.ply", no_texture=True).vertices - t) @ R
    assert np.sqrt(((a - b) ** 2).sum(1).mean()) < 0.2


@pytest.mark.build
def test_fit_from_the_scans_landmarks(tiny):
    # catches: --landmarks read at the wrong template points (the model's landmark keys
    # misread) or in the wrong order: a start that far off does not register as accurately
    out = tiny["base"] / "fit_landmarks"
    res = run_cli("fit", tiny["out"] / "model.npz", tiny["held"] / "scans" / f"{HELD}.ply",
                  "--landmarks", tiny["held"] / "landmarks" / f"{HELD}.pp", "-o", out, "-q")
    assert res.returncode == 0, res.stderr
    s = json.loads((out / "scores.json").read_text())
    assert s["registration"]["start"] == "landmarks"
    fit = _error(tiny, read_mesh(out / "registered.ply", no_texture=True).vertices)
    chain = _error(tiny, read_mesh(tiny["chain"] / "reg.ply", no_texture=True).vertices)
    assert fit <= 1.1 * chain, (fit, chain)


@pytest.mark.build
def test_fit_on_a_raw_bust_segments_the_face_first(tiny, raw_busts, tmp_path):
    # catches: a raw head-and-shoulders scan fitted as it came (no segmentation: refused, the
    # model's face 18 mm RMS from the bust), or fitted on the whole bust instead of the face
    # segment cut out (valid points on hair or clothing), the output not in the model's topology
    from scipy.spatial import cKDTree

    from facecli.model import AppearanceModel
    from facecli.stages.cut import FACE, SKIN

    folder, names = raw_busts
    name = names[3]  # a raw bust (names[0] is the dataset's cropped template)
    scan = folder / "scans" / f"{name}.ply"
    out = tmp_path / "fit_raw"
    res = run_cli("fit", tiny["out"] / "model.npz", scan, "-o", out)
    assert res.returncode == 0, res.stderr
    assert "segmented first" in res.stdout + res.stderr
    model = AppearanceModel.load(tiny["out"] / "model.npz")
    reg = read_mesh(out / "registered.ply", no_texture=True)
    assert len(reg.vertices) == model.n_points
    np.testing.assert_array_equal(reg.faces, model.faces)
    s = json.loads((out / "scores.json").read_text())
    seg = s["registration"]["segment"]
    assert seg["face"] > 0 and seg["hair"] > 0 and seg["clothing"] > 0, seg
    # fitted to the face and the skin beside it, not to the whole bust
    assert s["registration"]["region_share"] < 0.5, s["registration"]["region_share"]
    assert (out / "texture.exr").exists() and (out / "fit.png").exists()
    gt_t = load_gt(tiny["data"] / "gt/face01_gt.npz")
    gt_s = load_gt(folder / "gt" / f"{name}_gt.npz")
    template = read_mesh(tiny["out"] / "template/template.ply", no_texture=True)
    e, counted = correspondence_error(template.vertices, reg.vertices, gt_t, gt_s)
    # measured 1.62 mm (a 12 000-vertex bust, its face about 1 200 vertices; cropped scans of
    # 5 000 vertices fit to 1.30 mm with this model)
    assert float(e[counted].mean()) < 2.0, float(e[counted].mean())
    valid = reg.props["valid"] > 0
    raw = read_mesh(scan, no_texture=True)
    truth = gt_s["raw_label"][cKDTree(raw.vertices).query(reg.vertices[valid])[1]]
    assert np.isin(truth, (FACE, SKIN)).mean() > 0.98, np.bincount(truth, minlength=4)


def _not_faces(folder):
    """A plane and a sphere about a face's size, and a sphere the size of a head and shoulders
    (fit segments so large a scan first), as PLY files."""
    from facecli.render import icospheres

    u, v = np.meshgrid(np.linspace(-80, 80, 60), np.linspace(-100, 100, 70))
    i = np.arange(u.size).reshape(u.shape)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    plane = Mesh(np.c_[u.ravel(), v.ravel(), np.zeros(u.size)],
                 np.r_[np.c_[a, b, d], np.c_[a, d, c]], None)
    sv, sf, _ = icospheres(np.zeros((1, 3)), 90.0, subdivisions=4)
    paths = {"plane": folder / "plane.ply", "sphere": folder / "sphere.ply",
             "big sphere": folder / "big_sphere.ply"}
    write_ply(paths["plane"], plane)
    write_ply(paths["sphere"], Mesh(sv, sf, None))
    write_ply(paths["big sphere"], Mesh(sv * (250 / 90), sf, None))
    return paths


@pytest.mark.build
def test_a_scan_that_is_not_a_face_is_refused_in_one_line(tiny, tmp_path):
    # catches: a plane or a sphere fitted and written as a face (no not-a-face check), a
    # refusal with a traceback or leaving files behind
    for what, path in _not_faces(tmp_path).items():
        out = tmp_path / f"fit_{what}"
        res = run_cli("fit", tiny["out"] / "model.npz", path, "-o", out)
        line = one_line_error(res)
        assert line.startswith(f"facecli fit: error: {path}: cannot be fitted"), (what, line)
        assert res.returncode == 3, what
        assert not any(out.glob("*")) if out.exists() else True, what


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A tiny model.npz (conftest.fake_model, with a residual) and a scan of its face."""
    from facecli.formats.archive import save_npz

    d = tmp_path_factory.mktemp("fit_small")
    model = fake_model(textured=True)
    arrays = model.to_arrays()
    arrays.update({"shape_residual_variance": np.full(model.n_points, 0.2),
                   "shape_residual_length": np.array(10.0)})
    save_npz(d / "model.npz", "model", arrays)
    arrays = dict(np.load(d / "model.npz", allow_pickle=False))  # with the archive's own keys
    V, F, uv, L, _ = toy_face()
    write_ply(d / "scan.ply", Mesh(V, F, None))
    (d / "lm.csv").write_text("\n".join(",".join(f"{c:.4f}" for c in p) for p in L) + "\n")
    return d, arrays


def test_bad_inputs_get_one_line_and_a_non_zero_exit(small, tmp_path):
    # catches: tracebacks or half-written outputs for inputs a user can get wrong; a model
    # without its template's landmarks used for --landmarks, or without its texture space
    d, arrays = small
    V, F, _, _, _ = toy_face()
    big = tmp_path / "bust.ply"  # four times a face's size: segmented first, which needs them
    write_ply(big, Mesh((V - V.mean(0)) * 4.0, F, None))
    noshape = tmp_path / "noshape.npz"
    np.savez(noshape, **{k: v for k, v in arrays.items() if not k.startswith("shape_")})
    old = tmp_path / "old.npz"
    np.savez(old, **{k: v for k, v in arrays.items() if "residual" not in k})
    nospace = tmp_path / "nospace.npz"
    np.savez(nospace, **{k: v for k, v in arrays.items() if k != "texture_mask"})
    notascan = tmp_path / "notascan.ply"
    notascan.write_text("ply\nthis is not a mesh\n")
    out = tmp_path / "out"
    cases = {
        "a model without a shape part": (noshape, d / "scan.ply"),
        "a model from before completion": (old, d / "scan.ply"),
        "a texture part without its texture space": (nospace, d / "scan.ply"),
        "a missing model": (tmp_path / "nope.npz", d / "scan.ply"),
        "a missing scan": (d / "model.npz", tmp_path / "nope.ply"),
        "a scan that is no mesh": (d / "model.npz", notascan),
        "a missing landmark file": (d / "model.npz", d / "scan.ply", "--landmarks",
                                    tmp_path / "nope.csv"),
        "landmarks with a model without its template's": (d / "model.npz", d / "scan.ply",
                                                          "--landmarks", d / "lm.csv"),
        "a raw scan with a model without its template's landmarks": (d / "model.npz", big),
    }
    lines = {}
    for what, args in cases.items():
        res = run_cli("fit", *args, "-o", out)
        line = lines[what] = one_line_error(res)
        assert line.startswith("facecli fit: error:"), (what, line)
        assert res.returncode in (3, 4), (what, res.returncode)
        assert not out.exists(), what
    line = lines["a raw scan with a model without its template's landmarks"]
    assert "times the face's size" in line and "landmark_triangle" in line, line
    assert "shape_mean" in one_line_error(run_cli("fit", noshape, d / "scan.ply", "-o", out))
    assert "texture_mask" in one_line_error(run_cli("fit", nospace, d / "scan.ply", "-o", out))
    assert "landmark_triangle" in one_line_error(
        run_cli("fit", d / "model.npz", d / "scan.ply", "--landmarks", d / "lm.csv", "-o", out))


def test_the_model_keeps_its_template_landmarks(small, tmp_path):
    # catches: pca's --template-landmarks not written to model.npz or not read back, a broken
    # pair of keys not refused
    from facecli.formats.archive import save_npz
    from facecli.model import AppearanceModel

    d, arrays = small
    tri, bary = np.arange(9) * 7, np.full((9, 3), 1 / 3)
    save_npz(tmp_path / "m.npz", "model", dict(arrays, landmark_triangle=tri,
                                                  landmark_barycentric=bary))
    back = AppearanceModel.load(tmp_path / "m.npz")
    np.testing.assert_array_equal(back.landmark_triangle, tri)
    np.testing.assert_array_equal(back.landmark_barycentric, bary)
    np.savez(tmp_path / "bad.npz", **dict(arrays, landmark_triangle=tri))
    res = run_cli("fit", tmp_path / "bad.npz", d / "scan.ply", "-o", tmp_path / "o")
    assert "come together" in one_line_error(res)
