"""Outlier scans in evaluation.json (issue 9 item 3): a scan whose registration residual or
model distance lies far from the rest's is listed, with the measure, its value and the
threshold; a clean population lists none. The robust rule and the leave-one-out Mahalanobis
distance against direct implementations; evaluate_build on synthetic populations; `make` on a
small simulated dataset with one scan at another face scale."""

import json

import numpy as np
import pytest

from facecli.evaluate import outliers as ol
from facecli.evaluate import report
from facecli.formats.landmarks import LANDMARK_NAMES, read_landmarks
from facecli.formats.mesh import read_mesh, write_ply

from conftest import SAMPLE, make, run_cli


def test_robust_threshold_is_median_plus_3_5_mad_sds_or_twice_the_median():
    rng = np.random.default_rng(0)
    v = 2.0 + rng.normal(0, 0.8, 40)  # wide enough for the MAD term to decide
    med = np.median(v)
    mad = np.median(np.abs(v - med))
    assert ol.robust_threshold(v) == pytest.approx(med + 3.5 * 1.4826 * mad)
    # one far value moves neither the median nor the MAD much: it cannot hide itself
    assert ol.robust_threshold(np.r_[v, 1e6]) == pytest.approx(ol.robust_threshold(v), rel=0.05)
    tight = np.full(10, 0.08) + rng.normal(0, 1e-4, 10)  # a cluster 0.1 µm wide
    assert ol.robust_threshold(tight) == pytest.approx(2.0 * np.median(tight))
    assert ol.robust_threshold([1.0, 2.0, np.nan, 3.0, 4.0]) is None  # 4 values: too few
    assert ol.robust_threshold([1.0, 2.0, 3.0, 4.0, 5.0]) is not None


def test_find_outliers_says_which_measure_its_value_and_the_threshold():
    names = [f"s{i}" for i in range(8)]
    step = np.r_[np.nan, 0.07, 0.08, 0.09, 0.08, 0.07, 0.60, 0.08]  # s0: the template
    dist = np.r_[1.0, 1.2, 0.9, 1.1, 1.0, 1.3, 1.1, 9.0]
    block = ol.find_outliers(names, {
        "closest_point_step": {"values": step, "unit": "mm", "what": "mean step"},
        "shape_mahalanobis": {"values": dist, "unit": "s.d.", "what": "shape distance"}})
    assert [(e["name"], e["measure"]) for e in block["scans"]] == [
        ("s7", "shape_mahalanobis"), ("s6", "closest_point_step")]  # largest excess first
    e = block["scans"][1]
    thr = block["measures"]["closest_point_step"]["threshold"]
    assert e["value"] == 0.60 and e["threshold"] == thr and e["unit"] == "mm"
    assert block["measures"]["closest_point_step"]["count"] == 7  # the template not measured
    assert e["why"] == (f"mean step 0.6 mm > {thr:.3g} mm (the larger of median 0.08 + 3.5 × "
                        "1.4826 × MAD 0.01 and 2 × median, over 7 scans)"), e["why"]
    assert block["note"] is None
    few = ol.find_outliers(names[:4], {"x": {"values": [1, 1, 1, 9], "unit": "mm", "what": "x"}})
    assert few["scans"] == [] and "fewer than 5 scans" in few["note"]


def test_leave_one_out_mahalanobis_matches_rebuilding_the_model_without_each_example():
    rng = np.random.default_rng(4)
    k, d = 9, 60
    X = (rng.normal(size=(k, 4)) * [3.0, 2.0, 1.0, 0.5]) @ rng.normal(size=(4, d))
    X += 0.01 * rng.normal(size=X.shape)
    for modes in (1, 3, 7):
        got = ol.loo_mahalanobis(X, modes)
        for i in range(k):
            A = np.delete(X, i, axis=0)
            mean = A.mean(0)
            _, sv, Vt = np.linalg.svd(A - mean, full_matrices=False)
            m = min(modes, k - 2)
            b = Vt[:m] @ (X[i] - mean)
            var = sv[:m] ** 2 / (k - 2)
            assert got[i] == pytest.approx(np.sqrt((b ** 2 / var).sum()), rel=1e-6), (modes, i)


def test_mahalanobis_threshold_has_its_stated_false_alarm_rate():
    """Normal populations of 12 in three dimensions, all three modes (the F law is exact
    there): a scan exceeds the threshold at level alpha with probability alpha / k."""
    rng = np.random.default_rng(7)
    k, alpha, runs = 12, 0.5, 250  # a large alpha: enough exceedances to count
    thr = ol.mahalanobis_threshold(k, 3, alpha)
    hits = sum(int((ol.loo_mahalanobis(rng.normal(size=(k, 3)) * [5.0, 2.0, 1.0], 3)
                    > thr).sum()) for _ in range(runs))
    want = runs * k * alpha / k
    assert abs(hits - want) < 4 * np.sqrt(want), (hits, want)
    assert ol.mahalanobis_threshold(4, 1) is None and ol.mahalanobis_threshold(12, 10) is None


