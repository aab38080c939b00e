"""facecli complete: the shape posterior given a partly observed face (facecli.completion), its
calibration by the leave-one-out residual, and the command's files and errors.

Faces come from facecli.synthetic.population: the simulator's subjects sampled at the same
canonical grid points, so they are in dense correspondence with a known truth."""

import json

import numpy as np
import pytest

from facecli.completion import (
    complete,
    landmark_rows,
    loo_residual_variance,
    posterior,
    shape_residual,
)
from facecli.formats.landmarks import LANDMARK_NAMES
from facecli.formats.mesh import Mesh, read_mesh, write_ply
from facecli.geometry.layout import to_paper_layout
from facecli.model import AppearanceModel, build_shape_model
from facecli.outofcore import ArrayColumns
from facecli.synthetic.population import face_population

from conftest import one_line_error, rotation, run_cli, run_in_process

K = 40


@pytest.fixture(scope="module")
def pop():
    return face_population(K, seed=11, step=6.0)


def _model(X, faces):
    """An AppearanceModel (shape only) of faces X (k, n, 3) in one topology."""
    k, n = X.shape[:2]
    shape = build_shape_model(to_paper_layout(X), np.zeros((k, n), bool))
    return AppearanceModel(shape=shape, faces=faces, uv=np.zeros((n, 2)),
                           names=np.array([f"f{i}" for i in range(k)]),
                           shape_reference=shape.mean)


@pytest.fixture(scope="module")
def held_out(pop):
    """The model of faces 1…K−1 and face 0, held out."""
    return _model(pop["points"][1:], pop["faces"]), pop["points"][0]


def _nose_missing(pop, face):
    return np.linalg.norm(face - face[pop["nose_tip"]], axis=1) > 25.0


def _landmark_map(pop):
    """(9, n): the landmarks at their grid vertices, as template triangles + barycentrics."""
    tri, bary = _template_landmarks(pop)
    return landmark_rows(pop["faces"], tri, bary, pop["points"].shape[1])


def _template_landmarks(pop):
    F = pop["faces"]
    tri = [int(np.flatnonzero((F == v).any(1))[0]) for v in pop["landmark_vertex"]]
    bary = [[1.0 if F[t][c] == v else 0.0 for c in range(3)]
            for t, v in zip(tri, pop["landmark_vertex"])]
    return tri, bary


def _gp_posterior(mean, basis, variance, rho, observed, y, noise):
    """The posterior by the plain Gaussian-process formulas, written out independently: the
    covariance K = Φ Λ Φᵀ + diag(ρ) over the 3n coordinates, conditioned on the observed
    coordinates with noise σ²: mean μ + K_·O (K_OO + σ² I)⁻¹ (y_O − μ_O), covariance
    K − K_·O (K_OO + σ² I)⁻¹ K_O·. Returns (mean (n, 3), trace of each vertex's 3 × 3 (n,))."""
    n = len(mean) // 3
    Kf = (basis * variance) @ basis.T + np.diag(np.tile(rho, 3))
    o = np.flatnonzero(np.tile(observed, 3))
    yv = to_paper_layout(y[None])[0]
    Koo = Kf[np.ix_(o, o)] + noise ** 2 * np.eye(len(o))
    gain = np.linalg.solve(Koo, Kf[o]).T             # K_·O K_OO⁻¹ (3n, |O|)
    m = mean + gain @ (yv[o] - mean[o])
    cov_diag = np.diag(Kf) - np.einsum("ij,ji->i", gain, Kf[o])
    return m.reshape(3, n).T, cov_diag.reshape(3, n).sum(0)


# ------------------------------------------------------------------------------- the math

def test_posterior_equals_an_independent_gaussian_process_regression(pop, held_out):
    # catches: a wrong precision (Λ instead of Λ⁻¹), the observed points' blend α the wrong way
    # round, the residual left out of the prediction or the likelihood
    model, face = held_out
    s = model.shape
    rho, _ = shape_residual(to_paper_layout(pop["points"][1:]), s.n_modes, s.mean)
    obs = _nose_missing(pop, face)
    noise = 0.25
    post = posterior(s.mean, s.basis, s.variance, rho, obs, face, noise)
    gp_mean, gp_var = _gp_posterior(s.mean, s.basis, s.variance, rho, obs, face, noise)
    assert np.abs(post["mean"] - gp_mean).max() < 1e-6
    np.testing.assert_allclose(post["var"], gp_var, rtol=1e-6)


