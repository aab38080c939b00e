"""Annotation checks (issue 9 item 3, issue 12): a landmark file with two landmarks swapped, a
mirrored one, one in centimetres, and landmark sets that cannot be a face's (all on the midline,
a flat textured plane) are each refused by `facecli annotate-import` with one line naming the
problem and the landmarks; `--left-right swap` is suggested for a true mirror relabelling only
(never to a file already imported with it). Through the CLI on cleaned sample_data scans, through
`make all` on a small simulated dataset (the three mistakes; build tests, ~30 s together); the
exhaustive label permutations on the library."""

import itertools
import json

import numpy as np
import pytest

from facecli.errors import LandmarkError
from facecli.formats.landmarks import LANDMARK_NAMES, read_landmarks
from facecli.stages import annotate as an

from conftest import ROOT, SAMPLE, SIMPOP, run_in_process

MIRROR = [an.MIRRORED_NAMES.get(n, n) for n in LANDMARK_NAMES]
SCANS = ("face01",)


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """{NAME: (cleaned PLY, (9, 3) landmarks from the .pp)} for sample_data scans."""
    if not (SAMPLE / "scans").is_dir():
        pytest.skip("sample_data is missing")
    d = tmp_path_factory.mktemp("annot")
    out = {}
    for name in SCANS:
        res = run_in_process("clean", SAMPLE / f"scans/{name}.ply", "-o", d / f"{name}.ply", "-q")
        assert res.returncode == 0, res.stderr
        out[name] = (d / f"{name}.ply", read_landmarks(SAMPLE / f"landmarks/{name}.pp"))
    return out


def csv_file(path, points, names=None):
    """A landmark CSV: `name,x,y,z` with a header when names are given, else header-less x,y,z."""
    rows = [",".join(f"{c:.6f}" for c in p) for p in points]
    if names is not None:
        rows = ["name,x,y,z"] + [f"{n},{r}" for n, r in zip(names, rows)]
    path.write_text("\n".join(rows) + "\n")
    return path


def annotate(path, mesh, out, *extra):
    return run_in_process("annotate-import", path, "--mesh", mesh, "-o", out, *extra)


def refusal(res, out):
    """The one error line of a refused annotate-import (exit 4, no output written)."""
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 4 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert not out.exists()
    return lines[0]


def exchanged(points, a, b):
    i, j = LANDMARK_NAMES.index(a), LANDMARK_NAMES.index(b)
    P = np.array(points, np.float64)
    P[[i, j]] = P[[j, i]]
    return P


def relabelled(points, names):
    """The points a file holds when landmark LANDMARK_NAMES[k] is labelled names[k], written
    in canonical order (what a header-less file of that annotation gives)."""
    P = np.asarray(points)
    return np.array([P[list(names).index(n)] for n in LANDMARK_NAMES])


# ------------------------------------------------------------------------ good files pass

def real_landmark_files():
    files = sorted((SAMPLE / "landmarks").glob("*.pp"))
    return files + (sorted((SIMPOP / "landmarks").glob("*")) if SIMPOP.is_dir() else [])


def test_every_sample_and_simpop_face_passes_the_checks():
    files = real_landmark_files()
    assert len(files) >= 15
    for f in files:
        P = read_landmarks(f)
        assert an.face_problems(P) == [], f
        # and in any pose, at child size (scaled to 55 %) and with the lower face shortened
        R = np.linalg.qr(np.random.default_rng(len(str(f))).normal(size=(3, 3)))[0]
        R = R * np.sign(np.linalg.det(R))
        child = (P - P.mean(0)) * 0.55
        child[[0, 1, 2]] *= [1.0, 0.8, 1.0]
        assert an.face_problems(child @ R.T + 500.0) == [], f


def some_landmark_files():
    """A few of them, for the exhaustive tests: each file costs ~40 × 37 checks."""
    return real_landmark_files()[::4]


def test_good_files_import(scans, tmp_path):
    for name, (mesh, points) in scans.items():
        res = annotate(csv_file(tmp_path / "a.csv", points), mesh, tmp_path / f"{name}.json")
        assert res.returncode == 0, res.stderr


