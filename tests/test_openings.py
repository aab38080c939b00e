"""Templates that are not discs (issue 24, item 5): a template with holes that the scans share
(open eyes and mouth, `facecli simulate --openings`) keeps them, and the texture space made for
it flattens the disc its holes filled virtually make; a mesh that is no disc even then is one
line that says why."""

import shutil

import numpy as np
import pytest

from facecli.formats.images import linear_to_srgb, read_image
from facecli.formats.mesh import Mesh, read_mesh, write_ply
from facecli.geometry.closest import interpolate
from facecli.geometry.raster import rasterize
from facecli.synthetic.groundtruth import load_gt, sidecar_path

from conftest import curved_patch, make, patch_landmarks, run_cli


def _signed_areas(uv, F):
    a, b, c = uv[F[:, 0]], uv[F[:, 1]], uv[F[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])


def _patch_with_openings():
    """A curved face-like patch with two eye holes and a mouth slit: V, F, uv, landmarks."""
    from facecli.geometry.meshops import remove_unreferenced

    V, F, uv = curved_patch(60, 48)
    L = patch_landmarks(V, uv)
    c = uv[F].mean(1)
    opening = np.zeros(len(F), bool)
    for (u0, v0), (a, b) in (((0.3, 0.72), (0.08, 0.03)), ((0.7, 0.72), (0.08, 0.03)),
                             ((0.5, 0.3), (0.12, 0.025))):
        opening |= ((c[:, 0] - u0) / a) ** 2 + ((c[:, 1] - v0) / b) ** 2 < 1
    used, F = remove_unreferenced(V, F[~opening])
    return V[used], F, uv[used], L


@pytest.mark.parametrize("faces", ["as made", "reversed"])
def test_flatten_fills_holes_virtually_and_drops_the_fill(faces):
    """Three holes: every vertex gets a texture coordinate in [0, 1]², no real triangle folds,
    the outer border lies on the square's edges, the face's orientation holds, and the holes
    stay holes in the texture space (their texels belong to no face)."""
    import igl

    from facecli.geometry.flatten import fill_holes, flatten
    from facecli.geometry.meshops import boundary_edges

    V, F, uv, L = _patch_with_openings()
    if faces == "reversed":
        F = F[:, ::-1].copy()
    assert len(igl.boundary_loop_all(F)) == 4
    out = flatten(V, F, L)
    assert out.shape == (len(V), 2) and np.isfinite(out).all()
    assert (out >= 0).all() and (out <= 1).all()
    area = _signed_areas(out, F)
    assert (np.sign(area) == np.sign(np.median(area))).all()  # no fold
    Vf, Ff, outer = fill_holes(V, F)
    assert len(Vf) == len(V) + 3 and len(boundary_edges(Ff)) == len(outer)
    assert np.array_equal(Ff[:len(F)], F)
    on_edge = np.isclose(out[outer], 0, atol=1e-9) | np.isclose(out[outer], 1, atol=1e-9)
    assert on_edge.any(1).all()  # the outer border on the square's edges
    tri, _ = rasterize(out, F, 128, 96)
    covered = tri >= 0
    assert 0.85 < covered.mean() < 0.99  # the holes are holes of the texture space
    # the holes sit where they are on the face: an eye's centre is no texel of any face
    for centre in (L[4:6].mean(0), L[7:9].mean(0)):
        k = int(np.argmin(((V - centre) ** 2).sum(1)))
        col, row = int(out[k, 0] * 128), int((1 - out[k, 1]) * 96)
        assert not covered[row, col]
    _, luv = _at(V, F, out, L)
    assert luv[8, 0] > luv[4, 0] and luv[6, 1] > luv[0, 1]


def _at(V, F, uv, points):
    from facecli.geometry.closest import closest_points

    _, tri, _, bary = closest_points(V, F, points)
    return tri, interpolate(uv, F, tri, bary)


