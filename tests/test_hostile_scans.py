"""Scan files as hostile or unusual writers make them (issue 12's reliability findings on the
readers): OBJ objects with relative indices, several materials and textures, byte-order marks
and Latin-1 comments; PLY headers of scanner comments, Stanford range grids, wide property
types, upper-case suffixes; RGBA textures; non-ASCII names in the C locale. Each test goes
through the command line where a user would meet the problem, and through the library where
the exact result is checked."""

import os
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from facecli.errors import InputError
from facecli.formats.images import compose_atlas, image_size, read_image, write_image
from facecli.formats.mesh import Mesh, read_mesh, write_ply
from facecli.geometry.raster import sample_bilinear

from conftest import ROOT, curved_patch, in_a_full_folder, patch_landmarks, run_in_process

LANDMARK_NAMES = ("chin", "mouth_left", "mouth_right", "nose_tip", "left_eye_left",
                  "left_eye_right", "nose_bridge", "right_eye_left", "right_eye_right")


def one_line_error(res, code, *texts):
    """`res` failed with exit `code` and one stderr line holding every text, no traceback."""
    lines = res.stderr.strip().splitlines()
    assert res.returncode == code, res.stderr
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    for t in texts:
        assert t in lines[0], f"{t!r} not in {lines[0]!r}"


def two_patches():
    """Two disjoint curved patches (50 × 40 vertices each, 200 mm apart) with uv."""
    V, F, uv = curved_patch()
    return [(V, F, uv), (V + [200.0, 0, 0], F, uv)]


