"""Automatic landmarks: the pose-free rigid start, the face region, the landmark transfer and
the landmark-prior / landmark-auto commands."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from facecli.cli import main
from facecli.formats.landmarks import read_landmarks_json, write_landmarks_json
from facecli.formats.mesh import Mesh, read_mesh
from facecli.geometry.closest import closest_points
from facecli.stages import autolandmark as al
from facecli.stages import rigid
from facecli.stages.rigid import rotation_angle
from facecli.synthetic.groundtruth import load_gt

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"
SIMPOP = ROOT.parent / "shared" / "data" / "simpop_dev"


def _scan(name, data=SAMPLE):
    mesh = read_mesh(data / "scans" / f"{name}.ply", no_texture=True)
    return mesh, load_gt(data / "gt" / f"{name}_gt.npz", required=())


def _true_pose(gt_template, gt_scan):
    """The rigid map (R, t) from the template scan's frame to the scan's (their canonical
    frames agree)."""
    R = gt_scan["R"] @ gt_template["R"].T
    return R, gt_scan["t"] - R @ gt_template["t"]


def _rotation(seed):
    q = np.random.default_rng(seed).normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _axis_rotations():
    """The 24 proper signed permutation matrices, spelled out independently of facecli's."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            M = np.zeros((3, 3))
            M[range(3), perm] = signs
            if np.linalg.det(M) > 0:
                out.append(M)
    return out


def test_the_24_axis_rotations_are_the_proper_signed_permutations():
    S = rigid.proper_axis_rotations()
    assert S.shape == (24, 3, 3)
    assert np.allclose(np.linalg.det(S), 1.0)
    assert np.allclose(S @ S.transpose(0, 2, 1), np.eye(3))
    assert ({tuple(m.ravel()) for m in S.round().astype(int)}
            == {tuple(m.ravel()) for m in np.asarray(_axis_rotations(), int)})


def test_rigid_start_recovers_the_pose_under_every_axis_rotation_and_mirror_lookalike():
    """The scan, cropped to a strip narrower than the template (so that its principal axes
    come in another order than the template's), turned by each of the 24 rotations of its own
    principal axes (the poses whose axes look alike, mirror-symmetric faces' look-alikes among
    them) on top of a random rotation: the rigid start finds each pose within 6° (a look-alike
    is 90° or more off; a strip 70 mm wide holds the turn about its long axis loosely: on one
    of the 24 a pose 5.6° off fits it 0.016 mm better than one 1.4° off, 3.879 against
    3.895 mm, since rigid.anchor_poses adds the start that converges there)."""
    template, gt_t = _scan("face01")
    scan, gt_s = _scan("face02")
    R_true, t_true = _true_pose(gt_t, gt_s)
    c, A = rigid.principal_frame(scan.vertices)
    strip = (np.abs((scan.vertices - c) @ A[:, 0]) < 35.0)[scan.faces].all(1)
    used, faces = rigid.submesh(scan.vertices, scan.faces, strip)
    V = scan.vertices[used]
    _, B = rigid.principal_frame(V)
    assert abs(B[:, 0] @ A[:, 0]) < 0.5  # the strip's first axis is not the scan's
    errors = []
    for k, S in enumerate(_axis_rotations()):
        Q = _rotation(k) @ B @ S @ B.T
        pose = rigid.pose_search(template.vertices, template.faces, V @ Q.T, faces)
        errors.append(rotation_angle(pose["R"], Q @ R_true))
    assert max(errors) < 6.0, np.round(errors, 1)


def test_face_region_cuts_what_the_template_does_not_cover():
    """A scan with a chair back (a plate 30 mm beyond the face along its least-variance axis,
    wider than the face and with more triangles): the face region keeps the face and drops
    the plate."""
    scan, _ = _scan("face02")
    V, F = scan.vertices, scan.faces
    c, A = rigid.principal_frame(V)
    k = 251
    g = np.linspace(-100, 100, k)
    u, v = np.meshgrid(g, g)
    depth = ((V - c) @ A[:, 2]).min() - 30.0
    plate = c + u.ravel()[:, None] * A[:, 0] + v.ravel()[:, None] * A[:, 1] + depth * A[:, 2]
    i = (np.arange(k - 1)[:, None] * k + np.arange(k - 1)).ravel()
    plate_faces = np.concatenate([np.stack([i, i + 1, i + k + 1], 1),
                                  np.stack([i, i + k + 1, i + k], 1)]) + len(V)
    assert len(plate_faces) > len(F)
    V2 = np.concatenate([V, plate])
    F2 = np.concatenate([F, plate_faces])
    keep = rigid.face_region(V2, F2, V, F)  # the template placed exactly: the scan itself
    assert keep[:len(F)].mean() > 0.99
    assert not keep[len(F):].any()


