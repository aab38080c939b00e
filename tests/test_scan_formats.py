"""Scan files as scanners and archives ship them (issue 28): VRML 2.0, glTF 2.0, STL, and BMP /
TGA / JPEG textures. Each reader is tested on files written by an independent writer: trimesh
for glTF and STL, a VRML text writer here, Pillow for the images. Whole builds through `make
all` are in test_scan_format_builds.py."""

import json
import struct
import time

import numpy as np
import pytest

from facecli.errors import InputError, LimitError
from facecli.formats.images import read_image
from facecli.formats.mesh import read_mesh

from conftest import curved_patch, one_line_error, run_in_process

trimesh = pytest.importorskip("trimesh")
Image = pytest.importorskip("PIL.Image")


def _triangles(V, F):
    """The triangles as a sorted array of their corners' positions (vertex order free)."""
    t = np.round(V[F], 4).reshape(len(F), 9)
    return t[np.lexsort(t.T[::-1])]


# --------------------------------------------------------------------------------------- STL

@pytest.mark.parametrize("kind", ["stl", "stl_ascii"])
def test_stl_is_welded_into_the_mesh_it_was_written_from(tmp_path, kind):
    V, F, _ = curved_patch(30, 20)
    path = tmp_path / "s.stl"
    trimesh.Trimesh(V, F, process=False).export(path, file_type=kind)
    m = read_mesh(path)
    assert len(m.vertices) == len(V)  # every shared corner welded, nothing else merged
    assert m.uv is None and m.texture is None and m.colors is None
    np.testing.assert_allclose(_triangles(m.vertices, m.faces), _triangles(V, F), atol=1e-4)


def test_binary_stl_whose_header_starts_with_solid_is_read_as_binary(tmp_path):
    V, F, _ = curved_patch(10, 8)
    corners = V[F].astype("<f4")
    rec = np.zeros(len(F), [("n", "<f4", (3,)), ("c", "<f4", (3, 3)), ("a", "<u2")])
    rec["c"] = corners
    head = b"solid by a careless writer".ljust(80, b" ")
    (tmp_path / "b.stl").write_bytes(head + struct.pack("<I", len(F)) + rec.tobytes())
    m = read_mesh(tmp_path / "b.stl")
    assert len(m.vertices) == len(V) and len(m.faces) == len(F)


def test_ascii_stl_as_writers_vary_it(tmp_path):
    """CRLF line ends, upper-case keywords, a solid named with the word vertex, two solids."""
    facet = ("facet normal 0 0 1\r\n outer loop\r\n  VERTEX 0 0 0\r\n  vertex 1 0 0\r\n"
             "  vertex 0 1 {z}\r\n endloop\r\nendfacet\r\n")
    text = ("SOLID vertex model\r\n" + facet.format(z=0) + "ENDSOLID vertex model\r\n"
            "solid two\r\n" + facet.format(z="1e-1") + "endsolid\r\n")
    (tmp_path / "a.stl").write_bytes(text.encode())
    m = read_mesh(tmp_path / "a.stl")
    assert len(m.vertices) == 4 and m.faces.tolist() == [[0, 1, 2], [0, 1, 3]]
    assert m.vertices[3].tolist() == [0, 1, 0.1]
    (tmp_path / "b.stl").write_bytes(text.replace("1e-1", "x").encode())
    with pytest.raises(InputError, match="malformed STL file"):
        read_mesh(tmp_path / "b.stl")


@pytest.mark.parametrize("case, message", [
    ("zero", "no triangles"),
    ("ascii-zero", "no triangles"),
    ("too-many", "declares 1000 triangles, the file holds 12"),
    ("short", "shorter than a binary STL"),
])
def test_broken_stl_is_one_line_and_no_output(tmp_path, case, message):
    V, F, _ = curved_patch(5, 4)
    rec = np.zeros(12, [("n", "<f4", (3,)), ("c", "<f4", (3, 3)), ("a", "<u2")])
    rec["c"] = V[F[:12]]
    data = {"zero": b"\0" * 80 + struct.pack("<I", 0),
            "ascii-zero": b"solid empty\nendsolid empty\n",
            "too-many": b"\0" * 80 + struct.pack("<I", 1000) + rec.tobytes(),
            "short": b"\1\2\3"}[case]
    (tmp_path / "x.stl").write_bytes(data)
    res = run_in_process("clean", tmp_path / "x.stl", "-o", tmp_path / "out.ply")
    line = one_line_error(res)
    assert res.returncode == 3 and "x.stl: malformed STL file" in line and message in line, line
    assert not (tmp_path / "out.ply").exists()