def test_landmark_posterior_equals_bayesian_linear_regression_in_its_kernel_form(pop, held_out):
    # catches: landmarks read at the wrong vertices or weights, their noise or residual dropped
    model, face = held_out
    s = model.shape
    n = face.shape[0]
    rho = np.full(n, 0.3)
    L = _landmark_map(pop)
    y = L @ face
    sl = 1.5
    post = posterior(s.mean, s.basis, s.variance, rho, np.zeros(n, bool), face, 0.25, L, y, sl)
    # kernel (dual) form of the weight posterior: b̂ = Λ Φ_Lᵀ (Φ_L Λ Φ_Lᵀ + D)⁻¹ (y − μ_L)
    B = s.basis.reshape(3, n, -1)
    PhiL = np.concatenate([L @ B[c] for c in range(3)])          # (27, m) rows x…, y…, z…
    muL = np.concatenate([L @ s.mean.reshape(3, n)[c] for c in range(3)])
    D = np.diag(np.tile((L ** 2) @ rho + sl ** 2, 3))
    S = (PhiL * s.variance) @ PhiL.T + D
    b = s.variance * (PhiL.T @ np.linalg.solve(S, np.concatenate(y.T) - muL))
    np.testing.assert_allclose(post["b"], b, rtol=1e-7, atol=1e-9)


def test_completion_with_its_pose_is_as_accurate_as_the_exact_posterior(pop, held_out):
    # catches: pose iterations that drift or stop early, a pose correction applied the wrong way
    model, face = held_out
    s = model.shape
    obs = _nose_missing(pop, face)
    out = complete(s, s.residual_variance, face, obs, length=s.residual_length)
    gp_mean, _ = _gp_posterior(s.mean, s.basis, s.variance, s.residual_variance, obs, face, 0.25)
    u = ~obs
    rms = np.sqrt(((out["mean"] - face)[u] ** 2).sum(1).mean())
    rms_gp = np.sqrt(((gp_mean - face)[u] ** 2).sum(1).mean())
    assert rms <= 1.1 * rms_gp, (rms, rms_gp)
    assert out["moved_rms"] <= 0.5
    assert out["iterations"] < 20


def test_loo_residual_equals_rebuilding_the_pca_without_each_face(pop):
    # catches: the leave-one-out weights' centring or projection wrong, a block sweep that drops
    # or repeats columns, missing entries counted
    X = to_paper_layout(pop["points"][:12])
    m = 4
    brute = np.zeros_like(X)
    for i in range(len(X)):
        rest = np.delete(X, i, axis=0)
        mu = rest.mean(0)
        _, _, Vt = np.linalg.svd(rest - mu, full_matrices=False)
        z = X[i] - mu
        brute[i] = z - Vt[:m].T @ (Vt[:m] @ z)
    missing = np.zeros(X.shape, bool)
    missing[3, :100] = True
    want = np.where(missing, 0, brute ** 2).sum(0) / (~missing).sum(0)
    np.testing.assert_allclose(loo_residual_variance(X, m, missing), want, rtol=1e-8)
    blocks = loo_residual_variance(ArrayColumns(X.copy(), block_cols=97), m,
                                   ArrayColumns(missing, block_cols=97))
    np.testing.assert_allclose(blocks, want, rtol=1e-8)


# -------------------------------------------------------------------- invariances, inputs

def test_pose_invariance(pop, held_out):
    # catches: a pose start or correction that depends on the input's frame (e.g. no Procrustes
    # start, rotations linearized about the wrong origin)
    model, face = held_out
    s = model.shape
    obs = _nose_missing(pop, face)
    a = complete(s, s.residual_variance, face, obs, length=s.residual_length)
    R, t = rotation(25, -40, 15), np.array([30.0, -120.0, 400.0])
    b = complete(s, s.residual_variance, face @ R.T + t, obs, length=s.residual_length)
    assert np.abs(b["mean"] - (a["mean"] @ R.T + t)).max() < 1e-3
    np.testing.assert_allclose(b["sd"], a["sd"], rtol=1e-4)