def obj_of_objects(parts, relative, materials=None):
    """OBJ text: one `o` per part with its own v/vt block; faces with absolute or relative
    (negative) indices; `usemtl materials[k]` before part k's faces."""
    lines, nv = [], 0
    for k, (V, F, uv) in enumerate(parts):
        lines.append(f"o part{k}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in V]
        lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
        if materials:
            lines.append(f"usemtl {materials[k]}")
        idx = F - len(V) if relative else F + nv + 1
        lines += ["f " + " ".join(f"{i}/{i}" for i in f) for f in idx]
        nv += len(V)
    return "\n".join(lines) + "\n"


def texture(h, w, seed):
    """A smooth random RGB texture (h, w, 3) in [0, 1] (8-bit exact)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    img = np.stack([0.5 + 0.4 * np.sin(6 * xx + rng.uniform(0, 6)),
                    0.5 + 0.4 * np.cos(5 * yy + rng.uniform(0, 6)),
                    rng.uniform(0.1, 0.9) + 0 * xx], axis=2)
    return np.round(img * 255) / 255


# ---------------------------------------------------------------------------------------- OBJ

def test_obj_objects_with_relative_indices_are_read_as_written(tmp_path):
    parts = two_patches()
    (tmp_path / "rel.obj").write_text(obj_of_objects(parts, relative=True))
    (tmp_path / "abs.obj").write_text(obj_of_objects(parts, relative=False))
    rel, ab = read_mesh(tmp_path / "rel.obj"), read_mesh(tmp_path / "abs.obj")
    assert np.array_equal(rel.faces, ab.faces) and np.array_equal(rel.uv, ab.uv)
    assert len(np.unique(rel.faces)) == 2 * len(parts[0][0])  # both objects are referenced
    res = run_in_process("clean", tmp_path / "rel.obj", "-o", tmp_path / "c.ply", "--smooth-steps", "0")
    assert res.returncode == 0, res.stderr
    assert len(read_mesh(tmp_path / "c.ply").vertices) == 2 * len(parts[0][0])


def _two_texture_obj(tmp_path):
    """s.obj: two patches, materials 'left' and 'right' with textures of different sizes."""
    parts = [(V, F, 0.05 + 0.9 * uv) for V, F, uv in two_patches()]  # away from the image edge
    (tmp_path / "s.obj").write_text("mtllib s.mtl\n" + obj_of_objects(parts, False, ["left", "right"]))
    (tmp_path / "s.mtl").write_text("newmtl left\nKd 1 1 1\nmap_Kd left.png\n"
                                    "newmtl right\nmap_Kd -s 1 1 1 right.png\n")
    images = [texture(32, 64, 1), texture(50, 40, 2)]
    write_image(tmp_path / "left.png", images[0])
    write_image(tmp_path / "right.png", images[1])
    return parts, images


def test_obj_with_two_textures_is_never_coloured_from_the_first(tmp_path):
    parts, images = _two_texture_obj(tmp_path)
    out = tmp_path / "out" / "c.ply"
    res = run_in_process("clean", tmp_path / "s.obj", "-o", out, "--smooth-steps", "0")
    if res.returncode != 0:  # refused: one line naming the file and both materials
        one_line_error(res, 3, "s.obj", "'left'", "'right'", "left.png", "right.png")
        assert not out.exists()
        return
    cleaned = read_mesh(out)
    colours = sample_bilinear(read_image(cleaned.texture), cleaned.uv)[0]
    n = len(parts[0][0])
    for k, (_, _, uv) in enumerate(parts):
        want = sample_bilinear(images[k].astype(np.float32), uv)[0]
        assert np.allclose(colours[k * n:(k + 1) * n], want, atol=1 / 255)


def test_atlas_gives_each_corner_its_own_materials_colour(tmp_path):
    parts, images = _two_texture_obj(tmp_path)
    with pytest.raises(InputError, match="2 textures"):
        read_mesh(tmp_path / "s.obj")
    mesh = read_mesh(tmp_path / "s.obj", atlas=True)
    assert mesh.texture is None and mesh.atlas["size"] == (64, 32 + 4 + 50)
    atlas = compose_atlas(mesh.atlas)
    got = sample_bilinear(atlas, mesh.uv)[0]
    n = len(parts[0][0])
    for k, (_, _, uv) in enumerate(parts):
        want = sample_bilinear(images[k].astype(np.float32), uv)[0]
        assert np.allclose(got[k * n:(k + 1) * n], want, atol=1e-5)


def test_obj_with_a_byte_order_mark_keeps_its_texture(tmp_path):
    V, F, uv = curved_patch()
    text = obj_of_objects([(V, F, uv)], relative=False, materials=["skin"])
    (tmp_path / "s.obj").write_bytes(b"\xef\xbb\xbfmtllib s.mtl\n" + text.encode())
    (tmp_path / "s.mtl").write_bytes(b"\xef\xbb\xbfnewmtl skin\nmap_Kd s.png\n")
    write_image(tmp_path / "s.png", texture(32, 64, 3))
    assert read_mesh(tmp_path / "s.obj").texture == (tmp_path / "s.png").resolve()
    res = run_in_process("clean", tmp_path / "s.obj", "-o", tmp_path / "out" / "c.ply")
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "out" / "c.png").read_bytes() == (tmp_path / "s.png").read_bytes()


def test_latin1_comments_in_obj_and_mtl_are_ignored(tmp_path):
    V, F, uv = curved_patch()
    text = obj_of_objects([(V, F, uv)], relative=True, materials=["skin"]).encode()
    write_image(tmp_path / "s.png", texture(32, 64, 3))
    (tmp_path / "plain.obj").write_bytes(b"mtllib s.mtl\n" + text)
    (tmp_path / "s.mtl").write_bytes("# caméra n°2\nnewmtl skin\nmap_Kd s.png\n".encode("latin-1"))
    (tmp_path / "latin.obj").write_bytes("# scanné à Zürich\nmtllib s.mtl\n".encode("latin-1") + text)
    plain, latin = read_mesh(tmp_path / "plain.obj"), read_mesh(tmp_path / "latin.obj")
    assert np.array_equal(plain.vertices, latin.vertices) and np.array_equal(plain.uv, latin.uv)
    assert latin.texture == (tmp_path / "s.png").resolve()
    res = run_in_process("clean", tmp_path / "latin.obj", "-o", tmp_path / "out" / "c.ply")
    assert res.returncode == 0, res.stderr


def test_map_kd_options_and_a_name_with_spaces(tmp_path):
    V, F, uv = curved_patch()
    (tmp_path / "s.obj").write_text("mtllib my scan.mtl\n" + obj_of_objects([(V, F, uv)], False, ["skin"]))
    (tmp_path / "my scan.mtl").write_text("newmtl skin\nmap_Kd -clamp on -s 1 1 1 -bm 0.5 my face.jpg\n")
    write_image(tmp_path / "my face.jpg", texture(32, 64, 7))
    assert read_mesh(tmp_path / "s.obj").texture == (tmp_path / "my face.jpg").resolve()


def test_a_material_file_name_that_is_not_utf8_is_refused_naming_it(tmp_path):
    V, F, uv = curved_patch()
    text = obj_of_objects([(V, F, uv)], relative=False).encode()
    (tmp_path / "s.obj").write_bytes("mtllib matériau.mtl\n".encode("latin-1") + text)
    res = run_in_process("clean", tmp_path / "s.obj", "-o", tmp_path / "c.ply")
    one_line_error(res, 3, "s.obj", "mtllib name on line 1 is not UTF-8")


# ---------------------------------------------------------------------------------------- PLY

def ascii_ply(V, F, uv=None, header=(), between=""):
    """ASCII PLY text; `header` extra header lines before the elements; `between` an element
    (header, body) inserted between vertex and face."""
    head = ["ply", "format ascii 1.0", *header, f"element vertex {len(V)}",
            "property float x", "property float y", "property float z"]
    if uv is not None:
        head += ["property float s", "property float t"]
    rows = [" ".join(f"{x:.6f}" for x in (list(v) + (list(uv[i]) if uv is not None else [])))
            for i, v in enumerate(V)]
    extra_head, extra_body = between if between else ("", "")
    if extra_head:
        head.append(extra_head)
    head += [f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    body = rows + ([extra_body] if extra_body else []) + [" ".join(map(str, [len(f), *f])) for f in F]
    return "\n".join(head) + "\n" + "\n".join(body) + "\n"


def test_ply_with_900_scanner_comment_lines_is_read(tmp_path):
    V, F, uv = curved_patch()
    comments = [f"comment scanner calibration row {i}: " + "0.123456789 " * 6 for i in range(900)]
    text = ascii_ply(V, F, uv, comments)
    assert text.index("end_header") > 70_000
    (tmp_path / "s.ply").write_text(text)
    m = read_mesh(tmp_path / "s.ply")
    assert len(m.comments) == 900 and np.allclose(m.vertices, V, atol=1e-6)
    res = run_in_process("clean", tmp_path / "s.ply", "-o", tmp_path / "c.ply")
    assert res.returncode == 0, res.stderr


def _range_grid(n_vertices, rows=7, cols=9, rng=None):
    """A Stanford range grid: rows × cols cells, each empty or one vertex index."""
    rng = rng or np.random.default_rng(0)
    cells = [[] if rng.random() < 0.4 else [int(rng.integers(n_vertices))] for _ in range(rows * cols)]
    return cells


@pytest.mark.parametrize("binary", [False, True])
def test_stanford_range_grid_element_is_skipped(tmp_path, binary):
    V, F, uv = curved_patch()
    cells = _range_grid(len(V))
    if binary:
        head = ("ply\nformat binary_little_endian 1.0\nobj_info num_cols 9\nobj_info num_rows 7\n"
                f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
                f"element range_grid {len(cells)}\nproperty list uchar int vertex_indices\n"
                f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n")
        grid = b"".join(np.array([len(c)], "u1").tobytes() + np.array(c, "<i4").tobytes()
                        for c in cells)
        face = np.empty(len(F), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
        face["n"], face["i"] = 3, F
        data = head.encode() + V.astype("<f4").tobytes() + grid + face.tobytes()
    else:
        body = "\n".join(" ".join(map(str, [len(c), *c])) for c in cells)
        data = ascii_ply(V, F, between=(f"element range_grid {len(cells)}\n"
                                        "property list uchar int vertex_indices", body)).encode()
    (tmp_path / "s.ply").write_bytes(data)
    m = read_mesh(tmp_path / "s.ply")
    assert np.array_equal(m.faces, F) and np.allclose(m.vertices, V, atol=1e-5)
    res = run_in_process("clean", tmp_path / "s.ply", "-o", tmp_path / "c.ply")
    assert res.returncode == 0, res.stderr


def test_wide_ply_property_types_are_read(tmp_path):
    V, F, uv = curved_patch(10, 8)
    vert = np.empty(len(V), np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("q", "<f2"),
                                      ("label", "<i1"), ("id", "<u8")]))
    vert["x"], vert["y"], vert["z"] = V.T
    vert["q"], vert["label"], vert["id"] = 0.5, -3, 2**40
    face = np.empty(len(F), np.dtype([("n", "u1"), ("i", "<i8", (3,))]))
    face["n"], face["i"] = 3, F
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(V)}\nproperty float64 x\n"
            "property float64 y\nproperty float64 z\nproperty float16 q\nproperty int8 label\n"
            f"property uint64 id\nelement face {len(F)}\nproperty list uint8 int64 vertex_indices\n"
            "end_header\n")
    (tmp_path / "w.ply").write_bytes(head.encode() + vert.tobytes() + face.tobytes())
    m = read_mesh(tmp_path / "w.ply")
    assert np.array_equal(m.vertices, V) and np.array_equal(m.faces, F)
    assert (m.props["q"] == 0.5).all() and (m.props["label"] == -3).all()
    assert (m.props["id"] == 2**40).all()


@pytest.mark.parametrize("name", ["FACE.PLY", "Face.Obj"])
def test_upper_case_suffixes_are_read(tmp_path, name):
    V, F, uv = curved_patch()
    if name.lower().endswith(".ply"):
        write_ply(tmp_path / name, Mesh(V, F, uv))
    else:
        (tmp_path / name).write_text(obj_of_objects([(V, F, uv)], relative=False))
    res = run_in_process("clean", tmp_path / name, "-o", tmp_path / "out" / "c.ply")
    assert res.returncode == 0, res.stderr
    assert len(read_mesh(tmp_path / "out" / "c.ply").vertices) == len(V)


def test_ascii_ply_is_parsed_in_bulk_and_matches_binary(tmp_path):
    """Any whitespace between numbers, CRLF line ends, triangles mixed with quads: the same
    mesh as the binary file, parsed without a Python object per number (peak memory a small
    multiple of the file's size; a token list takes ~10×)."""
    V, F, uv = curved_patch(200, 150)
    V = V.astype(np.float32).astype(np.float64)
    quads = np.c_[F[:100, 0], F[:100, 1], F[:100, 2], F[100:200, 2]]
    polys = [list(q) for q in quads] + [list(f) for f in F[200:]]
    tri = np.r_[np.c_[quads[:, 0], quads[:, 1], quads[:, 2]], np.c_[quads[:, 0], quads[:, 2], quads[:, 3]]]
    want = np.r_[tri.reshape(2, -1, 3).transpose(1, 0, 2).reshape(-1, 3), F[200:]]
    head = ("ply\r\nformat ascii 1.0\r\n" f"element vertex {len(V)}\r\nproperty float x\r\n"
            "property float y\r\nproperty float z\r\nproperty float texture_u\r\n"
            f"property float texture_v\r\nelement face {len(polys)}\r\n"
            "property list uchar int vertex_indices\r\nend_header\r\n")
    rows = [f"{x!r}\t{y!r}  {z!r} {u!r} {v!r}" for (x, y, z), (u, v) in zip(V.tolist(), uv.tolist())]
    rows += [" ".join(map(str, [len(p), *p])) for p in polys]
    path = tmp_path / "a.ply"
    path.write_bytes((head + "\r\n".join(rows) + "\r\n").encode())
    tracemalloc.start()
    try:
        m = read_mesh(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert np.array_equal(m.vertices, V) and np.array_equal(m.faces, want)
    assert np.allclose(m.uv, uv)
    assert peak < 4 * path.stat().st_size, f"peak {peak / 1e6:.0f} MB for a {path.stat().st_size / 1e6:.0f} MB file"


def coloured_ply(path, V, F, values, kind, binary=False):
    """A PLY with per-vertex colour `values` (n, 3) stored as PLY type `kind` (ASCII, or binary
    little-endian)."""
    head = ("ply\n" f"format {'binary_little_endian' if binary else 'ascii'} 1.0\n"
            f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
            f"property {kind} red\nproperty {kind} green\nproperty {kind} blue\n"
            f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n")
    integer = not kind.startswith(("float", "double"))
    if binary:
        from facecli.formats.mesh import PLY_TYPES

        vert = np.empty(len(V), np.dtype([("p", "<f4", (3,)), ("c", "<" + PLY_TYPES[kind], (3,))]))
        vert["p"], vert["c"] = V, values
        face = np.empty(len(F), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
        face["n"], face["i"] = 3, F
        path.write_bytes(head.encode() + vert.tobytes() + face.tobytes())
        return path
    rows = [" ".join([*(f"{x:.6f}" for x in v), *((str(int(c)) if integer else f"{c:.6f}")
                                                 for c in cc)]) for v, cc in zip(V, values)]
    rows += [f"3 {a} {b} {c}" for a, b, c in F]
    path.write_text(head + "\n".join(rows) + "\n")
    return path


def cleaned_colours(tmp_path, scan):
    """Clean `scan` through the CLI (no smoothing: vertices kept in order); (its colours in
    [0, 1], stderr)."""
    res = run_in_process("clean", scan, "-o", tmp_path / "out" / "c.ply", "--smooth-steps", "0")
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    return read_mesh(tmp_path / "out" / "c.ply").colors, res.stderr


@pytest.mark.parametrize("where", ["ply", "obj"])
@pytest.mark.parametrize("overshoot", [[1.02], [1.5, 1.01, 1.003], [255.0]])
def test_float_colours_a_little_above_1_are_not_taken_for_0_255(tmp_path, where, overshoot):
    """Issue 25 §4.3: a colour-corrected export's [0, 1] colours with a few values above 1 are
    [0, 1] colours (those few clipped, a note says how many), never divided by 255 (a black
    scan); a whole 0…255 file still is."""
    V, F, _ = curved_patch()
    rgb = np.round(np.random.default_rng(3).uniform(0.2, 0.9, (len(V), 3)) * 255) / 255
    values = rgb.copy()
    values.flat[[7, 500, 2001][:len(overshoot)]] = overshoot
    if where == "ply":
        scan = coloured_ply(tmp_path / "s.ply", V, F, values, "float")
    else:
        scan = tmp_path / "s.obj"
        scan.write_text("\n".join([f"v {x:.6f} {y:.6f} {z:.6f} {r:.6f} {g:.6f} {b:.6f}"
                                   for (x, y, z), (r, g, b) in zip(V, values)] +
                                  [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]) + "\n")
    colours, err = cleaned_colours(tmp_path, scan)
    np.testing.assert_allclose(colours, np.clip(values, 0, 1), atol=0.5 / 255)
    assert f"{len(overshoot)} of {values.size} float vertex colour values above 1" in err
    if where == "ply":  # a 0…255 float file is still read as such
        coloured_ply(tmp_path / "s.ply", V, F, rgb * 255, "float")
        colours, err = cleaned_colours(tmp_path, tmp_path / "s.ply")
        np.testing.assert_allclose(colours, rgb, atol=0.5 / 255)
        assert "float vertex colours in 0…255: divided by 255" in err


@pytest.mark.parametrize("kind,binary", [("int", False), ("uint", True), ("int32", True),
                                         ("ushort", False), ("short", True), ("int64", True),
                                         ("char", True), ("char", False), ("uchar", True)])
def test_integer_colours_holding_0_255_are_read_as_8_bit(tmp_path, kind, binary):
    """Issue 25 §4.12: 8-bit colour values in a wider integer type (int, uint, ushort …), or
    in a signed char (as unsigned bytes), are 8-bit colour: divided by the type's maximum they
    were black, with no warning."""
    V, F, _ = curved_patch()
    rgb8 = np.random.default_rng(4).integers(30, 256, (len(V), 3))
    values = rgb8 - 256 * (rgb8 > 127) if (kind == "char" and binary) else rgb8
    colours, err = cleaned_colours(tmp_path, coloured_ply(tmp_path / "s.ply", V, F, values,
                                                          kind, binary))
    np.testing.assert_allclose(colours, rgb8 / 255.0, atol=0.5 / 255)
    assert "all black" not in err
    if kind != "uchar":
        assert "read as" in err and "8-bit" in err, err


def test_ushort_colours_in_16_bits_stay_16_bit_and_black_colours_are_warned_of(tmp_path):
    V, F, _ = curved_patch()
    rgb16 = np.random.default_rng(5).integers(3000, 65536, (len(V), 3))
    colours, err = cleaned_colours(tmp_path, coloured_ply(tmp_path / "s.ply", V, F, rgb16,
                                                          "ushort", True))
    np.testing.assert_allclose(colours, rgb16 / 65535.0, atol=0.5 / 255)
    assert "read as" not in err
    colours, err = cleaned_colours(tmp_path, coloured_ply(tmp_path / "s.ply", V, F,
                                                          np.zeros((len(V), 3)), "uchar"))
    assert "its vertex colours are all black" in err
    assert sum("warning" in line for line in err.splitlines()) == 1


def test_ply_texture_file_names_round_trip_utf8(tmp_path):
    V, F, uv = curved_patch()
    write_image(tmp_path / "tête_01.png", texture(32, 64, 4))
    write_ply(tmp_path / "visage_é.ply", Mesh(V, F, uv), texture_name="tête_01.png")
    assert read_mesh(tmp_path / "visage_é.ply").texture.name == "tête_01.png"
    data = (tmp_path / "visage_é.ply").read_bytes()
    (tmp_path / "bad.ply").write_bytes(data.replace("tête_01".encode(), "tête_01".encode("latin-1")))
    with pytest.raises(InputError, match="TextureFile name is not UTF-8"):
        read_mesh(tmp_path / "bad.ply")
    latin = data.replace(b"comment TextureFile", "comment scanné\ncomment TextureFile".encode("latin-1"))
    (tmp_path / "latin.ply").write_bytes(latin)
    assert read_mesh(tmp_path / "latin.ply").texture.name == "tête_01.png"


# ------------------------------------------------------------------------------------- images

def write_rgba_unassociated(path, rgba):
    """An 8-bit RGBA PNG storing exactly `rgba` (H, W, 4) in [0, 1] (colour not premultiplied)."""
    import OpenImageIO as oiio

    h, w, _ = rgba.shape
    spec = oiio.ImageSpec(w, h, 4, oiio.UINT8)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    assert out.write_image(np.round(rgba * 255).astype(np.uint8))
    out.close()


def test_rgba_texture_alpha_does_not_change_the_colours(tmp_path):
    rgb = texture(32, 64, 5)
    alpha = np.linspace(0, 1, 64)[None, :, None] * np.ones((32, 1, 1))
    write_image(tmp_path / "rgb.png", rgb)
    write_rgba_unassociated(tmp_path / "rgba.png", np.concatenate([rgb, alpha], axis=2))
    assert np.array_equal(read_image(tmp_path / "rgba.png", linear=True, rgb=True),
                          read_image(tmp_path / "rgb.png", linear=True, rgb=True))
    # through clean, annotate-import and texwarp: the same warped colours
    V, F, uv = curved_patch()
    L = patch_landmarks(V, uv)
    (tmp_path / "lm.csv").write_text("name,x,y,z\n" + "\n".join(
        f"{n},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}" for n, p in zip(LANDMARK_NAMES, L)) + "\n")
    exr = {}
    for name in ("rgb", "rgba"):
        write_ply(tmp_path / f"{name}.ply", Mesh(V, F, uv), texture_name=f"{name}.png")
        c, lm = tmp_path / "clean" / f"{name}.ply", tmp_path / f"{name}.json"
        for args in (("clean", tmp_path / f"{name}.ply", "-o", c, "--smooth-steps", "0"),
                     ("annotate-import", tmp_path / "lm.csv", "--mesh", c, "-o", lm),
                     ("texwarp", c, lm, "--template", tmp_path / "clean" / "rgb.ply",
                      "--registered", c, "--size", "64x32", "-o", tmp_path / f"{name}.exr")):
            res = run_in_process(*args)
            assert res.returncode == 0, (args[0], res.stderr)
        exr[name] = read_image(tmp_path / f"{name}.exr")
    assert exr["rgb"][:, :, 3].sum() > 500
    assert np.array_equal(exr["rgba"], exr["rgb"])


def _patch_texwarp_inputs(tmp_path, image, uv_scale=1.0):
    """A curved patch scan with texture `image` (h, w, 3), cleaned, its landmarks imported, and
    a template (the same patch, uv scaled by `uv_scale`, its own 64 × 32 texture) cleaned:
    (scan, scan landmarks, template) paths."""
    V, F, uv = curved_patch()
    L = patch_landmarks(V, uv)
    (tmp_path / "lm.csv").write_text("name,x,y,z\n" + "\n".join(
        f"{n},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}" for n, p in zip(LANDMARK_NAMES, L)) + "\n")
    write_image(tmp_path / "scan.png", image)
    write_ply(tmp_path / "scan.ply", Mesh(V, F, uv), texture_name="scan.png")
    write_image(tmp_path / "tmpl.png", texture(32, 64, 6))
    write_ply(tmp_path / "tmpl.ply", Mesh(V, F, uv * uv_scale), texture_name="tmpl.png")
    c = tmp_path / "clean"
    for args in (("clean", tmp_path / "scan.ply", "-o", c / "scan.ply", "--smooth-steps", "0"),
                 ("clean", tmp_path / "tmpl.ply", "-o", c / "tmpl.ply", "--smooth-steps", "0"),
                 ("annotate-import", tmp_path / "lm.csv", "--mesh", c / "scan.ply", "-o",
                  c / "scan.json")):
        res = run_in_process(*args)
        assert res.returncode == 0, (args[0], res.stderr)
    return c / "scan.ply", c / "scan.json", c / "tmpl.ply"


@pytest.mark.parametrize("shape", [(1, 1), (2, 2), (1, 9), (12, 5)])
def test_a_tiny_texture_warps_to_its_colour(tmp_path, shape):
    """Issue 25 §4.13: a 1 × 1 (or a few texels a side) texture warped to no valid texel, exit
    0: its edge texels were taken for background (bilinear taps are clamped at the edge), and
    its one depth for the whole face called most of the surface hidden. Now every texel the
    template covers takes its colour."""
    colour = np.array([0.8, 0.4, 0.2])
    scan, lm, tmpl = _patch_texwarp_inputs(tmp_path, np.ones(shape + (3,)) * colour)
    for method in ("dense", "tps"):
        out = tmp_path / f"{method}.exr"
        extra = ("--registered", tmpl) if method == "dense" else ("--template-landmarks", lm)
        res = run_in_process("texwarp", scan, lm, "--template", tmpl, *extra, "--method", method,
                      "-o", out)
        assert res.returncode == 0, res.stderr
        exr = read_image(out)
        valid = exr[:, :, 3] > 0
        assert valid.mean() > 0.95, (method, valid.mean())
        png = read_image(out.with_suffix(".png"), rgb=True)  # sRGB, as the texture was
        np.testing.assert_allclose(png[valid], np.broadcast_to(colour, png[valid].shape),
                                   atol=1 / 255)


def test_texwarp_to_no_valid_texel_is_an_error(tmp_path):
    """A warp that gives no valid texel (a registration valid nowhere; a texture space of too
    few texels for the template's texture coordinates to cover one) is refused in one line,
    nothing written, where it wrote an empty texture with exit 0."""
    scan, lm, tmpl = _patch_texwarp_inputs(tmp_path, texture(32, 64, 7), uv_scale=0.4)
    reg = read_mesh(tmpl, no_texture=True)
    write_ply(tmp_path / "reg.ply", Mesh(reg.vertices, reg.faces,
                                         props={"valid": np.zeros(len(reg.vertices))}))
    res = run_in_process("texwarp", scan, lm, "--template", tmpl, "--registered", tmp_path / "reg.ply",
                  "-o", tmp_path / "out" / "t.exr")
    one_line_error(res, 3, str(scan), "warps to no valid texel")
    res = run_in_process("texwarp", scan, lm, "--template", tmpl, "--registered", tmpl, "--size", "1x1",
                  "-o", tmp_path / "out" / "t.exr")
    one_line_error(res, 3, str(tmpl), "has no texel its texture coordinates cover")
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


@pytest.mark.parametrize("suffix", [".exr", ".png"])
def test_an_image_on_a_full_disk_says_no_space_left_and_leaves_nothing(tmp_path, suffix):
    """Issue 25 §4.17: an EXR written to a full disk failed with OpenEXR's "File output failed"
    naming the temporary file; a PNG was even left cut short with no error (the PNG writer
    reports the failed write but returns success). Both now say "No space left on device",
    name the file, and leave nothing."""
    full = tmp_path / "full"
    code = ("import sys, numpy as np\n"
            "from facecli.errors import OutputError\n"
            "from facecli.formats.images import write_image\n"
            "try:\n"
            "    write_image(sys.argv[1], np.random.default_rng(0).random((400, 800, 4)))\n"
            "except OutputError as e:\n"
            "    print(e)\n"
            "import os; print(os.listdir(os.path.dirname(sys.argv[1])))\n")
    res = in_a_full_folder(full, 64, sys.executable, "-c", code, full / f"face{suffix}")
    assert res.returncode == 0, res.stderr
    said, left = res.stdout.strip().splitlines()
    assert said == f"{full / f'face{suffix}'}: cannot write image (No space left on device)"
    assert left == "[]"  # neither the cut-short file nor a temporary one


def test_texwarp_on_a_full_disk_says_no_space_left_in_one_line(tmp_path):
    scan, lm, tmpl = _patch_texwarp_inputs(tmp_path, texture(32, 64, 8))
    full = tmp_path / "full"
    # 16 KiB: the PNG preview (about 1 kB) fits, the EXR (about 22 kB) does not
    res = in_a_full_folder(full, 16, sys.executable, "-m", "facecli", "texwarp", scan, lm,
                            "--template", tmpl, "--registered", tmpl, "--size", "256x128",
                            "-o", full / "scan.exr")
    one_line_error(res, 6, f"{full / 'scan.exr'}: cannot write image (No space left on device)")


def test_write_image_sets_png_options_on_png_only(tmp_path, monkeypatch):
    import OpenImageIO as oiio

    seen = []

    class Spec(oiio.ImageSpec):
        def attribute(self, name, *value):
            seen.append(name)
            return super().attribute(name, *value)

    monkeypatch.setattr(oiio, "ImageSpec", Spec)
    write_image(tmp_path / "a.exr", np.zeros((4, 6, 4)), metadata={"facecli:x": "1"})
    assert "facecli:x" in seen and not any(n.startswith("png:") for n in seen), seen
    seen.clear()
    write_image(tmp_path / "a.png", np.zeros((4, 6, 3)))
    assert "png:compressionLevel" in seen and "compression" not in seen, seen


def test_image_size_reads_width_and_height(tmp_path):
    write_image(tmp_path / "a.png", np.zeros((5, 7, 3)))
    assert image_size(tmp_path / "a.png") == (7, 5)
    (tmp_path / "b.png").write_bytes(b"\x89PNG junk")
    with pytest.raises(InputError, match="b.png: unreadable image"):
        image_size(tmp_path / "b.png")


# ------------------------------------------------------------------------------------- locale

@pytest.mark.parametrize("env", [{"LC_ALL": "C", "LANG": "C"},
                                 {"LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0",
                                  "PYTHONCOERCECLOCALE": "0"}], ids=["C", "C-ascii"])
def test_non_ascii_names_work_in_the_c_locale(tmp_path, env):
    d = tmp_path / "données"
    d.mkdir()
    V, F, uv = curved_patch()
    write_image(d / "tête_01.png", texture(32, 64, 6))
    write_ply(d / "visage_é.ply", Mesh(V, F, uv), texture_name="tête_01.png")
    L = patch_landmarks(V, uv)
    (d / "visage_é.csv").write_text("\n".join(",".join(f"{c:.6f}" for c in p) for p in L) + "\n")
    out = d / "sortie"
    full_env = {**os.environ, **env}

    def run(*args):
        return subprocess.run([sys.executable, "-m", "facecli", *map(str, args)], cwd=ROOT,
                              capture_output=True, env=full_env)

    c = out / "visage_é.ply"
    for args in (("clean", d / "visage_é.ply", "-o", c),
                 ("annotate-import", d / "visage_é.csv", "--mesh", c, "-o", out / "visage_é.json"),
                 ("texwarp", c, out / "visage_é.json", "--template", c, "--registered", c,
                  "--size", "64x32", "-o", out / "tête.exr")):
        res = run(*args)
        assert res.returncode == 0, (args[0], res.stderr.decode("utf-8", "replace"))
    assert read_mesh(c).texture.name == "visage_é.png"
    assert (out / "visage_é.png").read_bytes() == (d / "tête_01.png").read_bytes()
    assert read_image(out / "tête.exr")[:, :, 3].sum() > 500
