"""The interactive viewer (polyscope): a model with a slider per mode, or a set of meshes.

`ModelState` is the viewer's state, free of any window: the active model (combined, shape or
texture), each model's parameters in standard deviations, and the face they give. `ModelViewer`
shows that face in polyscope — rotate (left drag), zoom (scroll), pan (right drag) — with a
panel of sliders, Reset, Random face, Save PLY and Screenshot; `set_mode_value(part, mode, sd)`
and `screenshot()` drive it from code (the tests do, under Xvfb). `MeshViewer` shows meshes
(scans, registrations, synthesized faces) with their textures and landmarks.

The display is in the face's own viewing frame (facecli.render.face_frame: x right, y up, z out
of the face), so the home view is the front view whatever the scans' pose; saved faces are in
the model's frame, as `facecli synth` writes them.
"""

from pathlib import Path

import numpy as np

from facecli import render as R
from facecli.errors import FaceCliError

BACKGROUND = (1.0, 1.0, 1.0)
SKIN_LINEAR = tuple(float(x) for x in R.srgb_to_linear(R.SKIN))
SLIDER_SD = 3.0
# the model viewer's panel: its sliders' width (pixels), the line of help above them, and the
# lines it keeps beside the sliders (title, help, model choice, two rows of buttons and a
# message of three lines, with separators)
SLIDER_WIDTH = 220
HELP = "left drag: rotate, scroll: zoom, right drag: pan"
PANEL_LINES = 11


class ViewerError(FaceCliError):
    """The viewer cannot start (no display, no OpenGL) (exit code 1)."""


# ------------------------------------------------------------------------------------ state

class ModelState:
    """What the model viewer shows, as plain data.

    model: an AppearanceModel. `part` is the active model; `values[part]`
    (m,) that model's parameters in standard deviations. The face shown is the active model's
    face (a shape-model face has the mean texture, a texture-model face the mean shape).
    """

    def __init__(self, model, part=None):
        from facecli.figures import model_frame

        self.model = model
        self.parts = model.parts()
        if not self.parts:
            raise FaceCliError("the file holds no model (no *_variance arrays)")
        if part is not None and part not in self.parts:
            raise FaceCliError(f"the file has no {part} model (has: {', '.join(self.parts)})")
        self.part = part or self.parts[0]
        self.values = {p: np.zeros(model.part(p).n_modes) for p in self.parts}
        self.frame = model_frame(model)

    def n_modes(self, part=None):
        return len(self.values[part or self.part])

    def set_mode_value(self, part, mode, sd):
        """Set mode `mode` (from 1) of model `part` to `sd` standard deviations; `part` becomes
        the active model."""
        if part not in self.values:
            raise FaceCliError(f"no {part} model here (has: {', '.join(self.parts)})")
        m = len(self.values[part])
        if not 1 <= int(mode) <= m:
            raise FaceCliError(f"mode {mode}: the {part} model has modes 1..{m}")
        self.values[part][int(mode) - 1] = float(sd)
        self.part = part

    def set_part(self, part):
        if part not in self.values:
            raise FaceCliError(f"no {part} model here (has: {', '.join(self.parts)})")
        self.part = part

    def reset(self):
        """Every model back to its mean."""
        for v in self.values.values():
            v[:] = 0.0

    def random(self, seed=None):
        """Random parameters for the active model: standard normal, clipped to ±3 s.d."""
        rng = np.random.default_rng(seed)
        v = self.values[self.part]
        v[:] = np.clip(rng.standard_normal(len(v)), -SLIDER_SD, SLIDER_SD)

    def params(self):
        """(1, m) parameters of the active model in model units."""
        sdev = self.model.part(self.part).sd
        return (self.values[self.part] * sdev)[None]

    def face(self):
        """(vertices (n, 3) mm in the model frame, texture (H, W, 4) sRGB RGBA or None)."""
        from facecli.figures import model_faces

        verts, textures = model_faces(self.model, self.part, self.params())
        return verts[0], (None if textures is None else textures[0])

    def describe(self):
        """One line: the active model and its non-zero parameters."""
        v = self.values[self.part]
        nz = [f"{i + 1}: {x:+.2f}" for i, x in enumerate(v) if x]
        return f"{self.part} model, " + (", ".join(nz) + " s.d." if nz else "the mean")