def test_unobserved_coordinates_are_never_read(pop, held_out):
    # catches: the pose start or the posterior reading every vertex (a mean or a Procrustes over
    # all points)
    model, face = held_out
    s = model.shape
    obs = _nose_missing(pop, face)
    a = complete(s, s.residual_variance, face, obs, length=s.residual_length)
    junk = face.copy()
    junk[~obs] = np.random.default_rng(0).normal(0, 1e4, ((~obs).sum(), 3))
    b = complete(s, s.residual_variance, junk, obs, length=s.residual_length)
    np.testing.assert_array_equal(a["mean"], b["mean"])
    np.testing.assert_array_equal(a["sd"], b["sd"])


@pytest.fixture(scope="module")
def files(tmp_path_factory, pop, held_out):
    """model.npz (+ template/template.json), partial.ply (nose missing, NaN there), lm.json."""
    d = tmp_path_factory.mktemp("complete")
    model, face = held_out
    model.save(d / "model.npz")
    obs = _nose_missing(pop, face)
    V = face.copy()
    V[~obs] = np.nan
    write_ply(d / "partial.ply", Mesh(V, pop["faces"], None,
                                      props={"valid": obs.astype(np.uint8)}))
    (d / "template").mkdir()
    tri, bary = _template_landmarks(pop)
    pts = face[pop["landmark_vertex"]].tolist()
    (d / "template" / "template.json").write_text(json.dumps(
        {"names": list(LANDMARK_NAMES), "points": pts, "triangle": tri, "barycentric": bary,
         "uv": [[None, None]] * 9}))
    (d / "lm.json").write_text(json.dumps({"names": list(LANDMARK_NAMES), "points": pts}))
    return d, face, obs


def test_cli_writes_the_posterior_with_valid_and_sd(files, held_out):
    # catches: the output in the model's frame, valid or sd dropped, NaN read from the file
    d, face, obs = files
    res = run_cli("complete", d / "model.npz", d / "partial.ply", "-o", d / "out.ply")
    assert res.returncode == 0, res.stderr
    out = read_mesh(d / "out.ply", no_texture=True)
    np.testing.assert_array_equal(out.props["valid"] > 0, obs)
    s = held_out[0].shape
    lib = complete(s, s.residual_variance, face, obs, length=s.residual_length)
    np.testing.assert_allclose(out.vertices, lib["mean"], atol=1e-9)
    np.testing.assert_allclose(out.props["sd"], lib["sd"], rtol=1e-9)
    assert np.sqrt(((out.vertices - face)[obs] ** 2).sum(1).mean()) <= 0.5
    res = run_cli("complete", d / "model.npz", "-o", d / "lm.ply", "--landmarks", d / "lm.json")
    assert res.returncode == 0, res.stderr
    lm = read_mesh(d / "lm.ply", no_texture=True)
    assert not lm.props["valid"].any() and (lm.props["sd"] > 0).all()


def test_landmarks_are_placed_by_the_models_own_template_landmarks(files, tmp_path, pop):
    # catches: --landmarks reading only template/template.json (a model.npz copied away from
    # its build, with its landmark keys, refused), or the model's keys misread
    from facecli.formats.archive import save_npz

    d, face, obs = files
    arrays = dict(np.load(d / "model.npz", allow_pickle=False))
    tri, bary = _template_landmarks(pop)
    lonely = tmp_path / "model.npz"  # no template/ beside it
    save_npz(lonely, "model", {k: v for k, v in arrays.items() if k not in ("kind", "format_version")}
             | {"landmark_triangle": np.asarray(tri), "landmark_barycentric": np.asarray(bary)})
    res = run_cli("complete", lonely, "-o", tmp_path / "a.ply", "--landmarks", d / "lm.json")
    assert res.returncode == 0, res.stderr
    res = run_cli("complete", d / "model.npz", "-o", tmp_path / "b.ply", "--landmarks",
                  d / "lm.json")
    assert res.returncode == 0, res.stderr
    a = read_mesh(tmp_path / "a.ply", no_texture=True).vertices
    b = read_mesh(tmp_path / "b.ply", no_texture=True).vertices
    np.testing.assert_allclose(a, b, atol=1e-9)  # the same landmarks as template.json's


