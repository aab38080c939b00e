"""Headless rendering: the viewing frame, the offscreen renderer, the figures and `facecli render`.

Everything runs on small synthetic faces (a few thousand vertices) so the whole file takes a few
seconds; the offscreen OpenGL context (EGL, Mesa's software renderer) is made once per process.
"""

import numpy as np
import pytest

from facecli.formats.images import read_image, write_image
from facecli.formats.landmarks import write_landmarks_json
from facecli.formats.mesh import Mesh, write_ply

from conftest import covered, curved_patch, fake_model, one_line_error, run_cli, run_in_process, toy_face
from oracles import coverage_center


@pytest.fixture(scope="module")
def model_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    fake_model(textured=False).save(d / "shape.npz")
    fake_model(textured=True).save(d / "textured.npz")
    return d


@pytest.fixture(scope="module")
def toy_scan(tmp_path_factory):
    """A textured toy scan PLY (+ PNG: top half blue, bottom half red, a green left edge) and
    its landmark JSON."""
    d = tmp_path_factory.mktemp("scan")
    V, F, uv, L, _ = toy_face()
    tex = np.zeros((64, 96, 3), np.float32)
    tex[:32] = (0.2, 0.3, 0.9)
    tex[32:] = (0.9, 0.2, 0.2)
    tex[:, :12] = (0.1, 0.8, 0.1)
    write_image(d / "scan.png", tex)
    write_ply(d / "scan.ply", Mesh(V, F, uv), texture_name="scan.png")
    write_landmarks_json(d / "scan.json", L)
    return d


# ---------------------------------------------------------------------------- frame, camera

def test_face_frame_recovers_the_pose_from_landmarks_uv_or_shape():
    from facecli.render import face_frame

    V, F, uv, L, Rp = toy_face()
    truth = Rp.T  # rows: the face's right, up, out directions in world coordinates
    for frame in (face_frame(V, landmarks=L), face_frame(V, uv=uv), face_frame(V)):
        R = frame.rotation()
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) > 0
        # the normal points the way the nose does, up is up (within a few degrees)
        assert R[2] @ truth[2] > 0.97, R
        assert R[1] @ truth[1] > 0.95, R


@pytest.mark.parametrize("pose", [(0, 0, 0), (0, 180, 0), (180, 0, 0), (0, 90, 0), (37, -140, 75)])
def test_landmark_frame_faces_the_nose_and_is_never_mirrored_in_any_pose(pose):
    from facecli.render import landmark_frame

    V, F, uv, L, Rp = toy_face(pose=pose)
    R = landmark_frame(L).rotation()
    truth = Rp.T  # rows: the face's right, up and out directions
    assert R[2] @ truth[2] > 0.97 and R[1] @ truth[1] > 0.95 and R[0] @ truth[0] > 0.95, R
    assert np.linalg.det(R) > 0


def test_face_frame_ignores_missing_or_degenerate_uv():
    from facecli.render import face_frame

    V, F, uv, L, Rp = toy_face()
    uv = uv.copy()
    uv[::3] = np.nan
    assert face_frame(V, uv=uv).rotation()[2] @ Rp.T[2] > 0.97
    flat = np.zeros_like(uv)  # a model without texture coordinates stores zeros
    assert face_frame(V, uv=flat).rotation()[2] @ Rp.T[2] > 0.97


@pytest.mark.build  # the shared raw busts' simulation (seconds) and nine frames
def test_shape_frame_of_a_raw_bust_is_upright_and_faces_the_viewer_in_any_pose(raw_busts):
    """A head-and-shoulders bust without landmarks (`simulate --raw`: any pose, 12 000
    vertices): the frame from its shape is the face's (up within 20° of the true landmarks'
    chin-to-bridge direction, the normal out of the face), in the pose it was written in and
    turned at random. Before the nose was looked for off the bust's midline and on both sides,
    two of these three came out upside down in every pose."""
    from scipy.spatial.transform import Rotation

    from facecli.formats.mesh import read_mesh
    from facecli.render import face_frame, landmark_frame
    from facecli.synthetic.groundtruth import load_gt

    folder, names = raw_busts
    rng = np.random.default_rng(5)
    for name in names[1:]:  # the first is the cropped template
        scan = read_mesh(folder / "scans" / f"{name}.ply")
        truth = load_gt(folder / "gt" / f"{name}_gt.npz")["landmarks_gt_posed"]
        for Q in (np.eye(3), *Rotation.random(2, random_state=rng.integers(2 ** 31)).as_matrix()):
            frame, want = face_frame(scan.vertices @ Q.T, scan.uv), landmark_frame(truth @ Q.T)
            assert frame.up @ want.up > np.cos(np.radians(20)), (name, frame.up @ want.up)
            assert frame.normal @ want.normal > np.cos(np.radians(20)), name