def save_face(state, path):
    """Write the face of `state` (a ModelState) as PLY in the model's frame, with the template
    texture coordinates and, for a model with texture, its texture as PNG beside it (the PLY
    references it by name). Returns the path."""
    from facecli.formats.images import write_image
    from facecli.formats.mesh import Mesh, write_ply

    path = Path(path)
    V, tex = state.face()
    texture_name = None
    if tex is not None:
        texture_name = path.stem + ".png"
        write_image(path.with_name(texture_name), R.fill_outside_mask(tex))
    write_ply(path, Mesh(V, state.model.faces, state.model.uv), texture_name=texture_name,
              comments=[f"facecli view: {state.describe()}"])
    return path


# --------------------------------------------------------------------------------- polyscope

def start_polyscope(size=(1280, 800), backend="auto"):
    """Initialize polyscope once per process (`backend` 'auto': a window on the display when
    there is one, else EGL offscreen) and clear the scene. Returns the polyscope module."""
    try:
        import polyscope as ps
    except ImportError as e:
        raise ViewerError(f"the viewer needs the polyscope package ({e}); run `make venv`") \
            from None
    if not ps.is_initialized():
        ps.set_program_name("facecli view")
        ps.set_use_prefs_file(False)
        ps.set_allow_headless_backends(True)
        ps.set_errors_throw_exceptions(True)
        ps.set_verbosity(0)
        ps.set_window_size(*size)
        try:
            ps.init(backend)
        except Exception as e:  # polyscope raises RuntimeError for a missing display/driver
            raise ViewerError(f"cannot start the viewer ({str(e).strip()}); it needs a display "
                              "(or xvfb-run) or EGL (scripts/system-deps.sh)") from None
    else:
        ps.set_window_size(*size)
    ps.remove_all_structures()
    ps.set_up_dir("y_up")
    ps.set_front_dir("z_front")
    ps.set_ground_plane_mode("none")
    ps.set_navigation_style("turntable")
    ps.set_background_color(BACKGROUND)
    ps.set_SSAA_factor(2)
    ps.set_build_default_gui_panels(True)
    ps.set_user_gui_is_on_right_side(True)
    return ps


def _screenshot(ps, path=None):
    """The current view as (H, W, 3) float32 sRGB, written to `path` (PNG) when given."""
    ps.request_redraw()
    buf = ps.screenshot_to_buffer(transparent_bg=False)
    img = buf[:, :, :3].astype(np.float32) / 255.0
    if path is not None:
        from facecli.formats.images import write_image

        write_image(path, img)
    return img


def _front_view(ps, points, fill=0.6):
    """Look at `points` (display coordinates) from the front, the face filling `fill` of the
    window's height (or width): room for the panel beside it."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    lo, hi = P.min(0), P.max(0)
    center = (lo + hi) / 2
    w, h = ps.get_window_size()
    half = max((hi[1] - lo[1]) / 2, (hi[0] - lo[0]) / 2 * h / max(w, 1)) / fill
    dist = half / np.tan(np.radians(ps.get_vertical_fov_degrees()) / 2) + (hi[2] - center[2])
    ps.look_at(tuple(center + np.array([0.0, 0.0, dist])), tuple(center))


def _display(frame, vertices):
    """Vertices (n, 3) in `frame`'s coordinates (x right, y up, z out of the face)."""
    return (np.asarray(vertices, np.float64) - frame.center) @ frame.rotation().T


def _add_texture(mesh, uv, texture, name="texture"):
    mesh.add_parameterization_quantity("uv", np.nan_to_num(np.asarray(uv, np.float64)),
                                       defined_on="vertices", enabled=False)
    # polyscope's materials treat colours as linear light and encode the result: decode sRGB
    rgb = np.ascontiguousarray(R.srgb_to_linear(R.fill_outside_mask(texture)), np.float64)
    mesh.add_color_quantity(name, rgb, defined_on="texture", param_name="uv",
                            image_origin="upper_left", enabled=True)


def panel_layout(psim, labels, help_line):
    """(width, height) of the model panel's contents in pixels: width, that of a slider and
    its longest label (or of the help line, when wider); height, of the sliders' scrolling
    region when they would not fit in the window beside PANEL_LINES other lines, else None."""
    style = psim.GetStyle()
    label = max((psim.CalcTextSize(x)[0] for x in labels), default=0.0)
    width = max(SLIDER_WIDTH + style.ItemInnerSpacing[0] + label, psim.CalcTextSize(help_line)[0])
    row = psim.GetFrameHeightWithSpacing()
    room = psim.GetIO().DisplaySize[1] - PANEL_LINES * row - 2 * style.WindowPadding[1]
    if len(labels) * row <= room:
        return width, None
    return width, max(room, 3 * row)


