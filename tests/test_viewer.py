"""The interactive viewer: its state without a window, and polyscope on a virtual screen (Xvfb).

The polyscope tests run in child processes (polyscope is one global window per process) with
DISPLAY pointing at an Xvfb server (conftest's `display` fixture). They skip, naming the Debian
package, when Xvfb is not installed; the tests never install anything.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from facecli.formats.images import read_image
from facecli.formats.mesh import read_mesh

from conftest import covered, display_env, fake_model, one_line_error, run_cli, run_in_process, toy_face

# ----------------------------------------------------------------------- state, no window

def test_model_state_sliders_move_shape_or_texture_reset_and_refuse_bad_modes():
    from facecli.errors import FaceCliError
    from facecli.viewer import ModelState

    st = ModelState(fake_model(True))
    assert st.parts == ["combined", "shape", "texture"] and st.part == "combined"
    V0, T0 = st.face()
    assert T0.shape == (48, 64, 4)
    st.set_mode_value("shape", 1, 3.0)
    assert st.part == "shape"
    V1, T1 = st.face()
    assert np.abs(V1 - V0).max() > 1.0 and np.allclose(T1, T0)  # shape moves, mean texture
    st.set_mode_value("texture", 1, -3.0)
    V2, T2 = st.face()
    assert np.allclose(V2, V0) and np.abs(T2 - T0).max() > 0.1  # mean shape, texture changes
    st.random(seed=1)
    assert np.abs(st.values["texture"]).max() <= 3.0 and st.values["texture"].any()
    st.reset()
    assert all(not v.any() for v in st.values.values())
    with pytest.raises(FaceCliError, match="modes 1..2"):
        st.set_mode_value("shape", 3, 1.0)
    with pytest.raises(FaceCliError, match="no texture model"):
        ModelState(fake_model(False)).set_mode_value("texture", 1, 1.0)
    assert ModelState(fake_model(False)).face()[1] is None


def test_save_face_writes_a_textured_ply(tmp_path):
    from facecli.viewer import ModelState, save_face

    st = ModelState(fake_model(True))
    st.set_mode_value("combined", 1, 2.0)
    save_face(st, tmp_path / "face.ply")
    mesh = read_mesh(tmp_path / "face.ply")
    V, _ = st.face()
    assert np.allclose(mesh.vertices, V)
    assert mesh.texture.name == "face.png" and read_image(mesh.texture).shape == (48, 64, 3)


# ------------------------------------------------------------------------- Xvfb, polyscope

@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("viewer") / "model.npz"
    fake_model(True).save(p)
    return p


SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from facecli.formats.images import write_image
    from facecli.model import AppearanceModel
    from facecli.viewer import ModelViewer

    model_path, out = sys.argv[1], sys.argv[2]
    v = ModelViewer(AppearanceModel.load(model_path), size=(640, 480), backend="openGL3_glfw",
                    save_dir=out)
    shots = {"mean": v.screenshot()}
    v.set_mode_value("shape", 1, 3.0)                  # a slider, moved from code
    shots["shape1"] = v.screenshot()
    v.set_mode_value("texture", 1, -3.0)
    shots["texture1"] = v.screenshot()
    v.reset()
    shots["reset"] = v.screenshot()
    v.show(frames=3)                                   # the window, with its panel
    shots["after_show"] = v.screenshot()
    v.random_face(seed=3)
    v.save_ply(out + "/random.ply")
    v.screenshot(out + "/shot.png")
    for k, img in shots.items():
        write_image(f"{out}/{k}.png", img)
    # Random face's message on a model of 14 modes, then the panel drawn again
    v.message = "combined model, " + ", ".join(f"{k}: +1.00" for k in range(1, 15)) + " s.d."
    v.show(frames=3)
    print(json.dumps({"backend": v._ps.get_render_engine_backend_name(),
                      "panel": v.panel_box, "window": v._ps.get_window_size()}))
""")


