"""facecli stats: Procrustes ANOVA with RRPP permutation tests on a simulated study (faces in one
topology with a known group effect, a known age effect and covariates of pure noise, written as
aligned.npz by facecli's own writer), checked against an independent least-squares ANOVA on the
k × 3n matrix, an independent (slow, simple) RRPP, and R's vegan::adonis2 (a committed fixture,
tests/r/adonis2.R)."""

import json
from pathlib import Path

import numpy as np
import pytest

from facecli import stats as st
from facecli.geometry.layout import to_paper_layout
from facecli.synthetic.study import simulate_study, write_study

from conftest import run_cli, run_in_process

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "stats"
FORMULA = "~ sex + age + group + noise1 + noise2 + noise3"


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """The simulated study (120 faces, 600 points) on disk and `facecli stats` run on it."""
    folder = tmp_path_factory.mktemp("study")
    s = simulate_study(k=120, seed=3)
    write_study(s, folder / "aligned.npz", folder / "covariates.csv")
    res = run_cli("stats", folder / "aligned.npz", "--covariates", folder / "covariates.csv",
                  "--formula", FORMULA, "-o", folder / "out", "--seed", "1", "--no-figures")
    assert res.returncode == 0, res.stderr
    s.update(folder=folder, out=folder / "out", stdout=res.stdout,
             json=json.loads((folder / "out" / "stats.json").read_text()))
    return s


def _columns(s, names):
    """Covariate columns of a study as arrays (numbers where they parse)."""
    out = {}
    for c in names:
        v = [r[c] for r in s["covariates"]]
        try:
            out[c] = np.array(v, float)
        except ValueError:
            out[c] = np.array(v)
    return out


def _library(s, formula, ss_type="I", iterations=99, seed=0):
    """facecli's statistics on a study in memory: (Design, result, B)."""
    Y = to_paper_layout(s["vertices"])
    table, kinds, _ = st.covariate_table(s["covariates"], list(s["names"]),
                                         st.required_columns(formula))
    design = st.design_matrix(formula, table, kinds)
    K, _, B = st.sweep(Y, design.X)
    return design, st.procrustes_anova(K, design, ss_type, iterations, seed), B


# ---------------------------------------------------------------- an independent ANOVA

def _hand_design(s):
    """The design of '~ group * age + sex + noise1' built by hand (treatment coding, reference
    the first level sorted), its terms in R's order, each term's columns and variables."""
    c = _columns(s, ["group", "age", "sex", "noise1"])
    g, sex = (c["group"] == "b").astype(float), (c["sex"] == "m").astype(float)
    X = np.c_[np.ones(len(g)), g, c["age"], sex, c["noise1"], g * c["age"]]
    terms = {"group": [1], "age": [2], "sex": [3], "noise1": [4], "group:age": [5]}
    variables = {"group": {"group"}, "age": {"age"}, "sex": {"sex"}, "noise1": {"noise1"},
                 "group:age": {"group", "age"}}
    return X, terms, variables


def _rss(X, Y):
    b = np.linalg.lstsq(X, Y, rcond=None)[0]
    return float(((Y - X @ b) ** 2).sum())


def _hand_models(terms, variables, ss_type):
    """{term: (reduced columns, full columns)} by the textbook definitions."""
    names = list(terms)
    out = {}
    for j, t in enumerate(names):
        if ss_type == "I":
            red = [0] + [c for u in names[:j] for c in terms[u]]
        elif ss_type == "II":  # every term that does not contain t
            red = [0] + [c for u in names if u != t and not variables[t] <= variables[u]
                         for c in terms[u]]
        else:  # III: every other term
            red = [0] + [c for u in names if u != t for c in terms[u]]
        out[t] = (red, sorted(red + terms[t]))
    return out