def test_stl_above_the_vertex_limit_is_refused_naming_the_option(tmp_path):
    V, F, _ = curved_patch(30, 20)
    trimesh.Trimesh(V, F, process=False).export(tmp_path / "s.stl")
    with pytest.raises(LimitError, match="--max-vertices"):
        read_mesh(tmp_path / "s.stl", max_vertices=100)


# -------------------------------------------------------------------------------------- VRML

def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def write_vrml(path, shapes, header="#VRML V2.0 utf8"):
    """A VRML 2.0 file: `shapes` = [dict(V, F (polygons: lists), uv (or None), tci (per-corner
    texture indices, polygons like F; None: coordIndex), url, transform: dict of Transform
    fields or None, def_coord: a DEF name)], written the way BU-3DFE's and MeshLab's files look
    (comments, commas, -1 after each polygon)."""
    out = [header, "# written by the test's own VRML writer, { [ \" in a comment"]
    for s in shapes:
        body = ["Shape {"]
        if s.get("url"):
            body.append(f'  appearance Appearance {{ material Material {{ diffuseColor 0.8 0.8 0.8 }}\n'
                        f'    texture ImageTexture {{ url "{s["url"]}" repeatS FALSE }} }}')
        body.append("  geometry IndexedFaceSet {\n    solid FALSE creaseAngle 0.5")
        coord = " ,\n".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in s["V"])
        name = f"DEF {s['def_coord']} " if s.get("def_coord") else ""
        body.append(f"    coord {name}Coordinate {{ point [\n{coord} ] }}" if "use_coord" not in s
                    else f"    coord USE {s['use_coord']}")
        body.append("    coordIndex [ " + "\n".join(", ".join(map(str, f)) + ", -1," for f in s["F"]) + " ]")
        if s.get("uv") is not None:
            tc = ", ".join(f"{u:.7f} {v:.7f}" for u, v in s["uv"])
            body.append(f"    texCoord TextureCoordinate {{ point [ {tc} ] }}")
            if s.get("tci") is not None:
                body.append("    texCoordIndex [ " + " ".join(" ".join(map(str, f)) + " -1"
                                                           for f in s["tci"]) + " ]")
        body.append("  }\n}")
        text = "\n".join(body)
        if s.get("transform"):
            fields = " ".join(f"{k} {' '.join(map(str, v))}" for k, v in s["transform"].items())
            text = f"Transform {{ {fields}\n children [\n{text}\n ] }}"
        out.append(text)
    path.write_text("\n".join(out) + "\n")


def _quads(nx, ny):
    i = np.arange(nx * ny).reshape(ny, nx)
    return np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 4)


def test_vrml_shapes_transforms_and_texture_coordinates(tmp_path):
    """Two shapes: the first under a Transform (every field) with quads, its own texture
    coordinate table indexed by texCoordIndex (a seam: two texture coordinates for the
    vertices of one column), a BMP texture; the second untransformed, USE of the first's
    coordinates, no texture coordinates (its faces have none: NaN)."""
    V, _, uv = curved_patch(12, 10)
    Q = _quads(12, 10)
    # texture coordinates: the table of the vertices plus a shifted copy used by the left half
    table = np.r_[uv, uv * 0.5]
    left = (V[Q].mean(1)[:, 0] < 0)
    tci = np.where(left[:, None], Q + len(uv), Q)
    t = {"translation": (10, -5, 3), "rotation": (0.2, 1, 0.1, 0.7), "scale": (1.5, 0.8, 1.2),
         "scaleOrientation": (1, 0, 0, 0.4), "center": (1, 2, 3)}
    Image.new("RGB", (32, 16), (200, 120, 60)).save(tmp_path / "skin.bmp")
    write_vrml(tmp_path / "s.wrl", [
        {"V": V, "F": Q.tolist(), "uv": table, "tci": tci.tolist(), "url": "skin.bmp",
         "transform": t, "def_coord": "C"},
        {"use_coord": "C", "V": V, "F": [[0, 1, 13]]},
    ])
    m = read_mesh(tmp_path / "s.wrl")
    assert m.texture == (tmp_path / "skin.bmp").resolve()
    n = len(V)
    assert m.vertices.shape == (2 * n, 3) and len(m.faces) == 2 * len(Q) + 1
    # the Transform by the specification: T C R SR S SR^-1 C^-1
    R, SR = _rotation(t["rotation"][:3], t["rotation"][3]), _rotation((1, 0, 0), 0.4)
    S = SR @ np.diag(t["scale"]) @ SR.T
    want = (V - t["center"]) @ (R @ S).T + t["center"] + t["translation"]
    np.testing.assert_allclose(m.vertices[:n], want, atol=1e-4)
    np.testing.assert_allclose(m.vertices[n:], V, atol=1e-5)
    # every corner of the quads (fan-triangulated) keeps its own texture coordinate
    corners = m.corner_uv()
    fan = np.r_[np.c_[Q[:, 0], Q[:, 1], Q[:, 2]], np.c_[Q[:, 0], Q[:, 2], Q[:, 3]]]
    tfan = np.r_[np.c_[tci[:, 0], tci[:, 1], tci[:, 2]], np.c_[tci[:, 0], tci[:, 2], tci[:, 3]]]
    got = {tuple(f): tuple(np.round(c, 5).ravel()) for f, c in zip(m.faces[:2 * len(Q)].tolist(),
                                                                    corners[:2 * len(Q)])}
    for f, tf in zip(fan.tolist(), tfan):
        assert got[tuple(f)] == tuple(np.round(table[tf], 5).ravel())
    assert m.has_seams
    assert np.isnan(corners[-1]).all()  # the second shape's face: no texture coordinates


