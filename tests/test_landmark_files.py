"""Landmark files as people write them (issue 11 item 6): names in any case and spacing, 3D
Slicer's default labels and NAME.mrk.json, extra landmarks, and RAS files with a hint that says
how to fix them. Readers on small files; the RAS hints through `facecli annotate-import` on a
cleaned sample_data scan."""

import json

import numpy as np
import pytest

from facecli.errors import LandmarkError
from facecli.formats.landmarks import LANDMARK_NAMES, load_landmarks, name_key, read_landmarks, write_pp

from conftest import SAMPLE, run_in_process

RNG = np.random.default_rng(7)
POINTS = RNG.normal(0, 40, (9, 3)).round(4)
RAS = np.array([-1.0, -1.0, 1.0])

TITLE_CASE = ["Chin", "Mouth Left", "mouth-right", "NOSE_TIP", "Left Eye Left", "left eye-right",
              "Nose  Bridge", "RightEyeLeft", " right_eye_RIGHT "]


def csv_file(path, names, points):
    rows = [f"{n},{p[0]},{p[1]},{p[2]}" for n, p in zip(names, points)]
    path.write_text("name,x,y,z\n" + "\n".join(rows) + "\n")
    return path


def fcsv_file(path, names, points, system="LPS"):
    head = "# Markups fiducial file version = 4.11\n"
    if system is not None:
        head += f"# CoordinateSystem = {system}\n"
    head += "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
    rows = [f"vtkMRMLMarkupsFiducialNode_{i},{p[0]},{p[1]},{p[2]},0,0,0,1,1,1,0,{n},,"
            for i, (n, p) in enumerate(zip(names, points))]
    path.write_text(head + "\n".join(rows) + "\n")
    return path


def markups_file(path, names, points, system="LPS", extra_points=()):
    cps = [{"id": str(i + 1), "label": n, "position": list(map(float, p)),
            "positionStatus": "defined"} for i, (n, p) in enumerate(zip(names, points))]
    cps += list(extra_points)
    markup = {"type": "Fiducial", "coordinateUnits": "mm", "controlPoints": cps}
    if system is not None:
        markup["coordinateSystem"] = system
    path.write_text(json.dumps({"@schema": "https://raw.githubusercontent.com/slicer/slicer/"
                                "master/Modules/Loadable/Markups/Resources/Schema/"
                                "markups-schema-v1.0.3.json#", "markups": [markup]}))
    return path


# ------------------------------------------------------------------------------------- names

def test_name_key_ignores_case_spaces_hyphens_and_underscores():
    assert {name_key(n) for n in TITLE_CASE} == {name_key(n) for n in LANDMARK_NAMES}
    assert name_key("Mouth Left") == name_key("mouth_left") != name_key("mouth_right")


def test_names_in_any_case_and_spacing_are_matched_in_any_order(tmp_path):
    order = RNG.permutation(9)
    path = csv_file(tmp_path / "a.csv", [TITLE_CASE[i] for i in order], POINTS[order])
    assert np.array_equal(read_landmarks(path), POINTS)
    write_pp(tmp_path / "a.pp", [TITLE_CASE[i] for i in order], POINTS[order])
    assert np.allclose(read_landmarks(tmp_path / "a.pp"), POINTS, atol=1e-6)


def test_two_spellings_of_one_name_are_a_duplicate(tmp_path):
    names = list(LANDMARK_NAMES[:8]) + ["Chin"]
    with pytest.raises(LandmarkError, match="duplicate landmark 'chin' \\('chin' and 'Chin'\\)"):
        read_landmarks(csv_file(tmp_path / "a.csv", names, POINTS))


@pytest.mark.parametrize("labels", [[f"F-{i}" for i in range(1, 10)], [f"F_{i}" for i in range(1, 10)],
                                    [f"F{i}" for i in range(1, 10)], [str(i) for i in range(9)],
                                    [f"L-{i}" for i in range(1, 10)]])
def test_numbered_default_labels_are_read_in_order(tmp_path, labels):
    for path in (fcsv_file(tmp_path / "a.fcsv", labels, POINTS),
                 markups_file(tmp_path / "a.mrk.json", labels, POINTS),
                 csv_file(tmp_path / "a.csv", labels, POINTS)):
        got = load_landmarks(path)
        assert np.array_equal(got.points, POINTS), path.name
        assert got.notes == (), path.name


