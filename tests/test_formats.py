"""Readers and writers: PLY, OBJ+MTL, landmark files, images, NPZ archives."""

import json

import numpy as np
import pytest

from facecli.errors import InputError, LandmarkError, LimitError
from facecli.formats.archive import load_npz, save_npz
from facecli.formats.images import linear_to_srgb, read_image, srgb_to_linear, write_image
from facecli.formats.landmarks import LANDMARK_NAMES, read_landmarks, write_pp
from facecli.formats.mesh import Mesh, read_mesh, write_ply

from conftest import MESHMONK, SIMPOP, curved_patch

POINTS = np.arange(27, dtype=float).reshape(9, 3) * 1.5


def ascii_ply(V, F, uv=None, extra_header=""):
    head = ["ply", "format ascii 1.0", extra_header, f"element vertex {len(V)}",
            "property float x", "property float y", "property float z"]
    if uv is not None:
        head += ["property float s", "property float t"]
    head += [f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    rows = [" ".join(map(str, list(v) + (list(uv[i]) if uv is not None else []))) for i, v in enumerate(V)]
    rows += [" ".join(map(str, [len(f), *f])) for f in F]
    return "\n".join(h for h in head if h) + "\n" + "\n".join(rows) + "\n"


def test_ply_roundtrip_keeps_nan_uv_and_props(tmp_path):
    V, F, uv = curved_patch(10, 8)
    uv[3] = np.nan
    valid = (np.arange(len(V)) % 2).astype(float)
    write_ply(tmp_path / "a.ply", Mesh(V, F, uv, props={"valid": valid}), texture_name="a.png")
    (tmp_path / "a.png").write_bytes(b"")
    m = read_mesh(tmp_path / "a.ply")
    assert np.array_equal(m.vertices, V) and np.array_equal(m.faces, F)
    assert np.isnan(m.uv[3]).all() and np.allclose(m.uv[4:], uv[4:])
    assert np.array_equal(m.props["valid"], valid)
    assert m.texture == (tmp_path / "a.png").resolve()


def test_ascii_ply_quads_are_fan_triangulated_and_s_t_are_uv(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]], float)
    F = [[0, 1, 2, 3], [1, 4, 2]]
    p = tmp_path / "q.ply"
    p.write_text(ascii_ply(V, F, uv=np.full((5, 2), 0.5)))
    m = read_mesh(p)
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2]]
    assert np.allclose(m.uv, 0.5)


def test_big_endian_binary_ply_reads_the_same_mesh(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], ">f4")
    head = (b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty float x\n"
            b"property float y\nproperty float z\nelement face 1\n"
            b"property list uchar int vertex_indices\nend_header\n")
    face = np.array([3], ">u1").tobytes() + np.array([0, 1, 2], ">i4").tobytes()
    (tmp_path / "b.ply").write_bytes(head + V.tobytes() + face)
    m = read_mesh(tmp_path / "b.ply")
    assert np.allclose(m.vertices, V) and m.faces.tolist() == [[0, 1, 2]]


@pytest.mark.parametrize("body, message", [
    (b"not a ply at all", "malformed PLY"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     b"property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
     b"0 0 0\n1 0 0\n0 1 0\n", "no faces"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
     b"0 0 0\n1 0 nan\n0 1 0\n3 0 1 2\n", "NaN or infinite"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
     b"0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "out of range"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
     b"property float y\nproperty float z\nend_header\n" + b"\0" * 50, "truncated"),
])
def test_broken_ply_is_an_input_error(tmp_path, body, message):
    p = tmp_path / "bad.ply"
    p.write_bytes(body)
    with pytest.raises(InputError, match=message):
        read_mesh(p)


