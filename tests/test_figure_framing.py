"""Figures are framed by the face (issue 11, item 5): whatever the mesh's axes and its texture
layout, mode sheets and mesh figures show a front view (the face upright and symmetric about the
image's vertical axis, the eyes in the observer's order) and a profile view (the nose at the
side, the face's depth horizontal); registration figures list the landmark residuals.

The template is sample_data's face01 turned by a random rotation, with texture coordinates that
are a planar map of the face turned by 90° (so "up" taken from the UV layout points sideways).
Its texture carries coloured discs at four landmarks; the tests find the discs in the rendered
images, so they check where the face is in the picture, not just that a picture exists.
"""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facecli.formats.images import read_image, write_image
from facecli.formats.landmarks import read_landmarks, write_landmarks_json
from facecli.formats.mesh import Mesh, read_mesh, write_ply

from conftest import SAMPLE, covered, one_line_error, run_cli

pytestmark = pytest.mark.usefixtures("gl")

# landmark index -> (disc colour in the texture, its name in the checks)
MARKERS = {3: ((1.0, 0.0, 0.0), "nose_tip"), 0: ((0.0, 0.0, 1.0), "chin"),
           4: ((0.0, 1.0, 0.0), "left_eye_left"), 8: ((1.0, 0.0, 1.0), "right_eye_right"),
           1: ((0.0, 1.0, 1.0), "mouth_left")}
DISC_MM = 5.0
TEX = 256
# mode_sheet's layout (figures.mode_sheet): label column, header rows, the gap between views
LEFT, TOP, GAP = 190, 130, 24
PANEL = (240, 280)


@pytest.fixture(scope="module")
def template():
    """face01 of sample_data turned by a random rotation and moved; uv a planar map of the face
    turned by 90° about (½, ½); a texture with the marker discs. Returns a dict: vertices,
    faces, uv, texture (TEX, TEX, 3), landmarks (9, 3), their closest surface points snapped
    (9, 3) on triangle (9,) at barycentric (9, 3), rotation (3, 3)."""
    from facecli.formats.mesh import read_mesh
    from facecli.geometry.closest import closest_points

    scan = read_mesh(SAMPLE / "scans" / "face01.ply", no_texture=True)
    L0 = read_landmarks(SAMPLE / "landmarks" / "face01.pp")
    V0 = scan.vertices
    # a planar map in the scan's own frame (near upright), then turned by 90°: u runs down the
    # face, v across it
    lo, span = V0[:, :2].min(0), np.ptp(V0[:, :2], axis=0).max() * 1.02
    planar = (V0[:, :2] - lo) / span + (1 - np.ptp(V0[:, :2], axis=0) / span) / 2

    def turned(uv):
        return np.c_[1 - uv[:, 1], uv[:, 0]]

    uv = turned(planar)
    Q = Rotation.random(random_state=20261215).as_matrix()
    shift = np.array([310.0, -45.0, 820.0])
    V, L = V0 @ Q.T + shift, L0 @ Q.T + shift
    # the texture: skin, with a disc of each marker's colour around its landmark
    luv = turned((L0[:, :2] - lo) / span + (1 - np.ptp(V0[:, :2], axis=0) / span) / 2)
    jj, ii = np.mgrid[0:TEX, 0:TEX]
    tu, tv = (ii + 0.5) / TEX, 1 - (jj + 0.5) / TEX
    tex = np.empty((TEX, TEX, 3), np.float32)
    tex[:] = (0.80, 0.66, 0.57)
    for k, (color, _) in MARKERS.items():
        inside = np.hypot(tu - luv[k, 0], tv - luv[k, 1]) * span < DISC_MM
        tex[inside] = color
    _, tri, snapped, bary = closest_points(V, scan.faces, L)
    return {"vertices": V, "faces": scan.faces, "uv": uv, "texture": tex, "landmarks": L,
            "triangle": tri, "barycentric": bary, "snapped": snapped, "rotation": Q}