# ---------------------------------------------------------------------- the three mistakes

@pytest.mark.parametrize("a, b", [("mouth_left", "mouth_right"), ("nose_tip", "nose_bridge"),
                                  ("left_eye_right", "nose_bridge"), ("chin", "nose_tip"),
                                  ("left_eye_left", "right_eye_right")])
def test_two_swapped_landmarks_are_named(scans, tmp_path, a, b):
    for name, (mesh, points) in scans.items():
        path = csv_file(tmp_path / f"{name}.csv", exchanged(points, a, b))  # header-less
        line = refusal(annotate(path, mesh, tmp_path / "o.json"), tmp_path / "o.json")
        assert line.startswith(f"facecli annotate-import: error: {path}: {a} and {b} are swapped ("), line
        assert "--left-right swap" not in line, line


def test_nose_tip_and_bridge_swapped_never_advise_left_right_swap(scans, tmp_path):
    """Issue 9: this file got the advice `--left-right swap`, which imported eight landmarks
    35–86 mm off. Now it is named as what it is, and the swap is refused too."""
    mesh, points = scans["face01"]
    path = csv_file(tmp_path / "n.csv", exchanged(points, "nose_tip", "nose_bridge"))
    line = refusal(annotate(path, mesh, tmp_path / "o.json"), tmp_path / "o.json")
    assert "nose_tip and nose_bridge are swapped" in line and "--left-right swap" not in line
    line = refusal(annotate(path, mesh, tmp_path / "o.json", "--left-right", "swap"),
                   tmp_path / "o.json")
    assert "nose_tip" in line and "--left-right swap" not in line, line


def test_a_mirrored_file_is_caught_and_the_advised_swap_imports_it_right(scans, tmp_path):
    for name, (mesh, points) in scans.items():
        good = tmp_path / f"{name}.json"
        assert annotate(csv_file(tmp_path / "g.csv", points), mesh, good).returncode == 0
        path = csv_file(tmp_path / f"{name}.csv", points, MIRROR)  # labelled from the subject's side
        out = tmp_path / f"{name}-swapped.json"
        line = refusal(annotate(path, mesh, out), out)
        assert line.startswith(f"facecli annotate-import: error: {path}: left and right are swapped"), line
        assert "--left-right swap" in line, line
        res = annotate(path, mesh, out, "--left-right", "swap")
        assert res.returncode == 0, res.stderr
        got, want = (json.loads(p.read_text())["points"] for p in (out, good))
        assert np.abs(np.subtract(got, want)).max() < 1e-6


def test_a_right_file_imported_with_left_right_swap_is_told_it_was_right(scans, tmp_path):
    mesh, points = scans["face01"]
    path = csv_file(tmp_path / "r.csv", points, LANDMARK_NAMES)
    line = refusal(annotate(path, mesh, tmp_path / "o.json", "--left-right", "swap"),
                   tmp_path / "o.json")
    assert f"{path}: relabelling every left as right made these landmarks a mirror image" in line
    assert "--left-right swap" not in line and "default --left-right check" in line, line


def test_a_file_in_centimetres_is_caught(scans, tmp_path):
    mesh, points = scans["face01"]
    path = csv_file(tmp_path / "cm.csv", points / 10.0, LANDMARK_NAMES)
    line = refusal(annotate(path, mesh, tmp_path / "o.json"), tmp_path / "o.json")
    assert f"{path}: the landmarks measure" in line and "looks like centimetres" in line, line
    assert "--units cm" in line, line


