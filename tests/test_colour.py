"""Colour as scans carry it (design.md, issue 11 items 3, 4 and 7): vertex-coloured PLYs, OBJ atlases
with seams, scans without colour (shape-only models), and the colour space of the EXRs facecli
writes. The readers and stages are tested on small meshes; whole models through `make all`
(marked build) on small simulated datasets converted in the test."""

from pathlib import Path

import numpy as np
import pytest

from facecli.formats.images import read_image, write_image
from facecli.formats.mesh import Mesh, read_mesh, write_ply

from conftest import curved_patch
from make_support import facecli_command

# ------------------------------------------------------------------------- EXR colour space

def test_every_exr_says_linear_rec709(tmp_path):
    import OpenImageIO as oiio

    path = tmp_path / "t.exr"
    write_image(path, np.full((3, 5, 4), 0.25, np.float32), metadata={"x": "y"})
    spec = oiio.ImageInput.open(str(path)).spec()
    assert spec.getattribute("oiio:ColorSpace") == "lin_rec709_scene"
    np.testing.assert_allclose(spec.getattribute("chromaticities"),
                               [0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290], atol=1e-6)
    assert spec.getattribute("x") == "y"
    np.testing.assert_array_equal(read_image(path), np.full((3, 5, 4), 0.25, np.float32))
    # PNG previews carry no such claim (they are sRGB-encoded 8-bit)
    write_image(tmp_path / "t.png", np.full((3, 5, 3), 0.25, np.float32))
    png = oiio.ImageInput.open(str(tmp_path / "t.png")).spec()
    assert png.getattribute("chromaticities") is None


# ---------------------------------------------------------------------- readers and writers

def _grid(nx=30, ny=24):
    V, F, uv = curved_patch(nx, ny)
    return V, F, uv


def _seamed_obj(path, V, F, uv, cut=0.5, texture="tex.png"):
    """An OBJ atlas with a seam: faces whose centre lies right of u = `cut` take their texture
    coordinates from a second copy of the vt table shifted by +0.25 in v (modulo nothing: the
    test only needs them to differ); returns the per-corner uv (m, 3, 2) written."""
    right = uv[F].mean(1)[:, 0] > cut
    vt = np.r_[uv, np.c_[uv[:, 0], uv[:, 1] * 0.5 + 0.25]]
    T = np.where(right[:, None], F + len(uv), F)
    lines = [f"mtllib {path.stem}.mtl", "usemtl skin"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in V]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in vt]
    lines += [f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}"
              for (a, b, c), (ta, tb, tc) in zip(F, T)]
    path.write_text("\n".join(lines) + "\n")
    (path.parent / f"{path.stem}.mtl").write_text(f"newmtl skin\nmap_Kd {texture}\n")
    return vt[T]


def test_obj_atlas_keeps_every_corners_texture_coordinate(tmp_path):
    V, F, uv = _grid()
    write_image(tmp_path / "my face.png", np.full((8, 8, 3), 0.5, np.float32))
    corners = _seamed_obj(tmp_path / "s.obj", V, F, uv, texture="my face.png")
    m = read_mesh(tmp_path / "s.obj")
    assert m.texture.name == "my face.png"  # a name with a space is one name
    assert m.has_seams
    np.testing.assert_allclose(m.corner_uv(), corners, atol=1e-6)
    # the per-vertex API still gives one texture coordinate per vertex (one of its corners')
    assert m.uv.shape == (len(V), 2) and np.isfinite(m.uv).all()
    match = np.isclose(m.uv[F], corners, atol=1e-6).all(-1)  # (m, 3): the vertex's uv is this corner's
    one_of_its = np.zeros(len(V), bool)
    np.logical_or.at(one_of_its, F.ravel(), match.ravel())
    assert one_of_its.all()
    # a facecli PLY keeps the corners (face list texcoord, as MeshLab writes them)
    write_ply(tmp_path / "s.ply", m, texture_name="my face.png")
    back = read_mesh(tmp_path / "s.ply")
    np.testing.assert_allclose(back.corner_uv(), corners, atol=1e-6)
    np.testing.assert_allclose(back.uv, m.uv)
    # unwelded: per-vertex uv describe every corner, positions unchanged
    flat, vertex = m.unwelded()
    np.testing.assert_allclose(flat.uv[flat.faces], corners, atol=1e-6)
    np.testing.assert_allclose(flat.vertices, V[vertex], atol=1e-5)  # OBJ: 6 decimals
    np.testing.assert_array_equal(vertex[flat.faces], F)