# ---------------------------------------------------------------------------------- render

@pytest.mark.usefixtures("gl")
def test_render_front_and_profile_centred_on_white():
    from facecli import render as R

    V, F, uv, L, _ = toy_face()
    frame = R.face_frame(V, uv)
    w, h = 320, 400
    areas = {}
    for view in R.VIEWS:
        img = R.render([R.Surface(V, F)], R.view_camera(frame, view, V, w / h), w, h)
        assert img.shape == (h, w, 4) and img.dtype == np.float32
        (cx, cy), (x0, y0, x1, y1) = coverage_center(img)
        assert abs((x0 + x1) / 2 - w / 2) < 0.05 * w and abs((y0 + y1) / 2 - h / 2) < 0.05 * h
        assert (x1 - x0) > 0.25 * w and (y1 - y0) > 0.8 * h  # it fills the frame
        assert np.allclose(img[img[:, :, 3] == 0][:, :3], 1.0)  # plain background
        areas[view] = (img[:, :, 3] > 0.5).sum()
        # shaded: the lit surface is not one flat colour
        assert img[img[:, :, 3] > 0.99][:, :3].std() > 0.01
    assert areas["profile"] < 0.7 * areas["front"]  # a side view of a face is narrower


@pytest.mark.usefixtures("gl")
def test_render_maps_the_texture_the_right_way_up():
    from facecli import render as R

    V, F, uv, L, _ = toy_face(nose=0.0)
    tex = np.zeros((64, 96, 3), np.float32)
    tex[:32] = (0.1, 0.2, 0.9)   # image top (v near 1): blue
    tex[32:] = (0.9, 0.1, 0.1)   # bottom: red
    tex[:, :16] = (0.1, 0.8, 0.1)  # left (u near 0): green
    frame = R.face_frame(V, uv)
    w = h = 300
    img = R.render([R.Surface(V, F, uv, tex)], R.view_camera(frame, "front", V, 1.0), w, h)
    on = img[:, :, 3] > 0.99
    ys, xs = np.nonzero(on)
    top = img[ys.min() + 10, int(xs.mean())]
    bottom = img[ys.max() - 10, int(xs.mean())]
    left = img[int(ys.mean()) + 40, xs.min() + 5]
    assert top[2] > top[0] + 0.3, top          # blue at the top of the image
    assert bottom[0] > bottom[2] + 0.3, bottom  # red at the bottom
    assert left[1] > left[0] + 0.2, left        # green on the observer's left


def test_texture_outside_the_mask_does_not_bleed_black():
    from facecli.render import fill_outside_mask

    rgba = np.zeros((8, 8, 4), np.float32)
    rgba[2:6, 2:6] = (0.5, 0.6, 0.7, 1.0)
    out = fill_outside_mask(rgba)
    assert out.shape == (8, 8, 3)
    assert np.allclose(out, (0.5, 0.6, 0.7))


# --------------------------------------------------------------------------------- figures