@pytest.mark.parametrize("ss_type", ["I", "II", "III"])
def test_ss_and_f_equal_an_independent_least_squares_anova(study, ss_type):
    """Bug caught: a wrong Gram identity (uncentred K, a missing residual maker), type II
    including terms that contain the tested one, type III keeping the term, F over the wrong
    residual."""
    X, terms, variables = _hand_design(study)
    Y = to_paper_layout(study["vertices"])
    design, res, _ = _library(study, "~ group * age + sex + noise1", ss_type, iterations=9)
    assert [r["term"] for r in res["terms"]] == ["group", "age", "sex", "noise1", "group:age"]
    k = len(Y)
    dfe = k - X.shape[1]
    rss_all = _rss(X, Y)
    tss = float(((Y - Y.mean(0)) ** 2).sum())
    for r in res["terms"]:
        red, full = _hand_models(terms, variables, ss_type)[r["term"]]
        ss = _rss(X[:, red], Y) - _rss(X[:, full], Y)
        assert r["df"] == 1
        assert r["SS"] == pytest.approx(ss, rel=1e-6), r
        assert r["F"] == pytest.approx(ss / (rss_all / dfe), rel=1e-6), r
        assert r["R2"] == pytest.approx(ss / tss, rel=1e-6), r
        assert r["MS"] == pytest.approx(ss, rel=1e-6)
    assert res["residual"] == {"df": dfe, "SS": pytest.approx(rss_all, rel=1e-6)}
    assert res["total"] == {"df": k - 1, "SS": pytest.approx(tss, rel=1e-6)}


def _slow_rrpp(X, Y, models, perms):
    """RRPP written plainly: per permutation and term, Y* = fitted(reduced) + residuals(reduced)
    permuted, SS and the whole model's RSS by least squares on Y*; F (terms, perms)."""
    dfe = len(Y) - np.linalg.matrix_rank(X)
    out = []
    for red, full in models:
        Xr, Xf = X[:, red], X[:, full]
        fitted = Xr @ np.linalg.lstsq(Xr, Y, rcond=None)[0]
        resid = Y - fitted
        df = np.linalg.matrix_rank(Xf) - np.linalg.matrix_rank(Xr)
        F = []
        for p in perms:
            Ys = fitted + resid[p]
            F.append(((_rss(Xr, Ys) - _rss(Xf, Ys)) / df) / (_rss(X, Ys) / dfe))
        out.append(F)
    return np.array(out)


@pytest.mark.parametrize("ss_type", ["I", "III"])
def test_permutation_distribution_equals_an_independent_rrpp(ss_type):
    """With the same permutations, every term's F under every permutation equals a plain RRPP
    (so do the p-values). Bug caught: permuting the raw data or the whole model's residuals
    instead of the reduced model's, a different permutation per term, the observed statistic
    left out of the count."""
    s = simulate_study(k=50, nx=8, ny=6, n_noise=1, group_mm=0.3, age_mm=0.3, seed=9)
    X, terms, variables = _hand_design(s)
    Y = to_paper_layout(s["vertices"])
    design, res, _ = _library(s, "~ group * age + sex + noise1", ss_type, iterations=49,
                              seed=5)
    models = _hand_models(terms, variables, ss_type)
    perms = st.permutations(len(Y), 49, 5)
    slow = _slow_rrpp(X, Y, [models[t] for t in design.terms], perms)
    assert np.allclose(res["F_perm"], slow, rtol=1e-8)
    for r, F in zip(res["terms"], slow):
        assert r["p"] == pytest.approx(np.mean(F >= F[0] * (1 - 1e-9)))


@pytest.mark.parametrize("ss_type", ["I", "II", "III"])
def test_the_fast_projected_permutations_equal_the_direct_gather(ss_type):
    """The fast way (Γ_j in the whole model's column space) against the direct one (a gather
    of K_j[p][:, p] per term), on a model with a three-level factor and interactions. Bug
    caught: a wrong term in Γ_j's expansion, a term's directions taken from the wrong block."""
    s = simulate_study(k=36, nx=6, ny=5, n_noise=2, seed=21)
    for i, r in enumerate(s["covariates"]):
        r["site"] = "xyz"[i % 3]
    formula = "~ group * site + age * noise1 + noise2"
    Y = to_paper_layout(s["vertices"])
    table, kinds, _ = st.covariate_table(s["covariates"], list(s["names"]),
                                         st.required_columns(formula))
    design = st.design_matrix(formula, table, kinds)
    K, _, _ = st.sweep(Y, design.X)
    fast = st.procrustes_anova(K, design, ss_type, 59, 3)
    slow = st.procrustes_anova(K, design, ss_type, 59, 3, method="gather")
    assert np.allclose(fast["F_perm"], slow["F_perm"], rtol=1e-9)
    assert [r["p"] for r in fast["terms"]] == [r["p"] for r in slow["terms"]]