def test_obj_without_seams_has_no_corner_table(tmp_path):
    V, F, uv = _grid()
    write_image(tmp_path / "tex.png", np.full((8, 8, 3), 0.5, np.float32))
    _seamed_obj(tmp_path / "s.obj", V, F, uv, cut=2.0)  # no face right of u = 2: no seam
    m = read_mesh(tmp_path / "s.obj")
    assert not m.has_seams and m.faces_uv is None
    np.testing.assert_allclose(m.corner_uv(), uv[F], atol=1e-6)


@pytest.mark.parametrize("kind", ["uchar", "float", "obj"])
def test_vertex_colours_are_read_as_srgb_in_unit_range(tmp_path, kind):
    V, F, _ = _grid()
    rgb8 = np.random.default_rng(1).integers(0, 256, (len(V), 3))
    if kind == "uchar":
        write_ply(tmp_path / "c.ply", Mesh(V, F, colors=rgb8 / 255.0))
        path = tmp_path / "c.ply"
    elif kind == "float":
        head = ["ply", "format ascii 1.0", f"element vertex {len(V)}", "property float x",
                "property float y", "property float z", "property float red",
                "property float green", "property float blue", "property float alpha",
                f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
        rows = [" ".join(f"{x:.6f}" for x in (*v, *(c / 255.0), 1.0)) for v, c in zip(V, rgb8)]
        rows += [f"3 {a} {b} {c}" for a, b, c in F]
        path = tmp_path / "c.ply"
        path.write_text("\n".join(head + rows) + "\n")
    else:
        rows = [f"v {x:.6f} {y:.6f} {z:.6f} {r / 255:.6f} {g / 255:.6f} {b / 255:.6f}"
                for (x, y, z), (r, g, b) in zip(V, rgb8)]
        rows += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]
        path = tmp_path / "c.obj"
        path.write_text("\n".join(rows) + "\n")
    m = read_mesh(path)
    np.testing.assert_allclose(m.colors, rgb8 / 255.0, atol=1e-6)
    assert "red" not in m.props and "alpha" not in m.props and m.uv is None
    assert read_mesh(path, no_texture=True).colors is None  # shape only


# ----------------------------------------------------------- texture spaces: prune, flatten

def _face_patch():
    """A curved patch as a face: vertices (n, 3), faces (m, 3), uv (n, 2) and nine landmarks
    placed like a face's (x the observer's right, y up)."""
    from conftest import patch_landmarks

    V, F, uv = curved_patch(40, 32)
    return V, F, uv, patch_landmarks(V, uv)


def _signed_areas(uv, F):
    a, b, c = uv[F[:, 0]], uv[F[:, 1]], uv[F[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])


@pytest.mark.parametrize("faces", ["as made", "reversed"])
def test_flatten_maps_a_disc_onto_the_unit_square_without_folds(faces):
    from facecli.geometry.flatten import flatten
    from facecli.geometry.meshops import boundary_edges
    from facecli.geometry.raster import rasterize

    V, F, uv, L = _face_patch()
    if faces == "reversed":  # the boundary loop runs the other way round
        F = F[:, ::-1].copy()
    rng = np.random.default_rng(0)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    out = flatten(V @ R.T + 500.0, F, L @ R.T + 500.0)  # any pose: the landmarks orient it
    assert out.shape == (len(V), 2) and (out >= 0).all() and (out <= 1).all()
    area = _signed_areas(out, F)
    assert (np.sign(area) == np.sign(np.median(area))).all()  # no fold
    b = np.unique(boundary_edges(F))
    on_edge = np.isclose(out[b], 0, atol=1e-9) | np.isclose(out[b], 1, atol=1e-9)
    assert on_edge.any(1).all()  # the border on the square's edges
    tri, _ = rasterize(out, F, 64, 32)
    assert (tri >= 0).mean() > 0.99  # the whole texture is used
    # u to the observer's right, v up, like the face
    _, luv = _at(V, F, out, L)
    assert luv[8, 0] > luv[4, 0] and luv[2, 0] > luv[1, 0]  # right eye, mouth corner
    assert luv[6, 1] > luv[0, 1]  # nose bridge above the chin