@pytest.mark.usefixtures("gl")
@pytest.mark.parametrize("textured", [False, True])
def test_mode_sheet_rows_and_columns_hold_faces_centred_in_their_panels(textured):
    from facecli.figures import mode_sheet

    model = fake_model(textured)
    parts_ = ["combined", "shape", "texture"] if textured else ["shape"]
    for part in parts_:
        img = mode_sheet(model, part, 2, panel=(200, 240))
        assert img.shape[1] >= 800
        h, w = img.shape[:2]
        top, left, pw, ph = 130, 190, 200, 240
        assert h == top + 2 * ph + 50
        on = covered(img)
        for row in range(2):
            band = on[top + row * ph: top + (row + 1) * ph]
            assert band[:, :left].any()  # the row's label
            for col in range(6):
                x0 = left + col * pw + (24 if col >= 3 else 0)
                panel = band[:, x0: x0 + pw]
                ys, xs = np.nonzero(panel)
                assert abs((xs.min() + xs.max()) / 2 - pw / 2) < 0.08 * pw, (part, row, col)
                assert abs((ys.min() + ys.max()) / 2 - ph / 2) < 0.08 * ph, (part, row, col)
        assert on[:top].any()  # title and column headers
        faces = img[top:top + ph, left:left + 3 * pw][on[top:top + ph, left:left + 3 * pw]]
        if textured:
            # the texture model's mode 1 turns the face red on one side and green on the other
            if part == "texture":
                m1 = img[top:top + ph, left:left + pw]
                m3 = img[top:top + ph, left + 2 * pw:left + 3 * pw]
                assert np.abs(m1 - m3).max() > 0.2
        else:
            assert faces.std(0).max() < 0.2  # one neutral colour, shaded


@pytest.mark.usefixtures("gl")
def test_mode_sheet_of_a_missing_part_says_so():
    from facecli.figures import _missing, mode_sheet, variance_plot

    model = fake_model(textured=False)
    for f in (mode_sheet, variance_plot):
        img = f(model, "texture", source="m.npz")
        assert img.shape[1] >= 800 and covered(img).any()
    assert _missing(model, "texture", "m.npz").startswith("no texture model in this file")


@pytest.mark.usefixtures("gl")
def test_variance_shares_and_the_plot_of_bars_and_cumulative_line():
    from facecli.figures import variance_plot, variance_share

    model = fake_model(True)
    assert np.allclose(variance_share(model, "shape"), [10000 / 13000, 2500 / 13000])
    img = variance_plot(model, "combined")
    assert img.shape == (600, 1000, 3)
    # blue bars and a red cumulative line
    blue = (img[:, :, 2] > 0.55) & (img[:, :, 0] < 0.4)
    red = (img[:, :, 0] > 0.8) & (img[:, :, 1] < 0.45)
    assert blue.sum() > 2000 and red.sum() > 200


def test_registration_distances_see_offsets_and_cut_corners():
    from facecli.figures import registration_distances
    from facecli.render import vertex_normals

    nx, ny = 48, 60
    V, F, uv, L, _ = toy_face(nx, ny, nose=0.0)
    assert registration_distances(V, F, V, F).max() < 1e-6
    off = V + 1.5 * vertex_normals(V, F)  # a registration 1.5 mm off the surface
    assert np.median(registration_distances(off, F, V, F)) == pytest.approx(1.5, abs=0.05)
    # a coarse registration with every point on the (curved) surface: its flat triangles cut
    # the curve by R (1 − cos(Δθ/2)) ≈ 0.5 mm between the points, which the scan side sees
    i = np.arange(nx * ny).reshape(ny, nx)[::6, ::6]
    sub = i.ravel()
    r, c = i.shape
    j = np.arange(r * c).reshape(r, c)
    a, b, cc, d = j[:-1, :-1].ravel(), j[:-1, 1:].ravel(), j[1:, :-1].ravel(), j[1:, 1:].ravel()
    Fc = np.r_[np.c_[a, b, d], np.c_[a, d, cc]]
    dc = registration_distances(V[sub], Fc, V, F)
    assert 0.3 < dc.max() < 0.7


# ------------------------------------------------------------------------------------- CLI

