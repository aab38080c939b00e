"""Whole builds from scans as scanners and archives ship them (issue 28), through `make all`:
the same simulated faces written as VRML + BMP, glTF in metres (no landmark files: the pipeline
finds their landmarks) and OBJ beside PLY build a dense correspondence within 3 % of the
all-PLY build's, with a texture for every scan; written as binary and ASCII STL they build a
shape-only model within 3 % of the shape-only PLY build's. The files are written by writers
independent of facecli: trimesh (glTF, STL), Pillow (BMP), and the text writers below (VRML,
OBJ)."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from facecli.formats.mesh import Mesh, read_mesh, write_ply

from conftest import make, run_cli

trimesh = pytest.importorskip("trimesh")
Image = pytest.importorskip("PIL.Image")

SMALL = ("--scans", 4, "--vertices", 6000, "--texture-size", "256x128", "--seed", "11")
WITHIN = 1.03  # the 3 %


# ------------------------------------------------------------------------------ the writers

def vrml_scan(mesh, path, texture_name):
    """Scan `mesh` (a facecli Mesh with per-vertex uv, NaN where missing) as VRML 2.0: the faces
    with texture coordinates on all corners as one Shape with the texture, the others as a
    second Shape without (BU-3DFE-like: comments, commas, -1 after each face)."""
    V, F, uv = mesh.vertices, mesh.faces, mesh.uv
    have = np.isfinite(uv).all(1)[F].all(1)
    pts = ",\n".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in V)
    tc = ",\n".join(f"{u:.7f} {v:.7f}" for u, v in np.nan_to_num(uv))

    def faces(sel):
        return "\n".join(f"{a}, {b}, {c}, -1," for a, b, c in F[sel])

    path.write_text(f"""#VRML V2.0 utf8