def _at(V, F, uv, points):
    from facecli.geometry.closest import closest_points, interpolate

    _, tri, _, bary = closest_points(V, F, points)
    return tri, interpolate(uv, F, tri, bary)


@pytest.mark.parametrize("kind", ["textured", "vertex", "seams", "plain"])
def test_prune_keeps_makes_or_leaves_out_the_texture_space(tmp_path, kind):
    from facecli.stages.prune import prune

    V, F, uv, L = _face_patch()
    texture = tmp_path / "t.png"
    template = {"textured": Mesh(V, F, uv.copy(), texture),
                "vertex": Mesh(V, F, None, None, colors=np.full((len(V), 3), 0.5)),
                "plain": Mesh(V, F)}.get(kind)
    if kind == "seams":
        write_image(texture, np.full((8, 8, 3), 0.5, np.float32))
        _seamed_obj(tmp_path / "s.obj", V, F, uv, texture="t.png")
        template = read_mesh(tmp_path / "s.obj")
    border = np.zeros((2, len(V)), bool)
    border[1, np.argsort(V[:, 1])[:40]] = True  # one scan misses the lowest points
    pruned, snapped, space = prune(template, border, L)
    kept = pruned.props["full_index"].astype(int)
    assert len(kept) < len(V) and not np.isin(np.argsort(V[:, 1])[:40], kept).any()
    assert space == {"textured": "template", "vertex": "made", "seams": "made",
                     "plain": None}[kind]
    if kind == "textured":
        np.testing.assert_array_equal(pruned.uv, uv[kept])
    elif kind == "plain":
        assert pruned.uv is None and np.isnan(snapped["uv"]).all()
    else:
        assert pruned.faces_uv is None and (pruned.uv >= 0).all() and (pruned.uv <= 1).all()
        area = _signed_areas(pruned.uv, pruned.faces)
        assert (np.sign(area) == np.sign(np.median(area))).all()
        assert np.isfinite(snapped["uv"]).all()


def test_texwarp_interpolates_vertex_colours_in_linear_light():
    """A vertex-coloured scan warped onto itself: each texel's colour is the barycentric blend
    of its triangle's decoded (linear) vertex colours, not the decoded blend of the 8-bit ones."""
    from facecli.formats.images import srgb_to_linear
    from facecli.stages.texwarp import template_texels, warp_texture

    V, F, uv, _ = _face_patch()
    rng = np.random.default_rng(3)
    colors = np.round(rng.uniform(0, 1, (len(V), 3)) * 255) / 255
    scan = Mesh(V, F, None, None, colors=colors)
    template = Mesh(V, F, uv)
    itself = Mesh(V, F, None, None, {"valid": np.ones(len(V))})
    out, mask = warp_texture(template, scan, None, (64, 48), "dense", itself)
    _, tri, bary = template_texels(V, F, uv, 64, 48)
    want = np.einsum("qk,qkc->qc", bary, srgb_to_linear(colors)[F[tri]])
    np.testing.assert_allclose(out[mask][:, :3], want, atol=1e-5)
    assert (out[mask][:, 3] == 1).all() and (out[~mask] == 0).all()