def test_the_seed_makes_the_permutations_reproducible():
    """Bug caught: permutations drawn from an unseeded generator, or --seed ignored."""
    s = simulate_study(k=30, nx=6, ny=5, n_noise=2, seed=31)
    runs = [_library(s, "~ group + noise1 + noise2", "I", 49, seed)[1] for seed in (4, 4, 5)]
    assert np.array_equal(runs[0]["F_perm"], runs[1]["F_perm"])
    assert not np.array_equal(runs[0]["F_perm"], runs[2]["F_perm"])
    assert np.array_equal(runs[0]["F_perm"][:, 0], runs[2]["F_perm"][:, 0])  # the observed


def test_p_values_agree_with_an_independent_rrpp_within_permutation_noise():
    """Other permutations (the test's own generator): the p-values agree within the noise of
    999 permutations. Bug caught: a p-value that is not RRPP's (e.g. a parametric F test, or a
    one-sided count the wrong way)."""
    s = simulate_study(k=40, nx=8, ny=6, n_noise=3, group_mm=0.5, age_mm=0.4, seed=11)
    formula = "~ group + age + noise1"
    Y = to_paper_layout(s["vertices"])
    c = _columns(s, ["group", "age", "noise1"])
    X = np.c_[np.ones(len(Y)), (c["group"] == "b").astype(float), c["age"], c["noise1"]]
    _, res, _ = _library(s, formula, "I", iterations=999, seed=2)
    rng = np.random.default_rng(12345)
    perms = np.r_[[np.arange(len(Y))], [rng.permutation(len(Y)) for _ in range(999)]]
    slow = _slow_rrpp(X, Y, [([0], [0, 1]), ([0, 1], [0, 1, 2]), ([0, 1, 2], [0, 1, 2, 3])],
                      perms)
    for r, F in zip(res["terms"], slow):
        p = np.mean(F >= F[0] * (1 - 1e-9))
        noise = 4 * np.sqrt(max(p * (1 - p), 0.01) / 1000) * np.sqrt(2)
        assert abs(r["p"] - p) <= noise, (r["term"], r["p"], p)


# --------------------------------------------------------------- the study through the CLI

def test_group_and_age_effects_are_found_and_p_never_below_one_over_iterations(study):
    """1 mm RMS effects on 120 faces: p ≤ 0.01; no p below 1/(iterations + 1). Bug caught: p
    counted without the observed statistic (p = 0), permutations that break nothing."""
    terms = {r["term"]: r for r in study["json"]["terms"]}
    assert terms["group"]["p"] <= 0.01 and terms["age"]["p"] <= 0.01, terms
    assert terms["group"]["Z"] > 2 and terms["age"]["Z"] > 2
    assert min(r["p"] for r in terms.values()) == pytest.approx(1 / 1000)
    assert all(r["p"] >= 1 / 1000 for r in terms.values())
    for name in ("sex", "noise1", "noise2", "noise3"):
        assert terms[name]["p"] > 0.001, terms[name]


