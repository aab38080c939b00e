"""Per-point correspondence confidence (issue 24, item 3): register's `confidence` in every
registration, its summary in evaluation.json, and that it ranks the truly bad points (the
simulator's ground truth) on both development populations' kinds."""

import json

import numpy as np
import pytest
from scipy.stats import spearmanr

from facecli.evaluate.registration import confidence_ranking
from facecli.formats.mesh import Mesh, read_mesh

from conftest import curved_patch, patch_landmarks

# measured (docs/accuracy.md), pooled over the scans but the template's: sample_data Spearman
# 0.51, least confident tenth 42 % among the worst tenth; conftest's sfm_data 0.20 / 31 %. A
# constant or random confidence gives Spearman 0 (or none) and 10 %.
BOUNDS = {"sample": {"spearman": 0.4, "top_decile_precision": 0.3},
          "sfm": {"spearman": 0.15, "top_decile_precision": 0.2}}


def _patch():
    V, F, uv = curved_patch(40, 32)
    return V, F, uv, patch_landmarks(V, uv)


def test_confidence_is_low_where_the_passes_disagree_near_the_border_and_where_not_valid():
    from facecli.stages.register import confidence

    V, F, uv, L = _patch()
    target = Mesh(V.copy(), F)
    valid = np.ones(len(V), bool)
    valid[:5] = False
    first = V.copy()
    moved = np.hypot(uv[:, 0] - 0.5, uv[:, 1] - 0.4) < 0.08
    first[moved] += [3.0, 0.0, 0.0]  # the first pass put these 3 mm away
    c = confidence(V, F, L, V, valid, first, target)
    assert c.shape == (len(V),) and (c >= 0).all() and (c <= 1).all()
    assert (c[:5] == 0).all() and (c[5:] > 0).all()
    interior = (uv.min(1) > 0.2) & (uv.max(1) < 0.8) & valid
    assert c[moved].max() < np.median(c[interior & ~moved])
    rim = ((uv.min(1) == 0) | (uv.max(1) == 1)) & valid
    assert c[rim].mean() < c[interior & ~moved].mean()
    # a stretched registration: the stretched part is less confident
    X = V.copy()
    right = uv[:, 0] > 0.5
    X[right, 0] = V[right, 0] + 0.5 * (V[right, 0] - V[right, 0].min())
    c2 = confidence(V, F, L, X, np.ones(len(V), bool), X, Mesh(X, F))
    band = interior & (np.abs(uv[:, 1] - 0.5) < 0.1)
    assert np.median(c2[band & right & (uv[:, 0] > 0.6)]) < np.median(c2[band & ~right & (uv[:, 0] < 0.4)])


def test_confidence_ranking_scores_perfect_constant_and_random_confidences():
    rng = np.random.default_rng(0)
    err = rng.gamma(2.0, 1.0, 5000)
    perfect = confidence_ranking(1.0 / (1.0 + err), err)
    assert perfect["spearman"] == pytest.approx(1.0) and perfect["top_decile_precision"] == 1.0
    constant = confidence_ranking(np.full(5000, 0.5), err)
    assert constant["spearman"] is None and constant["top_decile_precision"] == pytest.approx(0.1, abs=1e-3)
    rand = confidence_ranking(rng.random(5000), err)
    assert abs(rand["spearman"]) < 0.05 and abs(rand["top_decile_precision"] - 0.1) < 0.03
    # the rank correlation is scipy's
    c = rng.random(300)
    e = c + rng.normal(0, 0.3, 300)
    assert confidence_ranking(c, e)["spearman"] == pytest.approx(-spearmanr(c, e)[0], abs=1e-12)


@pytest.fixture(params=["sample", "sfm"])
def built(request):
    """(kind, data folder, build folder) of a whole `make all` of either population's kind."""
    from conftest import SAMPLE

    out = request.getfixturevalue(f"{request.param}_build")
    data = SAMPLE if request.param == "sample" else request.getfixturevalue("sfm_data")
    return request.param, data, out


def test_the_least_confident_points_are_the_truly_worst(built):
    """Against ground truth, over the valid points of every registration but the template's:
    the confidence in OUT/registered/NAME.ply ranks the true error (Spearman with −confidence,
    and the share of the least confident tenth among the worst tenth) above bounds that a
    constant or a random confidence fails, and evaluation.json reports the same ranking."""
    from oracles import build_correspondence_errors

    kind, data, out = built
    errors = build_correspondence_errors(data, out)
    conf, err = [], []
    for name, (e, counted) in errors.items():
        reg = read_mesh(out / "registered" / f"{name}.ply", no_texture=True)
        assert list(reg.props) == ["valid", "moved", "confidence"]  # the new one last
        full = read_mesh(out / "full" / f"{name}.ply", no_texture=True)
        assert list(full.props) == ["valid", "border", "moved", "confidence"]
        c = reg.props["confidence"]
        valid = reg.props["valid"] > 0
        assert ((c > 0) == valid).all() and (c <= 1).all()
        conf.append(c[valid & counted])
        err.append(e[valid & counted])
    conf, err = np.concatenate(conf), np.concatenate(err)
    rho = -spearmanr(conf, err)[0]
    low, worst = conf <= np.percentile(conf, 10), err >= np.percentile(err, 90)
    top = (low & worst).sum() / low.sum()
    print(kind, f"Spearman {rho:.3f}, least confident tenth {top:.3f} among the worst tenth")
    bound = BOUNDS[kind]
    assert rho >= bound["spearman"] and top >= bound["top_decile_precision"], (rho, top)
    rng = np.random.default_rng(1)
    for other in (np.full(len(err), 0.5), rng.random(len(err))):  # the bounds mean something
        r = confidence_ranking(other, err)
        assert not (r["spearman"] or 0) >= bound["spearman"]
        assert not r["top_decile_precision"] >= bound["top_decile_precision"]
    block = json.loads((out / "evaluation.json").read_text())["registration"]["confidence"]
    assert block["ranking"]["spearman"] == pytest.approx(rho, abs=1e-9)
    assert block["ranking"]["top_decile_precision"] == pytest.approx(top, abs=1e-9)
    assert block["count"] >= block["ranking"]["count"] == len(err)