def test_numbered_labels_out_of_order_are_read_in_file_order_with_a_note(tmp_path):
    labels = [f"F-{i}" for i in (1, 2, 3, 5, 4, 6, 7, 8, 9)]
    got = load_landmarks(fcsv_file(tmp_path / "a.fcsv", labels, POINTS))
    assert np.array_equal(got.points, POINTS)
    assert len(got.notes) == 1 and "not in increasing order" in got.notes[0]


def test_ten_numbered_labels_are_refused(tmp_path):
    with pytest.raises(LandmarkError, match="10 landmarks, want 9"):
        read_landmarks(fcsv_file(tmp_path / "a.fcsv", [f"F-{i}" for i in range(1, 11)],
                                 np.r_[POINTS, POINTS[:1]]))


# ------------------------------------------------------------------------- extra landmarks

def test_nine_named_landmarks_plus_others_use_the_nine_and_note_the_rest(tmp_path):
    names = ["Ear Left", *TITLE_CASE[:4], "F-10", *TITLE_CASE[4:], ""]
    points = np.r_[[[1.0, 2.0, 3.0]], POINTS[:4], [[4.0, 5.0, 6.0]], POINTS[4:], [[7.0, 8.0, 9.0]]]
    got = load_landmarks(csv_file(tmp_path / "a.csv", names, points))
    assert np.array_equal(got.points, POINTS)
    assert len(got.notes) == 1
    assert "3 landmarks besides the nine left out" in got.notes[0]
    assert "'Ear Left'" in got.notes[0] and "'F-10'" in got.notes[0]
    assert np.array_equal(read_landmarks(tmp_path / "a.csv"), POINTS)  # the old API: points


def test_an_unknown_name_with_a_landmark_missing_names_both(tmp_path):
    names = list(LANDMARK_NAMES[:8]) + ["nose"]
    with pytest.raises(LandmarkError, match="unknown landmark name 'nose' and missing landmark "
                                            "'right_eye_right'"):
        read_landmarks(csv_file(tmp_path / "a.csv", names, POINTS))


# ----------------------------------------------------------------------------- 3D Slicer

@pytest.mark.parametrize("system, stored", [("LPS", POINTS), ("RAS", POINTS * RAS), (None, POINTS)])
def test_mrk_json_is_read_as_slicer_markups(tmp_path, system, stored):
    got = load_landmarks(markups_file(tmp_path / "face01.mrk.json", TITLE_CASE, stored, system))
    assert np.allclose(got.points, POINTS, atol=0)
    assert got.coordinate_system == (system or "LPS")


def test_mrk_json_leaves_out_points_not_yet_placed(tmp_path):
    unplaced = {"id": "10", "label": "F-10", "position": [0.0, 0.0, 0.0],
                "positionStatus": "undefined"}
    got = load_landmarks(markups_file(tmp_path / "a.mrk.json", TITLE_CASE, POINTS,
                                      extra_points=[unplaced]))
    assert np.array_equal(got.points, POINTS) and got.notes == ()


def test_mrk_json_that_is_not_markups_is_refused_as_such(tmp_path):
    (tmp_path / "a.mrk.json").write_text(json.dumps({"names": list(LANDMARK_NAMES),
                                                     "points": POINTS.tolist()}))
    with pytest.raises(LandmarkError, match="not a 3D Slicer markups file"):
        read_landmarks(tmp_path / "a.mrk.json")


# ------------------------------------------------------------- RAS hints, through the CLI

@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    """sample_data's face01 cleaned, and its landmarks (9, 3) as the .pp gives them."""
    if not (SAMPLE / "scans").is_dir():
        pytest.skip("sample_data is missing")
    d = tmp_path_factory.mktemp("lmfiles")
    res = run_in_process("clean", SAMPLE / "scans/face01.ply", "-o", d / "face01.ply", "-q")
    assert res.returncode == 0, res.stderr
    return d / "face01.ply", read_landmarks(SAMPLE / "landmarks/face01.pp")


def annotate(path, mesh, out):
    return run_in_process("annotate-import", path, "--mesh", mesh, "-o", out)


def refused(res):
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 4 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]