def test_vrml_without_texcoordindex_uses_coordindex(tmp_path):
    V, F, uv = curved_patch(10, 8)
    write_vrml(tmp_path / "s.wrl", [{"V": V, "F": F.tolist(), "uv": uv, "url": "t.png"}])
    Image.new("RGB", (8, 8)).save(tmp_path / "t.png")
    m = read_mesh(tmp_path / "s.wrl")
    assert not m.has_seams
    np.testing.assert_allclose(m.uv, uv, atol=1e-6)
    np.testing.assert_array_equal(m.faces, F)


def test_vrml_shared_def_use_transform_and_groups(tmp_path):
    """A DEF'd Transform USEd inside another Transform: both instances are in the mesh, the
    second with both transforms; Group and Switch children too (the Switch's choice only)."""
    V, F, _ = curved_patch(6, 5)
    pts = " ".join(f"{x} {y} {z}" for x, y, z in V)
    idx = " ".join(f"{a} {b} {c} -1" for a, b, c in F)
    shape = f"Shape {{ geometry IndexedFaceSet {{ coord Coordinate {{ point [{pts}] }} coordIndex [{idx}] }} }}"
    text = f"""#VRML V2.0 utf8
DEF A Transform {{ translation 100 0 0 children [ {shape} ] }}
Group {{ children [ Transform {{ scale 2 2 2 children USE A }} ] }}
Switch {{ whichChoice 1 choice [ Transform {{ translation 0 50 0 children [ USE A ] }} USE A ] }}
NavigationInfo {{ type ["EXAMINE" "ANY"] }}
"""
    (tmp_path / "d.wrl").write_text(text)
    m = read_mesh(tmp_path / "d.wrl")
    n = len(V)
    assert len(m.vertices) == 3 * n
    np.testing.assert_allclose(m.vertices[:n], V + [100, 0, 0], atol=1e-9)
    np.testing.assert_allclose(m.vertices[n:2 * n], 2 * (V + [100, 0, 0]), atol=1e-9)
    np.testing.assert_allclose(m.vertices[2 * n:], V + [100, 0, 0], atol=1e-9)
    assert m.uv is None and m.texture is None