def test_texwarp_samples_an_atlas_through_every_corners_texture_coordinate(tmp_path):
    """A scan whose texture is an atlas with a seam: every texel of the warp onto itself is
    the colour its corner texture coordinates point at (an image whose colour encodes the
    position, so a corner taking the other chart's coordinate shows), up to the texel
    grid's rounding (the two charts of this image show different colours: on the seam, the
    side the closest point lies on decides); the texels along the seam are supplied too."""
    from facecli.formats.images import srgb_to_linear
    from facecli.stages.texwarp import warp_texture

    V, F, uv, _ = _face_patch()
    w, h = 256, 256
    i, j = np.meshgrid(np.arange(w), np.arange(h))
    image = np.stack([(i + 0.5) / w, 1 - (j + 0.5) / h, np.zeros((h, w))], -1).astype(np.float32)
    write_image(tmp_path / "tex.png", image)
    _seamed_obj(tmp_path / "s.obj", V, F, uv)
    scan = read_mesh(tmp_path / "s.obj")
    template = Mesh(V, F, uv)  # the texture space: the seam-free layout
    itself = Mesh(V, F, None, None, {"valid": np.ones(len(V))})
    linear = srgb_to_linear(read_image(tmp_path / "tex.png"))
    out, mask = warp_texture(template, scan, linear, (128, 128), "dense", itself)
    from facecli.geometry.closest import closest_points
    from facecli.stages.texwarp import template_texels

    _, tri, bary = template_texels(V, F, uv, 128, 128)
    points = np.einsum("qk,qkd->qd", bary, V[F[tri]])
    _, stri, _, sbary = closest_points(scan.vertices, scan.faces, points)  # seam: either side
    want = np.einsum("qk,qkd->qd", sbary, scan.corner_uv()[stri])  # what each texel shows
    got = out[mask]
    ok = got[:, 3] > 0
    assert ok.mean() > 0.97  # no strip of missing texels along the seam
    from facecli.formats.images import linear_to_srgb

    shown = linear_to_srgb(got[ok, :3])[:, :2]
    assert np.abs(shown - want[ok]).max() < 3.0 / w


# ------------------------------------------------------ datasets converted from a simulated one

def vertex_coloured_dataset(src, dst):
    """Dataset `dst`: the scans of `src` as PLYs whose colour is on their vertices (uchar
    red/green/blue sampled from their texture at each vertex, missing texture coordinates
    filled over the mesh first: a scanner colours every vertex), no texture coordinates, no
    image; landmarks, template.txt and ground truth as in `src`."""
    from facecli.geometry.meshops import harmonic_fill
    from facecli.geometry.raster import sample_bilinear

    _copy_rest(src, dst)
    for p in sorted((src / "scans").glob("*.ply")):
        m = read_mesh(p)
        known = np.isfinite(m.uv).all(1)
        uv = np.clip(harmonic_fill(m.faces, m.uv, known), 0.0, 1.0)
        colors = sample_bilinear(read_image(m.texture, rgb=True), uv)[0]
        write_ply(dst / "scans" / p.name, Mesh(m.vertices, m.faces, colors=colors), single=True)


def plain_dataset(src, dst):
    """Dataset `dst`: the scans of `src` as plain PLYs (positions and faces only)."""
    _copy_rest(src, dst)
    for p in sorted((src / "scans").glob("*.ply")):
        m = read_mesh(p)
        write_ply(dst / "scans" / p.name, Mesh(m.vertices, m.faces), single=True)


ATLAS_MARGIN = 16  # texels of the other chart each chart's region keeps beyond the cut