def one_face_model(t):
    """A model whose mean shape is the template (one shape mode: size; one texture mode:
    brightness) with the marker texture as its mean texture."""
    from facecli.geometry.layout import to_paper_layout
    from facecli.model import AppearanceModel, PCAModel

    V = t["vertices"]
    size = V - V.mean(0)
    basis = to_paper_layout(size[None])[0]
    shape = PCAModel(to_paper_layout(V[None])[0], (basis / np.linalg.norm(basis))[:, None],
                     np.array([400.0]), None, 400.0)
    mask = np.ones((TEX, TEX), bool)
    mean = np.concatenate([t["texture"][:, :, c][mask] for c in range(3)]).astype(np.float64)
    bright = np.ones_like(mean) / np.sqrt(len(mean))
    texture = PCAModel(mean, bright[:, None], np.array([1e-4]), None, 1e-4)
    return AppearanceModel(shape=shape, faces=t["faces"], uv=t["uv"], names=np.array(["face01"]),
                           texture=texture, texture_mask=mask, shape_reference=shape.mean,
                           texture_reference=mean)


def markers(img):
    """{name: (x, y) pixel centroid} of the marker discs visible in image (h, w, 3|4)."""
    rgb = np.asarray(img, np.float32)[:, :, :3]
    r, g, b = rgb[:, :, 0], rgb[:, :, 1], rgb[:, :, 2]
    lit = rgb.max(2) > 0.2
    kinds = {"nose_tip": lit & (g < 0.35 * r) & (b < 0.35 * r),
             "chin": lit & (r < 0.35 * b) & (g < 0.35 * b),
             "left_eye_left": lit & (r < 0.35 * g) & (b < 0.35 * g),
             "right_eye_right": lit & (g < 0.35 * np.minimum(r, b)),
             "mouth_left": lit & (r < 0.35 * np.minimum(g, b))}
    out = {}
    for name, m in kinds.items():
        if m.sum() >= 4:
            ys, xs = np.nonzero(m)
            out[name] = (xs.mean(), ys.mean())
    return out


def assert_front(panel, what):
    """The face upright, seen from the front: the nose tip on the face's vertical axis above
    the chin, the eyes above the nose, left_eye_left on the observer's left."""
    m = markers(panel)
    assert set(m) == {"nose_tip", "chin", "left_eye_left", "right_eye_right", "mouth_left"}, \
        (what, m)
    ys, xs = np.nonzero(covered(panel))
    width = xs.max() - xs.min()
    middle = (xs.max() + xs.min()) / 2
    (nx, ny), (cx, cy) = m["nose_tip"], m["chin"]
    (lx, ly), (rx, ry) = m["left_eye_left"], m["right_eye_right"]
    assert abs(nx - middle) < 0.08 * width, (what, "nose off the vertical axis", nx, middle)
    assert abs(cx - nx) < 0.08 * width, (what, "chin not below the nose", cx, nx)
    assert cy - ny > 0.2 * (ys.max() - ys.min()), (what, "nose not above the chin", ny, cy)
    assert lx < nx - 0.2 * width and rx > nx + 0.2 * width, (what, "eyes' order", lx, nx, rx)
    assert max(ly, ry) < ny and abs(ly - ry) < 0.08 * width, (what, "eyes not level above", ly,
                                                              ry, ny)
    mx, my = m["mouth_left"]
    assert mx < nx and ny < my < cy, (what, "mouth_left not left, between nose and chin")


def assert_profile(panel, what):
    """A side view from the face's right (the observer's left): the nose tip at the right edge
    of the face, ahead of the eye and the mouth corner on that side; the eye above the nose, the
    mouth below it; the face taller than deep. (The midline's chin is edge-on here.)"""
    m = markers(panel)
    assert {"nose_tip", "left_eye_left", "mouth_left"} <= set(m), (what, m)
    assert "right_eye_right" not in m, (what, "both eyes seen: not a profile", m)
    ys, xs = np.nonzero(covered(panel))
    width, height = xs.max() - xs.min(), ys.max() - ys.min()
    (nx, ny), (ex, ey), (mx, my) = m["nose_tip"], m["left_eye_left"], m["mouth_left"]
    assert height > 1.6 * width, (what, "the face's depth is not horizontal", width, height)
    assert nx > xs.min() + 0.75 * width, (what, "the nose is not at the side", nx, xs.min(),
                                          width)
    assert nx > ex + 0.25 * width and nx > mx + 0.15 * width, (what, nx, ex, mx)
    assert ey < ny < my, (what, "not upright", ey, ny, my)


def sheet_panels(img, pw, ph):
    """The mean face's front and profile panels of a one-mode mode sheet."""
    front = img[TOP:TOP + ph, LEFT + pw:LEFT + 2 * pw]
    x = LEFT + 3 * pw + GAP + pw
    return front, img[TOP:TOP + ph, x:x + pw]