@pytest.mark.parametrize("case, message", [
    ("no mesh", "a VRML scene without a mesh (no IndexedFaceSet)"),
    ("vrml1", "VRML 1.0"),
    ("outside", "leaves the scan's folder"),
    ("missing texture", "not found"),
    ("bad index", "out of range"),
    ("deep", "nested more than"),
    ("deep without lists", "nested more than"),
    ("unclosed", "without its closing ']'"),
])
def test_bad_vrml_is_one_line_naming_the_file(tmp_path, case, message):
    V, F, uv = curved_patch(5, 4)
    p = tmp_path / "scans" / "x.wrl"
    p.parent.mkdir()
    (tmp_path / "t.png").write_bytes(b"")
    if case == "no mesh":
        p.write_text("#VRML V2.0 utf8\nViewpoint { position 0 0 10 }\n"
                     "Shape { geometry Sphere { radius 2 } }\n")
    elif case == "vrml1":
        p.write_text("#VRML V1.0 ascii\nSeparator { }\n")
    elif case in ("outside", "missing texture"):
        write_vrml(p, [{"V": V, "F": F.tolist(), "uv": uv,
                        "url": "../t.png" if case == "outside" else "gone.bmp"}])
    elif case == "bad index":
        write_vrml(p, [{"V": V, "F": [[0, 1, 99]]}])
    elif case == "deep":
        p.write_text("#VRML V2.0 utf8\n" + "Group { children [ " * 5000 + "] }" * 5000)
    elif case == "deep without lists":
        p.write_text("#VRML V2.0 utf8\n" + "Transform { children " * 5000 + "}" * 5000)
    else:
        p.write_text("#VRML V2.0 utf8\nShape { geometry IndexedFaceSet { coordIndex [ 0 1 2\n")
    res = run_in_process("clean", p, "-o", tmp_path / "out.ply")
    line = one_line_error(res)
    assert str(p) in line and message in line, line
    assert not (tmp_path / "out.ply").exists()


def test_vrml_texture_outside_the_folder_with_allow_outside(tmp_path):
    V, F, uv = curved_patch(40, 30)
    (tmp_path / "scans").mkdir()
    Image.new("RGB", (16, 16), (10, 200, 30)).save(tmp_path / "t.bmp")
    write_vrml(tmp_path / "scans" / "x.wrl", [{"V": V, "F": F.tolist(), "uv": uv, "url": "../t.bmp"}])
    m = read_mesh(tmp_path / "scans" / "x.wrl", allow_outside=True)
    assert m.texture == (tmp_path / "t.bmp").resolve()


def test_vrml_use_of_use_does_not_expand_without_end(tmp_path):
    """2^40 instances of a mesh by a chain of USEs is refused quickly, not expanded."""
    lines = ["#VRML V2.0 utf8",
             "DEF G0 Group { children [ Shape { geometry IndexedFaceSet { coord Coordinate "
             "{ point [0 0 0 1 0 0 0 1 0] } coordIndex [0 1 2] } } ] }"]
    lines += [f"DEF G{i} Group {{ children [ USE G{i - 1} USE G{i - 1} ] }}" for i in range(1, 41)]
    (tmp_path / "u.wrl").write_text("\n".join(lines) + "\n")
    start = time.monotonic()
    with pytest.raises((InputError, LimitError)):
        read_mesh(tmp_path / "u.wrl")
    assert time.monotonic() - start < 20


# -------------------------------------------------------------------------------------- glTF

def _texture_image(w=64, h=32, seed=0):
    rgb = np.random.default_rng(seed).integers(0, 256, (h, w, 3)).astype(np.uint8)
    return Image.fromarray(rgb), rgb


def test_glb_from_trimesh_in_metres_with_node_transform_and_embedded_texture(tmp_path):
    V, F, uv = curved_patch(20, 15)
    img, rgb = _texture_image()
    tm = trimesh.Trimesh(V / 1000.0, F, visual=trimesh.visual.TextureVisuals(uv=uv, image=img),
                         process=False)
    scene = trimesh.Scene()
    M = trimesh.transformations.rotation_matrix(0.5, [0, 1, 0])
    M[:3, 3] = [0.1, 0.02, -0.3]
    scene.add_geometry(tm, transform=M)
    scene.export(tmp_path / "f.glb")
    m = read_mesh(tmp_path / "f.glb")
    assert "glTF is in metres: converted to millimetres" in m.notes
    want = V @ M[:3, :3].T + M[:3, 3] * 1000.0
    np.testing.assert_allclose(m.vertices, want, atol=1e-3)
    np.testing.assert_allclose(m.uv, uv, atol=1e-6)  # v up again, as written
    np.testing.assert_array_equal(m.faces, F)
    # the embedded image, as the file holds it (PNG), beside the process's temporary files
    np.testing.assert_allclose(read_image(m.texture)[:, :, :3] * 255, rgb, atol=0.5)