def test_left_right_swap_is_suggested_only_for_a_true_mirror_relabelling():
    """Every relabelling of the nine that exchanges two labels, three random others per file,
    and the mirror: the advice comes for the mirror alone (and then it is right)."""
    rng = np.random.default_rng(3)
    pairs = list(itertools.combinations(LANDMARK_NAMES, 2))
    for f in some_landmark_files():
        P = read_landmarks(f)
        perms = [exchanged(np.arange(9)[:, None], a, b)[:, 0].astype(int) for a, b in pairs]
        perms += [rng.permutation(9) for _ in range(3)]
        for perm in perms:
            names = [LANDMARK_NAMES[k] for k in perm]
            if names in (list(LANDMARK_NAMES), MIRROR):
                continue
            with pytest.raises(LandmarkError) as e:
                an.check_landmarks(relabelled(P, names))
            assert "--left-right swap" not in str(e.value), (f, names)
            # imported with --left-right swap: relabelled first, never told to swap (again)
            with pytest.raises(LandmarkError) as e:
                an.check_landmarks(an.swap_left_right(relabelled(P, names)), "swap")
            assert "--left-right swap" not in str(e.value), (f, names)
        with pytest.raises(LandmarkError, match="--left-right swap"):
            an.check_landmarks(relabelled(P, MIRROR))
        an.check_landmarks(an.swap_left_right(relabelled(P, MIRROR)))
        # a right file imported with --left-right swap: told that it was right
        with pytest.raises(LandmarkError, match="the file already labels left and right from "
                                                "the observer's point of view") as e:
            an.check_landmarks(an.swap_left_right(P), "swap")
        assert "--left-right swap" not in str(e.value) and "--left-right check" in str(e.value)


def test_each_exchange_of_two_labels_is_named_as_that_exchange():
    for f in some_landmark_files():
        P = read_landmarks(f)
        for a, b in itertools.combinations(LANDMARK_NAMES, 2):
            with pytest.raises(LandmarkError, match=f"^{a} and {b} are swapped"):
                an.check_landmarks(exchanged(P, a, b))


# --------------------------------------------------------- configurations that are no face

def midline_points(mesh_path, points):
    """Nine surface points of the scan on its midline plane, near the nine landmarks."""
    from facecli.formats.mesh import read_mesh

    V = read_mesh(mesh_path, no_texture=True).vertices
    right, _, _, _, _ = an.face_frame(points)
    mid = points[[1, 2, 4, 5, 7, 8]].mean(0)
    on = V[np.abs((V - mid) @ right) < 0.5]
    proj = points - np.outer((points - mid) @ right, right)
    return on[np.argmin(((proj[:, None] - on[None]) ** 2).sum(2), axis=1)]


@pytest.mark.parametrize("left_right", ["check", "ignore"])
def test_nine_landmarks_on_the_midline_are_refused(scans, tmp_path, left_right):
    mesh, points = scans["face01"]
    path = csv_file(tmp_path / "mid.csv", midline_points(mesh, points), LANDMARK_NAMES)
    line = refusal(annotate(path, mesh, tmp_path / "o.json", "--left-right", left_right),
                   tmp_path / "o.json")
    assert f"{path}: " in line and "lie in one plane" in line and "midline" in line, line


def test_register_refuses_midline_landmarks(scans, tmp_path):
    """A hand-made landmark JSON that annotate-import never saw."""
    mesh, points = scans["face01"]
    good = tmp_path / "good.json"
    assert annotate(csv_file(tmp_path / "g.csv", points), mesh, good).returncode == 0
    bad = tmp_path / "mid.json"
    bad.write_text(json.dumps({"names": list(LANDMARK_NAMES),
                               "points": midline_points(mesh, points).tolist()}))
    res = run_in_process("register", mesh, good, mesh, bad, "-o", tmp_path / "r.ply")
    lines = res.stderr.strip().splitlines()
    assert res.returncode != 0 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert "the scan's landmarks" in lines[0] and "lie in one plane" in lines[0], lines[0]
    assert not (tmp_path / "r.ply").exists()