# ------------------------------------------------------------------------------ mode sheets

@pytest.mark.parametrize("with_landmarks", [True, False], ids=["landmarks", "shape-only"])
def test_mode_sheet_shows_front_and_profile_whatever_the_axes_and_uv_layout(template,
                                                                            with_landmarks):
    from facecli.figures import mode_sheet

    model = one_face_model(template)
    lm = (template["triangle"], template["barycentric"]) if with_landmarks else None
    img = mode_sheet(model, "shape", 1, panel=PANEL, landmarks=lm)
    front, profile = sheet_panels(img, *PANEL)
    assert_front(front, "mode sheet front")
    assert_profile(profile, "mode sheet profile")


def test_model_frame_is_the_template_landmarks_frame_on_the_mean(template):
    from facecli import render as R
    from facecli.figures import landmarks_on, model_frame

    model = one_face_model(template)
    frame = model_frame(model, (template["triangle"], template["barycentric"]))
    placed = landmarks_on(template["vertices"], template["faces"], template["triangle"],
                          template["barycentric"])
    assert np.abs(placed - template["snapped"]).max() < 1e-6
    want = R.landmark_frame(template["landmarks"])
    assert frame.right @ want.right > 0.999 and frame.up @ want.up > 0.999
    # the landmark frame of the unturned face is the face's: eyes left to right, bridge above
    Q = template["rotation"]
    L0 = (template["landmarks"] - template["landmarks"].mean(0)) @ Q
    f0 = R.landmark_frame(L0)
    assert f0.right @ (L0[8] - L0[4]) > 0 and f0.up @ (L0[6] - L0[0]) > 0
    assert f0.normal @ (L0[3] - L0[[1, 2, 4, 5, 7, 8]].mean(0)) > 0


def test_shape_frame_agrees_with_the_landmarks_on_rotated_scans(template):
    """Without landmarks the frame comes from the shape; on sample scans in random poses it is
    within a few degrees of the landmarks' (right) and within 20° (up: the landmarks' eye/mouth
    plane leans back from the face's principal plane)."""
    from facecli import render as R
    from facecli.formats.mesh import read_mesh

    rng = np.random.default_rng(7)
    for name in ("face02", "face05"):
        scan = read_mesh(SAMPLE / "scans" / f"{name}.ply", no_texture=True)
        L = read_landmarks(SAMPLE / "landmarks" / f"{name}.pp")
        Q = Rotation.random(random_state=rng.integers(2 ** 31)).as_matrix()
        uv = np.c_[rng.random(len(scan.vertices)), rng.random(len(scan.vertices))]
        f = R.face_frame(scan.vertices @ Q.T, uv)
        want = R.landmark_frame(L @ Q.T)
        assert f.right @ want.right > np.cos(np.radians(8)), (name, f.right @ want.right)
        assert f.up @ want.up > np.cos(np.radians(20)), (name, f.up @ want.up)


@pytest.mark.build  # the shared sfm dataset and eight frames
def test_shape_frame_of_round_cropped_faces_is_upright(sfm_data):
    """Faces cropped by a ball (the sfm population) or tightly (simpop09) are about as
    mirror-symmetric top to bottom as left to right; of the nearly equal mirror planes the
    midline is the one with a nose profile. Before, these came out on their side (80-96° off)
    in every pose; now up is within 30° of the landmarks' (sfm_data's sfm06 still is not:
    no start of the mirror search finds its midline)."""
    from facecli import render as R

    from conftest import SIMPOP

    cases = [(sfm_data, "sfm02"), (sfm_data, "sfm05")]
    if SIMPOP.is_dir():
        cases.append((SIMPOP, "simpop09"))
    rng = np.random.default_rng(3)
    for data, name in cases:
        path = next(p for p in (data / "scans").glob(f"{name}.*") if p.suffix in (".ply", ".obj"))
        scan = read_mesh(path, no_texture=True)
        L = read_landmarks(next((data / "landmarks").glob(f"{name}.*")))
        for Q in (np.eye(3), Rotation.random(random_state=rng.integers(2 ** 31)).as_matrix()):
            f, want = R.face_frame(scan.vertices @ Q.T), R.landmark_frame(L @ Q.T)
            assert f.up @ want.up > np.cos(np.radians(30)), (name, f.up @ want.up)