def test_stats_json_has_the_contract_keys_and_the_table_is_printed(study):
    """Bug caught: a key renamed or added (scripts read these), a row that is not a term."""
    doc = study["json"]
    assert set(doc) == {"formula", "ss_type", "iterations", "seed", "n", "part", "terms",
                        "residual", "total"}
    assert (doc["formula"], doc["ss_type"], doc["iterations"], doc["seed"], doc["n"],
            doc["part"]) == (FORMULA, "I", 999, 1, 120, "shape")
    assert [r["term"] for r in doc["terms"]] == ["sex", "age", "group", "noise1", "noise2",
                                                 "noise3"]
    for r in doc["terms"]:
        assert set(r) == {"term", "df", "SS", "MS", "R2", "F", "Z", "p"}
    assert set(doc["residual"]) == {"df", "SS"} and set(doc["total"]) == {"df", "SS"}
    assert doc["residual"]["df"] == 120 - 7 and doc["total"]["df"] == 119
    ss = sum(r["SS"] for r in doc["terms"]) + doc["residual"]["SS"]
    assert ss == pytest.approx(doc["total"]["SS"], rel=1e-9)  # type I: the SS add up
    for word in ("group", "Residuals", "Total"):
        assert word in study["stdout"]


def test_effect_group_ply_correlates_with_the_true_effect(study):
    """effect_group.ply: the mean shape with the template's faces and float dx dy dz magnitude;
    its dx dy dz correlate ≥ 0.95 with the simulated group effect. Bug caught: the effect from
    the wrong coefficient or the wrong layout (x…, y…, z… read as xyz xyz …), the sign of the
    level difference, vertices not the mean."""
    from facecli.formats.mesh import read_mesh

    path = study["out"] / "effect_group.ply"
    head = path.read_bytes().split(b"end_header")[0].decode()
    for p in ("dx", "dy", "dz", "magnitude"):
        assert f"property float {p}\n" in head
    m = read_mesh(path, no_texture=True)
    assert np.array_equal(m.faces, study["faces"])
    assert np.allclose(m.vertices, study["vertices"].mean(0))
    d = np.c_[m.props["dx"], m.props["dy"], m.props["dz"]]
    assert np.allclose(m.props["magnitude"], np.linalg.norm(d, axis=1), atol=1e-5)
    r = np.corrcoef(d.ravel(), study["group_effect"].ravel())[0, 1]
    assert r >= 0.95, r
    age = read_mesh(study["out"] / "effect_age.ply", no_texture=True)
    a = np.c_[age.props["dx"], age.props["dy"], age.props["dz"]]
    assert np.corrcoef(a.ravel(), study["age_effect"].ravel())[0, 1] >= 0.95


def test_effect_figures_are_drawn_on_the_mean_face(gl, tmp_path):
    """figures/effect_TERM.png per effect file (offscreen OpenGL: skipped without it). Bug
    caught: a figure missing or named otherwise than its PLY."""
    from facecli.formats.images import read_image

    s = simulate_study(k=24, nx=12, ny=10, n_noise=0, seed=6)
    write_study(s, tmp_path / "a.npz", tmp_path / "c.csv")
    res = run_cli("stats", tmp_path / "a.npz", "--covariates", tmp_path / "c.csv", "--formula",
                  "~ group + age", "-o", tmp_path / "o", "--iterations", "19", "-q")
    assert res.returncode == 0, res.stderr
    names = sorted(p.stem for p in (tmp_path / "o").glob("effect_*.ply"))
    assert sorted(p.stem for p in (tmp_path / "o" / "figures").glob("*.png")) == names
    img = read_image(tmp_path / "o" / "figures" / "effect_group.png")
    assert img.shape[1] > img.shape[0] > 300 and img[..., :3].std() > 0.05


def test_a_categorical_term_of_three_levels_gives_one_effect_per_level(tmp_path):
    """Bug caught: a level's file overwriting another's, levels not sorted."""
    s = simulate_study(k=30, nx=8, ny=6, n_noise=0, seed=4)
    for i, r in enumerate(s["covariates"]):
        r["site"] = ["zurich", "bern", "aarau"][i % 3]
    write_study(s, tmp_path / "a.npz", tmp_path / "c.csv")
    res = run_cli("stats", tmp_path / "a.npz", "--covariates", tmp_path / "c.csv", "--formula",
                  "~ site + age", "-o", tmp_path / "o", "--iterations", "19", "--no-figures",
                  "-q")
    assert res.returncode == 0, res.stderr
    assert res.stdout == "" and res.stderr == ""
    assert sorted(p.name for p in (tmp_path / "o").glob("*.ply")) == [
        "effect_age.ply", "effect_site_bern.ply", "effect_site_zurich.ply"]
    assert json.loads((tmp_path / "o" / "stats.json").read_text())["terms"][0]["df"] == 2


