"""The second simulated population (`facecli simulate --population sfm`,
facecli.synthetic.sfm): Surrey Face Model faces seen by a frontal range camera. Its dataset
follows the same contract as sample_data's kind, and differs from it in face model, mesh,
cropping and texture; `make all` builds it (tests/test_registration.py measures the build)."""

import json

import numpy as np
import pytest

from facecli.formats.images import read_image
from facecli.formats.landmarks import LANDMARK_NAMES, read_landmarks
from facecli.formats.mesh import read_mesh
from facecli.geometry.closest import interpolate
from facecli.synthetic import sfm
from facecli.synthetic.groundtruth import GT_KEYS, correspondence_error, load_gt, sidecar_path
from facecli.synthetic.scans import BACKGROUND

from conftest import ROOT, one_line_error, run_cli

SMALL = {"n_vertices": 3000, "tex_size": (64, 64)}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("sfm")
    return out, sfm.simulate_dataset(out, n_scans=2, seed=7, prefix="s", template_index=1, **SMALL)


def _gt(out, name):
    return load_gt(sidecar_path(out, name))


def test_dataset_has_the_contract_s_files_csv_landmarks_and_usable_ground_truth(dataset):
    out, names = dataset
    assert names == ["s01", "s02"]
    assert (out / "template.txt").read_text().strip() == "s02"
    assert "--population sfm" in (out / "README.md").read_text()
    for name in names:
        mesh = read_mesh(out / "scans" / f"{name}.ply")
        assert mesh.texture.name == f"{name}.png"
        assert abs(len(mesh.vertices) - 3000) <= 0.1 * 3000
        assert read_image(mesh.texture).shape == (64, 64, 3)
        lm = read_landmarks(out / "landmarks" / f"{name}.csv")
        assert len(lm) == 9
        gt = _gt(out, name)  # load_gt checks the sidecar's correspondence arrays
        assert set(GT_KEYS) <= set(gt)
        assert len(gt["scan_src_tri"]) == len(mesh.vertices)
        assert list(gt["landmark_names"]) == list(LANDMARK_NAMES)
        meta = json.loads(str(gt["meta_json"]))
        assert meta["name"] == name and meta["population"] == "sfm"
        assert np.allclose(lm, gt["landmarks_manual_posed"], atol=1e-5)
    res = run_cli("check-data", out, "-q")
    assert res.returncode == 0, res.stderr


def test_ground_truth_matches_the_scans_and_the_landmarks_are_the_nine(dataset):
    out, names = dataset
    k = {n: i for i, n in enumerate(LANDMARK_NAMES)}
    for name in names:
        gt = _gt(out, name)
        mesh = read_mesh(out / "scans" / f"{name}.ply")
        truth = interpolate(gt["gt_vertices_posed"], gt["src_triangles"].astype(np.int64),
                            gt["scan_src_tri"].astype(np.int64),
                            gt["scan_src_bary"].astype(np.float64))
        d = np.linalg.norm(mesh.vertices - truth, axis=1)
        sigma = float(gt["noise_sigma_mm"])
        assert d.max() < 6 * sigma and 0.6 * sigma < d.mean() < 1.0 * sigma
        lm_gt = gt["landmarks_gt_posed"]
        assert np.allclose(lm_gt, gt["gt_vertices_posed"][gt["landmark_src_vertex"]])
        assert np.linalg.norm(read_landmarks(out / "landmarks" / f"{name}.csv") - lm_gt,
                              axis=1).max() < 5.0
        canon = (lm_gt - gt["t"]) @ gt["R"]  # y up, z towards the viewer, x to the right
        assert np.argmax(canon[:, 2]) == k["nose_tip"]
        assert canon[k["left_eye_left"], 0] < canon[k["left_eye_right"], 0] < 0
        assert 0 < canon[k["right_eye_left"], 0] < canon[k["right_eye_right"], 0]
        assert canon[k["mouth_left"], 0] < 0 < canon[k["mouth_right"], 0]
        assert np.argmin(canon[:, 1]) == k["chin"]
        # the nose bridge is the sellion: the deepest point of the profile between the eyes
        eyes = canon[[k["left_eye_right"], k["right_eye_left"]]].mean(0)
        assert canon[k["nose_bridge"], 2] > eyes[2] and abs(canon[k["nose_bridge"], 0]) < 3
    # the faces differ (the model's coefficients), the same source vertex is the same landmark
    a, b = (_gt(out, n) for n in names)
    assert np.array_equal(a["landmark_src_vertex"], b["landmark_src_vertex"])
    assert not np.allclose(a["id_weights"], b["id_weights"])


def test_true_correspondence_between_two_scans_is_measurable(dataset):
    """The evaluator's measure (groundtruth.correspondence_error) on this layout: the true
    correspondents of the template's vertices register with zero error, mostly counted; the
    same vertices left where they are (another face, another pose) are far off."""
    out, (target, template) = dataset
    gt_t, gt_s = _gt(out, template), _gt(out, target)
    T = read_mesh(out / "scans" / f"{template}.ply", no_texture=True).vertices
    tri, bary = gt_t["scan_src_tri"].astype(np.int64), gt_t["scan_src_bary"].astype(np.float64)
    noise_free = interpolate(gt_t["gt_vertices_posed"], gt_t["src_triangles"].astype(np.int64),
                             tri, bary)
    truth = interpolate(gt_s["gt_vertices_posed"], gt_s["src_triangles"].astype(np.int64), tri, bary)
    err, counted = correspondence_error(noise_free, truth, gt_t, gt_s)
    assert counted.mean() > 0.7 and err[counted].max() < 1e-3
    err, counted = correspondence_error(T, T, gt_t, gt_s)
    assert err[counted].mean() > 10.0