def test_vertex_limit_is_a_limit_error_naming_its_option(tmp_path):
    V, F, uv = curved_patch(10, 8)
    write_ply(tmp_path / "a.ply", Mesh(V, F))
    (tmp_path / "a.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in V) +
                                    "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in F))
    for name in ("a.ply", "a.obj"):
        with pytest.raises(LimitError, match=r"80 vertices exceed the limit of 79 .*--max-vertices"):
            read_mesh(tmp_path / name, max_vertices=79)
        assert len(read_mesh(tmp_path / name, max_vertices=80).vertices) == 80


def test_obj_faces_without_vt_keep_missing_texture_coordinates(tmp_path):
    (tmp_path / "s.mtl").write_text("newmtl tex\nmap_Kd s.png\nnewmtl plain\nKd 1 1 1\n")
    (tmp_path / "s.png").write_bytes(b"")
    (tmp_path / "s.obj").write_text(
        "mtllib s.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 2 2 0\n"
        "vt 0.1 0.2\nvt 0.3 0.4\nvt 0.5 0.6\nvt 0.7 0.8\n"
        "usemtl tex\nf 1/1 2/2 3/3\nf 2/2 4/4 3/3\nusemtl plain\nf 4 5 3\n")
    m = read_mesh(tmp_path / "s.obj")
    assert m.faces.tolist() == [[0, 1, 2], [1, 3, 2], [3, 4, 2]]
    assert np.allclose(m.uv[:4], [[0.1, 0.2], [0.3, 0.4], [0.5, 0.6], [0.7, 0.8]])
    assert np.isnan(m.uv[4]).all()
    assert m.texture == (tmp_path / "s.png").resolve()


def test_texture_path_may_not_leave_the_scan_folder(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "secret.png").write_bytes(b"")
    V, F, uv = curved_patch(10, 8)
    write_ply(tmp_path / "sub" / "a.ply", Mesh(V, F, uv), texture_name="../secret.png")
    with pytest.raises(InputError, match="leaves the scan's folder"):
        read_mesh(tmp_path / "sub" / "a.ply")
    assert read_mesh(tmp_path / "sub" / "a.ply", allow_outside=True).texture is not None


def test_missing_texture_is_an_error_unless_no_texture(tmp_path):
    V, F, uv = curved_patch(10, 8)
    write_ply(tmp_path / "a.ply", Mesh(V, F, uv), texture_name="gone.png")
    with pytest.raises(InputError, match="not found"):
        read_mesh(tmp_path / "a.ply")
    assert read_mesh(tmp_path / "a.ply", no_texture=True).texture is None


@pytest.mark.skipif(not SIMPOP.is_dir(), reason="simpop_dev not here")
def test_simpop_obj_and_ply_missing_uv_match_ground_truth():
    for name in ("simpop01.obj", "simpop02.ply"):
        m = read_mesh(SIMPOP / "scans" / name)
        gt = np.load(SIMPOP / "gt" / f"{name[:-4]}_gt.npz")
        missing = np.isnan(m.uv[:, 0])
        assert (missing | ~gt["missing_uv"]).all()  # every truly missing one is missing
        assert missing.mean() - gt["missing_uv"].mean() < 0.03  # (plus a few outside [0, 1])


@pytest.mark.skipif(not MESHMONK.is_dir(), reason="meshmonk_reference not here")
def test_meshmonk_obj_reads_without_texture():
    m = read_mesh(MESHMONK / "DemoFace_10K.obj")
    assert m.vertices.shape == (10000, 3) and m.uv is None and m.texture is None


# ------------------------------------------------------------------------------- landmarks

def test_pp_roundtrip_and_name_matching(tmp_path):
    order = list(reversed(LANDMARK_NAMES))
    write_pp(tmp_path / "a.pp", order, POINTS[::-1])
    assert np.allclose(read_landmarks(tmp_path / "a.pp"), POINTS)


def test_pp_default_numeric_names_are_read_in_order(tmp_path):
    write_pp(tmp_path / "a.pp", [str(i) for i in range(9)], POINTS)
    assert np.allclose(read_landmarks(tmp_path / "a.pp"), POINTS)


def test_pp_refuses_entity_expansion(tmp_path):
    (tmp_path / "bomb.pp").write_text(
        '<?xml version="1.0"?><!DOCTYPE PickedPoints [<!ENTITY a "aaaaaaaaaa">'
        '<!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;">]><PickedPoints><point name="&b;" x="0" y="0" z="0"/>'
        '</PickedPoints>')
    with pytest.raises(LandmarkError, match="malformed"):
        read_landmarks(tmp_path / "bomb.pp")


def test_csv_named_rows_by_name_and_unnamed_rows_in_canonical_order(tmp_path):
    rows = "\n".join(f"{n},{p[0]},{p[1]},{p[2]}" for n, p in zip(LANDMARK_NAMES, POINTS))
    (tmp_path / "a.csv").write_text("name,x,y,z\n" + rows)
    (tmp_path / "b.csv").write_text("\n".join(f"{p[0]},{p[1]},{p[2]}" for p in POINTS))
    assert np.allclose(read_landmarks(tmp_path / "a.csv"), POINTS)
    assert np.allclose(read_landmarks(tmp_path / "b.csv"), POINTS)


def test_facecli_scalismo_and_slicer_json_give_the_same_points(tmp_path):
    (tmp_path / "f.json").write_text(json.dumps({"names": list(LANDMARK_NAMES), "points": POINTS.tolist()}))
    (tmp_path / "s.json").write_text(json.dumps(
        [{"id": n, "coordinates": p.tolist()} for n, p in zip(LANDMARK_NAMES, POINTS)]))
    (tmp_path / "m.json").write_text(json.dumps({"markups": [{"coordinateSystem": "RAS", "controlPoints": [
        {"label": n, "position": (p * [-1, -1, 1]).tolist()} for n, p in zip(LANDMARK_NAMES, POINTS)]}]}))
    for f in ("f", "s", "m"):
        assert np.allclose(read_landmarks(tmp_path / f"{f}.json"), POINTS), f


def test_fcsv_lps_is_read_as_is_and_ras_negates_x_and_y(tmp_path):
    rows = "\n".join(f"vtkMRMLMarkupsFiducialNode_{i},{p[0]},{p[1]},{p[2]},0,0,0,1,1,1,0,{n},,"
                     for i, (n, p) in enumerate(zip(LANDMARK_NAMES, POINTS)))
    head = "# Markups fiducial file version = 4.11\n# CoordinateSystem = {}\n" \
           "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
    (tmp_path / "l.fcsv").write_text(head.format("LPS") + rows)
    (tmp_path / "r.fcsv").write_text(head.format("RAS") + rows)
    assert np.allclose(read_landmarks(tmp_path / "l.fcsv"), POINTS)
    assert np.allclose(read_landmarks(tmp_path / "r.fcsv"), POINTS * [-1, -1, 1])


@pytest.mark.parametrize("text, message", [
    ("name,x,y,z\nchin,0,0,0\n", "missing landmark 'mouth_left'"),
    ("0,0,0\n1,1,1\n", "2 landmarks, want 9"),
    ("name,x,y,z\n" + "\n".join(f"{n},1,2,3" for n in LANDMARK_NAMES[:8]) + "\nnose,1,2,3\n", "unknown landmark name 'nose'"),
    ("name,x,y,z\n" + "\n".join(f"{n},1,2,3" for n in LANDMARK_NAMES[:8]) + "\nchin,1,2,3\n", "duplicate landmark 'chin'"),
    ("name,x,y,z\n" + "\n".join(f"{n},1,2,3" for n in LANDMARK_NAMES[:8]) + "\n", "missing landmark 'right_eye_right'"),
    ("name,x,y,z\n" + "\n".join(f"{n},1,2,{'nan' if n == 'chin' else 3}" for n in LANDMARK_NAMES), "'chin' has a NaN"),
    ("name,x,y,z\nchin,a,b,c\n", "malformed"),
])
def test_bad_landmark_csv_is_refused_naming_the_problem(tmp_path, text, message):
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(LandmarkError, match=message):
        read_landmarks(tmp_path / "bad.csv")


@pytest.mark.parametrize("name, text", [("a.pp", "<PickedPoints><point x="), ("a.json", "{"),
                                        ("a.json", '{"other": 1}'), ("a.txt", "1,2,3")])
def test_malformed_landmark_file_is_a_landmark_error(tmp_path, name, text):
    (tmp_path / name).write_text(text)
    with pytest.raises(LandmarkError):
        read_landmarks(tmp_path / name)


# ------------------------------------------------------------------------------ images, npz

def test_srgb_encoding_inverts_decoding():
    x = np.linspace(0, 1, 256, dtype=np.float32)
    assert np.abs(linear_to_srgb(srgb_to_linear(x)) - x).max() < 1e-5


def test_exr_with_alpha_and_png_roundtrip(tmp_path):
    rgba = np.random.default_rng(0).random((20, 30, 4)).astype(np.float32)
    write_image(tmp_path / "a.exr", rgba)
    assert np.array_equal(read_image(tmp_path / "a.exr"), rgba)
    write_image(tmp_path / "a.png", rgba[..., :3])
    assert np.abs(read_image(tmp_path / "a.png") - rgba[..., :3]).max() <= 0.5 / 255 + 1e-6


def test_unreadable_image_is_an_input_error(tmp_path):
    (tmp_path / "x.png").write_bytes(b"not an image")
    with pytest.raises(InputError, match="unreadable"):
        read_image(tmp_path / "x.png")


def test_npz_of_another_kind_with_objects_or_junk_is_refused(tmp_path):
    save_npz(tmp_path / "a.npz", "aligned", {"x": np.arange(3)})
    assert load_npz(tmp_path / "a.npz", "aligned")["x"].tolist() == [0, 1, 2]
    with pytest.raises(InputError, match="want 'model'"):
        load_npz(tmp_path / "a.npz", "model")
    np.savez(tmp_path / "o.npz", x=np.array([{"a": 1}], dtype=object))
    with pytest.raises(InputError):
        load_npz(tmp_path / "o.npz", "model")
    (tmp_path / "junk.npz").write_bytes(b"PK junk")
    with pytest.raises(InputError, match="not a readable"):
        load_npz(tmp_path / "junk.npz", "model")