def test_part_texture_tests_the_texture_vectors(tmp_path):
    """--part texture: the response is aligned.npz's textures (a known group difference in
    colour is found; SS as least squares on them) and no effect PLY is written. Bug caught:
    the shapes tested whatever --part says."""
    from facecli.formats.archive import save_npz
    from facecli.synthetic.study import aligned_arrays, covariates_csv

    s = simulate_study(k=40, nx=6, ny=5, n_noise=1, group_mm=0.0, age_mm=0.0, seed=8)
    rng = np.random.default_rng(8)
    mask = np.zeros((6, 8), bool)
    mask[1:5, 1:7] = True
    q = int(mask.sum())
    group = np.array([r["group"] == "b" for r in s["covariates"]], float)
    T = (0.5 + 0.02 * rng.normal(size=(40, 3 * q)) + 0.03 * group[:, None]).astype(np.float32)
    arrays = aligned_arrays(s)
    arrays.update(textures=T, texture_valid=np.ones((40, q), bool), texture_mask=mask,
                  mean_texture=T.mean(0).astype(np.float64))
    save_npz(tmp_path / "a.npz", "aligned", arrays)
    (tmp_path / "c.csv").write_text(covariates_csv(s["covariates"]))
    res = run_cli("stats", tmp_path / "a.npz", "--covariates", tmp_path / "c.csv", "--formula",
                  "~ group + noise1", "--part", "texture", "-o", tmp_path / "o",
                  "--iterations", "99")  # with its figures
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "o" / "stats.json").read_text())
    assert doc["part"] == "texture" and doc["terms"][0]["p"] <= 0.01
    X = np.c_[np.ones(40), group]
    Td = T.astype(np.float64)
    assert doc["terms"][0]["SS"] == pytest.approx(_rss(X[:, :1], Td) - _rss(X, Td), rel=1e-6)
    assert not list((tmp_path / "o").glob("*.ply"))
    assert (tmp_path / "o" / "figures" / "effect_group_texture.png").is_file()


@pytest.mark.build  # about 6-11 s on this 2-core machine
def test_noise_covariates_are_rejected_at_five_percent_about_five_percent_of_the_time():
    """40 covariates of pure noise (with the group and age effects in the model) on 4 simulated
    studies: 160 tests at 5 %, about 8 rejections (binomial: 1.3 %–10 % allowed). Bug caught:
    an anticonservative test (permuting the full model's residuals, F against the wrong
    residual), or a dead one."""
    p = []
    for seed in range(4):
        s = simulate_study(k=100, nx=10, ny=8, n_noise=40, seed=100 + seed)
        noise = " + ".join(f"noise{j + 1}" for j in range(40))
        _, res, _ = _library(s, f"~ group + age + {noise}", "I", iterations=199, seed=seed)
        p += [r["p"] for r in res["terms"][2:]]
        assert min(r["p"] for r in res["terms"]) >= 1 / 200
    rate = np.mean(np.array(p) <= 0.05)
    assert 0.013 <= rate <= 0.10, rate


def test_effect_size_is_rrpps_box_cox_z():
    """RRPP's effect.size: Box-Cox λ fitted to the permutations' values, then the standard
    deviate of the observed among all. Checked against a plain grid search over λ (as RRPP's
    box.cox.true). Bug caught: λ fitted with the observed value in, the sample sd (n − 1)."""
    rng = np.random.default_rng(0)
    F = np.r_[12.0, rng.f(2, 60, 199)]
    y = F[1:]
    yy = y / np.exp(np.mean(np.log(y)))
    best, lam = -np.inf, 0.0
    for la in np.arange(-2, 2.0005, 0.001):
        yt = np.log(yy) if abs(la) < 1e-3 else (yy ** la - 1) / la
        ll = -len(y) / 2 * np.log(np.sum((yt - yt.mean()) ** 2))
        if ll > best:
            best, lam = ll, la
    x = np.log(F) if abs(lam) < 1e-3 else (F ** lam - 1) / lam
    z = (x[0] - x.mean()) / np.sqrt(np.mean((x - x.mean()) ** 2))
    assert st.effect_size(F) == pytest.approx(z, abs=1e-3)
    assert st.effect_size(np.ones(10)) == 0.0