def test_bad_inputs_get_one_line_and_a_non_zero_exit(files, tmp_path, pop):
    # catches: tracebacks or half-written outputs for inputs a user can get wrong
    d, face, obs = files
    out = tmp_path / "o.ply"
    other = tmp_path / "other.ply"
    write_ply(other, Mesh(face[:-5], pop["faces"][:-20], None))
    none = tmp_path / "none.ply"
    write_ply(none, Mesh(face, pop["faces"], None, props={"valid": np.zeros(len(face), np.uint8)}))
    arrays = dict(np.load(d / "model.npz", allow_pickle=False))
    noshape = tmp_path / "noshape.npz"
    np.savez(noshape, **{k: v for k, v in arrays.items() if not k.startswith("shape_")})
    old = tmp_path / "old.npz"
    np.savez(old, **{k: v for k, v in arrays.items() if "residual" not in k})
    cases = {
        "another topology": ("complete", d / "model.npz", other, "-o", out),
        "no observed points": ("complete", d / "model.npz", none, "-o", out),
        "a model without a shape part": ("complete", noshape, d / "partial.ply", "-o", out),
        "a model from before completion": ("complete", old, d / "partial.ply", "-o", out),
        "a missing model": ("complete", tmp_path / "nope.npz", d / "partial.ply", "-o", out),
        "a missing partial": ("complete", d / "model.npz", tmp_path / "nope.ply", "-o", out),
        "a missing landmark file": ("complete", d / "model.npz", "-o", out,
                                    "--landmarks", tmp_path / "nope.json"),
        "nothing to complete from": ("complete", d / "model.npz", "-o", out),
    }
    for i, (what, args) in enumerate(cases.items()):
        res = (run_cli if i == 0 else run_in_process)(*args)
        line = one_line_error(res)
        assert line.startswith("facecli complete: error:"), (what, line)
        assert not out.exists(), what


# ------------------------------------------------------------------------------ calibration

def _calibration(pop, n_held=8):
    """Over faces held out of the model one at a time: squared error of the predicted points /
    their sd², per scenario (nose removed, half the face missing, landmarks only)."""
    X, faces = pop["points"], pop["faces"]
    L = _landmark_map(pop)
    sums = {k: np.zeros(3) for k in ("nose", "half", "landmarks")}
    for i in range(n_held):
        model = _model(np.delete(X, i, axis=0), faces)
        s = model.shape
        R, t = rotation(10 * i, -5 * i, 3 * i), np.array([5.0 * i, -20.0, 7.0])
        face = X[i] @ R.T + t
        scen = {"nose": (_nose_missing(pop, X[i]), None),
                "half": (X[i][:, 0] > X[i][pop["nose_tip"], 0], None),
                "landmarks": (np.zeros(len(face), bool), L @ face)}
        for name, (obs, lm) in scen.items():
            out = complete(s, s.residual_variance, face if obs.any() else None, obs,
                           landmarks=lm, landmark_map=L if lm is not None else None,
                           landmark_noise=0.5, length=s.residual_length)
            u = ~obs
            sums[name] += [((out["mean"] - face)[u] ** 2).sum(), (out["sd"][u] ** 2).sum(),
                           out["moved_rms"]]
    return {k: v[0] / v[1] for k, v in sums.items()}


@pytest.mark.build
def test_sd_is_calibrated_on_faces_left_out_of_the_model(pop):
    # catches: the posterior of the kept modes alone (no residual: ratio ≫ 10), a residual
    # measured on the training faces themselves (too small), residuals treated as independent
    # points (a half face's sd several times too small)
    ratios = _calibration(pop)
    for name, r in ratios.items():
        assert 0.5 <= r <= 2.0, (name, ratios)


