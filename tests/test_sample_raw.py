"""The raw sample dataset in CI (issue 22, item 6): sample_data/raw (`make sample-data`: the
cropped, annotated template and three raw head-and-shoulders busts of about 6000 vertices,
`simulate --raw --seed 11`, only the template annotated) built from nothing by `make all`, and
its segments, automatic landmarks and correspondence held to bounds measured with a margin.

Measured (docs/method.md, "The CI dataset"): face IoU 0.947, 0.952, 0.956; of the true face
within 15 mm of a landmark 0-0.7 % labelled otherwise; landmark-auto 2.94 mm on average
(6.7 mm at most); true correspondence 2.40 mm (worst scan 2.88 mm). With clean's ten Taubin
steps on these 7 mm edges (before `--smooth-reach`) and the landmark-auto before its speed-up:
IoU 0.930, 3.31 mm, 2.59 mm (worst 3.05), which the bounds below fail."""

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facecli.formats.build import Build
from facecli.formats.mesh import read_mesh
from facecli.stages.segment import FACE
from facecli.synthetic.groundtruth import load_gt, sidecar_path

from conftest import SAMPLE, made_once, make

pytestmark = pytest.mark.build

RAW = SAMPLE / "raw"
NAMES = ("face01", "face02", "face03", "face04")  # face01 the cropped, annotated template
BUSTS = NAMES[1:]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """OUT of `make all DATA=sample_data/raw` (from nothing, on both cores)."""
    if not (RAW / "scans").is_dir():
        pytest.skip("sample_data/raw is missing (make sample-data)")
    return made_once(tmp_path_factory, "sample_raw_build", lambda out: make("all", RAW, out))


def _truth(name):
    return load_gt(sidecar_path(RAW, name), required=())


def _labels(out, name):
    """(the segment's labels, the true labels, true positions) per cleaned vertex."""
    seg = read_mesh(Build(out).segment(name), no_texture=True)
    raw = read_mesh(RAW / "scans" / f"{name}.ply", no_texture=True)
    gt = _truth(name)
    ix = cKDTree(raw.vertices).query(seg.vertices)[1]  # clean moves vertices by its smoothing
    return seg.props["label"], gt["raw_label"][ix], gt["raw_true_posed"][ix]


def test_every_scan_is_segmented_and_the_face_found(built):
    iou, near_wrong = [], []
    for name in BUSTS:
        got, truth, pos = _labels(built, name)
        g, t = got == FACE, truth == FACE
        iou.append((g & t).sum() / (g | t).sum())
        near = t & (cKDTree(_truth(name)["landmarks_gt_posed"]).query(pos)[0] < 15)
        assert near.sum() > 100
        near_wrong.append((~g[near]).mean())
    assert np.mean(iou) >= 0.93 and min(iou) >= 0.92, iou
    assert max(near_wrong) <= 0.015, near_wrong
    # evaluation.json reports the same (facecli.evaluate.segmentation, which maps each segment
    # vertex through the sidecar's true positions, not the raw scan's: an independent path)
    seg = json.loads(Build(built).evaluation.read_text())["segmentation"]
    assert seg["scans"] == list(BUSTS)
    got = [[seg["per_scan"][n][k] for n in BUSTS] for k in ("face_iou", "near_landmarks_not_face")]
    assert np.allclose(got, [iou, near_wrong], atol=0.002), (got, iou, near_wrong)
    assert seg["face_iou"]["min"] == min(got[0])
    template = read_mesh(Build(built).segment(NAMES[0]), no_texture=True)
    assert (template.props["label"] == FACE).all()  # the cropped template: all face


def test_the_automatic_landmarks_are_near_the_truth(built):
    err = []
    for name in BUSTS:
        doc = json.loads(Build(built).landmarks(name).read_text())
        assert doc["source"] == "auto"
        err.append(np.linalg.norm(np.asarray(doc["points"]) - _truth(name)["landmarks_gt_posed"],
                                  axis=1))
    err = np.concatenate(err)
    assert err.mean() <= 3.2 and err.max() <= 8.0, err.round(1)


def test_the_model_has_every_scan_and_the_true_correspondence_is_held(built):
    report = json.loads(Build(built).evaluation.read_text())
    truth = report["registration"]["ground_truth"]
    assert truth["mean"] <= 2.5 and truth["worst_scan_mean"] <= 3.0, truth
    assert truth["counted_share"] >= 0.95
    from facecli.formats.archive import load_npz

    assert [str(n) for n in load_npz(Build(built).aligned, "aligned")["names"]] == list(NAMES)