def _population(rng, k=14, p=400):
    """k face-like shapes (k, 3p) mm: a mean surface plus four modes of a few mm (the first a
    size change of about 4 %, as in faces), in the paper's layout (all x, then y, then z)."""
    t = rng.uniform(-1, 1, (p, 2))
    mean = np.c_[60 * t[:, 0], 80 * t[:, 1], 30 * np.cos(1.4 * t[:, 0]) * np.cos(t[:, 1])]
    modes = [mean - mean.mean(0), np.c_[0 * t[:, 0], 0 * t[:, 0], 10 * t[:, 1] ** 2],
             np.c_[5 * t[:, 0] * t[:, 1], 0 * t[:, 0], 0 * t[:, 0]],
             np.c_[0 * t[:, 0], 4 * np.sin(3 * t[:, 0]), 0 * t[:, 0]]]
    sd = [0.04, 0.3, 0.4, 0.4]
    b = rng.normal(size=(k, 4)) * sd
    S = mean + np.einsum("km,mpc->kpc", b, np.array(modes))
    S += rng.normal(0, 0.2, S.shape)  # registration noise
    return S


def _layout(S):
    return np.transpose(S, (0, 2, 1)).reshape(len(S), -1)


def _model_of(shapes, textures=None):
    """aligned.npz- and model.npz-like arrays of k faces (shape, and texture when given)."""
    from facecli.geometry.pca import pca
    from facecli.model import AppearanceModel, PCAModel

    def part(X):
        m = pca(X, 1.0)
        return PCAModel(m["mean"], m["basis"], m["variance"], m["params"],
                        float(m["total_variance"]))

    k = len(shapes)
    names = np.array([f"s{i:02d}" for i in range(k)])
    aligned = {"names": names, "shapes": shapes, "valid": np.ones((k, shapes.shape[1] // 3), bool)}
    if textures is not None:
        aligned |= {"textures": textures,
                    "texture_valid": np.ones((k, textures.shape[1] // 3), bool)}
    return aligned, AppearanceModel(
        shape=part(shapes), faces=np.zeros((0, 3), np.int64),
        uv=np.zeros((shapes.shape[1] // 3, 2)), names=names,
        texture=None if textures is None else part(textures))


def test_a_face_at_another_scale_is_listed_and_clean_populations_list_none():
    for seed in range(6):
        S = _population(np.random.default_rng(seed))
        aligned, model = _model_of(_layout(S))
        rep = report.evaluate_build(aligned, model, None, "none", samples=10)
        assert rep["outliers"]["scans"] == [], (seed, rep["outliers"]["scans"])
        assert set(rep["outliers"]["measures"]) == {"shape_reconstruction", "shape_mahalanobis"}
        if seed < 2:  # one face 25 % larger than the population's
            S[5] = S[5].mean(0) + 1.25 * (S[5] - S[5].mean(0))
            aligned, model = _model_of(_layout(S))
            rep = report.evaluate_build(aligned, model, None, "none", samples=10)
            listed = {e["name"] for e in rep["outliers"]["scans"]}
            assert listed == {"s05"}, rep["outliers"]["scans"]
            assert "outliers: s05 (shape " in report.table(rep)


def test_evaluate_build_lists_outliers_of_every_part_and_registration():
    rng = np.random.default_rng(1)
    S = _layout(_population(rng, k=8))
    T = 0.5 + 0.05 * rng.normal(size=(8, 1)) + 0.02 * rng.normal(size=(8, 300))
    aligned, model = _model_of(S, T)
    rep = report.evaluate_build(aligned, model, None, "none", samples=10)
    assert set(rep["outliers"]["measures"]) == {
        "shape_reconstruction", "shape_mahalanobis", "texture_reconstruction",
        "texture_mahalanobis"}
    assert rep["outliers"]["measures"]["texture_reconstruction"]["unit"] == "grey levels"
    json.loads(report.to_json(rep))
    # registration residuals: one scan's closest-point step far above the others'
    names = [str(n) for n in aligned["names"]]
    per = {n: {"closest_point_step": {"mean": 0.08 + 0.005 * i},
               "landmark_warp_gap": 0.006 + 0.0005 * i} for i, n in enumerate(names)}
    per["s03"]["closest_point_step"]["mean"] = 0.9
    per["s05"]["landmark_warp_gap"] = 0.02  # a scan whose landmarks are off
    rep["registration"] = {"available": True, "template": "s00", "per_scan": per}
    block = report.outlier_report(names, rep, aligned["shapes"], aligned["textures"])
    step = [e for e in block["scans"] if e["measure"] == "closest_point_step"]
    assert [e["name"] for e in step] == ["s03"] and step[0]["value"] == 0.9
    assert block["measures"]["closest_point_step"]["count"] == 7  # the template left out
    gap = [e for e in block["scans"] if e["measure"] == "landmark_warp_gap"]
    assert [e["name"] for e in gap] == ["s05"] and gap[0]["value"] == pytest.approx(2.0)
    assert gap[0]["unit"] == "% of the face's size"


def test_landmark_warp_gap_of_a_face_own_landmarks_and_of_landmarks_turned_off_it():
    """The measure behind `landmark_warp_gap`: face02 with its own landmarks about 0.8 % of
    its size, with them turned 20° in the face's plane (snapped back onto it) several times
    more — while the closest-point step after refinement would not tell the two apart."""
    from facecli.evaluate.registration import landmark_warp_gap
    from facecli.geometry.closest import closest_points
    from facecli.stages import annotate as an

    template = read_mesh(SAMPLE / "scans/face01.ply", no_texture=True)
    scan = read_mesh(SAMPLE / "scans/face02.ply", no_texture=True)
    tl = read_landmarks(SAMPLE / "landmarks/face01.pp")
    sl = read_landmarks(SAMPLE / "landmarks/face02.pp")
    own = landmark_warp_gap(template.vertices, tl, scan, sl)
    assert 0.002 < own < 0.012
    right, up, forward, _, centre = an.face_frame(sl)
    a = np.radians(20.0)
    R = (np.cos(a) * np.eye(3) + np.sin(a) * (np.outer(up, right) - np.outer(right, up))
         + (1 - np.cos(a)) * np.outer(forward, forward))
    turned = closest_points(scan.vertices, scan.faces, centre + (sl - centre) @ R.T)[2]
    assert landmark_warp_gap(template.vertices, tl, scan, turned) > 2.0 * own


# ------------------------------------------------------------------------ through make

def _rescale_scan(data, name, factor):
    """Scan NAME of a simulated dataset (mesh and landmarks) scaled by `factor` about its
    landmarks' centre: another face size, correctly annotated."""
    mesh = read_mesh(data / f"scans/{name}.ply")
    lm_file = data / f"landmarks/{name}.pp"
    L = read_landmarks(lm_file)
    c = L.mean(0)
    mesh.vertices = c + factor * (mesh.vertices - c)
    write_ply(data / f"scans/{name}.ply", mesh, texture_name=f"{name}.png")
    lm_file.unlink()
    rows = ["name,x,y,z"] + [f"{n},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}"
                             for n, p in zip(LANDMARK_NAMES, c + factor * (L - c))]
    (data / f"landmarks/{name}.csv").write_text("\n".join(rows) + "\n")


@pytest.mark.build
def test_make_lists_a_scan_at_another_face_scale_in_evaluation_json(tmp_path):
    data, out = tmp_path / "data", tmp_path / "out"
    res = run_cli("simulate", data, "-n", 6, "--vertices", 3000, "--texture-size", "100x50",
                  "--seed", 7, "-q")
    assert res.returncode == 0, res.stderr
    _rescale_scan(data, "face04", 1.3)
    for f in (data / "gt").glob("*"):  # its ground truth no longer fits: a dataset without
        f.unlink()
    make(str(out / "evaluation.json"), data, out, "EVALUATE_OPTS=--samples 50")
    block = json.loads((out / "evaluation.json").read_text())["outliers"]
    assert block["scans"] and {e["name"] for e in block["scans"]} == {"face04"}, block
    assert all(e["measure"].startswith("shape_") for e in block["scans"]), block["scans"]
    e = block["scans"][0]
    assert e["value"] > e["threshold"] and f"> {e['threshold']:.3g}" in e["why"]


def test_sample_data_lists_no_outlier_scans(sample_build):
    path = sample_build / "evaluation.json"
    if not path.is_file():
        res = run_cli("evaluate", sample_build, "--data", SAMPLE, "-o", path, "-q")
        assert res.returncode == 0, res.stderr
    block = json.loads(path.read_text())["outliers"]
    assert block["note"] is None and block["scans"] == [], block["scans"]
    assert {"closest_point_step", "ground_truth", "shape_mahalanobis",
            "texture_reconstruction"} <= set(block["measures"])