def test_slicer_files_with_default_labels_and_title_case_import(scan, tmp_path):
    mesh, points = scan
    res = annotate(SAMPLE / "landmarks/face01.pp", mesh, tmp_path / "pp.json")
    assert res.returncode == 0, res.stderr
    want = json.loads((tmp_path / "pp.json").read_text())["points"]
    for path in (fcsv_file(tmp_path / "face01.fcsv", [f"F-{i}" for i in range(1, 10)], points),
                 markups_file(tmp_path / "face01.mrk.json", TITLE_CASE, points * RAS, "RAS"),
                 csv_file(tmp_path / "face01.csv", [*TITLE_CASE, "Ear Left"],
                          np.r_[points, [[0.0, 0.0, 0.0]]])):
        res = annotate(path, mesh, tmp_path / "out.json")
        assert res.returncode == 0, res.stderr
        got = json.loads((tmp_path / "out.json").read_text())["points"]
        assert np.abs(np.subtract(got, want)).max() < 1e-5, path.name


@pytest.mark.parametrize("file, fix", [
    # an old Slicer's RAS file whose points are in fact in the mesh's (LPS) frame
    (lambda d, p: fcsv_file(d / "a.fcsv", LANDMARK_NAMES, p, "RAS"),
     "the header says RAS but the points are LPS coordinates: change its line "
     "`# CoordinateSystem = RAS` to `# CoordinateSystem = LPS`"),
    (lambda d, p: fcsv_file(d / "a.fcsv", LANDMARK_NAMES, p, "0"),
     "change its line `# CoordinateSystem = 0` to `# CoordinateSystem = LPS`"),
    (lambda d, p: fcsv_file(d / "a.fcsv", LANDMARK_NAMES, p, None),
     "add the header line `# CoordinateSystem = LPS`"),
    # points in RAS under an LPS header
    (lambda d, p: fcsv_file(d / "a.fcsv", LANDMARK_NAMES, p * RAS, "LPS"),
     "the header says LPS but the points are RAS coordinates: change its line "
     "`# CoordinateSystem = LPS` to `# CoordinateSystem = RAS`"),
    (lambda d, p: markups_file(d / "a.mrk.json", LANDMARK_NAMES, p * RAS, "LPS"),
     'the file says "coordinateSystem": "LPS" but the points are RAS coordinates: change it to '
     '"coordinateSystem": "RAS"'),
    (lambda d, p: markups_file(d / "a.mrk.json", LANDMARK_NAMES, p, "RAS"),
     'change it to "coordinateSystem": "LPS"'),
    (lambda d, p: csv_file(d / "a.csv", LANDMARK_NAMES, p * RAS),
     "the points look like 3D Slicer RAS coordinates while the mesh file's frame is LPS: negate "
     "their x and y in the file (or export them from Slicer in LPS)"),
])
def test_points_that_fit_after_negating_x_and_y_say_how_to_fix_the_file(scan, tmp_path, file, fix):
    """The exact fix through what annotate-import calls (load_landmarks → import_landmarks)."""
    from facecli.formats.mesh import read_mesh
    from facecli.stages.annotate import import_landmarks

    mesh, points = scan
    lf = load_landmarks(file(tmp_path, points))
    with pytest.raises(LandmarkError) as e:
        import_landmarks(lf.points, read_mesh(mesh, no_texture=True), frame_fix=lf.frame_fix)
    assert str(e.value).startswith("landmarks farther than 10 mm from the mesh surface: ")
    assert "with x and y negated all nine lie within" in str(e.value)
    assert str(e.value).endswith(fix), str(e.value)


def test_an_old_ras_fcsv_is_refused_with_the_ras_hint_by_annotate_import(scan, tmp_path):
    mesh, points = scan
    path = fcsv_file(tmp_path / "a.fcsv", LANDMARK_NAMES, points, "RAS")
    line = refused(annotate(path, mesh, tmp_path / "out.json"))
    assert line.startswith(f"facecli annotate-import: error: {path}: landmarks farther than "), line
    assert "with x and y negated all nine lie within" in line, line
    assert line.endswith("change its line `# CoordinateSystem = RAS` to "
                         "`# CoordinateSystem = LPS`"), line
    assert not (tmp_path / "out.json").exists()