@pytest.mark.usefixtures("gl")
@pytest.mark.build  # slow (several seconds): make test runs it, make test-fast not
def test_model_viewer_under_xvfb_slider_changes_the_image(display, model_path, tmp_path):
    res = subprocess.run([sys.executable, "-c", SCRIPT, str(model_path), str(tmp_path)],
                         capture_output=True, text=True, env=display_env(display), timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    info = json.loads(res.stdout.strip().splitlines()[-1])
    assert info["backend"] == "openGL3_glfw"  # a real window on the X server
    img = {k: read_image(tmp_path / f"{k}.png") for k in ("mean", "shape1", "texture1", "reset")}
    assert img["mean"].shape == (480, 640, 3)
    on = covered(img["mean"])
    ys, xs = np.nonzero(on)
    assert on.mean() > 0.05  # the face is drawn
    assert abs(xs.mean() - 320) < 64 and abs(ys.mean() - 240) < 48  # in the middle
    assert (covered(img["shape1"]) != on).mean() > 0.01  # the silhouette moved
    diff = np.abs(img["texture1"] - img["reset"]).max(2)
    assert (diff > 0.1).mean() > 0.02  # the colours changed
    assert np.abs(img["reset"] - img["mean"]).max() < 0.05  # reset: the mean again
    assert np.abs(read_image(tmp_path / "after_show.png") - img["mean"]).max() < 0.05
    assert read_mesh(tmp_path / "random.ply").texture.name == "random.png"
    assert read_image(tmp_path / "shot.png").shape == (480, 640, 3)
    # the panel keeps its width with a long message (it wraps) and stays in the window: it
    # grew over the face and out of the window, clipping the lines after "Random face"
    x, y, w, h = info["panel"]
    assert tuple(info["window"]) == (640, 480)
    assert x + w < 0.6 * 640 and y + h <= 480, info["panel"]


@pytest.mark.usefixtures("gl")
@pytest.mark.build  # slow (several seconds): make test runs it, make test-fast not
def test_view_screenshots_follow_the_sliders_and_show_a_mesh_texture(display, model_path, tmp_path):
    env = display_env(display)
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    res = run_cli("view", model_path, "--size", "500x400", "--screenshot", a, env=env)
    assert res.returncode == 0, res.stderr
    res = run_cli("view", model_path, "--model", "shape", "--set", "1=-3", "--size",
                      "500x400", "--screenshot", b, env=env)
    assert res.returncode == 0, res.stderr
    assert "shape model, 1: -3.00 s.d." in res.stderr
    ia, ib = read_image(a), read_image(b)
    assert ia.shape == (400, 500, 3)
    assert (covered(ia) != covered(ib)).mean() > 0.01

    # meshes: a textured PLY with its landmarks
    from facecli.formats.images import write_image
    from facecli.formats.landmarks import write_landmarks_json
    from facecli.formats.mesh import Mesh, write_ply

    V, F, uv, L, _ = toy_face()
    tex = np.zeros((32, 32, 3), np.float32)
    tex[:, :16] = (0.1, 0.3, 0.9)
    tex[:, 16:] = (0.9, 0.2, 0.1)
    write_image(tmp_path / "s.png", tex)
    write_ply(tmp_path / "s.ply", Mesh(V, F, uv), texture_name="s.png")
    write_landmarks_json(tmp_path / "s.json", L)
    c = tmp_path / "c.png"
    res = run_cli("view", tmp_path / "s.ply", tmp_path / "s.json", "--size", "500x400",
                      "--screenshot", c, env=env)
    assert res.returncode == 0, res.stderr
    img = read_image(c)
    face = img[covered(img)]
    assert (face[:, 2] > face[:, 0] + 0.2).mean() > 0.1  # the blue half of the texture
    assert (face[:, 0] > face[:, 2] + 0.2).mean() > 0.1  # and the red half

    # a scan whose colour is on its vertices: drawn in it (the viewer drew it skin-grey)
    colours = np.where((V[:, 0] < np.median(V[:, 0]))[:, None], (0.1, 0.8, 0.2), (0.9, 0.1, 0.8))
    write_ply(tmp_path / "v.ply", Mesh(V, F, None, colors=colours))
    v = tmp_path / "v.png"
    res = run_cli("view", tmp_path / "v.ply", "--size", "500x400", "--screenshot", v, env=env)
    assert res.returncode == 0, res.stderr
    img = read_image(v)
    face = img[covered(img)]
    assert (face[:, 1] > face[:, 0] + 0.2).mean() > 0.1  # green
    assert (face[:, 0] > face[:, 1] + 0.2).mean() > 0.1  # and magenta


def test_view_errors_are_one_line_and_write_nothing(model_path, tmp_path, monkeypatch):
    env = dict(os.environ)
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    monkeypatch.delenv("DISPLAY", raising=False)  # the in-process cases see no screen either
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    cases = [
        (("view", model_path), "no display"),  # interactive, but no screen
        (("view", model_path, "--set", "7=1", "--screenshot", tmp_path / "x.png"), "modes 1.."),
        (("view", model_path, "--set", "one=1", "--screenshot", tmp_path / "x.png"), "--set"),
        (("view", tmp_path / "missing.ply", "--screenshot", tmp_path / "x.png"), "no such file"),
        (("view", model_path, model_path, "--screenshot", tmp_path / "x.png"), "on its own"),
    ]
    for i, (args, needle) in enumerate(cases):
        res = run_cli(*args, env=env) if i == 0 else run_in_process(*args)
        line = one_line_error(res)
        assert needle in line and line.startswith("facecli view"), line
    assert not (tmp_path / "x.png").exists()
