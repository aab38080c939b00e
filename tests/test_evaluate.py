"""facecli evaluate: the measures against direct slow implementations, the command, and the
sample-data regression against recorded baselines.

Re-record the baselines after an intended change of the figures:
    .venv/bin/python tests/test_evaluate.py OUT/evaluation.json \
        > tests/baselines/evaluation_sample.json
(OUT a `make all` build of sample_data, evaluated with the default options).
"""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from facecli.evaluate import measures as ev
from facecli.evaluate import registration, report
from facecli.geometry.pca import pca
from facecli.model import build_combined_model

from conftest import ROOT, make, run_cli

BASELINES = Path(__file__).parent / "baselines" / "evaluation_sample.json"


# ------------------------------------------------------------------------- small synthetic data

def _smooth_stack(rng, k, p, missing=0.08):
    """k shape-like vectors (k, 3p) of smooth random fields, with missing points (k, p)."""
    t = np.linspace(0, 1, p)
    X = np.concatenate([
        np.sin(np.outer(rng.normal(size=k) * 3, t * 6) + rng.normal(size=(k, 1)))
        * rng.normal(size=(k, 1)) + rng.normal(size=(k, 1)) * t for _ in range(3)], axis=1)
    X += 0.05 * rng.normal(size=X.shape)
    return X, rng.random((k, p)) > missing


def _texture_stack(rng, k, q, missing=0.05):
    T = 0.4 + 0.3 * rng.random((k, 1)) + 0.1 * np.sin(np.outer(rng.normal(size=k),
                                                              np.linspace(0, 9, 3 * q)))
    return T + 0.02 * rng.normal(size=T.shape), rng.random((k, q)) > missing


def _distance(a, b, valid):
    """Mean per-point Euclidean distance of two paper-layout vectors over valid points."""
    e = np.linalg.norm((a - b).reshape(3, len(valid)).T, axis=1)
    return e[valid].mean()


def _signed(model):
    """pca output with the canonical mode signs (those evaluate's random draws use)."""
    s = ev.canonical_signs(model["basis"])
    return model["basis"] * s, model["params"] * s


def _slow_generalization(X, valid, scale=1.0):
    """Rebuild the PCA from scratch without each example; project; measure. (k, k−1)."""
    k = len(X)
    out = np.full((k, k - 1), np.nan)
    for i in range(k):
        m = pca(np.delete(X, i, 0), 1.0)
        b = m["basis"].T @ (X[i] - m["mean"])
        for M in range(1, m["basis"].shape[1] + 1):
            out[i, M - 1] = scale * _distance(m["mean"] + m["basis"][:, :M] @ b[:M], X[i], valid[i])
    return out


def _slow_specificity(X, valid, samples, seed, scale=1.0):
    """Brute force: every sample against every training example. (samples, k−1)."""
    k = len(X)
    m = pca(X, 1.0)
    basis, _ = _signed(m)
    z = np.random.default_rng(seed).standard_normal((samples, basis.shape[1]))
    out = np.full((samples, k - 1), np.nan)
    for M in range(1, basis.shape[1] + 1):
        for n in range(samples):
            x = m["mean"] + basis[:, :M] @ (z[n, :M] * np.sqrt(m["variance"][:M]))
            out[n, M - 1] = scale * min(_distance(x, X[j], valid[j]) for j in range(k))
    return out


def _slow_combined(Xs, Xt, vs, vt, r, ms, mt, samples, seed):
    """Direct combined generalization (k, k−1) × 2 and brute-force specificity × 2."""
    k = len(Xs)
    gs, gt = np.full((k, k - 1), np.nan), np.full((k, k - 1), np.nan)
    for i in range(k):
        a, b = pca(np.delete(Xs, i, 0), 1.0), pca(np.delete(Xt, i, 0), 1.0)
        ms_, mt_ = min(ms, a["basis"].shape[1]), min(mt, b["basis"].shape[1])
        c, _ = build_combined_model(a["params"][:, :ms_], b["params"][:, :mt_], shape_weight=r,
                                    variance_fraction=1.0)
        phi = c.basis
        bs = a["basis"][:, :ms_].T @ (Xs[i] - a["mean"])
        bt = b["basis"][:, :mt_].T @ (Xt[i] - b["mean"])
        cc = phi.T @ np.r_[r * bs, bt]
        for M in range(1, phi.shape[1] + 1):
            bh = phi[:, :M] @ cc[:M]
            gs[i, M - 1] = _distance(a["mean"] + a["basis"][:, :ms_] @ (bh[:ms_] / r), Xs[i], vs[i])
            gt[i, M - 1] = 255 * _distance(b["mean"] + b["basis"][:, :mt_] @ bh[ms_:], Xt[i], vt[i])
    a, b = pca(Xs, 1.0), pca(Xt, 1.0)
    (Bs, Ps), (Bt, Pt) = _signed(a), _signed(b)
    c, _ = build_combined_model(Ps[:, :ms], Pt[:, :mt], shape_weight=r, variance_fraction=1.0)
    phi = c.basis * ev.canonical_signs(c.basis)
    var = c.variance
    z = np.random.default_rng(seed).standard_normal((samples, len(var)))
    ss, st = np.full((samples, k - 1), np.nan), np.full((samples, k - 1), np.nan)
    for M in range(1, len(var) + 1):
        for n in range(samples):
            bb = phi[:, :M] @ (z[n, :M] * np.sqrt(var[:M]))
            s, t = a["mean"] + Bs[:, :ms] @ (bb[:ms] / r), b["mean"] + Bt[:, :mt] @ bb[ms:]
            d = [(_distance(s, Xs[j], vs[j]), _distance(t, Xt[j], vt[j])) for j in range(k)]
            j = int(np.argmin([r * x + y for x, y in d]))
            ss[n, M - 1], st[n, M - 1] = d[j][0], 255 * d[j][1]
    return (gs, gt), (ss, st)