@pytest.mark.usefixtures("gl")
@pytest.mark.build  # slow (several seconds): make test runs it, make test-fast not
def test_render_modes_and_figures_write_textured_sheets_and_placeholders(model_files, tmp_path):
    out = tmp_path / "modes.png"
    res = run_cli("render", "modes", model_files / "textured.npz", "-o", out, "--modes", 2)
    assert res.returncode == 0, res.stderr
    assert "combined model" in res.stderr
    img = read_image(out)
    assert img.shape[1] >= 800
    on = covered(img)
    ys, xs = np.nonzero(on[130:])
    assert abs(xs.mean() - img.shape[1] / 2) < 0.1 * img.shape[1]
    # textures are on: the faces are not one colour
    assert img[130:][on[130:]].std(0).max() > 0.05

    res = run_cli("render", "figures", model_files / "shape.npz", "-o", tmp_path / "figs")
    assert res.returncode == 0, res.stderr
    assert "warning" in res.stderr and "texture" in res.stderr
    for part in ("combined", "shape", "texture"):
        for kind in ("modes", "variance"):
            img = read_image(tmp_path / "figs" / f"{kind}_{part}.png")
            assert img.shape[1] >= 800 and covered(img).any()


@pytest.mark.usefixtures("gl")
@pytest.mark.build  # slow (several seconds): make test runs it, make test-fast not
def test_render_mesh_and_registration_show_the_texture_and_invalid_vertices(toy_scan, tmp_path):
    out = tmp_path / "mesh.png"
    res = run_cli("render", "mesh", toy_scan / "scan.ply", "--landmarks",
                      toy_scan / "scan.json", "-o", out)
    assert res.returncode == 0, res.stderr
    img = read_image(out)
    assert img.shape[1] >= 800
    face = img[70:-80][covered(img[70:-80])]
    assert (face[:, 2] > face[:, 0] + 0.3).mean() > 0.1  # the blue texture is on
    assert (face[:, 0] > face[:, 2] + 0.3).mean() > 0.1  # and the red

    V, F, uv, L, _ = toy_face()
    reg = V + np.random.default_rng(1).normal(0, 0.2, V.shape)
    write_ply(tmp_path / "reg.ply", Mesh(reg[::1], F, None, None,
                                         {"valid": (np.arange(len(V)) % 50 > 0).astype(np.uint8)}))
    out = tmp_path / "reg.png"
    res = run_cli("render", "registration", tmp_path / "reg.ply", toy_scan / "scan.ply",
                      "-o", out)
    assert res.returncode == 0, res.stderr
    assert "not valid" in res.stderr
    img = read_image(out)
    assert img.shape[1] >= 800 and covered(img).any()


@pytest.mark.usefixtures("gl")
@pytest.mark.build  # slow (two renders in their own processes): make test runs it
def test_registration_figures_of_two_scans_show_the_same_mm_in_the_same_colour(tmp_path):
    """Each scan's registration figure is drawn in its own process (one make rule per scan):
    on the fixed colour scale, a registration 0.3 mm off everywhere and one 0.3 mm off but
    4 mm in a patch show the 0.3 mm part in the same colours (a per-scan scale, e.g. to the
    99th percentile, would draw it pale on one and orange on the other)."""
    from facecli.figures import DISTANCE_SCALE_MM, distance_colors

    V, F, uv = curved_patch()  # a cylinder about the axis x = 0, z = -60 (r = 80 mm)
    normal = (V - [0.0, V[:, 1].mean(), -60.0]) * [1.0, 0.0, 1.0] / 80.0
    normal[:, 1] = 0.0
    write_ply(tmp_path / "scan.ply", Mesh(V, F, None))
    # the 4 mm patch lies inside the front view's bounds, so both figures frame alike
    patch = (uv[:, 0] > 0.75) & (uv[:, 0] < 0.9) & (uv[:, 1] > 0.3) & (uv[:, 1] < 0.7)
    images = {}
    for name, off in (("near", np.full(len(V), 0.3)), ("far", np.where(patch, 4.0, 0.3))):
        write_ply(tmp_path / f"{name}.ply", Mesh(V + off[:, None] * normal, F, None))
        res = run_cli("render", "registration", tmp_path / f"{name}.ply", tmp_path / "scan.ply",
                      "-o", tmp_path / f"{name}.png")
        assert res.returncode == 0, res.stderr
        assert f"beyond the colour scale's {DISTANCE_SCALE_MM:g} mm" in res.stderr, res.stderr
        assert ("(0 beyond" in res.stderr) == (name == "near"), res.stderr
        images[name] = read_image(tmp_path / f"{name}.png")[..., :3]
    near, far = images["near"], images["far"]
    assert near.shape == far.shape
    # the registration's front view: right of the scan column, in the first row
    left, top, pw, ph = 110, 110, 440, 500  # registration_figure's layout
    a = near[top:top + ph, left + pw:left + 2 * pw]
    b = far[top:top + ph, left + pw:left + 2 * pw]
    drawn = covered(a)
    assert drawn.mean() > 0.3
    same = (np.abs(a - b).max(2) < 0.02)[drawn]
    assert same.mean() > 0.8, same.mean()  # all but the 4 mm patch and its rim
    # and that colour is 0.3 mm's on the fixed scale (shaded: compare hues, not values)
    want = distance_colors([0.3])[0]
    got = np.median(a[drawn], axis=0)
    assert np.abs(got / got.max() - want / want.max()).max() < 0.12, (got, want)


