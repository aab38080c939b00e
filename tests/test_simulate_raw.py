"""Tests of the raw head-and-shoulders scans of the simulator (`facecli simulate --raw`,
facecli.synthetic.raw): what they hold, and that their ground truth is true."""

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facecli.formats.landmarks import read_landmarks
from facecli.formats.mesh import read_mesh
from facecli.geometry.closest import closest_points, interpolate
from facecli.synthetic.groundtruth import load_gt, sidecar_path
from facecli.synthetic.raw import CLOTH, FACE, HAIR, SKIN
from facecli.synthetic.scans import _SourceGrid

from conftest import run_cli


def _gt(out, name):
    return load_gt(sidecar_path(out, name), required=())


@pytest.fixture(scope="module")
def raw(raw_busts):
    return raw_busts


def test_only_the_template_is_cropped_and_annotated(raw):
    out, names = raw
    assert (out / "template.txt").read_text().strip() == names[0]
    assert len(read_landmarks(out / "landmarks" / f"{names[0]}.pp")) == 9
    assert "raw_label" not in _gt(out, names[0])
    for name in names[1:]:
        assert not (out / "landmarks" / f"{name}.pp").exists()
        mesh = read_mesh(out / "scans" / f"{name}.ply")
        assert mesh.colors is not None and mesh.texture is None
        gt = _gt(out, name)
        assert len(gt["raw_label"]) == len(gt["raw_true_posed"]) == len(mesh.vertices)
        assert json.loads(str(gt["meta_json"]))["raw"] is True


def test_every_label_is_there_and_each_looks_its_part(raw):
    out, names = raw
    for name in names[1:]:
        mesh, gt = read_mesh(out / "scans" / f"{name}.ply"), _gt(out, name)
        label = gt["raw_label"]
        frac = np.bincount(label, minlength=4) / len(label)
        assert (frac > 0.05).all(), frac  # face, hair, other skin and clothing all present
        assert 0.08 < frac[FACE] < 0.3
        # in the subject's own frame: hair is on top, clothing at the bottom, the face in front
        X = (gt["raw_true_posed"] - gt["t"]) @ gt["R"]
        lm = (gt["landmarks_gt_posed"] - gt["t"]) @ gt["R"]
        nose = lm[3]
        assert np.median(X[label == HAIR, 1]) > nose[1] + 40
        assert np.median(X[label == CLOTH, 1]) < nose[1] - 100
        assert np.median(X[label == FACE, 2]) > np.median(X[label == SKIN, 2]) + 30
        # colour: the shirt differs from the skin, the hair is darker than the face
        c = mesh.colors
        assert np.linalg.norm(np.median(c[label == CLOTH], 0) - np.median(c[label == FACE], 0)) > 0.1
        assert c[label == HAIR].mean() < c[label == FACE].mean()


def test_true_positions_are_the_noise_free_surface_and_the_face_lies_on_the_face(raw):
    out, names = raw
    src = _SourceGrid()
    hair_over_face = 0
    for name in names[1:]:
        mesh, gt = read_mesh(out / "scans" / f"{name}.ply"), _gt(out, name)
        label, T = gt["raw_label"], gt["raw_true_posed"]
        sigma = json.loads(str(gt["meta_json"]))["noise_sigma_mm"]
        assert np.abs(mesh.vertices - T).max() < 6 * sigma + 0.01  # scanner noise only
        face = label == FACE
        tri = gt["scan_src_tri"].astype(np.int64)
        assert (tri[face] >= 0).all()
        on_grid = interpolate(gt["gt_vertices_posed"], gt["src_triangles"].astype(np.int64),
                              tri[face], gt["scan_src_bary"][face].astype(np.float64))
        # a face vertex is on the face's skin (not on the hair above it): within the 1.5 mm
        # grid's interpolation error of the subject's own surface (under 1 mm where it curves
        # under the chin)
        err = np.linalg.norm(on_grid - T[face], axis=1)
        assert err.max() < 1.0 and np.median(err) < 0.05
        # and within the region the template covers, on the canonical domain
        q = interpolate(src.q, src.triangles.astype(np.int64), tri[face],
                        gt["scan_src_bary"][face].astype(np.float64))
        tq = interpolate(src.q, src.triangles.astype(np.int64),
                         _gt(out, names[0])["scan_src_tri"].astype(np.int64),
                         _gt(out, names[0])["scan_src_bary"].astype(np.float64))
        tree = cKDTree(tq)
        assert tree.query(q)[0].max() < 5.0  # (the template's holes, 2-4 mm, count)
        # hair over part of the forehead: hair where the template has face
        hair = (label == HAIR) & (tri >= 0)
        qh = interpolate(src.q, src.triangles.astype(np.int64), tri[hair],
                         gt["scan_src_bary"][hair].astype(np.float64))
        hair_over_face += int((tree.query(qh)[0] < 1.0).sum())
        # the true landmarks lie on the scan
        d = closest_points(mesh.vertices, mesh.faces, gt["landmarks_gt_posed"])[0]
        assert d.max() < 2.0
    assert hair_over_face > 10


def test_poses_are_any(raw):
    out, names = raw
    angles = [np.degrees(np.arccos(np.clip((np.trace(_gt(out, n)["R"]) - 1) / 2, -1, 1)))
              for n in names[1:]]
    assert max(angles) > 45


def test_simulate_raw_from_the_command_line(tmp_path):
    res = run_cli("simulate", tmp_path / "d", "-n", 2, "--vertices", 3000, "--texture-size",
                  "64x32", "--raw")
    assert res.returncode == 0, res.stderr
    assert "1 raw" in res.stdout + res.stderr
    assert "raw_label" in _gt(tmp_path / "d", "face02")


def test_a_raw_scans_sidecar_is_usable_ground_truth(raw):
    """Vertices off the face domain (scan_src_tri -1) are what a raw sidecar holds, not damage:
    evaluate measures a raw build's correspondence (gt_problem called every raw sidecar
    unusable: barycentric rows of zeros, index -1)."""
    from facecli.synthetic.groundtruth import GT_KEYS

    out, names = raw
    for name in names[1:]:
        gt = load_gt(sidecar_path(out, name))  # raises ValueError naming the problem
        assert set(GT_KEYS) <= set(gt) and (gt["scan_src_tri"] < 0).any()