def atlas_dataset(src, dst):
    """Dataset `dst`: the scans of `src` as OBJ atlases with a seam down the middle of the face.

    Each texture (W × H) is cut at u = ½ into two charts, stored swapped side by side (the
    right chart first), each with ATLAS_MARGIN texels beyond the cut so that no triangle
    leaves its chart's region; a face goes to the chart of its centre. The vertices of the
    faces along the cut get two `vt`: one per chart. Texel for texel the same colours."""
    _copy_rest(src, dst)
    for p in sorted((src / "scans").glob("*.ply")):
        m = read_mesh(p)
        img = read_image(m.texture)
        h, w = img.shape[:2]
        half = w // 2
        a0, a1 = half - ATLAS_MARGIN, half + ATLAS_MARGIN  # right chart from a0, left to a1
        atlas = np.concatenate([img[:, a0:], img[:, :a1]], axis=1)
        W = atlas.shape[1]
        corners = m.uv[m.faces]  # (m, 3, 2), NaN where missing
        left = np.nanmax(np.nan_to_num(corners[:, :, 0], nan=-1.0), axis=1) < 0.5
        x = corners[:, :, 0] * w  # texel units
        u = np.where(left[:, None], x + (w - a0), x - a0) / W
        vt = np.stack([u, corners[:, :, 1]], -1).reshape(-1, 2)
        have = np.isfinite(vt).all(1).reshape(-1, 3).all(1)
        write_image(dst / "scans" / f"{p.stem} atlas.png", atlas)  # a name with a space
        lines = [f"mtllib {p.stem}.mtl", "usemtl skin"]
        lines += [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in m.vertices]
        lines += [f"vt {a:.8f} {b:.8f}" for a, b in np.nan_to_num(vt)]
        F = m.faces + 1
        T = np.arange(1, 3 * len(F) + 1).reshape(-1, 3)
        lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(F[have], T[have])]
        lines += [f"f {a} {b} {c}" for a, b, c in F[~have]]
        (dst / "scans" / f"{p.stem}.obj").write_text("\n".join(lines) + "\n")
        (dst / "scans" / f"{p.stem}.mtl").write_text(f"newmtl skin\nmap_Kd {p.stem} atlas.png\n")


def _copy_rest(src, dst):
    import shutil

    (dst / "scans").mkdir(parents=True)
    for part in ("landmarks", "gt"):
        shutil.copytree(src / part, dst / part)
    shutil.copy(src / "template.txt", dst / "template.txt")


# ------------------------------------------------------------------ models through `make all`

SMALL = ("--scans", 4, "--vertices", 8000, "--texture-size", "256x128")
MADE = "PRUNE_OPTS=--texture-size 256x128"  # the size of a made texture space (quick)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """A small simulated textured dataset (cylindrical texture maps) and its `make all` build:
    (data folder, build folder)."""
    from conftest import make, run_cli

    root = tmp_path_factory.mktemp("colour")
    res = run_cli("simulate", root / "sim", *SMALL, "-q")
    assert res.returncode == 0, res.stderr
    make("all", root / "sim", root / "b_sim")
    return root / "sim", root / "b_sim"


def _texture_errors(data, out):
    """Texture error (8-bit grey levels, oracles.texture_error) of every scan's warped texture
    but the template's, against the simulator's ground truth: {NAME: error}."""
    from oracles import evaluate_texture

    template = (Path(data) / "template.txt").read_text().split()[0]
    names = sorted(p.stem for p in (Path(out) / "textures").glob("*.exr"))
    return {n: evaluate_texture(data, out, n, Path(out) / "textures" / f"{n}.exr", template)[0]
            for n in names if n != template}


def _model_parts(out):
    from facecli.model import AppearanceModel

    return set(AppearanceModel.load(Path(out) / "model.npz").parts())


@pytest.mark.build
def test_model_from_vertex_coloured_plys(simulated, tmp_path):
    """PLYs whose colour is on their vertices give a textured model: each scan's texture in a
    texture space made for the template (PRUNE_OPTS sets its size), as accurate against the
    ground truth as the textured scans' (within 1.5×)."""
    from conftest import make

    data, textured = simulated
    vertex_coloured_dataset(data, tmp_path / "vc")
    out = tmp_path / "b_vc"
    res = make("all", tmp_path / "vc", out, MADE)
    assert "a texture space made for it (256x128, colour from its vertices)" in res.stderr
    template = read_mesh(out / "template" / "template.ply")
    assert template.uv is not None and template.texture.name == "template.png"
    assert read_image(template.texture).shape == (128, 256, 4)
    assert _model_parts(out) == {"shape", "texture", "combined"}
    exr = read_image(out / "textures" / "face02.exr")
    assert exr.shape == (128, 256, 4) and (exr[:, :, 3] > 0).mean() > 0.9
    ours, theirs = _texture_errors(tmp_path / "vc", out), _texture_errors(data, textured)
    assert set(ours) == set(theirs) and len(ours) == 3
    assert np.mean(list(ours.values())) <= 1.5 * np.mean(list(theirs.values())), (ours, theirs)