def test_render_registration_colour_scale_defaults_to_the_figures_fixed_scale():
    from facecli.cli.render import render_registration
    from facecli.figures import DISTANCE_SCALE_MM

    (param,) = [p for p in render_registration.params if p.name == "max_distance"]
    assert param.default == DISTANCE_SCALE_MM


def test_distance_colours_are_matplotlibs_ylorrd_without_matplotlib():
    """The registration figure draws without matplotlib (its import was 0.4 s of each scan's
    figure): figures.distance_cmap is YlOrRd's 256-level table, the same colours."""
    from matplotlib import colormaps

    from facecli.figures import DISTANCE_CMAP, distance_cmap, distance_colors

    cmap = colormaps[DISTANCE_CMAP]
    x = np.concatenate([np.linspace(0, 1, 100_001), np.arange(257) / 256,
                        np.nextafter(np.arange(1, 257) / 256, 0),
                        np.random.default_rng(0).random(10_000), [0.0, 1.0]])
    diff = np.abs(distance_cmap(x) - cmap(x)[:, :3])
    assert diff.max() <= 1e-9, diff.max()  # well inside 1/255
    d = np.array([-1.0, 0.0, 0.3, 0.999, 1.0, 2.0, 7.5, np.inf])
    for scale in (1.0, 2.0, 0.25):
        want = cmap(np.clip(d / scale, 0, 1))[:, :3]
        assert np.abs(distance_colors(d, scale) - want).max() <= 1e-9
    assert np.array_equal(distance_cmap([np.nan]), cmap([np.nan])[:, :3])  # black