def test_auto_landmarks_average_the_annotated_locations_and_leave_outliers_out():
    """Three annotations on a flat square, mapped through the identity registration: the
    landmarks are their mean, the spread their RMS distance from it, and an annotation the
    prior leaves out does not count."""
    g = np.linspace(0, 100, 21)
    x, y = np.meshgrid(g, g)
    V = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    i = (np.arange(20)[:, None] * 21 + np.arange(20)).ravel()
    F = np.concatenate([np.stack([i, i + 1, i + 22], 1), np.stack([i, i + 22, i + 21], 1)])
    base = np.stack([np.linspace(20, 80, 9), np.full(9, 50.0), np.zeros(9)], 1)
    offsets = np.array([[-1.0, 0, 0], [1.0, 0, 0], [0, 30.0, 0]])
    tris, barys = [], []
    for o in offsets:
        _, tri, _, bary = closest_points(V, F, base + o)
        tris.append(tri)
        barys.append(bary)
    tri, bary = np.stack(tris), np.stack(barys)
    mesh = Mesh(V, F)
    use = np.ones((3, 9), bool)
    use[2] = False
    out = al.auto_landmarks(V, F, np.zeros(len(V)), tri, bary, mesh, use)
    assert np.allclose(out["points"], base, atol=1e-6)
    assert np.allclose(out["spread"], 1.0, atol=1e-6)
    assert np.allclose(out["confidence"], 1.0, atol=1e-6)
    out = al.auto_landmarks(V, F, np.full(len(V), 0.5), tri, bary, mesh)
    assert np.allclose(out["points"], base + [0, 10.0, 0], atol=1e-6)
    spread = np.sqrt((1 + 1 + 2 * 10 ** 2 + 20 ** 2) / 3)
    assert np.allclose(out["spread"], spread, atol=1e-6)
    assert np.allclose(out["confidence"], np.hypot(spread, 0.5), atol=1e-6)


def test_landmark_json_says_its_source_and_confidence(tmp_path):
    P = np.arange(27.0).reshape(9, 3)
    write_landmarks_json(tmp_path / "a.json", P, source="auto", confidence=np.arange(9) / 4)
    doc = json.loads((tmp_path / "a.json").read_text())
    assert doc["source"] == "auto"
    assert doc["confidence"] == [k / 4 for k in range(9)]
    assert np.allclose(read_landmarks_json(tmp_path / "a.json")["points"], P)
    write_landmarks_json(tmp_path / "b.json", P)
    assert "source" not in json.loads((tmp_path / "b.json").read_text())