@pytest.mark.build
def test_model_from_seamed_obj_atlases(simulated, tmp_path):
    """OBJ atlases with a seam through the face (two vt per seam vertex, a texture name with a
    space) give the colours the cylindrical maps give, along the seam too: texwarp of the
    atlas scan and of the same scan's cylindrical texture agree texel for texel in the
    texture space made for the seamed template, with no strip of missing texels along the
    seam."""
    from conftest import make, run_cli

    data, textured = simulated
    atlas_dataset(data, tmp_path / "obj")
    out = tmp_path / "b_obj"
    res = make("all", tmp_path / "obj", out, MADE)
    assert "a texture space made for it (256x128, colour from its texture)" in res.stderr
    clean = read_mesh(out / "clean" / "face02.ply")
    assert clean.has_seams  # the cleaned scan keeps every corner's texture coordinate
    assert _model_parts(out) == {"shape", "texture", "combined"}
    # the same scan with its cylindrical map, warped into this build's texture space
    ref = tmp_path / "ref.exr"
    r = run_cli("texwarp", textured / "clean" / "face02.ply", out / "landmarks" / "face02.json",
                "--template", out / "template" / "template.ply",
                "--registered", out / "registered" / "face02.ply", "-o", ref, "-q")
    assert r.returncode == 0, r.stderr
    a, b = read_image(out / "textures" / "face02.exr"), read_image(ref)
    va, vb = a[:, :, 3] > 0, b[:, :, 3] > 0
    assert (vb & ~va).sum() < 0.01 * vb.sum()  # the atlas supplies what the map does
    d = np.abs(a[:, :, :3] - b[:, :, :3]).max(-1)[va & vb]
    assert np.percentile(d, 99) < 0.02 and (d > 0.05).mean() < 0.005
    ours, theirs = _texture_errors(tmp_path / "obj", out), _texture_errors(data, textured)
    assert np.mean(list(ours.values())) <= 1.2 * np.mean(list(theirs.values())), (ours, theirs)


@pytest.mark.build
def test_shape_only_scans_build_a_shape_model(simulated, tmp_path):
    """Plain PLYs (positions and faces) build a shape-only model with `make all`, saying so in
    one line: no textures, no texture space, no texture or combined model; figures and the
    evaluation still made."""
    from conftest import make

    data, _ = simulated
    plain_dataset(data, tmp_path / "plain")
    out = tmp_path / "b_plain"
    res = make("all", tmp_path / "plain", out)
    said = [line for line in (res.stdout + res.stderr).splitlines()
            if line.startswith("make: ") and "shape-only" in line]
    assert said == ["make: no scan carries colour: a shape-only model (no textures, no texture "
                    "or combined model)"]
    assert not (out / "textures").exists()
    assert read_mesh(out / "template" / "template.ply").uv is None
    assert _model_parts(out) == {"shape"}
    assert (out / "evaluation.json").is_file() and (out / "figures" / "modes_shape.png").is_file()
    assert (out / "synth" / "mean.ply").is_file()


@pytest.mark.build
def test_no_texture_option_builds_a_shape_model_from_textured_scans(simulated, tmp_path):
    from conftest import make

    data, _ = simulated
    out = tmp_path / "b"
    res = make("all", data, out, "CLEAN_OPTS=--no-texture")
    assert "make: no scan carries colour (CLEAN_OPTS has --no-texture): a shape-only model" in res.stdout + res.stderr
    assert not (out / "textures").exists() and _model_parts(out) == {"shape"}