@pytest.mark.parametrize("vmax", [1.0, 0.5, 2.0, 1.5, 3.0, 0.3, 0.25, 5.0, 0.7, 10.0, 0.05])
def test_registration_colour_bar_has_matplotlibs_ticks_and_labels(vmax):
    """The colour bar's ticks and their labels are those matplotlib's colorbar gives the same
    bar (22 x 800 px at DPI 100, 11 pt labels) on 0..vmax mm."""
    from matplotlib import cm
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    from facecli.figures import _ticks

    fig = Figure(figsize=(11.8, 12.54), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_axes([1020 / 1180, 1 - 990 / 1254, 22 / 1180, 840 / 1254])
    cb = fig.colorbar(cm.ScalarMappable(Normalize(0, vmax), "YlOrRd"), cax=ax, extend="max")
    ax.tick_params(labelsize=11)
    fig.canvas.draw()
    want = [(t, lab.get_text()) for t, lab in zip(cb.get_ticks(), ax.get_yticklabels())
            if -1e-12 <= t <= vmax * (1 + 1e-12)]
    ticks, labels = _ticks(vmax)
    assert [(round(t, 9), s) for t, s in zip(ticks, labels)] == \
        [(round(t, 9), s) for t, s in want]


@pytest.mark.usefixtures("gl")
@pytest.mark.parametrize("beyond", [False, True])
def test_registration_figure_colour_bar_shows_the_scale_and_its_arrow(beyond):
    """The colour bar (Pillow) at registration_figure's layout: the box right of the two panel
    columns, 22 px wide, 1.0 mm at the top, 0 at the bottom, in distance_colors' colours; the
    triangle above it ('extend max') only when some distance is beyond the scale."""
    from facecli.figures import distance_colors, registration_figure

    V, F, uv = curved_patch()
    off = np.full(len(V), 0.2)
    if beyond:
        off[: len(V) // 50] = 3.0
    img, st = registration_figure(V + [0.0, 0.0, 1.0] * off[:, None], F, V, F)
    assert (st["above"] > 0) == beyond
    left, top, pw, ph = 110, 110, 440, 500  # registration_figure's layout
    x, y, w, h = left + 2 * pw + 30, top + 40, 22, 2 * ph - 160
    bar_h = h / 1.05 if beyond else h
    col = img[:, x + w // 2]
    for v in (0.05, 0.3, 0.5, 0.8, 0.97):
        row = int(y + h - v * bar_h)
        assert np.abs(col[row] - distance_colors([v])[0]).max() < 2 / 255, (v, col[row])
    arrow = col[y + 8:int(y + h - h / 1.05) - 2]  # the triangle, below its tip (or the bar)
    top_colour = distance_colors([1.0])[0]
    assert (np.abs(arrow - top_colour).max(1) < 2 / 255).all() == beyond
    assert (col[y - 20:y - 2] > 0.99).all()  # the box's top: the tip, or the bar's top edge
    assert (col[y - 1] < 0.2).all() == (not beyond)
    assert (img[y:y + h, x + w + 12:x + w + 40] < 0.5).any()  # the tick labels
    assert (img[top:top + 2 * ph, left + 2 * pw + 70:] < 0.5).any()  # the axis label


def test_render_errors_are_one_line_and_write_nothing(model_files, toy_scan, tmp_path):
    bad = tmp_path / "notamodel.npz"
    np.savez(bad, x=np.zeros(3))
    cases = [
        (("render", "modes", tmp_path / "missing.npz", "-o", tmp_path / "a.png"), 3,
         "no such file"),
        (("render", "modes", bad, "-o", tmp_path / "b.png"), 3, "notamodel.npz"),
        (("render", "variance", model_files / "shape.npz", "-o", tmp_path / "c.jpg"), 1, ".png"),
        (("render", "mesh", toy_scan / "scan.png", "-o", tmp_path / "d.png"), 3, "scan.png"),
        (("render", "mesh", toy_scan / "scan.ply", "--landmarks", toy_scan / "scan.ply",
          "-o", tmp_path / "e.png"), 4, "scan.ply"),
    ]
    for i, (args, code, needle) in enumerate(cases):
        res = (run_cli if i == 0 else run_in_process)(*args)
        line = one_line_error(res)
        assert res.returncode == code, (args, res.stderr)
        assert needle in line and line.startswith("facecli render"), line
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob("*.jpg"))
    assert not list(tmp_path.glob(".*tmp*"))


def test_render_mesh_draws_a_segments_labels(tmp_path):
    """--labels colours the vertices by their label (face and clothing differ in the image);
    a mesh without labels is a one-line error."""
    V, F, _ = curved_patch(40, 32)
    label = np.where(V[:, 1] > np.median(V[:, 1]), 0, 3).astype(np.uint8)
    write_ply(tmp_path / "seg.ply", Mesh(V, F, props={"label": label}))
    res = run_cli("render", "mesh", tmp_path / "seg.ply", "--labels", "-o", tmp_path / "s.png")
    assert res.returncode == 0, res.stderr
    img = read_image(tmp_path / "s.png")[:, :, :3].reshape(-1, 3)
    blue = (img[:, 2] > img[:, 0] + 0.2).sum()
    pink = (img[:, 0] > img[:, 2] + 0.2).sum()
    assert blue > 1000 and pink > 1000, (blue, pink)
    write_ply(tmp_path / "plain.ply", Mesh(V, F))
    res = run_cli("render", "mesh", tmp_path / "plain.ply", "--labels", "-o", tmp_path / "p.png")
    assert res.returncode != 0 and "no per-vertex label" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