def test_clean_of_a_glb_says_metres_and_writes_the_texture_beside_it(tmp_path):
    V, F, uv = curved_patch(40, 30)
    img, rgb = _texture_image()
    trimesh.Trimesh(V / 1000.0, F, visual=trimesh.visual.TextureVisuals(uv=uv, image=img),
                    process=False).export(tmp_path / "f.glb")
    res = run_in_process("clean", tmp_path / "f.glb", "-o", tmp_path / "out" / "f.ply", "--smooth-steps", 0)
    assert res.returncode == 0, res.stderr
    assert f"facecli clean: {tmp_path / 'f.glb'}: glTF is in metres: converted to millimetres" \
        in res.stderr.splitlines()
    out = read_mesh(tmp_path / "out" / "f.ply")
    assert out.texture == (tmp_path / "out" / "f.png").resolve()
    np.testing.assert_allclose(read_image(out.texture)[:, :, :3] * 255, rgb, atol=0.5)
    assert np.ptp(out.vertices, axis=0).max() > 100  # mm, not m
    quiet = run_in_process("clean", tmp_path / "f.glb", "-o", tmp_path / "q.ply", "-q")
    assert quiet.returncode == 0 and quiet.stderr == ""


def _glb(doc, binary):
    """A GLB of JSON `doc` and BIN chunk `binary` (padded), as the specification lays it out."""
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


def _triangle_doc(P, idx, colors=None, extra_nodes=None):
    """A glTF document of one triangle mesh (positions (n, 3) float32, indices (m,) uint16,
    optional COLOR_0 float32 (n, 4)), and its binary buffer."""
    blobs = [P.astype("<f4").tobytes(), idx.astype("<u2").tobytes()]
    if colors is not None:
        blobs.append(colors.astype("<f4").tobytes())
    views, off = [], 0
    for b in blobs:
        views.append({"buffer": 0, "byteOffset": off, "byteLength": len(b)})
        off += len(b) + (-len(b) % 4)
    binary = b"".join(b + b"\0" * (-len(b) % 4) for b in blobs)
    accessors = [{"bufferView": 0, "componentType": 5126, "count": len(P), "type": "VEC3"},
                 {"bufferView": 1, "componentType": 5123, "count": len(idx), "type": "SCALAR"}]
    attrs = {"POSITION": 0}
    if colors is not None:
        accessors.append({"bufferView": 2, "componentType": 5126, "count": len(P), "type": "VEC4"})
        attrs["COLOR_0"] = 2
    nodes = extra_nodes or [{"mesh": 0}]
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": nodes,
           "meshes": [{"primitives": [{"attributes": attrs, "indices": 1}]}],
           "buffers": [{"byteLength": len(binary)}], "bufferViews": views, "accessors": accessors}
    return doc, binary


def test_glb_colour_0_is_linear_and_read_as_srgb_with_trs_nodes(tmp_path):
    V, F, _ = curved_patch(6, 5)
    lin = np.random.default_rng(3).random((len(V), 4)).astype(np.float32)
    # a parent node that translates, its child that scales and rotates (quaternion x y z w)
    q = [0, np.sin(0.25), 0, np.cos(0.25)]
    nodes = [{"translation": [1, 2, 3], "children": [1]},
             {"rotation": q, "scale": [2, 2, 2], "mesh": 0}]
    doc, binary = _triangle_doc(V / 1000.0, F.ravel(), lin, nodes)
    (tmp_path / "c.glb").write_bytes(_glb(doc, binary))
    m = read_mesh(tmp_path / "c.glb")
    from facecli.formats.images import linear_to_srgb

    np.testing.assert_allclose(m.colors, linear_to_srgb(lin[:, :3]), atol=1e-6)
    R = _rotation((0, 1, 0), 0.5)
    np.testing.assert_allclose(m.vertices, 2 * (V.astype(np.float32) / 1000 @ R.T) * 1000
                               + [1000, 2000, 3000], atol=1e-3)