# ----------------------------------------------------------------------------- mesh figures

def test_mesh_figure_of_a_rotated_scan_shows_front_and_profile(template):
    from facecli.figures import mesh_figure

    pw, ph = 300, 340
    img = mesh_figure(template["vertices"], template["faces"], template["uv"],
                      template["texture"], panel=(pw, ph))
    assert_front(img[70:70 + ph, :pw], "mesh front")
    assert_profile(img[70:70 + ph, pw:2 * pw], "mesh profile")


# ------------------------------------------------------------------------------------- CLI

@pytest.fixture(scope="module")
def files(template, tmp_path_factory):
    """The one-face model (model.npz), the template's landmarks as prune writes them, and the
    template as a scan (PLY + texture) with its own landmarks."""
    from facecli.formats.archive import save_npz
    from facecli.geometry.closest import interpolate

    d = tmp_path_factory.mktemp("framing")
    model = one_face_model(template)
    save_npz(d / "model.npz", "model", model.to_arrays())
    t = template
    luv = interpolate(t["uv"], t["faces"], t["triangle"], t["barycentric"])
    write_landmarks_json(d / "template.json", t["landmarks"], triangle=t["triangle"],
                         barycentric=t["barycentric"], uv=luv,
                         provenance={"facecli": "0", "stages": {"prune": {}}, "inputs": {}})
    write_landmarks_json(d / "scan_lm.json", t["snapped"], triangle=t["triangle"],
                         barycentric=t["barycentric"], uv=luv,
                         provenance={"facecli": "0", "stages": {"annotate-import": {}},
                                     "inputs": {}})
    write_image(d / "scan.png", t["texture"])
    write_ply(d / "scan.ply", Mesh(t["vertices"], t["faces"], t["uv"]), texture_name="scan.png")
    return d


def test_render_figures_with_the_template_landmarks(files, tmp_path):
    out = tmp_path / "figs"
    res = run_cli("render", "figures", files / "model.npz", "--modes", 1, "--landmarks",
                  files / "template.json", "-o", out)
    assert res.returncode == 0, res.stderr
    front, profile = sheet_panels(read_image(out / "modes_shape.png"), 300, 360)
    assert_front(front, "render figures front")
    assert_profile(profile, "render figures profile")


def test_render_figures_refuses_landmarks_that_are_not_the_templates(files, tmp_path):
    cases = [(files / "scan_lm.json", "not the pruned template's landmarks")]
    bad = tmp_path / "other.json"
    doc = json.loads((files / "template.json").read_text())
    doc["triangle"][3] = 10 ** 6
    bad.write_text(json.dumps(doc))
    cases.append((bad, "not landmarks of"))
    for path, needle in cases:
        for command in (("figures", "-o", tmp_path / "figs"), ("modes", "-o", tmp_path / "m.png")):
            res = run_cli("render", command[0], files / "model.npz", "--landmarks", path,
                          *command[1:])
            line = one_line_error(res)
            assert res.returncode == 4 and needle in line and path.name in line, line
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob("figs/*.png"))


def test_registration_figure_lists_the_landmark_residuals(template):
    from facecli.figures import landmarks_on, registration_figure

    t = template
    V, F = t["vertices"], t["faces"]
    shift = np.array([0.3, 0.0, 0.0])
    reg = V + shift
    reg_lm = landmarks_on(reg, F, t["triangle"], t["barycentric"])
    assert np.abs(reg_lm - (t["snapped"] + shift)).max() < 1e-6
    offsets = np.linspace(0.5, 4.5, 9)  # mm, each landmark moved along a different direction
    dirs = np.random.default_rng(3).normal(size=(9, 3))
    scan_lm = reg_lm + offsets[:, None] * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    pw, ph = 300, 340
    img, st = registration_figure(reg, F, V, F, t["uv"], t["texture"], panel=(pw, ph),
                                  scan_landmarks=scan_lm, reg_landmarks=reg_lm)
    assert np.allclose(st["residuals"], offsets, atol=1e-6)
    assert st["residual_max"] == pytest.approx(4.5) and st["residual_mean"] == pytest.approx(2.5)
    # the scan (left column) framed by its landmarks: front then profile
    assert_front(img[110:110 + ph, 110:110 + pw], "registration front")
    assert_profile(img[110 + ph:110 + 2 * ph, 110:110 + pw], "registration profile")
    # the residual list under the views, the largest in red
    foot = img[110 + 2 * ph:]
    assert covered(foot[:90]).sum() > 2000
    red = (foot[:, :, 0] > 0.55) & (foot[:, :, 1] < 0.3) & (foot[:, :, 2] < 0.3)
    assert red.sum() > 30
    _, none = registration_figure(reg, F, V, F, t["uv"], t["texture"], panel=(pw, ph))
    assert "residuals" not in none