def test_register_refuses_landmarks_turned_off_the_face(scans, tmp_path):
    """face01's landmarks turned 45° in the face's plane and snapped back onto it: every
    landmark check passes and the warp folds nothing, but it leaves the template off the
    scan: register says so in one line naming the scan's landmark file, and writes nothing."""
    from facecli.formats.mesh import read_mesh
    from facecli.geometry.closest import closest_points

    mesh, points = scans["face01"]
    good = tmp_path / "good.json"
    assert annotate(csv_file(tmp_path / "g.csv", points), mesh, good).returncode == 0
    P = np.array(json.loads(good.read_text())["points"])
    right, up, forward, _, centre = an.face_frame(P)
    a = np.radians(45.0)
    R = (np.cos(a) * np.eye(3) + np.sin(a) * (np.outer(up, right) - np.outer(right, up))
         + (1 - np.cos(a)) * np.outer(forward, forward))
    M = read_mesh(mesh, no_texture=True)
    turned = closest_points(M.vertices, M.faces, centre + (P - centre) @ R.T)[2]
    bad = tmp_path / "turned.json"
    bad.write_text(json.dumps({"names": list(LANDMARK_NAMES), "points": turned.tolist()}))
    res = run_in_process("register", mesh, good, mesh, bad, "-o", tmp_path / "r.ply")
    lines = res.stderr.strip().splitlines()
    assert res.returncode != 0 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0].startswith(f"facecli register: error: {bad}: the warp through the landmarks "
                               "leaves the template "), lines[0]
    assert not (tmp_path / "r.ply").exists()
    assert run_in_process("register", mesh, good, mesh, good, "-o", tmp_path / "ok.ply").returncode == 0


@pytest.fixture(scope="module")
def plane(tmp_path_factory, scans):
    """A textured flat plane (200 × 240 mm, 2 mm grid) cleaned, and face-sized landmarks on it
    (face01's, flattened into the plane z = 0)."""
    from facecli.formats.images import write_image
    from facecli.formats.mesh import Mesh, write_ply

    d = tmp_path_factory.mktemp("plane")
    u, v = np.meshgrid(np.linspace(0, 1, 101), np.linspace(0, 1, 121))
    V = np.c_[(u.ravel() - 0.5) * 200, (v.ravel() - 0.6) * 240, np.zeros(u.size)]
    i = np.arange(u.size).reshape(u.shape)
    a, b, c, e = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, e], np.c_[a, e, c]]
    write_ply(d / "plane.ply", Mesh(V, F, np.c_[u.ravel(), v.ravel()]), texture_name="plane.png")
    yy, xx = np.mgrid[0:64, 0:64] / 64.0
    write_image(d / "plane.png", np.dstack([xx, yy, 0.5 + 0 * xx]))
    res = run_in_process("clean", d / "plane.ply", "-o", d / "clean.ply", "-q")
    assert res.returncode == 0, res.stderr
    P = scans["face01"][1]
    right, up, forward, _, centre = an.face_frame(P)
    flat = np.c_[(P - centre) @ right, (P - centre) @ up, np.zeros(9)]
    return d / "clean.ply", flat


def test_face_sized_landmarks_on_a_flat_plane_are_refused(plane, tmp_path):
    mesh, flat = plane
    path = csv_file(tmp_path / "p.csv", flat, LANDMARK_NAMES)
    line = refusal(annotate(path, mesh, tmp_path / "o.json"), tmp_path / "o.json")
    assert f"{path}: " in line and "lie in one plane" in line and "flat surface" in line, line


def test_a_nose_tip_off_the_plane_is_refused_once_snapped_onto_it(plane, tmp_path):
    """The file's points stand out of a plane (the nose tip 9 mm in front), but the surface
    does not: the check on the snapped points refuses them."""
    mesh, flat = plane
    P = flat.copy()
    P[3, 2] = 9.0
    assert an.face_problems(P) == []  # as the file has them
    path = csv_file(tmp_path / "p.csv", P, LANDMARK_NAMES)
    line = refusal(annotate(path, mesh, tmp_path / "o.json"), tmp_path / "o.json")
    assert f"{path}: not a face's landmarks: " in line and "plane" in line, line