@pytest.mark.build
def test_a_dataset_mixing_colour_and_none_is_refused_naming_the_scans_without(simulated, tmp_path):
    import shutil
    import subprocess

    from conftest import ROOT

    data, _ = simulated
    plain_dataset(data, tmp_path / "plain")
    mixed = tmp_path / "mixed"
    shutil.copytree(data, mixed)
    for n in ("face03", "face04"):
        (mixed / "scans" / f"{n}.ply").write_bytes((tmp_path / "plain" / "scans" / f"{n}.ply").read_bytes())
    out = tmp_path / "b"
    res = subprocess.run(["make", "all", f"DATA={mixed}", f"OUT={out}"], cwd=ROOT,
                         capture_output=True, text=True)
    assert res.returncode != 0
    first = res.stderr.splitlines()[0]
    assert first.startswith("facecli check-data: error: 2 of 4 scans carry no colour")
    assert f"{mixed}/scans/face03.ply, {mixed}/scans/face04.ply;" in first
    assert "face01" not in first and "Traceback" not in res.stderr
    assert not out.exists() or not any((out / d).exists() for d in ("clean", "full"))
    # the fix named as each user sets it: make's variable, build's option, clean's option
    assert 'clean with CLEAN_OPTS="--no-texture" for a shape-only model' in first
    cli = subprocess.run([*facecli_command(), "check-data", str(mixed), "--colour",
                          str(tmp_path / "colour.mk")], capture_output=True,
                         text=True)
    assert cli.returncode == 3 and "clean with --no-texture for a shape-only" in cli.stderr
    build = subprocess.run([*facecli_command(), "build", str(mixed), str(out), "--dry-run"],
                           capture_output=True, text=True)
    assert build.returncode == 3, build.stderr
    assert 'clean with --clean-opts "--no-texture" for a shape-only' in build.stderr


def test_prune_texture_size_option_defaults_to_the_librarys_size():
    from facecli.cli.pipeline import prune
    from facecli.limits import TEXTURE_SIZE

    (param,) = [p for p in prune.params if p.name == "texture_size"]
    assert param.type.convert(param.default, param, None) == TEXTURE_SIZE


def test_clean_never_fills_texture_coordinates_across_a_seam():
    """An atlas whose two charts sit swapped in the image, with a patch of faces without
    texture coordinates on the seam: clean fills the patch over the mesh, which knows no
    charts; a face it would stretch across the atlas loses its texture coordinates (texwarp then
    flags its texels) instead of showing the wrong part of the image. The rest keep theirs."""
    from facecli.formats.mesh import corner_texcoords
    from facecli.stages.clean import clean_scan

    V, F, uv = curved_patch(40, 32)
    centre = uv[F].mean(1)
    right = centre[:, 0] > 0.5
    corners = uv[F] + np.where(right, -0.5, 0.5)[:, None, None] * [1.0, 0.0]
    patch = (np.abs(centre[:, 0] - 0.5) < 0.06) & (np.abs(centre[:, 1] - 0.5) < 0.1)
    corners[patch] = np.nan  # faces without vt
    vuv, faces_uv, uv_table = corner_texcoords(F, corners, len(V), fill=False)  # as OBJ reads
    assert np.isnan(vuv).any() and faces_uv is not None
    cleaned, report = clean_scan(Mesh(V, F, vuv, None, faces_uv=faces_uv, uv_table=uv_table),
                                 smooth_steps=0)
    assert report["filled_uv"] > 0 and cleaned.has_seams
    c = cleaned.corner_uv()
    have = np.isfinite(c).all(axis=(1, 2))
    assert 0 < (~have).sum() < patch.sum() + 40  # the stretched faces, not the mesh
    P = cleaned.vertices[cleaned.faces]
    area = 0.5 * np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    uv_area = 0.5 * np.abs(_signed_areas(c.reshape(-1, 2), np.arange(3 * len(c)).reshape(-1, 3)))
    ratio = uv_area[have] / area[have]
    assert ratio.max() < 9 * np.median(ratio)  # no face keeps a texture stretched over the atlas
    np.testing.assert_allclose(c[~patch & have], corners[~patch & have])  # the others as read