def _landmark_json(out, data, name, mesh_path):
    r = CliRunner().invoke(main, ["annotate-import", str(data / "landmarks" / f"{name}.pp"),
                                  "--mesh", str(mesh_path), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output


@pytest.mark.build
def test_landmark_auto_finds_a_sample_scans_landmarks_and_refuses_unsure_ones(tmp_path):
    """face01 (template) and face02 annotated: face03's automatic landmarks lie within 5 mm of
    the truth, say "source": "auto" and carry nine confidences; a confidence bound no
    landmark meets is an error naming the scan, with no output left behind."""
    runner = CliRunner()
    names = ("face01", "face02", "face03")
    for n in names:  # the raw scans stand in for cleaned ones (a test of the method, not clean)
        if n != "face03":
            _landmark_json(tmp_path / f"{n}.json", SAMPLE, n, SAMPLE / "scans" / f"{n}.ply")
    scans = {n: str(SAMPLE / "scans" / f"{n}.ply") for n in names}
    prior = tmp_path / "prior.json"
    r = runner.invoke(main, ["landmark-prior", scans["face01"], str(tmp_path / "face01.json"),
                             scans["face02"], str(tmp_path / "face02.json"), "-o", str(prior)])
    assert r.exit_code == 0, r.output
    out = tmp_path / "face03.json"
    r = runner.invoke(main, ["landmark-auto", scans["face03"], "--template", scans["face01"],
                             "--prior", str(prior), "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "face region: cut" in r.output
    doc = json.loads(out.read_text())
    assert doc["source"] == "auto" and len(doc["confidence"]) == 9
    truth = load_gt(SAMPLE / "gt" / "face03_gt.npz", required=())["landmarks_gt_posed"]
    err = np.linalg.norm(np.asarray(doc["points"]) - truth, axis=1)
    assert err.max() < 5.0, err.round(2)
    bad = tmp_path / "bad.json"
    r = runner.invoke(main, ["landmark-auto", scans["face03"], "--template", scans["face01"],
                             "--prior", str(prior), "-o", str(bad), "--max-confidence", "0.01"])
    assert r.exit_code == 1
    # the progress line that starts the long work, then the error in one line
    lines = r.output.strip().splitlines()
    assert len(lines) == 2 and "registering the template without landmarks" in lines[0], lines
    assert "face03.ply: cannot be landmarked reliably" in lines[1]
    assert not bad.exists()


def _simpop_cleaned(name):
    """A simpop_dev scan as read (the pipeline's clean smooths; the method is the same)."""
    path = SIMPOP / "scans" / f"{name}.ply"
    return read_mesh(path if path.exists() else path.with_suffix(".obj"), no_texture=True)


def _simpop_manual(name):
    from facecli.formats.landmarks import read_landmarks
    return read_landmarks(next((SIMPOP / "landmarks").glob(f"{name}.*")))


def _simpop_dense(template, template_name, scan, name, tl, landmarks):
    """The dense correspondence error (mm) of simpop_dev scan `name` (its cleaned Mesh `scan`)
    registered from the template (Mesh, landmarks tl) through `landmarks` (9, 3), as the
    pipeline registers (TPS + 20 refinement iterations)."""
    from facecli.stages.register import register
    from facecli.synthetic.groundtruth import correspondence_error

    r = register(template.vertices, template.faces, tl, scan, landmarks, refine=20)
    e, counted = correspondence_error(
        template.vertices, r["vertices"],
        load_gt(SIMPOP / "gt" / f"{template_name}_gt.npz", required=()),
        load_gt(SIMPOP / "gt" / f"{name}_gt.npz", required=()))
    return float(e[counted].mean())


def _simpop_auto_and_manual(name, template_name, tl, prior):
    """One scan of the simpop_dev test: (its automatic landmarks' errors (9,) mm, [dense
    correspondence error through the automatic landmarks, through the manual ones] mm)."""
    template, scan = _simpop_cleaned(template_name), _simpop_cleaned(name)
    gt = load_gt(SIMPOP / "gt" / f"{name}_gt.npz", required=())
    reg = al.register_free(template.vertices, template.faces, scan)
    auto = al.auto_landmarks(reg["vertices"], template.faces, reg["residual"],
                             prior["triangle"], prior["barycentric"], scan, prior["use"])
    dense = [_simpop_dense(template, template_name, scan, name, tl, lm)
             for lm in (auto["points"], _simpop_manual(name))]
    return np.linalg.norm(auto["points"] - gt["landmarks_gt_posed"], axis=1), dense


def _simpop_manual_dense(name, template_name, tl):
    """The dense correspondence error (mm) of an annotated simpop_dev scan registered through
    its manual landmarks (the same in both runs of the simpop_dev test)."""
    return _simpop_dense(_simpop_cleaned(template_name), template_name, _simpop_cleaned(name),
                         name, tl, _simpop_manual(name))


@pytest.mark.build
@pytest.mark.skipif(not SIMPOP.is_dir(), reason="needs ../shared/data/simpop_dev")
def test_simpop_dev_with_five_annotated_scans_gets_landmarks_and_correspondence_right():
    """simpop_dev with only the template and four more scans annotated: the other seven
    scans' automatic landmarks are within 2 mm of the truth on average, under 2 % of them more
    than 5 mm off; registered through them (TPS + 20 refinement iterations, the pipeline's
    registration), the dense correspondence error over all eleven scans (the four annotated
    ones registered through their manual landmarks in both runs) is within 10 % of the fully
    annotated run's (the issue's criterion), and the seven scans' own stays at most 1.90 mm
    (measured 1.847 mm, against 1.669 mm through their manual landmarks: +10.7 %; it was
    1.853 against 1.710 before the smoothing warp, which helps manual landmarks more: their
    errors are independent of the registration, the automatic ones are where a registration
    put them). The scans run in two processes (the machine's two cores)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    names = [f"simpop{i:02d}" for i in range(1, 13)]
    template = _simpop_cleaned(names[0])
    TV, TF = template.vertices, template.faces
    tl = _simpop_manual(names[0])
    _, ttri, _, tbary = closest_points(TV, TF, tl)
    prior = al.landmark_prior(TV, TF, ttri, tbary,
                              [(_simpop_cleaned(n), _simpop_manual(n)) for n in names[1:5]])
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        annotated = pool.map(_simpop_manual_dense, names[1:5], [names[0]] * 4, [tl] * 4)
        results = list(pool.map(_simpop_auto_and_manual, names[5:], [names[0]] * 7, [tl] * 7,
                                [prior] * 7))
        annotated = list(annotated)
    errors = np.concatenate([r[0] for r in results])
    dense = np.asarray([r[1] for r in results])  # (7, 2): automatic, manual landmarks
    auto_run, full_run = (np.r_[annotated, dense[:, k]].mean() for k in (0, 1))
    print(f"automatic landmarks: mean {errors.mean():.2f} mm, max {errors.max():.2f} mm, "
          f"{100 * (errors > 5.0).mean():.1f} % over 5 mm; dense correspondence of those scans "
          f"{dense[:, 0].mean():.3f} mm (manual landmarks {dense[:, 1].mean():.3f} mm); over "
          f"all eleven {auto_run:.3f} mm (fully annotated {full_run:.3f} mm)")
    assert errors.mean() < 2.0, errors.round(2)
    assert (errors > 5.0).mean() < 0.02, errors.round(2)
    assert auto_run <= 1.10 * full_run, (auto_run, full_run)
    assert dense[:, 0].mean() <= 1.90, dense


def test_make_finds_the_landmarks_of_scans_without_a_landmark_file(tmp_path):
    """sample_data with only face01 (the template) and face02 annotated: make plans one
    landmark-prior over both and a landmark-auto for each of the 13 others (face03's then feed
    its registration); without the template's landmark file make refuses, naming the problem."""
    import shutil
    import subprocess

    data = tmp_path / "data"
    (data / "landmarks").mkdir(parents=True)
    # copies: check-data refuses files that resolve outside the dataset (symlinks out of it)
    shutil.copytree(SAMPLE / "scans", data / "scans")
    (data / "template.txt").write_text("face01\n")
    for n in ("face01", "face02"):
        shutil.copy(SAMPLE / "landmarks" / f"{n}.pp", data / "landmarks" / f"{n}.pp")
    out = tmp_path / "out"
    r = subprocess.run(["make", "-n", "all", f"DATA={data}", f"OUT={out}"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.replace("\\\n", " ").splitlines()
    prior = [ln for ln in lines if " landmark-prior " in ln]
    auto = [ln for ln in lines if " landmark-auto " in ln]
    assert len(prior) == 1 and len(auto) == 13
    assert prior[0].split()[2:6] == [f"{out}/clean/face01.ply", f"{out}/landmarks/face01.json",
                                     f"{out}/clean/face02.ply", f"{out}/landmarks/face02.json"]
    face03 = next(ln for ln in auto if f"{out}/clean/face03.ply" in ln)
    assert f"-o {out}/landmarks/face03.json" in face03
    assert not any("annotate-import" in ln and "face03" in ln for ln in lines)
    assert lines.index(face03) < next(i for i, ln in enumerate(lines)
                                       if " register " in ln and "clean/face03.ply" in ln)
    (data / "landmarks" / "face01.pp").unlink()
    r = subprocess.run(["make", "all", f"DATA={data}", f"OUT={tmp_path / 'out2'}"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode != 0
    assert "face01.ply: no landmarks" in r.stderr and "template scan must be annotated" in r.stderr


@pytest.mark.build
def test_landmark_prior_leaves_out_an_annotation_its_surface_disagrees_with():
    """face03 annotated with nose_tip and nose_bridge swapped: registered without its
    landmarks, those two lie far from where face01 and face02 put them on the template, and the
    prior leaves out exactly them."""
    from facecli.formats.landmarks import LANDMARK_NAMES, read_landmarks

    template, _ = _scan("face01")
    TV, TF = template.vertices, template.faces
    _, tri, _, bary = closest_points(TV, TF, read_landmarks(SAMPLE / "landmarks" / "face01.pp"))
    swapped = read_landmarks(SAMPLE / "landmarks" / "face03.pp")
    a, b = LANDMARK_NAMES.index("nose_tip"), LANDMARK_NAMES.index("nose_bridge")
    swapped[[a, b]] = swapped[[b, a]]
    annotated = [(_scan("face02")[0], read_landmarks(SAMPLE / "landmarks" / "face02.pp")),
                 (_scan("face03")[0], swapped)]
    prior = al.landmark_prior(TV, TF, tri, bary, annotated)
    left_out = {(int(i), LANDMARK_NAMES[j]) for i, j in zip(*np.nonzero(~prior["use"]))}
    assert left_out == {(2, "nose_tip"), (2, "nose_bridge")}, prior["disagreement"].round(1)


def test_register_refuses_landmarks_whose_warp_folds_the_template():
    """face02's landmarks with mouth_left and mouth_right exchanged turn over 14 % of the
    template's triangles in the TPS warp: register refuses them, saying so; its own landmarks
    turn over none."""
    from facecli.formats.landmarks import LANDMARK_NAMES, read_landmarks
    from facecli.geometry.tps import tps_apply, tps_fit
    from facecli.stages.register import folded_share, register

    template, _ = _scan("face01")
    scan, _ = _scan("face02")
    tl = read_landmarks(SAMPLE / "landmarks" / "face01.pp")
    sl = read_landmarks(SAMPLE / "landmarks" / "face02.pp")
    warped = tps_apply(tps_fit(tl, sl), template.vertices)
    assert folded_share(template.vertices, warped, template.faces) == 0.0
    a, b = LANDMARK_NAMES.index("mouth_left"), LANDMARK_NAMES.index("mouth_right")
    sl[[a, b]] = sl[[b, a]]
    with pytest.raises(ValueError, match="folds the template: 1[0-9].[0-9] %"):
        register(template.vertices, template.faces, tl, scan, sl)


def test_register_refuses_landmarks_whose_warp_leaves_the_template_off_the_scan():
    """face02's landmarks turned 45° about their centre in the face's plane and snapped back
    onto the surface: a plausible face's set that folds nothing, but the warp through it leaves
    the template floating 3 mm (3 % of the face's size) off the scan, where its own landmarks
    leave it 0.8 mm (0.8 %): register refuses them, naming the gap; after refine_warp the
    closest-point step could not tell (the refinement pulls any warp onto the surface)."""
    from facecli.formats.landmarks import read_landmarks
    from facecli.geometry import meshops
    from facecli.geometry.tps import tps_apply, tps_fit
    from facecli.stages import annotate as an
    from facecli.stages.register import MAX_WARP_GAP, register, warp_gap

    template, _ = _scan("face01")
    scan, _ = _scan("face02")
    tl = read_landmarks(SAMPLE / "landmarks" / "face01.pp")
    sl = read_landmarks(SAMPLE / "landmarks" / "face02.pp")
    labels = meshops.boundary_labels(scan.vertices, scan.faces)
    size = an.face_size(sl)[0]
    good = warp_gap(tps_apply(tps_fit(tl, sl), template.vertices), scan, labels)
    assert good < 0.4 * MAX_WARP_GAP * size
    register(template.vertices, template.faces, tl, scan, sl)
    # a scan covering less than the template (the face alone) too: the template's points
    # beyond its border do not count
    face = Mesh(scan.vertices, scan.faces[np.linalg.norm(
        scan.vertices[scan.faces].mean(1) - sl.mean(0), axis=1) < 0.5 * size])
    register(template.vertices, template.faces, tl, face, sl)
    right, up, forward, _, centre = an.face_frame(sl)
    a = np.radians(45.0)
    R = (np.cos(a) * np.eye(3) + np.sin(a) * (np.outer(up, right) - np.outer(right, up))
         + (1 - np.cos(a)) * np.outer(forward, forward))
    turned = closest_points(scan.vertices, scan.faces, centre + (sl - centre) @ R.T)[2]
    an.check_landmarks(turned, "ignore")  # still a face's shape
    with pytest.raises(ValueError, match=r"the warp through the landmarks leaves the template "
                                         r"3\.[0-9] mm off the scan's surface \(median; 3\.[0-9] %"):
        register(template.vertices, template.faces, tl, scan, turned)


@pytest.fixture(scope="module")
def template_prior(tmp_path_factory):
    """sample_data's face01 (raw, standing in for the cleaned template), its landmark JSON and
    a prior from the template alone (no registration: seconds)."""
    d = tmp_path_factory.mktemp("auto_units")
    _landmark_json(d / "face01.json", SAMPLE, "face01", SAMPLE / "scans" / "face01.ply")
    r = CliRunner().invoke(main, ["landmark-prior", str(SAMPLE / "scans" / "face01.ply"),
                                  str(d / "face01.json"), "-o", str(d / "prior.json"), "-q"])
    assert r.exit_code == 0, r.output
    return d


@pytest.mark.parametrize("factor, says", [
    (1000.0, "convert it to millimetres"),  # in µm, or scaled: no --units of clean fits
    (20.0, " times the template's"),
    (0.001, "if it is in metres, clean it with --units m"),
    (0.1, "if it is in centimetres, clean it with --units cm"),
    ("cleaned --units m", "it was cleaned with --units m: if it is in millimetres already, clean it with --units mm"),
])
def test_landmark_auto_on_a_scan_in_other_units_gives_the_units_hint(template_prior, tmp_path,
                                                                     factor, says):
    """Issue 25 §4.9: a scan far from the template's size (1000× too large gave exit 70) is
    refused in one line (exit 3) that says its size against the template's and what to do."""
    import subprocess
    import sys

    scan = tmp_path / "face02.ply"
    if isinstance(factor, str):  # a scan in mm that was cleaned as if it were in metres
        r = CliRunner().invoke(main, ["clean", str(SAMPLE / "scans" / "face02.ply"), "-o",
                                      str(scan), "--units", "m", "--smooth-steps", "0", "-q"])
        assert r.exit_code == 0, r.output
    else:
        m = read_mesh(SAMPLE / "scans" / "face02.ply", no_texture=True)
        from facecli.formats.mesh import write_ply

        write_ply(scan, Mesh(m.vertices * factor, m.faces))
    res = subprocess.run([sys.executable, "-m", "facecli", "landmark-auto", str(scan),
                          "--template", str(SAMPLE / "scans" / "face01.ply"), "--prior",
                          str(template_prior / "prior.json"), "-o", str(tmp_path / "a.json")],
                         capture_output=True, text=True)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 3 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert f"{scan}: " in lines[0] and "not in millimetres" in lines[0] and says in lines[0], lines[0]
    assert not (tmp_path / "a.json").exists()
    if factor == 0.001:  # under make, the hint names the make variable
        res = subprocess.run(res.args, capture_output=True, text=True,
                             env={**os.environ, "FACECLI_HINTS": "make"})
        assert 'clean it with CLEAN_OPTS="--units m"' in res.stderr, res.stderr


def _edited_prior(source, path, change):
    doc = json.loads(source.read_text())
    change(doc)
    path.write_text(json.dumps(doc))
    return path


def _set_bary(value, where=(0, 0, 0)):
    def change(doc):
        a, b, c = where
        doc["barycentric"][a][b][c] = value
    return change


@pytest.mark.parametrize("damage, says", [
    ("bomb", "JSON nested too deep"),
    ("bomb_in_a_key", "JSON nested too deep"),
    (_set_bary(1e300), "not a point of their triangle"),
    (_set_bary(-1e300), "not a point of their triangle"),
    (_set_bary(-0.5), "not a point of their triangle"),
    (_set_bary(0.9, (0, 4, 1)), "not a point of their triangle"),  # the three sum to more than 1
    (_set_bary(1e400), "non-finite"),  # json writes Infinity
])
def test_landmark_auto_refuses_a_broken_prior_in_one_line(template_prior, tmp_path, damage, says):
    """Issue 25 §4.10: a prior that is a JSON bomb, or whose barycentric coordinates are not a
    point of their triangle (1e300 overflowed to inf in the mapping: exit 70), is refused
    naming the file (exit 3), before the scan is registered."""
    import subprocess
    import sys

    prior = tmp_path / "prior.json"
    if damage == "bomb":
        prior.write_text("[" * 500_000 + "]" * 500_000)
    elif damage == "bomb_in_a_key":
        doc = json.loads((template_prior / "prior.json").read_text())
        text = json.dumps(doc)
        prior.write_text(text[:-1] + ', "x": ' + "[" * 100_000 + "]" * 100_000 + "}")
    else:
        _edited_prior(template_prior / "prior.json", prior, damage)
    res = subprocess.run([sys.executable, "-m", "facecli", "landmark-auto",
                          str(SAMPLE / "scans" / "face02.ply"), "--template",
                          str(SAMPLE / "scans" / "face01.ply"), "--prior", str(prior), "-o",
                          str(tmp_path / "a.json")], capture_output=True, text=True)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 3 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert f"{prior}: " in lines[0] and says in lines[0], lines[0]
    assert not (tmp_path / "a.json").exists()


def test_a_prior_whose_provenance_is_nested_too_deep_is_read_without_it(template_prior, tmp_path):
    from facecli.formats.prior import read_prior

    def deep(doc):
        nest = {}
        for _ in range(200):
            nest = {"a": nest}
        doc["provenance"] = {"stages": nest, "inputs": {}}
    prior = _edited_prior(template_prior / "prior.json", tmp_path / "prior.json", deep)
    faces = len(read_mesh(SAMPLE / "scans" / "face01.ply", no_texture=True).faces)
    assert read_prior(prior, faces)["provenance"] is None
    assert read_prior(template_prior / "prior.json", faces)["provenance"] is not None


@pytest.mark.parametrize("value", [1e300, -3.0])
def test_landmark_json_barycentrics_off_their_triangle_are_refused(template_prior, tmp_path, value):
    """The canonical landmark JSON's barycentric coordinates, like the prior's (issue 25 §4.10),
    must be a point of their triangle: landmark-prior on an edited one says so (exit 4)."""
    import subprocess
    import sys

    doc = json.loads((template_prior / "face01.json").read_text())
    doc["barycentric"][2][1] = value
    lm = tmp_path / "face01.json"
    lm.write_text(json.dumps(doc))
    res = subprocess.run([sys.executable, "-m", "facecli", "landmark-prior",
                          str(SAMPLE / "scans" / "face01.ply"), str(lm), "-o",
                          str(tmp_path / "prior.json")], capture_output=True, text=True)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 4 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert f"{lm}: barycentric coordinates that are not a point of their triangle" in lines[0]
    assert not (tmp_path / "prior.json").exists()


def _textured_plane(spots, bumps=(), size=60.0, step=1.0):
    """A square plane (z = 0, 1 mm grid) with Gaussian bumps [(x, y, height, σ)] and dark
    colour spots [(x, y, σ)] on a mid-grey skin: (Mesh with per-vertex colours, the colours
    (n, 3))."""
    g = np.arange(0.0, size + step / 2, step)
    x, y = np.meshgrid(g, g)
    k = len(g)
    z = np.zeros_like(x)
    for bx, by, h, s in bumps:
        z += h * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / (2 * s * s))
    V = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    i = (np.arange(k - 1)[:, None] * k + np.arange(k - 1)).ravel()
    F = np.concatenate([np.stack([i, i + 1, i + k + 1], 1), np.stack([i, i + k + 1, i + k], 1)])
    c = np.full(len(V), 0.6)
    for sx, sy, s in spots:
        c -= 0.4 * np.exp(-((V[:, 0] - sx) ** 2 + (V[:, 1] - sy) ** 2) / (2 * s * s))
    colours = np.stack([c, 0.8 * c, 0.7 * c], 1)
    return Mesh(V, F, colors=colours), colours


def _at(mesh, points):
    _, tri, _, bary = closest_points(mesh.vertices, mesh.faces, points)
    return tri, bary


def test_refine_landmarks_undoes_a_registrations_slide_by_colour_and_says_where_it_cannot():
    """The template's landmarks on a plane: one at a dark spot, one on plain skin. The
    'registration' has slid the template 3 mm and 2 mm along the surface; on a scan whose
    colours are the template's under another gain and offset (another scanner), the landmark
    at the spot goes back to it within 0.3 mm, and its localization spread is small; the one on
    plain skin has nothing to go by: it stays where the registration put it, with a spread
    several times larger (the confidence ranks the two)."""
    template, colours = _textured_plane([(20.0, 30.0, 2.5)])
    scan = Mesh(template.vertices, template.faces, colors=0.8 * colours + 0.05)
    truth = np.array([[20.0, 30.0, 0.0], [42.0, 30.0, 0.0]])
    tri, bary = _at(template, truth)
    slide = np.array([3.0, -2.0, 0.0])
    out = al.refine_landmarks(template.vertices, template.faces, colours, tri, bary,
                              template.vertices + slide, scan, al.colour_at(scan, None))
    err = np.linalg.norm(out["points"] - truth, axis=1)
    assert err[0] < 0.3, err
    assert abs(err[1] - np.linalg.norm(slide)) < 0.3, err   # nothing to go by: it stays
    assert out["spread"][0] < 0.5 and out["spread"][1] > 4 * out["spread"][0], out["spread"]


def test_refine_landmarks_uses_the_shape_where_there_is_no_colour():
    """A bump (a nose tip) and no colours at all: the slid landmark goes back to the top of the
    bump by its shape alone, within 0.3 mm."""
    template, _ = _textured_plane([], bumps=[(30.0, 30.0, 6.0, 4.0)])
    tri, bary = _at(template, [[30.0, 30.0, 6.0]])
    slide = np.array([-2.5, 1.5, 0.0])
    out = al.refine_landmarks(template.vertices, template.faces, None, tri, bary,
                              template.vertices + slide, template, None)
    assert np.linalg.norm(out["points"][0, :2] - [30.0, 30.0]) < 0.3, out["points"]


def test_refine_landmarks_weighs_a_patch_by_its_area_not_by_the_template_resolution():
    """A faint wide spot (a tenth of the usual contrast: the posterior has a width), the
    landmark slid 3.6 mm, matched from a template of 1 mm and of 2 mm vertex spacing onto the
    same 1 mm scan: the patch is the same 10 mm of skin, so both find the spot within 0.4 mm
    and pin it down alike (localization spreads within 25 % of each other). Counting the
    points instead of their area weighs the coarse patch 4 times less against the prior:
    0.71 mm off and a spread 1.7 times wider (measured)."""
    grey = np.array([0.6, 0.48, 0.42])
    scan, colours = _textured_plane([(20.0, 30.0, 4.0)])
    scan = Mesh(scan.vertices, scan.faces, colors=0.8 * (grey + 0.1 * (colours - grey)) + 0.05)
    truth = np.array([[20.0, 30.0, 0.0]])
    slide = np.array([3.0, -2.0, 0.0])
    spreads = []
    for step in (1.0, 2.0):
        template, tcol = _textured_plane([(20.0, 30.0, 4.0)], step=step)
        tri, bary = _at(template, truth)
        out = al.refine_landmarks(template.vertices, template.faces, grey + 0.1 * (tcol - grey),
                                  tri, bary, template.vertices + slide, scan,
                                  al.colour_at(scan, None))
        assert np.linalg.norm(out["points"][0] - truth[0]) < 0.4, (step, out["points"])
        spreads.append(out["spread"][0])
    assert 0.8 < spreads[1] / spreads[0] < 1.25, spreads


def test_blur_colours_is_a_gaussian_over_the_mesh_and_leaves_missing_colours_out():
    """A sharp colour edge (0.2 | 0.8 at x = 29.5 mm) on a 1 mm plane, blurred with σ = 2 mm
    as a scan with vertices 3 mm apart would see it (refine_landmarks compares the template
    so): along a line across it, the profile is the Gaussian's integral, 0.2 + 0.6 Φ((x −
    29.5) / 2), within 0.02; vertices without colour (NaN, beyond x = 40) count as none, so a
    point among them keeps the colour of its coloured neighbours, and one with none near is
    NaN."""
    from math import erf

    plane, _ = _textured_plane([])
    V = plane.vertices
    C = np.where((V[:, 0] < 29.5)[:, None], 0.2, 0.8) * np.ones((1, 3))
    C[V[:, 0] > 40.5] = np.nan
    x = np.arange(24.0, 36.5, 1.0)
    points = np.stack([x, np.full_like(x, 30.0), np.zeros_like(x)], 1)
    got = al.blur_colours(V, C, points, 2.0)
    want = 0.2 + 0.6 * np.array([0.5 * (1 + erf((v - 29.5) / (2.0 * np.sqrt(2)))) for v in x])
    assert np.abs(got - want[:, None]).max() < 0.02, (got[:, 0].round(3), want.round(3))
    beyond = al.blur_colours(V, C, [[42.0, 30.0, 0.0], [60.0, 30.0, 0.0]], 2.0)
    assert np.allclose(beyond[0], 0.8) and np.isnan(beyond[1]).all(), beyond


@pytest.mark.build
def test_template_only_landmarks_of_the_worst_sample_scans_and_a_confidence_that_ranks_them(tmp_path):
    """Only face01 (the template) annotated: landmark-auto on face02 and face03, whose outer
    eye corners the landmark-free registration put 7.3-8.3 mm off. With their colour, the
    automatic landmarks are within 2 mm of the truth on average and none is 5 mm off. Shape
    alone (cleaned --no-texture) cannot place the outer eye corners (a closed lid says little):
    they stay 5-9 mm off, and the confidence ranks the 18 errors (Spearman > 0: it was the
    same 2.00 mm for every landmark, which ranks nothing)."""
    from scipy.stats import spearmanr

    runner = CliRunner()
    names = ("face01", "face02", "face03")
    result = {}
    for colour in ("textured", "shape"):
        d = tmp_path / colour
        d.mkdir()
        for n in names:  # cleaned as make cleans them (missing texture coordinates filled in)
            r = runner.invoke(main, ["clean", str(SAMPLE / "scans" / f"{n}.ply"), "-o",
                                     str(d / f"{n}.ply"), "-q"]
                              + (["--no-texture"] if colour == "shape" else []))
            assert r.exit_code == 0, r.output
        _landmark_json(d / "face01.json", SAMPLE, "face01", d / "face01.ply")
        r = runner.invoke(main, ["landmark-prior", str(d / "face01.ply"), str(d / "face01.json"),
                                 "-o", str(d / "prior.json")])
        assert r.exit_code == 0, r.output
        errors, confidence = [], []
        for name in names[1:]:
            out = d / f"{name}.json"
            r = runner.invoke(main, ["landmark-auto", str(d / f"{name}.ply"), "--template",
                                     str(d / "face01.ply"), "--prior", str(d / "prior.json"),
                                     "-o", str(out)])
            assert r.exit_code == 0, r.output
            how = ("2 rounds of patch matching (shape and colour)" if colour == "textured"
                   else "1 round of patch matching (shape only)")
            lines = r.output.splitlines()  # a line before the long work, one after it
            assert lines[0].startswith(f"landmark-auto: {name}.ply: registering the template")
            assert how in lines[-1]
            doc = json.loads(out.read_text())
            truth = load_gt(SAMPLE / "gt" / f"{name}_gt.npz", required=())["landmarks_gt_posed"]
            errors.append(np.linalg.norm(np.asarray(doc["points"]) - truth, axis=1))
            confidence.append(doc["confidence"])
        result[colour] = np.concatenate(errors), np.concatenate(confidence)
    errors, _ = result["textured"]
    assert errors.mean() < 2.0 and errors.max() < 5.0, errors.round(2)
    errors, confidence = result["shape"]
    assert errors.max() > 5.0, errors.round(2)  # bad landmarks to rank
    rho = spearmanr(confidence, errors)[0]
    assert rho > 0, (rho, confidence.round(2), errors.round(2))


@pytest.mark.build
def test_template_only_confidence_ranks_the_worst_landmark_of_a_scan_the_registration_misses(
        tmp_path):
    """sfm04 of the sfm population (seed 2024), template sfm01 the only one annotated: the
    landmark-free registration misses its lower face (chin 23 mm off, mouth corners 11-18 mm,
    in development runs), and patch matching cannot bring it back. The confidence's agreement
    term (how far the second round's landmarks lie from the first's) gives the chin, the worst,
    the highest confidence of the nine, 1.35x their median (2.46 mm; 1.8x, 3.0 mm, with the
    earlier 30 first-registration iterations and point-counted patches); without it the mouth
    corner 11 mm off has the highest (1.24 mm against the chin's 1.10)."""
    runner = CliRunner()
    data = tmp_path / "sfm"
    r = runner.invoke(main, ["simulate", str(data), "--population", "sfm", "-n", "4",
                             "--seed", "2024", "-q"])
    assert r.exit_code == 0, r.output
    for n in ("sfm01", "sfm04"):
        r = runner.invoke(main, ["clean", str(data / "scans" / f"{n}.ply"), "-o",
                                 str(tmp_path / f"{n}.ply"), "-q"])
        assert r.exit_code == 0, r.output
    r = runner.invoke(main, ["annotate-import", str(data / "landmarks" / "sfm01.csv"), "--mesh",
                             str(tmp_path / "sfm01.ply"), "-o", str(tmp_path / "sfm01.json"),
                             "-q"])
    assert r.exit_code == 0, r.output
    prior = tmp_path / "prior.json"
    r = runner.invoke(main, ["landmark-prior", str(tmp_path / "sfm01.ply"),
                             str(tmp_path / "sfm01.json"), "-o", str(prior), "-q"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "sfm04.json"
    r = runner.invoke(main, ["landmark-auto", str(tmp_path / "sfm04.ply"), "--template",
                             str(tmp_path / "sfm01.ply"), "--prior", str(prior), "-o", str(out),
                             "-q"])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    truth = load_gt(data / "gt" / "sfm04_gt.npz", required=())["landmarks_gt_posed"]
    errors = np.linalg.norm(np.asarray(doc["points"]) - truth, axis=1)
    confidence = np.asarray(doc["confidence"])
    assert errors.max() > 10.0, errors.round(2)  # a landmark the method gets badly wrong
    worst = int(np.argmax(errors))
    assert int(np.argmax(confidence)) == worst, (errors.round(2), confidence.round(2))
    assert confidence[worst] > 1.25 * np.median(confidence), confidence.round(2)