@pytest.mark.parametrize("case, message", [
    ("short buffer", "broken buffer"),
    ("truncated", "truncated or broken"),
    ("accessor past view", "runs past the end of its bufferView"),
    ("bad json", "not JSON"),
    ("draco", "requires KHR_draco_mesh_compression"),
    ("no mesh", "no mesh in the default scene"),
])
def test_broken_glb_is_one_line_and_no_output(tmp_path, case, message):
    V, F, _ = curved_patch(5, 4)
    doc, binary = _triangle_doc(V, F.ravel())
    if case == "short buffer":
        doc["buffers"][0]["byteLength"] = len(binary) + 400
    elif case == "accessor past view":
        doc["accessors"][0]["count"] = len(V) + 50
    elif case == "draco":
        doc["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    elif case == "no mesh":
        doc["nodes"] = [{"name": "empty"}]
    data = _glb(doc, binary)
    if case == "truncated":
        data = data[:-100]
    elif case == "bad json":
        data = data[:20] + b"{{{" + data[23:]
    (tmp_path / "x.glb").write_bytes(data)
    res = run_in_process("clean", tmp_path / "x.glb", "-o", tmp_path / "out.ply")
    line = one_line_error(res)
    assert res.returncode == 3 and f"{tmp_path / 'x.glb'}: malformed glTF file" in line, line
    assert message in line, line
    assert not (tmp_path / "out.ply").exists()


def test_gltf_with_buffer_and_texture_files_beside_it(tmp_path):
    """A .gltf (trimesh's JSON export) with its .bin and texture beside it; the same file with
    its texture uri pointing out of the folder is refused, unless --allow-outside."""
    V, F, uv = curved_patch(40, 30)
    img, rgb = _texture_image(seed=2)
    tm = trimesh.Trimesh(V / 1000.0, F, visual=trimesh.visual.TextureVisuals(uv=uv, image=img),
                         process=False)
    files = trimesh.exchange.gltf.export_gltf(trimesh.Scene(tm))
    scan = tmp_path / "scans"
    scan.mkdir()
    doc = json.loads(files.pop("model.gltf"))
    for name, data in files.items():
        (scan / name).write_bytes(data)
    (scan / "f.gltf").write_text(json.dumps(doc))
    m = read_mesh(scan / "f.gltf")
    np.testing.assert_allclose(m.vertices, V, atol=1e-3)
    np.testing.assert_allclose(m.uv, uv, atol=1e-6)
    assert m.texture.parent == scan.resolve() or m.texture.name.startswith("f.gltf.image")
    np.testing.assert_allclose(read_image(m.texture)[:, :, :3] * 255, rgb, atol=0.5)
    # the texture as a file out of the scan's folder
    img.save(tmp_path / "outside.png")
    doc["images"] = [{"uri": "../outside.png"}]
    (scan / "g.gltf").write_text(json.dumps(doc))
    res = run_in_process("clean", scan / "g.gltf", "-o", tmp_path / "out.ply")
    line = one_line_error(res)
    assert "g.gltf: texture path '../outside.png' leaves the scan's folder" in line, line
    assert read_mesh(scan / "g.gltf", allow_outside=True).texture == (tmp_path / "outside.png").resolve()
    # a buffer out of the folder is refused by the same rule
    doc["buffers"][0]["uri"] = "../elsewhere.bin"
    (scan / "h.gltf").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="leaves the scan's folder"):
        read_mesh(scan / "h.gltf")


# ---------------------------------------------------------------------------------- textures

@pytest.mark.parametrize("fmt, mode", [("bmp", "RGB"), ("bmp", "RGBA"), ("tga", "RGB"),
                                       ("tga", "RGBA"), ("jpg", "RGB")])
def test_textures_bmp_tga_jpeg_read_like_png(tmp_path, fmt, mode):
    h, w = 24, 40
    rgb = np.random.default_rng(5).integers(0, 256, (h, w, 3)).astype(np.uint8)
    if fmt == "jpg":  # smooth, so that JPEG's loss stays small
        yy, xx = np.mgrid[:h, :w]
        rgb = np.stack([xx * 6, yy * 10, 128 + 0 * xx], -1).astype(np.uint8)
    img = Image.fromarray(rgb)
    if mode == "RGBA":
        img = img.convert("RGBA")
    path = tmp_path / f"t.{fmt}"
    img.save(path, quality=98) if fmt == "jpg" else img.save(path)
    got = read_image(path, rgb=True)
    assert got.shape == (h, w, 3)
    if fmt == "jpg":  # lossy: as Pillow decodes it (libjpeg's rounding may differ by a level)
        rgb = np.asarray(Image.open(path).convert("RGB"))
    np.testing.assert_allclose(got * 255, rgb, atol=2 if fmt == "jpg" else 0.5)
    lin = read_image(path, rgb=True, linear=True)
    from facecli.formats.images import srgb_to_linear

    np.testing.assert_allclose(lin, srgb_to_linear(got), atol=1e-6)