def test_the_numbers_equal_vegan_adonis2():
    """SS, F and R² of R's vegan::adonis2 (by = "terms", method = "euclidean") on a small
    simulated data set, computed once by tests/r/adonis2.R into a committed fixture. Bug caught:
    any drift from the reference's definitions (mm² summed over coordinates, R² over the total
    SS, R's term order and treatment coding of a three-level factor and its interaction)."""
    ref = json.loads((FIXTURES / "vegan_adonis2.json").read_text())
    Y = np.loadtxt(FIXTURES / "vegan_Y.csv", delimiter=",", skiprows=1)
    import csv

    rows = list(csv.DictReader((FIXTURES / "vegan_covariates.csv").open()))
    names = [r["name"] for r in rows]
    table, kinds, _ = st.covariate_table(rows, names, st.required_columns(ref["formula"]))
    design = st.design_matrix(ref["formula"], table, kinds)
    K, _, _ = st.sweep(Y, design.X)
    res = st.procrustes_anova(K, design, "I", 9, 0)
    assert [r["term"] for r in res["terms"]] == ref["terms"]
    for r, ss, f, r2, df in zip(res["terms"], ref["SS"], ref["F"], ref["R2"], ref["df"]):
        assert r["df"] == df
        assert r["SS"] == pytest.approx(ss, rel=1e-9)
        assert r["F"] == pytest.approx(f, rel=1e-9)
        assert r["R2"] == pytest.approx(r2, rel=1e-9)
    assert res["residual"]["SS"] == pytest.approx(ref["residual_SS"], rel=1e-9)
    assert res["total"]["SS"] == pytest.approx(ref["total_SS"], rel=1e-9)


# ---------------------------------------------------------------------------- bad inputs

@pytest.fixture(scope="module")
def small(tmp_path_factory):
    folder = tmp_path_factory.mktemp("small")
    s = simulate_study(k=12, nx=6, ny=5, n_noise=12, seed=7)
    write_study(s, folder / "aligned.npz", folder / "covariates.csv")
    return folder, s


def _csv(folder, s, edit):
    from facecli.synthetic.study import covariates_csv

    rows = [dict(r) for r in s["covariates"]]
    rows = edit(rows) or rows
    path = folder / "edited.csv"
    path.write_text(covariates_csv(rows))
    return path


BAD = {
    "missing column": ("~ age + height", None, "names column 'height', which"),
    "one level": ("~ age + sex", lambda rows: [dict(r, sex="f") for r in rows], "one level"),
    "more terms than faces": ("~ " + " + ".join(f"noise{j + 1}" for j in range(12)), None,
                              "too few"),
    "duplicate names": ("~ age", lambda rows: rows + [dict(rows[0])], "two rows"),
    "name missing from the CSV": ("~ age", lambda rows: rows[1:], "has no row"),
    "missing value": ("~ age + group", lambda rows: rows[3].update(group="NA"), "no value"),
    "a left-hand side": ("shape ~ age", None, "left-hand side"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_gives_one_line_and_a_non_zero_exit_and_no_output(small, case):
    """Bug caught: a traceback, exit 0, a half-written output folder, an error that does not
    say what is wrong."""
    folder, s = small
    formula, edit, words = BAD[case]
    csv_path = folder / "covariates.csv" if edit is None else _csv(folder, s, edit)
    out = folder / f"out_{case.replace(' ', '_')}"
    run = run_cli if case == next(iter(BAD)) else run_in_process
    res = run("stats", folder / "aligned.npz", "--covariates", csv_path, "--formula",
              formula, "-o", out, "--iterations", "9", "--no-figures")
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("facecli stats: error:") and words in lines[0], lines[0]
    assert "Traceback" not in res.stderr
    assert not out.exists() or not any(out.iterdir())