def test_unlike_the_default_population(dataset):
    """Another mesh (the SFM surface, no 1.5 mm grid), crop (a ball), texture (a frontal
    photograph, square pixels) and landmark files (.csv)."""
    out, names = dataset
    gt = _gt(out, names[0])
    meta = json.loads(str(gt["meta_json"]))
    assert len(gt["gt_vertices_posed"]) == 54481  # the SFM (mouth closed), Loop-subdivided twice
    X0 = ((interpolate(gt["gt_vertices_posed"], gt["src_triangles"].astype(np.int64),
                       gt["scan_src_tri"].astype(np.int64), gt["scan_src_bary"].astype(np.float64))
           - gt["t"]) @ gt["R"])
    ball = meta["crop"]
    assert np.linalg.norm(X0 - ball["ball_centre_mm"], axis=1).max() < ball["ball_radius_mm"]
    mesh = read_mesh(out / "scans" / f"{names[0]}.ply")
    ok = ~np.isnan(mesh.uv).any(1)
    assert 0.04 <= 1 - ok.mean() <= 0.06
    # the photograph: texture coordinates are the camera's orthographic projection
    cam = ((X0[ok] @ gt["camera_R"].T)[:, :2] - gt["camera_centre_mm"]) / gt["camera_scale_mm"]
    assert np.allclose(cam / 64 + 0.5, mesh.uv[ok], atol=1e-5)
    # and it shows skin, not the background, where the vertices map
    img = read_image(mesh.texture)
    px = img[np.clip(((1 - mesh.uv[ok, 1]) * 64).astype(int), 0, 63),
             np.clip((mesh.uv[ok, 0] * 64).astype(int), 0, 63)]
    assert (px.mean(1) > BACKGROUND + 0.1).mean() > 0.97
    assert not list((out / "landmarks").glob("*.pp"))


def test_simulate_population_sfm_from_the_command_line_and_its_bad_input(tmp_path):
    res = run_cli("simulate", tmp_path / "d", "--population", "sfm", "--raw")
    line = one_line_error(res)
    assert line == ("facecli simulate: error: --raw makes the default population's busts only, "
                    "not --population sfm's"), line
    assert not (tmp_path / "d").exists()
    res = run_cli("simulate", tmp_path / "d", "--population", "bust")
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert "population" in res.stderr


def test_the_model_derivative_is_the_noticed_file():
    """The stored derivative (scripts/sfm_derivative.py) names its source and is what the
    NOTICE describes: 20 modes, the mouth closed, the nine landmark vertices."""
    with np.load(sfm.MODEL_FILE, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    notice = (ROOT / "facecli" / "synthetic" / "SFM_NOTICE.md").read_text()
    assert "patrikhuber/eos" in str(d["source"]) and "non-commercial" in notice
    assert d["mean"].shape == (3448, 3) and d["components"].shape == (20, 3448, 3)
    assert int(d["closing_triangles"]) > 0 and len(d["triangles"]) == 6736 + int(d["closing_triangles"])
    assert list(d["landmark_names"]) == list(LANDMARK_NAMES)


def test_make_all_builds_the_second_population_and_evaluate_measures_it(sfm_build, sfm_data):
    """The six-scan dataset (conftest's sfm_data) through `make all`: every output, and
    evaluate's true correspondence error from the sidecars (measured 1.581 mm, worst scan 1.98;
    the bounds are tests/test_registration.py's)."""
    out = sfm_build
    names = sorted(p.stem for p in (sfm_data / "scans").glob("*.ply"))
    for name in names:
        assert (out / "registered" / f"{name}.ply").is_file()
        assert (out / "textures" / f"{name}.exr").is_file()
    assert (out / "model.npz").is_file() and list((out / "figures").glob("*.png"))
    reg = json.loads((out / "evaluation.json").read_text())["registration"]
    assert reg["template"] == "sfm01" and reg["note"] is None
    gt = reg["ground_truth"]
    print(f"sfm make all: {gt}")
    assert gt["counted_share"] > 0.9
    assert gt["mean"] <= 1.61 and gt["worst_scan_mean"] <= 2.03
    assert set(reg["per_scan"]) == set(names)


def test_without_the_model_file_the_population_is_one_line(tmp_path, monkeypatch):
    """The model file is left out of the wheel (non-commercial terms): a facecli installed
    from one says so in one line instead of a traceback of np.load."""
    from conftest import run_in_process

    monkeypatch.setattr(sfm, "MODEL_FILE", tmp_path / "sfm_shape_3448.npz")
    sfm.source.cache_clear()
    line = one_line_error(run_in_process("simulate", tmp_path / "d", "--population", "sfm",
                                         "-n", "2"))
    assert "sfm_shape_3448.npz" in line and "checkout" in line, line
    assert not (tmp_path / "d").exists() or not any((tmp_path / "d").rglob("*.ply"))
    sfm.source.cache_clear()