class ModelViewer:
    """The model viewer: one face of `model`, a slider per mode of the active model.

    size: window (and screenshot) size in pixels; backend: polyscope's ('auto', 'openGL3_glfw',
    'openGL3_egl'); save_dir: where the Save PLY and Screenshot buttons write; state: a
    ModelState to start from (then `model` and `part` are ignored).
    """

    def __init__(self, model, part=None, size=(1280, 800), backend="auto", save_dir=".",
                 name="model", state=None):
        self.state = state if state is not None else ModelState(model, part)
        model = self.state.model
        self.save_dir = Path(save_dir)
        self.name = name
        self.message = ""
        self.panel_box = None
        self._ps = start_polyscope(size, backend)
        self._ps.set_build_default_gui_panels(False)
        self._ps.set_user_gui_is_on_right_side(False)
        # the camera frames the mean face, so every face is seen at the same scale
        values = {p: v.copy() for p, v in self.state.values.items()}
        self.state.reset()
        V, tex = self.state.face()
        self.state.values = values
        self._mesh = self._ps.register_surface_mesh(
            "face", _display(self.state.frame, V), np.asarray(model.faces),
            smooth_shade=True, color=SKIN_LINEAR, material="clay", back_face_policy="identical")
        self._has_texture = tex is not None
        if self._has_texture:
            _add_texture(self._mesh, model.uv, tex)
        self._home = _display(self.state.frame, V)
        self.reset_view()
        self.update()

    # -- driven from code or the panel
    def set_mode_value(self, part, mode, sd):
        """Set mode `mode` (from 1) of `part` to `sd` s.d. and show the new face."""
        self.state.set_mode_value(part, mode, sd)
        self.update()

    def set_part(self, part):
        self.state.set_part(part)
        self.update()

    def reset_view(self):
        """The camera back to the front view of the mean face."""
        _front_view(self._ps, self._home)

    def reset(self):
        self.state.reset()
        self.update()

    def random_face(self, seed=None):
        self.state.random(seed)
        self.update()

    def update(self):
        """Push the state's face to the display."""
        V, tex = self.state.face()
        self._mesh.update_vertex_positions(_display(self.state.frame, V))
        if tex is not None:
            _add_texture(self._mesh, self.state.model.uv, tex)
        self._ps.request_redraw()

    def save_ply(self, path):
        """Write the current face as PLY (+ texture PNG beside it); see save_face."""
        return save_face(self.state, path)

    def screenshot(self, path=None):
        """The current view (H, W, 3) float32 sRGB, without the panel; PNG to `path` if given."""
        return _screenshot(self._ps, path)

    def show(self, frames=None):
        """Open the window with the panel and run until it is closed (or for `frames` frames)."""
        if self._ps.is_headless():
            raise ViewerError("no display to open the viewer on (set DISPLAY, or run under "
                              "xvfb-run; --screenshot works without one)")
        self._ps.set_user_callback(self._panel)
        try:
            self._ps.show(frames)
        finally:
            self._ps.clear_user_callback()

    # -- the panel
    def _next_name(self, stem, suffix):
        self.save_dir.mkdir(parents=True, exist_ok=True)
        i = 1
        while (self.save_dir / f"{stem}_{i:03d}{suffix}").exists():
            i += 1
        return self.save_dir / f"{stem}_{i:03d}{suffix}"

    def _panel(self):
        import polyscope.imgui as psim

        from facecli.figures import variance_share

        st = self.state
        share = variance_share(st.model, st.part)
        labels = [f"mode {k + 1} ({100 * share[k]:.1f} %)" for k in range(st.n_modes())]
        width, rows_height = panel_layout(psim, labels, HELP)
        # every line wraps at the sliders' width (a Random face's message lists every mode: the
        # panel grew with it over the face and out of the window)
        psim.PushTextWrapPos(psim.GetCursorPosX() + width)
        psim.TextWrapped(f"facecli view: {self.name}")
        psim.TextWrapped(HELP)
        psim.Separator()
        for i, p in enumerate(st.parts):
            if i:
                psim.SameLine()
            if psim.RadioButton(p, st.part == p):
                self.set_part(p)
        changed = False
        scrolled = rows_height is not None
        if scrolled:  # more modes than the window holds: they scroll, the buttons stay
            psim.BeginChild("modes", (width + psim.GetStyle().ScrollbarSize, rows_height))
        psim.PushItemWidth(SLIDER_WIDTH)
        for k, label in enumerate(labels):
            ch, val = psim.SliderFloat(label, float(st.values[st.part][k]), -SLIDER_SD,
                                       SLIDER_SD, format="%+.2f s.d.")
            if ch:
                st.values[st.part][k] = val
                changed = True
        psim.PopItemWidth()
        if scrolled:
            psim.EndChild()
        if changed:
            self.update()
        psim.Separator()
        if psim.Button("Reset"):
            self.reset()
            self.reset_view()
            self.message = "reset to the mean face and the front view"
        psim.SameLine()
        if psim.Button("Random face"):
            self.random_face()
            self.message = st.describe()
        if psim.Button("Save PLY"):
            try:
                self.message = f"saved {self.save_ply(self._next_name('face', '.ply'))}"
            except (OSError, FaceCliError) as e:
                self.message = f"cannot save: {e}"
        psim.SameLine()
        if psim.Button("Screenshot"):
            try:
                path = self._next_name("screenshot", ".png")
                self.screenshot(path)
                self.message = f"saved {path}"
            except (OSError, FaceCliError) as e:
                self.message = f"cannot save: {e}"
        if self.message:
            psim.TextWrapped(self.message)
        psim.PopTextWrapPos()
        # where the panel is drawn, (x, y, width, height) in pixels (the tests read it)
        self.panel_box = (*psim.GetWindowPos(), *psim.GetWindowSize())