# ----------------------------------------------------------------------------- model measures

def test_generalization_matches_rebuilding_the_model_per_left_out_example():
    X, valid = _smooth_stack(np.random.default_rng(1), 7, 400)
    g = ev.generalization(X, valid)
    slow = _slow_generalization(X, valid)
    assert np.array_equal(np.isnan(g["errors"]), np.isnan(slow))
    assert np.isnan(slow[:, -1]).all()  # k − 2 modes in every leave-one-out model
    np.testing.assert_allclose(g["errors"], slow, rtol=1e-10, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(g["mean"][:-1], slow[:, :-1].mean(0), rtol=1e-10)
    np.testing.assert_allclose(g["se"][:-1], slow[:, :-1].std(0, ddof=1) / np.sqrt(7), rtol=1e-9)


@pytest.mark.parametrize("positions", [False, True])
def test_specificity_matches_brute_force_nearest_neighbour(positions):
    X, valid = _smooth_stack(np.random.default_rng(2), 6, 300)
    pos = np.c_[np.linspace(0, 1, 300), np.zeros(300)] if positions else None
    s = ev.specificity(X, valid, samples=40, seed=3, positions=pos, dtype=np.float64)
    slow = _slow_specificity(X, valid, 40, 3)
    np.testing.assert_allclose(s["distances"], slow, rtol=1e-10, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(s["mean"], slow.mean(0), rtol=1e-10)
    np.testing.assert_allclose(s["se"], slow.std(0, ddof=1) / np.sqrt(40), rtol=1e-9)
    # the default float32 distance evaluations agree to single precision
    s32 = ev.specificity(X, valid, samples=40, seed=3, positions=pos)
    np.testing.assert_allclose(s32["distances"], slow, rtol=1e-5, equal_nan=True)


def test_texture_specificity_in_grey_levels_matches_brute_force():
    T, tv = _texture_stack(np.random.default_rng(4), 6, 250)
    s = ev.specificity(T, tv, samples=25, seed=1, scale=255, dtype=np.float64)
    np.testing.assert_allclose(s["distances"], _slow_specificity(T, tv, 25, 1, scale=255),
                               rtol=1e-10, equal_nan=True)
    g = ev.generalization(T, tv, scale=255)
    np.testing.assert_allclose(g["errors"], _slow_generalization(T, tv, 255), rtol=1e-10,
                               equal_nan=True)


def test_combined_measures_match_direct_implementations():
    rng = np.random.default_rng(5)
    Xs, vs = _smooth_stack(rng, 7, 200)
    Xt, vt = _texture_stack(rng, 7, 300)
    r, ms, mt = 0.01, 4, 3
    (gs, gt), (ss, st) = _slow_combined(Xs, Xt, vs, vt, r, ms, mt, 30, 6)
    g = ev.combined_generalization(Xs, Xt, r, ms, mt, vs, vt)
    np.testing.assert_allclose(g["shape"]["errors"], gs, rtol=1e-9, equal_nan=True)
    np.testing.assert_allclose(g["texture"]["errors"], gt, rtol=1e-9, equal_nan=True)
    s = ev.combined_specificity(Xs, Xt, r, ms, mt, vs, vt, samples=30, seed=6, dtype=np.float64)
    np.testing.assert_allclose(s["shape"]["distances"], ss, rtol=1e-9, equal_nan=True)
    np.testing.assert_allclose(s["texture"]["distances"], st, rtol=1e-9, equal_nan=True)


def test_compactness_is_the_cumulative_variance():
    X, _ = _smooth_stack(np.random.default_rng(7), 9, 200)
    ref = pca(X, 1.0)
    modes = ev.principal_modes(X)
    np.testing.assert_allclose(modes["variance"], ref["variance"], rtol=1e-10)
    c, share = ev.compactness(modes["variance"], modes["total_variance"])
    np.testing.assert_allclose(c, np.cumsum(ref["variance"]), rtol=1e-10)
    np.testing.assert_allclose(share[-1], 1.0, rtol=1e-10)
    M = ev.modes_for_share(share, 0.9)
    assert share[M - 1] >= 0.9 and (M == 1 or share[M - 2] < 0.9)
    # principal modes: orthonormal, canonical signs, params reproduce the centred data
    B = modes["basis"]
    np.testing.assert_allclose(B.T @ B, np.eye(B.shape[1]), atol=1e-10)
    assert (ev.canonical_signs(B) > 0).all()
    np.testing.assert_allclose(modes["params"] @ B.T, X - X.mean(0), atol=1e-10)


def test_training_data_fills_missing_entries_as_the_model_does():
    X, valid = _smooth_stack(np.random.default_rng(8), 6, 150, missing=0.1)
    m = pca(X, 1.0, np.tile(~valid, (1, 3)), tol=1e-12, em_iterations=2000)
    filled = ev.training_data(X, valid, m["mean"], m["basis"], m["params"])
    np.testing.assert_allclose(filled, m["data"], atol=1e-8)
    assert np.array_equal(filled[np.tile(valid, (1, 3))], X[np.tile(valid, (1, 3))])


def test_part_report_layout_and_undefined_entries():
    X, valid = _smooth_stack(np.random.default_rng(9), 5, 120)
    rep = report.part_report(X, valid, samples=20, model_modes=3)
    json.dumps(rep, allow_nan=False)  # JSON-ready: no NaN, only None
    for key in ("compactness", "compactness_share", "variance", "modes"):
        assert len(rep[key]) == 4
    assert len(rep["generalization"]["mean"]) == 4 and rep["generalization"]["mean"][-1] is None
    assert None not in rep["specificity"]["mean"]
    empty = report.empty_part("why")
    assert empty["generalization"] == {"mean": [], "se": []} and empty["note"] == "why"


def _small_build(k=6):
    """aligned.npz- and model.npz-like arrays of a small textured build (no missing data)."""
    rng = np.random.default_rng(12)
    Xs, _ = _smooth_stack(rng, k, 150)
    Xt, _ = _texture_stack(rng, k, 200)
    names = np.array([f"s{i}" for i in range(k)])
    aligned = {"names": names, "shapes": Xs, "valid": np.ones((k, 150), bool), "textures": Xt,
               "texture_valid": np.ones((k, 200), bool)}
    from facecli.model import AppearanceModel, PCAModel

    parts = {}
    for part, X in (("shape", Xs), ("texture", Xt)):
        m = pca(X, 1.0)
        parts[part] = PCAModel(m["mean"], m["basis"], m["variance"], m["params"],
                               float(m["total_variance"]))
    r = 0.02
    c, _ = build_combined_model(parts["shape"].params, parts["texture"].params, shape_weight=r,
                                variance_fraction=1.0)
    model = AppearanceModel(shape=parts["shape"], faces=np.zeros((0, 3), np.int64),
                            uv=np.zeros((50, 2)), names=names, texture=parts["texture"],
                            combined=c, shape_weight=r)
    return aligned, model


def test_evaluate_build_measures_every_part_a_build_has():
    aligned, model = _small_build()
    steps = []
    rep = report.evaluate_build(aligned, model, None, "no registrations here", build="B",
                                samples=10, progress=steps.append)
    assert steps == ["shape model of 6 faces", "texture model", "combined model", "registrations",
                     "outliers"]
    assert rep["build"] == "B" and rep["names"] == [f"s{i}" for i in range(6)]
    for part in report.PARTS:
        assert rep[part]["available"] and rep[part]["note"] is None, part
        assert len(rep[part]["modes"]) == 5 and rep[part]["model_modes"] == 5
    assert rep["registration"] == registration.empty_registration("no registrations here")
    want = report.part_report(aligned["shapes"], aligned["valid"], model_modes=5, samples=10)
    assert rep["shape"]["generalization"] == want["generalization"]
    assert rep["shape"]["compactness"] == want["compactness"]
    json.loads(report.to_json(rep))
    # a shape-only build: the texture and combined blocks say why they are empty
    shape_only = {k: v for k, v in aligned.items() if not k.startswith("texture")}
    rep2 = report.evaluate_build(shape_only, model, None, "none", samples=10)
    assert not rep2["texture"]["available"] and "no textures" in rep2["texture"]["note"]
    assert not rep2["combined"]["available"] and rep2["combined"]["note"]
    assert rep2["shape"] == rep["shape"]
    # a stale model: noted, not silently measured as if it were the build's
    from dataclasses import replace

    stale = replace(model, shape=replace(model.shape, mean=model.shape.mean + 1.0))
    assert "differs" in report.evaluate_build(aligned, stale, None, "", samples=10)["shape"]["note"]
    with pytest.raises(report.MisfitError, match="training faces"):
        report.evaluate_build(dict(aligned, shapes=aligned["shapes"][:5], valid=aligned["valid"][:5],
                                   names=aligned["names"][:5]), model, None, "")
    with pytest.raises(report.MisfitError, match="at least 3"):
        report.evaluate_build({k: v[:2] for k, v in aligned.items()}, model, None, "")


def test_evaluation_figures_draw_every_measured_part():
    from facecli.figures import EVALUATION_PLOTS, evaluation_figures

    aligned, model = _small_build()
    rep = report.evaluate_build(aligned, model, None, "", samples=10)
    figs = evaluation_figures(rep)
    assert tuple(figs) == EVALUATION_PLOTS
    assert [line.get_label() for line in figs["compactness"].axes[0].get_lines()[:3]] == \
        ["shape", "texture", "combined"]
    for measure in ("generalization", "specificity"):
        titles = [ax.get_title() for ax in figs[measure].axes if ax.get_title()]
        assert titles == [f"{measure.capitalize()}: {p}" for p in report.PARTS]
        assert len(figs[measure].axes) == 4  # three panels and the combined texture axis
    shape_only = {k: v for k, v in aligned.items() if not k.startswith("texture")}
    figs = evaluation_figures(report.evaluate_build(shape_only, model, None, "", samples=10))
    assert [ax.get_title() for ax in figs["specificity"].axes] == ["Specificity: shape"]
    # a large study's grid: the mode counts not evaluated are null, and the line joins the rest
    gen = rep["shape"]["generalization"]
    gen["mean"][2:4] = [None, None]
    line = evaluation_figures(rep)["generalization"].axes[0].get_lines()[0]
    want = [m for m, v in zip(rep["shape"]["modes"], gen["mean"]) if v is not None]
    assert list(line.get_xdata()) == want and np.isfinite(line.get_ydata()).all()


# ------------------------------------------------------------------------ registration measures

def test_mesh_uniformity_of_a_stretched_and_a_folded_mesh():
    from conftest import curved_patch

    V, F, _ = curved_patch(20, 15)
    same = registration.mesh_uniformity(V, V @ np.diag([1.1, 1.1, 1.1]), F)  # a uniform scale is even
    assert same["flipped"] == 0 and abs(same["edge_cv_ratio"] - 1) < 1e-9
    assert same["stretch_log_sd"] < 1e-9
    W = V.copy()
    W[[150, 151], 0] = W[[151, 150], 0]  # two neighbours swap places: folded triangles
    folded = registration.mesh_uniformity(V, W, F)
    assert folded["flipped"] > 0 and folded["edge_cv_ratio"] > 1
    # faces touching an invalid point are left out
    valid = np.ones(len(V), bool)
    valid[[150, 151]] = False
    assert registration.mesh_uniformity(V, W, F, valid)["flipped"] == 0


def test_mesh_uniformity_counts_collapsed_triangles_not_a_smaller_face():
    """Catches a degenerate count that ignores the registration's size (a face a fifth of the
    template's size is not degenerate) or misses a triangle collapsed onto a line."""
    from conftest import curved_patch

    V, F, _ = curved_patch(20, 15)
    small = registration.mesh_uniformity(V, 0.2 * V, F)
    assert small["degenerate"] == 0 and small["degenerate_share"] == 0
    W = V.copy()
    a, b, c = F[100]
    W[c] = (W[a] + W[b]) / 2  # its third corner onto the opposite edge: zero area
    collapsed = registration.mesh_uniformity(V, W, F)
    assert collapsed["degenerate"] >= 1 and collapsed["degenerate_share"] == pytest.approx(
        collapsed["degenerate"] / len(F))


def test_registration_report_pools_all_but_the_template():
    from conftest import curved_patch

    V, F, _ = curved_patch(20, 15)
    n = len(V)
    rng = np.random.default_rng(0)
    scans = {"t": {"vertices": V, "valid": np.ones(n, bool), "moved": np.zeros(n)},
             "a": {"vertices": V + 0.01, "valid": np.r_[np.zeros(3, bool), np.ones(n - 3, bool)],
                   "moved": rng.random(n), "full_valid": np.ones(n + 10, bool),
                   "full_border": np.r_[np.ones(10, bool), np.zeros(n, bool)],
                   "gt_error": np.full(n, 2.0), "gt_counted": np.ones(n, bool)}}
    rep = registration.registration_report(V, F, scans, "t")
    json.dumps(rep, allow_nan=False)
    assert rep["pooled_scans"] == 1 and rep["template"] == "t"
    assert rep["closest_point_step"]["count"] == n - 3  # valid points of the scan only
    assert rep["border_share"]["mean"] == pytest.approx(10 / (n + 10))
    assert rep["missing_share"]["mean"] == pytest.approx(3 / n)
    assert rep["ground_truth"]["mean"] == pytest.approx(2.0)
    assert "ground_truth" not in rep["per_scan"]["t"]


# ----------------------------------------------------------------------------------- the command

def _evaluate(*args):
    return run_cli("evaluate", *args)


@pytest.fixture(scope="module")
def tiny_build(tmp_path_factory):
    """A 4-scan simulated dataset and its `make all` build."""
    root = tmp_path_factory.mktemp("tiny_eval")
    data, out = root / "data", root / "build"
    res = run_cli("simulate", data, "-n", 4, "--vertices", 6000, "--texture-size", "200x100",
                  "--seed", 11)
    assert res.returncode == 0, res.stderr
    make("all", data, out)
    return data, out


def test_evaluate_writes_json_plots_and_table(tiny_build, tmp_path):
    data, out = tiny_build
    target = tmp_path / "e" / "evaluation.json"
    res = _evaluate(out, "--data", data, "-o", target, "--samples", 40, "--seed", 2)
    assert res.returncode == 0, res.stderr
    rep = json.loads(target.read_text())
    names = [f"face{i:02d}" for i in range(1, 5)]
    assert rep["names"] == names and rep["examples"] == 4
    for part in ("shape", "texture", "combined"):  # a textured build: every part measured
        b = rep[part]
        assert b["available"] and b["note"] is None, (part, b["note"])
        assert b["modes"] == [1, 2, 3] and len(b["compactness"]) == 3
        assert b["compactness_share"][-1] == pytest.approx(1.0)
        assert 1 <= b["modes_90"] <= 3
        assert all(v is not None for v in b["generalization"]["mean"][:-1])
        assert b["generalization"]["mean"][-1] is None  # k − 2 modes left out of one
        assert all(v is not None for v in b["specificity"]["mean"])
        assert b["specificity"]["samples"] == 40 and b["specificity"]["seed"] == 2
    assert rep["shape"]["units"]["distance"] == "mm"
    assert rep["texture"]["units"]["distance"] == "grey levels"
    assert all(len(v) == 2 for v in rep["combined"]["specificity"]["mean"])
    reg = rep["registration"]
    template = (data / "template.txt").read_text().strip()
    assert reg["available"] and reg["note"] is None, reg["note"]
    assert reg["scans"] == names and set(reg["per_scan"]) == set(names)
    assert reg["template"] == template and reg["pooled_scans"] == 3
    assert reg["closest_point_step_source"] == ["stored"]
    assert reg["ground_truth"]["mean"] > 0 and reg["closest_point_step"]["mean"] > 0
    assert "ground_truth" not in reg["per_scan"][template]
    assert all("ground_truth" in reg["per_scan"][n] for n in names if n != template)
    assert 0 < reg["border_share"]["mean"] < 0.5
    for name in ("compactness", "generalization", "specificity"):
        png = tmp_path / "e" / "figures" / f"evaluation_{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = res.stdout.splitlines()
    for part in ("shape", "texture", "combined"):
        assert any(line.startswith(f"{part} ") and "%" in line for line in table), res.stderr
    assert any(line.startswith("registration (3 scans") for line in table), res.stderr
    assert all(0 < reg["per_scan"][n]["landmark_warp_gap"] < 0.025 for n in names if n != template)
    assert "landmark_warp_gap" not in reg["per_scan"][template]
    # four scans are too few to call one far from the rest
    assert rep["outliers"]["scans"] == [] and "fewer than 5 scans" in rep["outliers"]["note"]
    assert table[-1] == f"outliers: ({rep['outliers']['note']})", table
    # -q: nothing but errors
    quiet = _evaluate(out, "-o", tmp_path / "q.json", "--samples", 5, "-q")
    assert quiet.returncode == 0 and quiet.stdout == "" and quiet.stderr == ""
    rep = json.loads((tmp_path / "q.json").read_text())
    assert rep["registration"]["ground_truth"] is None
    assert "no --data" in rep["registration"]["note"]


def test_evaluate_ignores_a_temporary_file_left_by_a_killed_stage(tiny_build, tmp_path):
    """`kill -9` of crop or register leaves OUT/registered/.NAME.XXXX.tmp.ply (and full/):
    not an output, so evaluate measures the build as if it were not there."""
    data, out = tiny_build
    args = ("--data", data, "--samples", 10, "--seed", 1)
    res = _evaluate(out, *args, "-o", tmp_path / "clean.json")
    assert res.returncode == 0, res.stderr
    copy = tmp_path / "build"
    shutil.copytree(out, copy)
    for folder in ("registered", "full"):
        whole = (copy / folder / "face02.ply").read_bytes()
        (copy / folder / ".face02.k3j9x_.tmp.ply").write_bytes(whole[:len(whole) // 2])
    res = _evaluate(copy, *args, "-o", tmp_path / "left.json")
    assert res.returncode == 0, res.stderr
    clean, left = (json.loads((tmp_path / f).read_text()) for f in ("clean.json", "left.json"))
    assert left["registration"]["scans"] == [f"face{i:02d}" for i in range(1, 5)]
    assert left["registration"]["ground_truth"] is not None, left["registration"]["note"]
    clean["build"] = left["build"]
    assert left == clean


def _edit(key, change):
    """A sidecar damage: array `key` replaced by change(array)."""
    def edit(arrays):
        arrays[key] = change(arrays[key].copy())
    return edit


def _set(a, index, value):
    a[index] = value
    return a


GT_DAMAGE = {  # issue 25 §4.8: sidecars whose arrays do not fit gave exit 70
    "index_out_of_range": _edit("src_triangles", lambda a: _set(a, (5, 1), 10**6)),
    "negative_index": _edit("src_triangles", lambda a: _set(a, (0, 0), -3)),
    "scan_tri_out_of_range": _edit("scan_src_tri", lambda a: _set(a, 7, 10**7)),
    "nan_vertices": _edit("gt_vertices_posed", lambda a: _set(a, (3, 2), np.nan)),
    "inf_barycentric": _edit("scan_src_bary", lambda a: _set(a, (0, 0), np.inf)),
    "flat_vertices": _edit("gt_vertices_posed", lambda a: a[:, :2]),
    "float_triangles": _edit("src_triangles", lambda a: a + 0.5),
    "other_source_mesh": _edit("src_triangles", lambda a: a[: len(a) // 2]),
    "empty_vertices": _edit("gt_vertices_posed", lambda a: a[:0]),
    "huge_vertices": _edit("gt_vertices_posed", lambda a: _set(a, (0, 0), 1e300)),
    "huge_barycentric": _edit("scan_src_bary", lambda a: _set(a.astype(np.float64), (1, 1), 1e300)),
}


@pytest.mark.parametrize("damage", ["truncated", "missing", *GT_DAMAGE])
def test_evaluate_reports_unusable_ground_truth_and_measures_the_rest(tiny_build, tmp_path, damage):
    data, out = tiny_build
    copy = tmp_path / "data"
    shutil.copytree(data, copy)
    sidecar = copy / "gt" / "face03_gt.npz"
    if damage == "truncated":  # a download cut short: not a readable zip
        sidecar.write_bytes(sidecar.read_bytes()[:1000])
    elif damage == "missing":
        sidecar.unlink()
    else:
        with np.load(sidecar, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        GT_DAMAGE[damage](arrays)
        np.savez(sidecar, **arrays)
    res = _evaluate(out, "--data", copy, "-o", tmp_path / "e.json", "--samples", 5)
    assert res.returncode == 0, res.stderr
    reg = json.loads((tmp_path / "e.json").read_text())["registration"]
    assert reg["ground_truth"] is None and "unusable ground truth" in reg["note"]
    assert "face03_gt.npz" in reg["note"]
    assert reg["closest_point_step"]["count"] > 0 and reg["border_share"] is not None


def test_evaluate_bad_input_one_line_no_output(tiny_build, tmp_path):
    data, out = tiny_build
    empty = tmp_path / "empty"
    empty.mkdir()
    target = tmp_path / "x" / "evaluation.json"
    res = _evaluate(empty, "-o", target)
    assert res.returncode == 3 and len(res.stderr.strip().splitlines()) == 1
    assert "aligned.npz" in res.stderr and "Traceback" not in res.stderr
    assert not target.exists() and not (tmp_path / "x" / "figures").exists()
    # an aligned stack from other scans than the model
    broken = tmp_path / "broken"
    broken.mkdir()
    z = dict(np.load(out / "aligned.npz", allow_pickle=False))
    z["names"] = np.array([f"other{i}" for i in range(len(z["names"]))])
    np.savez(broken / "aligned.npz", **z)
    (broken / "model.npz").write_bytes((out / "model.npz").read_bytes())
    res = _evaluate(broken, "-o", target)
    assert res.returncode == 3 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "model.npz" in res.stderr and not target.exists()
    # a NaN in the textures, found as the stack is read by runs
    z = dict(np.load(out / "aligned.npz", allow_pickle=False))
    z["textures"][1, 5] = np.nan
    np.savez(broken / "aligned.npz", **z)
    res = _evaluate(broken, "-o", target, "-q")  # -q: no progress lines before the error
    assert res.returncode == 3 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "'textures' has NaN" in res.stderr and not target.exists()
    # a corrupt model file
    (broken / "model.npz").write_bytes(b"not a zip")
    res = _evaluate(broken, "-o", target)
    assert res.returncode == 3 and len(res.stderr.strip().splitlines()) == 1
    assert not target.exists()


@pytest.mark.parametrize("option", [["--seed", "-1"], ["--seed", "1.5"], ["--samples", "1"],
                                    ["--max-points", "10"], ["--samples", "nan"],
                                    ["--folds", "-1"], ["--dense-modes", "x"]])
def test_evaluate_bad_option_values_are_usage_errors_before_anything_is_read(tmp_path, option):
    target = tmp_path / "x" / "evaluation.json"
    res = _evaluate(tmp_path / "no-such-build", "-o", target, *option)
    assert res.returncode == 2 and "Usage:" in res.stderr and "Traceback" not in res.stderr
    assert option[0] in res.stderr and not (tmp_path / "x").exists()


# ---------------------------------------------------------------- regression on sample_data

def figures(rep):
    """The regression figures of an evaluation: {name: value}."""
    out = {}
    for part in ("shape", "texture", "combined"):
        b = rep[part]
        if not b["available"]:
            continue
        m = b["modes_90"]
        out[f"{part}.modes_90"] = m
        for measure in ("generalization", "specificity"):
            v = b[measure]["mean"][m - 1]
            if part == "combined":
                out[f"combined.{measure}_90.shape"], out[f"combined.{measure}_90.texture"] = v
            else:
                out[f"{part}.{measure}_90"] = v
    r = rep["registration"]
    out["registration.closest_point_step.mean"] = r["closest_point_step"]["mean"]
    out["registration.closest_point_step.p95"] = r["closest_point_step"]["p95"]
    out["registration.border_share"] = r["border_share"]["mean"]
    out["registration.edge_cv_ratio"] = r["uniformity"]["edge_cv_ratio"]["mean"]
    if r["ground_truth"]:
        out["registration.ground_truth.mean"] = r["ground_truth"]["mean"]
        out["registration.ground_truth.p95"] = r["ground_truth"]["p95"]
    return out


# Tolerances, relative to the baseline: (worse, better). The pipeline is deterministic (seeded
# simulator, seeded samples): rebuilding sample_data reproduces these figures to ~1e-6 on one
# platform, so a tolerance guards against real changes only. "Worse" allows 5 % — about five
# times specificity's sampling standard error at 1 000 samples (0.5-1 %), and well under what a
# correspondence regression costs (a cut-off nose or an uneven point distribution moves G and
# the true error by 10 % or more). A figure much *better* than recorded is also flagged (15 %):
# it usually means the evaluation broke (e.g. a leak of the left-out face) or the baseline is
# stale; re-record it then. Shares and the closest-point step describe behaviour rather than
# quality, so they get a symmetric band.
TOLERANCES = {"generalization": (0.05, 0.15), "specificity": (0.05, 0.15),
              "ground_truth": (0.05, 0.15), "closest_point_step": (0.10, 0.10),
              "border_share": (0.15, 0.15), "edge_cv_ratio": (0.05, 0.05)}


def _tolerance(name):
    return next(t for key, t in TOLERANCES.items() if key in name)


def test_sample_data_figures_match_baselines(sample_build):
    path = sample_build / "evaluation.json"
    if not path.is_file():  # the Makefile writes it with `make all`; else evaluate here
        res = _evaluate(sample_build, "--data", ROOT / "sample_data", "-o", path, "-q")
        assert res.returncode == 0, res.stderr
    got = figures(json.loads(path.read_text()))
    base = json.loads(BASELINES.read_text())["figures"]
    problems = _baseline_problems(got, base)
    assert not problems, "; ".join(problems)


def _baseline_problems(got, base):
    """Every way the figures `got` ({name: value}) depart from the recorded `base`: a figure
    missing, one the baseline does not know, a different M90 (the other figures are taken at
    it), a value outside its tolerance."""
    problems = [f"{name}: missing (baseline {want})" for name, want in base.items()
                if name not in got]
    problems += [f"{name}: {got[name]} not in the baseline (re-record it)"
                 for name in sorted(set(got) - set(base))]
    for name, want in base.items():
        if name not in got:
            continue
        if name.endswith("modes_90"):
            if got[name] != want:
                problems.append(f"{name}: {got[name]} modes vs baseline {want}")
            continue
        worse, better = _tolerance(name)
        if not want * (1 - better) <= got[name] <= want * (1 + worse):
            problems.append(f"{name}: {got[name]:.4g} vs baseline {want:.4g} "
                            f"(allowed -{better:.0%}/+{worse:.0%})")
    return problems


def test_baseline_comparison_flags_every_departure():
    base = json.loads(BASELINES.read_text())["figures"]
    assert _baseline_problems(dict(base), base) == []
    changed = dict(base)
    changed["shape.modes_90"] += 1
    changed["texture.generalization_90"] *= 1.06  # 6 % worse: beyond the 5 %
    changed["combined.specificity_90.shape"] *= 0.8  # 20 % better: a broken evaluation
    changed["registration.extra"] = 1.0
    del changed["registration.ground_truth.mean"]
    problems = " | ".join(_baseline_problems(changed, base))
    for name in ("shape.modes_90", "texture.generalization_90", "combined.specificity_90.shape",
                 "registration.extra", "registration.ground_truth.mean"):
        assert name in problems, (name, problems)
    assert len(_baseline_problems(changed, base)) == 5
    slightly = dict(base, **{"texture.generalization_90": base["texture.generalization_90"] * 1.04})
    assert _baseline_problems(slightly, base) == []


if __name__ == "__main__":
    rep = json.loads(Path(sys.argv[1]).read_text())
    print(json.dumps({"dataset": "sample_data",
                      "recorded_with": "make all; facecli evaluate OUT --data sample_data "
                                       "(defaults: --samples 1000 --seed 0 --max-points 30000)",
                      "figures": figures(rep)}, indent=1))


def test_the_table_gives_the_modes_the_model_keeps():
    """A model keeping 7 of 14 modes (pca --variance): the table said 14, the modes measured."""
    from facecli.evaluate.report import table

    part = {"available": True, "modes_90": 3, "variance": [1.0] * 14, "model_modes": 7,
            "compactness_share": [0.5, 0.8, 0.91] + [1.0] * 11,
            "generalization": {"mean": [1.0] * 14, "se": [0.1] * 14},
            "specificity": {"mean": [1.0] * 14, "se": [0.1] * 14}}
    report = {"shape": part, "texture": {"available": False, "note": "no textures"},
              "combined": {"available": False, "note": "no textures"},
              "registration": {"available": False, "note": "none"}, "outliers": None}
    (line,) = [ln for ln in table(report).splitlines() if ln.startswith("shape ")]
    assert line.split()[1:3] == ["7", "3"], line


def test_segmentation_accuracy_counts_each_vertex_by_its_true_label():
    """scan_segmentation maps each segment vertex to the nearest true position (clean's
    smoothing moves it by a fraction of the spacing) and counts IoU and the near-landmark face
    share exactly. Catches: labels read in the segment's order instead of through the mapping,
    the near test made on the noisy position or with another radius, IoU over all labels."""
    from facecli.evaluate.segmentation import scan_segmentation, summary

    rng = np.random.default_rng(4)
    g = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2) * 2.0
    true = np.c_[g, np.zeros(len(g))]               # a 2 mm grid, 400 vertices
    true_labels = np.where(true[:, 0] < 20.0, 0, 3)  # face on the left half
    order = rng.permutation(len(true))               # the segment's own vertex order
    seg = true[order] + rng.normal(0, 0.2, (len(true), 3))
    labels = true_labels[order].copy()
    landmark = np.array([[10.0, 20.0, 0.0]])
    near_face = np.flatnonzero((np.linalg.norm(true[order] - landmark, axis=1) < 6.0)
                               & (labels == 0))
    labels[near_face[:3]] = 1                        # three face vertices near it called hair
    wrong_far = np.flatnonzero(true[order][:, 0] > 30.0)[:5]
    labels[wrong_far] = 0                            # five clothing vertices called face
    r = scan_segmentation(seg, labels, true, true_labels, landmark, near=6.0)
    assert r["face_iou"] == pytest.approx(197 / 205)
    assert r["near_landmarks_not_face"] == pytest.approx(3 / len(near_face))
    assert r["near_landmarks_count"] == len(near_face)
    assert r["agreement"] == pytest.approx(392 / 400)
    s = summary({"b": r, "a": r | {"face_iou": 0.5}})
    assert s["scans"] == ["a", "b"] and s["face_iou"]["min"] == 0.5
    assert s["face_iou"]["mean"] == pytest.approx((0.5 + 197 / 205) / 2)