def test_a_nose_tip_flush_with_the_eyes_and_mouth_is_refused():
    """The nose tip moved back into the plane of the eye and mouth corners (the set as a
    whole still stands out of a plane: the outer eye corners lie back)."""
    for f in real_landmark_files():
        P = read_landmarks(f)
        _, _, forward, _, centre = an.face_frame(P)
        P[3] -= ((P[3] - centre) @ forward) * forward
        with pytest.raises(LandmarkError, match="nose_tip stands only 0.0 mm out of the plane "
                                                "of the eye and mouth corners"):
            an.check_landmarks(P, "ignore")


def test_a_face_without_left_right_spread_is_refused():
    """Squeezed left to right to 15 % of its width: not coplanar, but no face's eyes are so
    close together."""
    for f in real_landmark_files():
        P = read_landmarks(f)
        right, _, _, _, centre = an.face_frame(P)
        P = P - 0.85 * np.outer((P - centre) @ right, right)
        with pytest.raises(LandmarkError, match="not a face's landmarks: the outer eye corners "
                                                "are [0-9.]+ mm apart left to right"):
            an.check_landmarks(P, "ignore")


# ------------------------------------------------------------------- the same through make

@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    """A simulated dataset of three small scans (face01 the template)."""
    data = tmp_path_factory.mktemp("annot_make") / "data"
    res = run_in_process("simulate", data, "--scans", 3, "--vertices", 2000, "--texture-size", "64x32",
                  "--seed", 5, "-q")
    assert res.returncode == 0, res.stderr
    return data


def make_all_failing(data, out, *extra):
    """`make -j2 all` that must fail: (its stderr, the lines naming facecli errors)."""
    import subprocess

    from make_support import make_env

    res = subprocess.run(["make", "-j2", "all", f"DATA={data}", f"OUT={out}", *extra], cwd=ROOT,
                         env=make_env(), capture_output=True, text=True)
    assert res.returncode != 0, res.stdout[-2000:]
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    return res.stderr, [ln for ln in res.stderr.splitlines() if ": error: " in ln]


MISTAKES = {
    # the file: nose_tip and nose_bridge swapped, header-less
    "swapped": (lambda P: (exchanged(P, "nose_tip", "nose_bridge"), None),
                "nose_tip and nose_bridge are swapped ("),
    "mirrored": (lambda P: (P, MIRROR), "left and right are swapped: "),
    "centimetres": (lambda P: (P / 10.0, LANDMARK_NAMES), "the file looks like centimetres"),
}


@pytest.mark.build
@pytest.mark.parametrize("mistake", list(MISTAKES))
def test_make_all_stops_at_a_landmark_file_with_the_mistake_named(small_dataset, tmp_path, mistake):
    import shutil

    data, out = tmp_path / "data", tmp_path / "out"
    shutil.copytree(small_dataset, data)
    pp = data / "landmarks/face02.pp"
    points, names = MISTAKES[mistake][0](read_landmarks(pp))
    pp.unlink()
    bad = csv_file(data / "landmarks/face02.csv", points, names)
    stderr, errors = make_all_failing(data, out)
    assert len(errors) == 1, stderr[-2000:]
    line = errors[0]
    assert line.startswith(f"facecli annotate-import: error: {bad}: "), line
    assert MISTAKES[mistake][1] in line, line
    assert ("--left-right swap" in line) == (mistake == "mirrored"), line
    assert not (out / "landmarks/face02.json").exists()
    assert not (out / "model.npz").exists()


@pytest.mark.build
def test_make_all_with_left_right_swap_on_right_files_says_they_were_right(small_dataset,
                                                                          tmp_path):
    """ANNOTATE_OPTS applies to every file: on files that label left and right as facecli
    does, the advice is to drop the option, never to swap."""
    out = tmp_path / "out"
    stderr, errors = make_all_failing(small_dataset, out, "ANNOTATE_OPTS=--left-right swap")
    assert errors, stderr[-2000:]
    for line in errors:
        assert line.startswith(f"facecli annotate-import: error: {small_dataset}/landmarks/"), line
        assert "already labels left and right" in line and "--left-right swap" not in line, line
    assert not list((out / "landmarks").glob("*.json"))