# written by facecli's tests (an independent VRML text writer)
DEF scan Transform {{
  children [
    Shape {{
      appearance Appearance {{ texture ImageTexture {{ url "{texture_name}" }} }}
      geometry IndexedFaceSet {{
        coord DEF points Coordinate {{ point [
{pts} ] }}
        texCoord TextureCoordinate {{ point [
{tc} ] }}
        coordIndex [
{faces(have)} ]
      }}
    }}
    Shape {{ geometry IndexedFaceSet {{ coord USE points coordIndex [
{faces(~have)} ] }} }}
  ]
}}
""")


def obj_scan(mesh, path, texture_name):
    """Scan `mesh` as OBJ + MTL, faces with a missing texture coordinate without `vt`."""
    V, F, uv = mesh.vertices, mesh.faces, mesh.uv
    have = np.isfinite(uv).all(1)[F].all(1)
    lines = [f"mtllib {path.stem}.mtl", "usemtl skin"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in V]
    lines += [f"vt {u:.8f} {v:.8f}" for u, v in np.nan_to_num(uv)]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in F[have] + 1]
    lines += [f"f {a} {b} {c}" for a, b, c in F[~have] + 1]
    path.write_text("\n".join(lines) + "\n")
    path.with_suffix(".mtl").write_text(f"newmtl skin\nmap_Kd {texture_name}\n")


def glb_scan(mesh, path, texture):
    """Scan `mesh` as binary glTF by trimesh, in metres, the texture (PNG) embedded. The
    vertices without texture coordinates go into a second primitive without TEXCOORD_0 (glTF
    has no missing value)."""
    V, F, uv = mesh.vertices / 1000.0, mesh.faces, mesh.uv
    have = np.isfinite(uv).all(1)[F].all(1)
    scene = trimesh.Scene()
    img = Image.open(texture).convert("RGB")
    textured = trimesh.Trimesh(V, F[have], process=False,
                               visual=trimesh.visual.TextureVisuals(uv=np.nan_to_num(uv), image=img))
    scene.add_geometry(textured, geom_name="skin")
    if (~have).any():
        scene.add_geometry(trimesh.Trimesh(V, F[~have], process=False), geom_name="rest")
    scene.export(path)


def _copy_rest(src, dst, landmarks=True, skip=()):
    (dst / "scans").mkdir(parents=True)
    shutil.copytree(src / "gt", dst / "gt")
    shutil.copy(src / "template.txt", dst / "template.txt")
    (dst / "landmarks").mkdir()
    for p in (src / "landmarks").iterdir():
        if landmarks and p.name.split(".")[0] not in skip:
            shutil.copy(p, dst / "landmarks" / p.name)


def mixed_dataset(src, dst, kinds):
    """Dataset `dst`: the scans of `src`, scan NAME written as kinds[NAME] (ply, wrl, glb, obj);
    the glTF scans without landmark files."""
    _copy_rest(src, dst, skip=[n for n, k in kinds.items() if k == "glb"])
    for p in sorted((src / "scans").glob("*.ply")):
        kind, out = kinds[p.stem], dst / "scans"
        if kind == "ply":
            shutil.copy(p, out / p.name)
            shutil.copy(p.with_suffix(".png"), out / f"{p.stem}.png")
            continue
        m = read_mesh(p)
        if kind == "wrl":
            Image.open(m.texture).convert("RGB").save(out / f"{p.stem}.bmp")
            vrml_scan(m, out / f"{p.stem}.wrl", f"{p.stem}.bmp")
        elif kind == "obj":
            shutil.copy(m.texture, out / f"{p.stem}.png")
            obj_scan(m, out / f"{p.stem}.obj", f"{p.stem}.png")
        else:
            glb_scan(m, out / f"{p.stem}.glb", m.texture)


def stl_dataset(src, dst, ascii_names):
    """Dataset `dst`: the scans of `src` as STL by trimesh (ASCII for `ascii_names`, else
    binary), landmarks as in `src`."""
    _copy_rest(src, dst)
    for p in sorted((src / "scans").glob("*.ply")):
        m = read_mesh(p, no_texture=True)
        kind = "stl_ascii" if p.stem in ascii_names else "stl"
        trimesh.Trimesh(m.vertices, m.faces, process=False).export(dst / "scans" / f"{p.stem}.stl",
                                                                   file_type=kind)


def plain_dataset(src, dst):
    _copy_rest(src, dst)
    for p in sorted((src / "scans").glob("*.ply")):
        m = read_mesh(p)
        write_ply(dst / "scans" / p.name, Mesh(m.vertices, m.faces), single=True)


def mean_error(data, out):
    """The true correspondence error (mm) of a build: the mean over every counted point of
    every scan's registration but the template's."""
    from oracles import build_correspondence_errors

    errs = build_correspondence_errors(data, out)
    return float(np.concatenate([e[c] for e, c in errs.values()]).mean())


# ------------------------------------------------------------------------------- the builds

@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    root = tmp_path_factory.mktemp("scan_formats")
    res = run_cli("simulate", root / "sim", *SMALL, "-q")
    assert res.returncode == 0, res.stderr
    return root


@pytest.mark.build
def test_vrml_bmp_gltf_obj_and_ply_build_the_all_ply_correspondence(simulated, tmp_path):
    """face02 as VRML + BMP, face03 as glTF in metres (no landmark file), face04 as OBJ, the
    template face01 as PLY: within 3 % of the true correspondence error of the same faces all
    as PLY, with the glTF scan's landmark file missing there too (both builds find its
    landmarks themselves: what is compared is what the formats change); a texture for every
    scan, covering as much and as true to the ground truth as the PLY scan's. (Against an
    all-PLY build whose face03 has its manual landmarks the error is 3.4 % higher on this
    4-scan dataset: landmark-auto's own error on one of three scans, not the formats'.)"""
    sim = simulated / "sim"
    kinds = {"face01": "ply", "face02": "wrl", "face03": "glb", "face04": "obj"}
    mixed = tmp_path / "mixed"
    mixed_dataset(sim, mixed, kinds)
    same = tmp_path / "ply"  # the same faces as PLY, the same landmark files
    _copy_rest(sim, same, skip=["face03"])
    for p in (sim / "scans").iterdir():
        shutil.copy(p, same / "scans" / p.name)
    res = make("all", mixed, tmp_path / "b_mixed")
    assert f"facecli clean: {mixed}/scans/face03.glb: glTF is in metres: converted to " \
        "millimetres" in res.stderr.splitlines()
    res = make("all", same, tmp_path / "b_ply")
    assert "glTF is in metres: converted to millimetres" not in res.stderr
    out, ply = tmp_path / "b_mixed", tmp_path / "b_ply"
    import json

    from facecli.formats.images import read_image

    from oracles import evaluate_texture

    for n in kinds:  # a texture for every scan, as much of it and as true as from the PLY
        clean = read_mesh(out / "clean" / f"{n}.ply")
        assert clean.texture is not None and clean.uv is not None, n
        covered = [(read_image(b / "textures" / f"{n}.exr")[:, :, 3] > 0).mean() for b in (out, ply)]
        assert covered[0] >= 0.99 * covered[1], (n, covered)
        if n != "face01":
            errors = [evaluate_texture(d, b, n, b / "textures" / f"{n}.exr", "face01")[0]
                      for d, b in ((mixed, out), (same, ply))]
            assert errors[0] <= WITHIN * errors[1], (n, errors)
    assert read_mesh(out / "clean" / "face02.ply").texture.name == "face02.bmp"
    auto = json.loads((out / "landmarks" / "face03.json").read_text())
    assert auto["source"] == "auto"
    ours, theirs = mean_error(mixed, out), mean_error(same, tmp_path / "b_ply")
    print(f"true correspondence error: mixed formats {ours:.4f} mm, all PLY {theirs:.4f} mm, "
          f"ratio {ours / theirs:.4f}")
    assert ours <= WITHIN * theirs, (ours, theirs)


@pytest.mark.build
def test_binary_and_ascii_stl_build_the_shape_only_ply_model(simulated, tmp_path):
    """The same faces as binary STL (face01, face03) and ASCII STL (face02, face04): a
    shape-only model whose true correspondence error is within 3 % of the shape-only PLY
    build's (the same positions and faces as plain PLYs)."""
    sim = simulated / "sim"
    stl_dataset(sim, tmp_path / "stl", ascii_names={"face02", "face04"})
    plain_dataset(sim, tmp_path / "plain")
    res = make("all", tmp_path / "stl", tmp_path / "b_stl")
    assert "a shape-only model" in res.stdout + res.stderr
    make("all", tmp_path / "plain", tmp_path / "b_plain")
    assert not (tmp_path / "b_stl" / "textures").exists()
    from facecli.model import AppearanceModel

    assert set(AppearanceModel.load(tmp_path / "b_stl" / "model.npz").parts()) == {"shape"}
    ours = mean_error(tmp_path / "stl", tmp_path / "b_stl")
    theirs = mean_error(tmp_path / "plain", tmp_path / "b_plain")
    print(f"true correspondence error: STL {ours:.4f} mm, plain PLY {theirs:.4f} mm, "
          f"ratio {ours / theirs:.4f}")
    assert ours <= WITHIN * theirs, (ours, theirs)
    assert Path(tmp_path / "b_stl" / "model.npz").is_file()