def _torus(nu=24, nv=12):
    """A torus grid mesh (R 60, r 20 mm) with one quad cut out: a handle, one boundary loop."""
    u, v = np.meshgrid(np.arange(nu) * 2 * np.pi / nu, np.arange(nv) * 2 * np.pi / nv)
    V = np.c_[((60 + 20 * np.cos(v)) * np.cos(u)).ravel(),
              ((60 + 20 * np.cos(v)) * np.sin(u)).ravel(), (20 * np.sin(v)).ravel()]
    i = np.arange(nu * nv).reshape(nv, nu)
    a, b = i, np.roll(i, -1, 1)
    c, d = np.roll(i, -1, 0), np.roll(np.roll(i, -1, 0), -1, 1)
    F = np.stack([np.c_[a.ravel(), b.ravel(), d.ravel()], np.c_[a.ravel(), d.ravel(), c.ravel()]],
                 1).reshape(-1, 3)  # the two triangles of each quad in turn
    return V, F[2:], F[:2]  # quad 0 cut out


def test_flatten_says_why_a_mesh_with_a_handle_or_without_a_border_cannot_be_flattened():
    from facecli.errors import InputError
    from facecli.geometry.flatten import flatten

    V, F, quad = _torus()
    with pytest.raises(InputError, match=r"not a disc with its holes filled \(Euler "
                                         r"characteristic -1, 1 boundary loops: a handle"):
        flatten(V, F)
    with pytest.raises(InputError, match="has no border"):  # the quad put back
        flatten(V, np.r_[F, quad])


def test_prune_closes_the_templates_own_holes_and_keeps_the_ones_the_scans_share():
    """A template hole whose rim the registrations put over holes of the scans (an opening)
    stays open; one where they find surface (the template scan's own gap) is closed."""
    import igl

    from facecli.stages.prune import prune_template

    V, F, uv = curved_patch(60, 48)
    c = uv[F].mean(1)
    F = F[(np.hypot(c[:, 0] - 0.3, c[:, 1] - 0.6) > 0.06) & (np.hypot(c[:, 0] - 0.7, c[:, 1] - 0.6) > 0.06)]
    left = np.unique(F[np.hypot(*(uv[F].mean(1) - [0.3, 0.6]).T) < 0.1])
    border = np.zeros((4, len(V)), bool)
    over = np.zeros((4, len(V)), bool)
    over[1:3, left] = True  # two of four scans have a hole at the left one, none at the right
    for holes, n_loops in ((None, 1), (over, 2)):
        kept, faces = prune_template(V, F, border, holes)
        assert len(kept) == len(np.unique(F)) and len(igl.boundary_loop_all(faces)) == n_loops
    kept, faces = prune_template(V, F, border, over)
    loops = igl.boundary_loop_all(faces)
    inner = min(loops, key=len)
    assert np.hypot(*(uv[kept][inner].mean(0) - [0.3, 0.6])) < 0.03  # the shared one


# ---------------------------------------------------------------- a whole build: make all

def position_coded_dataset(src, dst, margin=30.0):
    """Dataset `dst`: the scans of the simulated dataset `src` as vertex-coloured PLYs whose
    colour says where each vertex truly lies on the template's face: the template subject's
    true surface at the vertex's true source point, in the template scan's frame, scaled into
    [0, 1] by (position − lo) / span. Returns (lo (3,), span mm). A texel's colour then names
    the place its colour was taken from, on the template, to ~1 mm (8-bit colours)."""
    (dst / "scans").mkdir(parents=True)
    for part in ("landmarks", "gt"):
        shutil.copytree(src / part, dst / part)
    shutil.copy(src / "template.txt", dst / "template.txt")
    template = (src / "template.txt").read_text().split()[0]
    gt_t = load_gt(sidecar_path(src, template))
    G, T = gt_t["gt_vertices_posed"], gt_t["src_triangles"].astype(np.int64)

    def on_template(name):
        gt = load_gt(sidecar_path(src, name))
        return interpolate(G, T, gt["scan_src_tri"].astype(np.int64),
                           gt["scan_src_bary"].astype(np.float64))

    P = on_template(template)
    lo = P.min(0) - margin
    span = float((P.max(0) + margin - lo).max())
    for p in sorted((src / "scans").glob("*.ply")):
        m = read_mesh(p, no_texture=True)
        write_ply(dst / "scans" / p.name,
                  Mesh(m.vertices, m.faces, colors=(on_template(p.stem) - lo) / span), single=True)
    return lo, span