def test_clean_of_a_vrml_scan_with_a_bmp_texture(tmp_path):
    V, F, uv = curved_patch(40, 30)
    rgb = np.random.default_rng(1).integers(0, 256, (16, 32, 3)).astype(np.uint8)
    Image.fromarray(rgb).save(tmp_path / "face.bmp")
    write_vrml(tmp_path / "f.wrl", [{"V": V, "F": F.tolist(), "uv": uv, "url": "face.bmp"}])
    res = run_in_process("clean", tmp_path / "f.wrl", "-o", tmp_path / "out" / "f.ply")
    assert res.returncode == 0, res.stderr
    out = read_mesh(tmp_path / "out" / "f.ply")
    assert out.texture.name == "f.bmp" and out.uv is not None
    assert (tmp_path / "out" / "f.bmp").read_bytes() == (tmp_path / "face.bmp").read_bytes()


# ------------------------------------------------------------- check-data, make and build

def _dataset_of_every_format(folder, stl=False):
    """Dataset `folder` of small textured scans, one per scan format (or, with `stl`, STL
    scans only), the template `a` annotated (its landmarks are never read here)."""
    scans = folder / "scans"
    scans.mkdir(parents=True)
    (folder / "landmarks").mkdir()
    (folder / "landmarks" / "a.csv").write_text("x,y,z\n" + "0,0,0\n" * 9)
    V, F, uv = curved_patch(40, 30)
    img, _ = _texture_image()
    if stl:
        for name, kind in (("a", "stl"), ("b", "stl_ascii")):
            trimesh.Trimesh(V, F, process=False).export(scans / f"{name}.stl", file_type=kind)
        return
    from facecli.formats.mesh import Mesh, write_ply

    img.save(scans / "a.png")
    write_ply(scans / "a.ply", Mesh(V, F, uv), texture_name="a.png")
    img.save(scans / "b.bmp")
    write_vrml(scans / "b.wrl", [{"V": V, "F": F.tolist(), "uv": uv, "url": "b.bmp"}])
    textured = trimesh.Trimesh(V / 1000.0, F, process=False,
                               visual=trimesh.visual.TextureVisuals(uv=uv, image=img))
    textured.export(scans / "c.glb")
    files = trimesh.exchange.gltf.export_gltf(trimesh.Scene(textured))
    for name, data in files.items():
        (scans / ("d.gltf" if name == "model.gltf" else name)).write_bytes(data)
    lines = ["mtllib e.mtl", "usemtl skin"] + [f"v {x} {y} {z}" for x, y, z in V]
    lines += [f"vt {u} {v}" for u, v in uv] + [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in F + 1]
    (scans / "e.obj").write_text("\n".join(lines) + "\n")
    (scans / "e.mtl").write_text("newmtl skin\nmap_Kd a.png\n")