def test_render_registration_reports_the_landmark_residuals(files, tmp_path):
    out = tmp_path / "reg.png"
    res = run_cli("render", "registration", files / "scan.ply", files / "scan.ply",
                  "--landmarks", files / "scan_lm.json", "--template-landmarks",
                  files / "template.json", "-o", out)
    assert res.returncode == 0, res.stderr
    assert "landmark residuals mean 0.00 mm, max 0.00 mm" in res.stderr, res.stderr
    img = read_image(out)
    assert_front(img[110:610, 110:550], "render registration front")
    res = run_cli("render", "registration", files / "scan.ply", files / "scan.ply",
                  "--template-landmarks", files / "template.json", "-o", tmp_path / "x.png")
    assert res.returncode == 2 and "--template-landmarks needs --landmarks" in res.stderr
    assert not (tmp_path / "x.png").exists()


def test_meshmonk_template_in_any_pose_shows_front_and_profile():
    """The issue's case: MeshMonk's Template.obj (its own UV layout, which turned the face about
    130° and showed its back) in a random pose, drawn with a marker texture in that layout."""
    from facecli.figures import mesh_figure
    from facecli.formats.mesh import read_mesh

    from conftest import MESHMONK

    path = MESHMONK / "Template.obj"
    if not path.is_file():
        pytest.skip("../shared/data/meshmonk_reference is not here")
    mesh = read_mesh(path, no_texture=True)
    index = json.loads((MESHMONK / "Template_landmarks9.json").read_text())["indices_0based"]
    V, F, uv = mesh.vertices, mesh.faces, mesh.uv
    e = np.r_[F[:, [0, 1]], F[:, [1, 2]]]
    mm_per_uv = np.median(np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
                          / np.maximum(np.linalg.norm(uv[e[:, 0]] - uv[e[:, 1]], axis=1), 1e-9))
    jj, ii = np.mgrid[0:TEX, 0:TEX]
    tu, tv = (ii + 0.5) / TEX, 1 - (jj + 0.5) / TEX
    tex = np.empty((TEX, TEX, 3), np.float32)
    tex[:] = (0.80, 0.66, 0.57)
    for k, (color, _) in MARKERS.items():
        tex[np.hypot(tu - uv[index[k], 0], tv - uv[index[k], 1]) * mm_per_uv < DISC_MM] = color
    Q = Rotation.random(random_state=110).as_matrix()
    pw, ph = 300, 340
    img = mesh_figure(V @ Q.T + 500.0, F, uv, tex, panel=(pw, ph))
    assert_front(img[70:70 + ph, :pw], "MeshMonk front")
    assert_profile(img[70:70 + ph, pw:2 * pw], "MeshMonk profile")


@pytest.mark.usefixtures("gl")
def test_render_mesh_draws_a_vertex_coloured_scan_in_its_own_colours(tmp_path):
    """A PLY whose colour lives on its vertices (no texture image) is drawn in those colours,
    not in the neutral skin colour of an uncoloured mesh."""
    from conftest import curved_patch

    V, F, _ = curved_patch()
    red = np.tile([0.9, 0.1, 0.1], (len(V), 1))
    write_ply(tmp_path / "red.ply", Mesh(V, F, colors=red))
    write_ply(tmp_path / "plain.ply", Mesh(V, F))
    for name in ("red", "plain"):
        res = run_cli("render", "mesh", tmp_path / f"{name}.ply", "-o", tmp_path / f"{name}.png")
        assert res.returncode == 0, res.stderr
    img = read_image(tmp_path / "red.png")[..., :3]
    reddish = (img[..., 0] > 0.45) & (img[..., 1] < 0.2) & (img[..., 2] < 0.2)
    plain = read_image(tmp_path / "plain.png")[..., :3]
    assert reddish.sum() > 2000, reddish.sum()
    assert ((plain[..., 0] > 0.45) & (plain[..., 1] < 0.2) & (plain[..., 2] < 0.2)).sum() < 50