def test_pca_stores_the_residual_in_memory_and_out_of_core_alike(pop, tmp_path):
    # catches: the out-of-core PCA (row sources, column blocks) computing another residual than
    # the in-memory one (blocks or rows mixed up), the keys not written or not read back
    from facecli.formats.archive import RowStream

    X = to_paper_layout(pop["points"][:15])
    valid = np.ones((15, X.shape[1] // 3), bool)
    valid[2, :40] = False
    mem = build_shape_model(X, ~valid)

    def runs(a):
        return lambda: (a[i:i + 4] for i in range(0, len(a), 4))

    ooc = build_shape_model(RowStream(X.shape, np.float64, runs(X)),
                            RowStream(valid.shape, bool, runs(~valid)))
    assert mem.residual_variance.shape == (X.shape[1] // 3,)
    np.testing.assert_allclose(ooc.residual_variance, mem.residual_variance, rtol=1e-6)
    assert abs(ooc.residual_length - mem.residual_length) < 1e-6 * mem.residual_length
    model = AppearanceModel(shape=mem, faces=pop["faces"], uv=np.zeros((len(valid[0]), 2)),
                            names=np.array([f"f{i}" for i in range(15)]))
    model.save(tmp_path / "m.npz")
    back = AppearanceModel.load(tmp_path / "m.npz")
    np.testing.assert_array_equal(back.shape.residual_variance, mem.residual_variance)
    assert back.shape.residual_length == mem.residual_length


def test_facecli_pca_writes_the_residual_keys(pop, tmp_path):
    # catches: `pca` building its model without the residual (complete would refuse it)
    from facecli.formats.archive import save_npz

    X = to_paper_layout(pop["points"][:10])
    n = X.shape[1] // 3
    save_npz(tmp_path / "aligned.npz", "aligned", {
        "names": np.array([f"f{i}" for i in range(10)]), "shapes": X,
        "valid": np.ones((10, n), bool), "mean_shape": X.mean(0),
        "rotations": np.tile(np.eye(3), (10, 1, 1)), "scales": np.ones(10),
        "translations": np.zeros((10, 3)), "faces": pop["faces"], "uv": np.zeros((n, 2)),
        "scaled": np.array(False)})
    res = run_cli("pca", tmp_path / "aligned.npz", "-o", tmp_path / "model.npz")
    assert res.returncode == 0, res.stderr
    with np.load(tmp_path / "model.npz", allow_pickle=False) as z:
        assert z["shape_residual_variance"].shape == (n,)
        assert float(z["shape_residual_length"]) > 0


def test_texture_predicted_from_the_shape_through_the_combined_model(tmp_path):
    # catches: the shape weight Ws applied the wrong way, texture written without its image or
    # texture coordinates, --texture on a shape-only model not refused
    from facecli.completion import conditional_texture

    from conftest import fake_model

    model = fake_model(textured=True)
    bs = np.array([30.0, -20.0])
    # independently: the Gaussian conditional of bt given bs, with bs = Ws⁻¹ Φc,s c and
    # bt = Φc,t c, c ~ N(0, Λc)
    P, lam, r = model.combined.basis, model.combined.variance, model.shape_weight
    Ps, Pt = P[:2] / r, P[2:]
    want = (Pt * lam) @ Ps.T @ np.linalg.pinv((Ps * lam) @ Ps.T) @ bs
    np.testing.assert_allclose(conditional_texture(model, bs), want, rtol=1e-8)

    arrays = model.to_arrays()
    n = model.n_points
    arrays.update({"shape_residual_variance": np.full(n, 0.2),
                   "shape_residual_length": np.array(10.0)})
    from facecli.formats.archive import save_npz

    save_npz(tmp_path / "m.npz", "model", arrays)
    V = model.shape.mean.reshape(3, n).T
    valid = np.arange(n) % 3 > 0
    write_ply(tmp_path / "p.ply", Mesh(V, model.faces, None,
                                       props={"valid": valid.astype(np.uint8)}))
    res = run_cli("complete", tmp_path / "m.npz", tmp_path / "p.ply", "-o", tmp_path / "o.ply",
                  "--texture")
    assert res.returncode == 0, res.stderr
    out = read_mesh(tmp_path / "o.ply")
    assert out.texture.name == "o.png" and (tmp_path / "o.exr").is_file()
    assert out.uv is not None
    shape_only = {k: v for k, v in arrays.items()
                  if not k.startswith(("texture", "combined")) and k != "shape_weight"}
    save_npz(tmp_path / "s.npz", "model", shape_only)
    res = run_cli("complete", tmp_path / "s.npz", tmp_path / "p.ply", "-o", tmp_path / "x.ply",
                  "--texture")
    assert "has no texture model" in one_line_error(res)
    assert not (tmp_path / "x.ply").exists()


def test_a_model_with_a_broken_residual_is_refused_in_one_line(files, tmp_path):
    # catches: a residual of the wrong length or with NaN reaching the posterior (garbage sd or
    # an internal error instead of one line)
    d, _, _ = files
    arrays = dict(np.load(d / "model.npz", allow_pickle=False))
    for what, change in {"short": lambda a: a[:-1], "nan": lambda a: np.r_[a[:-1], np.nan]}.items():
        bad = dict(arrays, shape_residual_variance=change(arrays["shape_residual_variance"]))
        np.savez(tmp_path / f"{what}.npz", **bad)
        res = run_cli("complete", tmp_path / f"{what}.npz", d / "partial.ply", "-o",
                      tmp_path / "o.ply")
        assert "shape_residual_variance" in one_line_error(res), what