class MeshViewer:
    """Meshes in one scene: `meshes` a list of (name, Mesh, texture (H, W, C) or None,
    landmarks (9, 3) or None). Shown in the first mesh's viewing frame, where they are (a scan
    and its registration coincide) or, with `apart`, side by side, with their texture or else
    their vertex colours; a per-vertex `valid` property is offered as a colour quantity."""

    def __init__(self, meshes, size=(1280, 800), backend="auto", apart=False):
        if not meshes:
            raise FaceCliError("nothing to show")
        self._ps = start_polyscope(size, backend)
        name0, m0, _, lm0 = meshes[0]
        self.frame = R.face_frame(m0.vertices, m0.uv, lm0)
        right_edge, gap, shown = None, 0.0, []
        for name, mesh, texture, landmarks in meshes:
            D = _display(self.frame, mesh.vertices)
            offset = np.zeros(3)
            if apart:  # side by side, left to right
                if right_edge is not None:
                    offset[0] = right_edge + gap - D[:, 0].min()
                else:
                    gap = 0.1 * np.ptp(D[:, 0])
                D = D + offset
                right_edge = D[:, 0].max()
            s = self._ps.register_surface_mesh(
                name, D, np.asarray(mesh.faces),
                smooth_shade=True, color=SKIN_LINEAR, material="clay", back_face_policy="identical")
            if texture is not None and mesh.uv is not None:
                _add_texture(s, mesh.uv, texture)
            elif mesh.colors is not None:  # a scan's vertex colours (sRGB in the file)
                from facecli.formats.images import srgb_to_linear

                s.add_color_quantity("colour", srgb_to_linear(np.asarray(mesh.colors, np.float64)),
                                     enabled=True)
            if "valid" in mesh.props:
                s.add_scalar_quantity("valid", np.asarray(mesh.props["valid"], np.float64),
                                      enabled=False, vminmax=(0.0, 1.0))
            shown.append(D)
            if landmarks is not None:
                pc = self._ps.register_point_cloud(f"{name} landmarks",
                                                   _display(self.frame, landmarks) + offset,
                                                   radius=0.01, color=(0.9, 0.1, 0.1))
                pc.add_scalar_quantity("index", np.arange(1, len(landmarks) + 1, dtype=float),
                                       enabled=True, cmap="turbo")
        _front_view(self._ps, np.concatenate(shown), fill=0.8)

    def screenshot(self, path=None):
        return _screenshot(self._ps, path)

    def show(self):
        if self._ps.is_headless():
            raise ViewerError("no display to open the viewer on (set DISPLAY, or run under "
                              "xvfb-run; --screenshot works without one)")
        self._ps.show()