def texel_places(out, name, lo, span):
    """For scan `name`'s texture in build `out` of a position-coded dataset: the distance (q,)
    mm from each valid texel's point on the pruned template to the place its colour came from,
    and the share of the template's texels that are valid."""
    t = read_mesh(out / "template" / "template.ply", no_texture=True)
    img = read_image(out / "textures" / f"{name}.exr")
    h, w = img.shape[:2]
    tri, bary = rasterize(t.uv, t.faces, w, h)
    mask = tri >= 0
    points = np.einsum("qk,qkd->qd", bary[mask], t.vertices[t.faces[tri[mask]]])
    ok = img[mask][:, 3] > 0.5
    came_from = linear_to_srgb(img[mask][:, :3]) * span + lo
    return np.linalg.norm(came_from - points, axis=1)[ok], float(ok.mean())


@pytest.fixture(scope="module")
def openings(tmp_path_factory):
    """Four small simulated scans with open eyes and mouth, position-coded vertex colours, and
    their `make all` build (a texture space of 256×128 made for the template): (data, out,
    (lo, span))."""
    root = tmp_path_factory.mktemp("openings")
    res = run_cli("simulate", root / "sim", "--openings", "--scans", 4, "--vertices", 5000,
                  "--texture-size", "256x128", "-q")
    assert res.returncode == 0, res.stderr
    code = position_coded_dataset(root / "sim", root / "vc")
    make("all", root / "vc", root / "out", "PRUNE_OPTS=--texture-size 256x128")
    return root / "vc", root / "out", code


@pytest.mark.build
def test_a_template_with_open_eyes_and_mouth_builds_and_its_textures_take_colour_from_the_right_place(
        openings):
    """measured at these 5 000 vertices: median 0.90-1.22 mm from the true place, 97.7-98.2 %
    of the texels valid, on the three scans but the template (at 8 000, docs/accuracy.md:
    0.95-1.26 mm, 98.3-98.8 %; closing the openings instead, as prune did, left 95.3-96.0 %
    valid, colour smeared over them from their rims)."""
    import igl

    data, out, (lo, span) = openings
    template = read_mesh(out / "template" / "template.ply", no_texture=True)
    # the openings stay holes of the model: the outer border and at least eyes and mouth
    assert len(igl.boundary_loop_all(template.faces)) >= 4
    names = sorted(p.stem for p in (data / "scans").glob("*.ply"))
    tname = (data / "template.txt").read_text().split()[0]
    for name in names:
        d, valid = texel_places(out, name, lo, span)
        print(name, f"median {np.median(d):.2f} mm, p95 {np.percentile(d, 95):.2f}, "
                    f"{100 * valid:.1f} % valid")
        assert np.median(d) <= (0.6 if name == tname else 3.0), name
        assert valid >= 0.9, name


def test_openings_lie_between_the_eye_and_mouth_corners_and_leave_the_corners_on_the_face():
    from facecli.synthetic.scans import _canonical_layout, openings_mask

    canon = _canonical_layout()
    L = canon[:9]
    inside = np.array([L[4:6].mean(0), L[7:9].mean(0), L[1:3].mean(0)])
    assert openings_mask(inside, canon).all()
    assert not openings_mask(L, canon).any()  # every landmark stays on the surface
    assert not openings_mask(L[[4, 5, 7, 8, 1, 2]] + [[2.5, 0], [-2.5, 0], [2.5, 0], [-2.5, 0],
                                                       [3.5, 0], [-3.5, 0]], canon).any()


def test_simulate_refuses_openings_on_raw_busts_in_one_line(tmp_path):
    from conftest import run_in_process

    res = run_in_process("simulate", tmp_path / "d", "--raw", "--openings", "--scans", 2)
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert res.stderr.splitlines() == [
        "facecli simulate: error: --openings makes cropped scans, not --raw busts"]
    assert not (tmp_path / "d").exists()