def _make_commands(data, out):
    """The facecli commands `make -n all` would run (argv after `facecli`, check-data left
    out), as a set of tuples."""
    import shlex
    import subprocess

    from conftest import ROOT

    res = subprocess.run(["make", "-n", "--no-print-directory", "all", f"DATA={data}",
                          f"OUT={out}"], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    cmds = set()
    for line in res.stdout.replace("\\\n", " ").splitlines():
        words = shlex.split(line)
        if words and words[0].endswith("/facecli") and words[1] != "check-data":
            cmds.add(tuple(words[1:]))
    return cmds


@pytest.mark.parametrize("stl", [False, True], ids=["textured formats", "stl"])
def test_make_and_build_clean_every_scan_format(tmp_path, stl):
    """check-data takes every suffix; `make all` and `facecli build` run the same `clean` of
    each scan file into OUT/clean/NAME.ply (the colour check reads every format: textured, or
    for STL shape only)."""
    from facecli.formats.dataset import check_dataset
    from facecli.formats.mesh import dataset_colour
    from facecli.plan import tasks

    data, out = tmp_path / "data", tmp_path / "out"
    _dataset_of_every_format(data, stl)
    found = check_dataset(data)
    want = {"a": ".stl", "b": ".stl"} if stl else {"a": ".ply", "b": ".wrl", "c": ".glb",
                                                   "d": ".gltf", "e": ".obj"}
    assert {n: p.suffix for n, p in found["scans"].items()} == want
    colour = dataset_colour(found["scans"])
    assert colour == ("shape" if stl else "textured")
    made = _make_commands(data, out)
    cleans = {c for c in made if c[0] == "clean"}
    assert cleans == {("clean", str(data / "scans" / f"{n}{s}"), "-o", str(out / "clean" / f"{n}.ply"))
                      for n, s in want.items()}
    assert {tuple(t.args) for t in tasks(data, out, found, {}, textured=colour == "textured")} == made


def test_check_data_refuses_two_scan_files_of_one_name_naming_both(tmp_path):
    _dataset_of_every_format(tmp_path / "d")
    scans = tmp_path / "d" / "scans"
    (scans / "b.stl").write_bytes(b"solid x\nendsolid x\n")
    res = run_in_process("check-data", tmp_path / "d")
    line = one_line_error(res)
    assert f"{scans / 'b.stl'} and {scans / 'b.wrl'} both exist" in line, line


# ------------------------------------------------------------------- a stranger's damaged file

@pytest.mark.parametrize("suffix", [".wrl", ".glb", ".stl", ".ascii.stl"])
def test_damaged_files_are_input_errors_never_anything_else(tmp_path, suffix):
    """Valid scans cut short or with bytes overwritten at random (a damaged download): every
    read ends in the mesh or an InputError / LimitError (one line at the command line), never
    another exception (a traceback)."""
    V, F, uv = curved_patch(12, 10)
    good = tmp_path / f"good{suffix}"
    if suffix == ".wrl":
        write_vrml(good, [{"V": V, "F": _quads(12, 10).tolist(), "uv": uv, "url": "t.png",
                           "transform": {"translation": (1, 2, 3)}}, {"V": V, "F": [[0, 1, 2]]}])
        Image.new("RGB", (4, 4)).save(tmp_path / "t.png")
    elif suffix == ".glb":
        img, _ = _texture_image(8, 8)
        trimesh.Trimesh(V, F, process=False,
                        visual=trimesh.visual.TextureVisuals(uv=uv, image=img)).export(good)
    else:
        trimesh.Trimesh(V, F, process=False).export(
            good, file_type="stl_ascii" if suffix == ".ascii.stl" else "stl")
    data = good.read_bytes()
    rng = np.random.default_rng(28)
    bad = tmp_path / f"bad{suffix}"
    outcomes = set()
    for trial in range(150):
        b = bytearray(data)
        if trial % 3 == 0:
            b = b[:int(rng.integers(0, len(b)))]
        else:
            for i in rng.integers(0, len(b), int(rng.integers(1, 8))):
                b[i] = int(rng.integers(0, 256)) if trial % 3 == 1 else b"0123456789-.e []{}#\""[
                    int(rng.integers(0, 20))]
        bad.write_bytes(bytes(b))
        try:
            read_mesh(bad, max_vertices=10_000)
            outcomes.add("read")
        except (InputError, LimitError):
            outcomes.add("refused")
    assert "refused" in outcomes


@pytest.mark.parametrize("scale", [1.0, 255.0])
def test_vrml_and_gltf_colours_follow_the_float_colour_rule(tmp_path, scale):
    """Issue 25 §4.3's rule for every format's float colours: [0, 1] with a few values a
    little above 1 clipped (not all divided by 255), 0…255 (most values above 1) divided by
    255, where VRML clipped 0…255 colours to white."""
    from facecli.formats.images import linear_to_srgb

    V, F, _ = curved_patch(12, 10)
    rgb = np.random.default_rng(9).uniform(0.2, 0.9, (len(V), 3))
    values = rgb * scale
    values[3, 1] = 1.02 if scale == 1 else values[3, 1]
    want = np.clip(values / scale, 0, 1)
    coords = ", ".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in V)
    cols = ", ".join(f"{r:.6f} {g:.6f} {b:.6f}" for r, g, b in values)
    faces = " ".join(f"{a} {b} {c} -1" for a, b, c in F)
    (tmp_path / "c.wrl").write_text(
        "#VRML V2.0 utf8\nShape { geometry IndexedFaceSet { coord Coordinate { point [ "
        f"{coords} ] }} coordIndex [ {faces} ] color Color {{ color [ {cols} ] }} }} }}\n")
    np.testing.assert_allclose(read_mesh(tmp_path / "c.wrl").colors, want, atol=1e-5)
    doc, binary = _triangle_doc(V / 1000.0, F.ravel(),
                                np.c_[values, np.ones(len(V))].astype(np.float32))
    (tmp_path / "c.glb").write_bytes(_glb(doc, binary))
    np.testing.assert_allclose(read_mesh(tmp_path / "c.glb").colors, linear_to_srgb(want),
                               atol=1e-5)