def test_annotate_import_gives_the_exact_fix_for_the_file(scan, tmp_path):
    mesh, points = scan
    path = fcsv_file(tmp_path / "a.fcsv", LANDMARK_NAMES, points, "RAS")
    line = refused(annotate(path, mesh, tmp_path / "out.json"))
    assert line.endswith("change its line `# CoordinateSystem = RAS` to "
                         "`# CoordinateSystem = LPS`"), line


def test_far_points_that_do_not_fit_negated_get_no_ras_hint(scan, tmp_path):
    mesh, points = scan
    path = csv_file(tmp_path / "a.csv", LANDMARK_NAMES, points + [0.0, 0.0, 40.0])
    line = refused(annotate(path, mesh, tmp_path / "out.json"))
    assert "landmarks farther than 10 mm" in line and "negated" not in line, line


def test_annotate_import_warns_about_the_landmarks_it_leaves_out(scan, tmp_path):
    mesh, points = scan
    path = csv_file(tmp_path / "a.csv", [*LANDMARK_NAMES, "ear_left"], np.r_[points, [[0.0, 0, 0]]])
    res = annotate(path, mesh, tmp_path / "out.json")
    assert res.returncode == 0, res.stderr
    assert f"warning: {path}: 1 landmark besides the nine left out: 'ear_left'" in res.stderr



def test_canonical_json_triangles_follow_the_names_as_the_points_do(tmp_path):
    """triangle, barycentric and uv stay with their landmark however its name is written."""
    from facecli.formats.landmarks import read_landmarks_json

    tri, bary = np.arange(9) * 10, RNG.dirichlet(np.ones(3), 9)
    uv = RNG.uniform(0, 1, (9, 2))
    order = RNG.permutation(9)
    (tmp_path / "l.json").write_text(json.dumps({
        "names": [TITLE_CASE[i] for i in order], "points": POINTS[order].tolist(),
        "triangle": tri[order].tolist(), "barycentric": bary[order].tolist(),
        "uv": uv[order].tolist()}))
    got = read_landmarks_json(tmp_path / "l.json")
    assert np.array_equal(got["points"], POINTS) and np.array_equal(got["triangle"], tri)
    assert np.array_equal(got["barycentric"], bary) and np.array_equal(got["uv"], uv)


def test_imported_landmarks_say_they_are_manual(scan, tmp_path):
    """The contract: imported files say "source": "manual" (landmark-auto's say "auto")."""
    mesh, points = scan
    res = annotate(csv_file(tmp_path / "a.csv", LANDMARK_NAMES, points), mesh, tmp_path / "o.json")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "o.json").read_text())
    assert doc["source"] == "manual" and "confidence" not in doc


SECRET = "hunter2-SECRET"
CONTENT = {  # files that are not landmark files, holding text no message may quote
    "a.csv": f"user,password,token\nalice,{SECRET},x\n",
    "b.csv": f"1,2,{SECRET}\n" * 9,
    "c.csv": "name,x,y,z\n" + "".join(f"{n},1,2,{SECRET}\n" for n in LANDMARK_NAMES),
    "d.pp": f"<{SECRET}><point x='1' y='2' z='3'/></{SECRET}>",
    "e.pp": f"<PickedPoints><point x='{SECRET}' y='2' z='3' name='chin'/></PickedPoints>",
    "f.mrk.json": json.dumps({"markups": [{"type": "Fiducial", "controlPoints": [
        {"label": "chin", "position": [SECRET, 1, 2]}]}]}),
    "g.json": json.dumps({"names": [f"aws_secret_access_key = {SECRET}/abcdefghijklmnopqrst"]
                          + list(LANDMARK_NAMES[1:]), "points": [[1, 2, 3]] * 9}),
    "h.fcsv": f"# CoordinateSystem = LPS\n{SECRET},{SECRET},{SECRET},{SECRET}\n",
}


@pytest.mark.parametrize("name", sorted(CONTENT))
def test_messages_never_quote_what_a_file_holds(tmp_path, name):
    """Issue 25 §4.4: whatever file a landmark path names (a symlink to a key, a password
    list), annotate-import's one line says what is wrong and where (row, point), never the
    file's text; a label that looks like a landmark name is still quoted."""
    path = tmp_path / name
    path.write_text(CONTENT[name])
    res = annotate(path, tmp_path / "mesh.ply", tmp_path / "out.json")
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 4 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert str(path) in lines[0] and SECRET not in lines[0], lines[0]
    assert not (tmp_path / "out.json").exists()
