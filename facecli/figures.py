"""Figures of models and meshes: mode sheets, variance plots, mesh views, registration checks.

Each function takes arrays (or a facecli.model.AppearanceModel) and returns an
image (H, W, 3) float32 sRGB in [0, 1], row 0 at the top, on a white background; none of them
reads or writes files or prints. Faces are drawn by facecli.render (offscreen OpenGL), text and
plots by matplotlib (Agg), except in the registration figure: it is drawn once per scan, each in
its own process, so it and distance_colors compose with Pillow (_Picture, _colorbar: the same
layout, DejaVu Sans text, YlOrRd scale and colour bar) and import no matplotlib, whose import
alone took 0.4 s of the process's CPU (issue 10). The evaluation plots (evaluation_figures:
compactness, generalization, specificity) are matplotlib Figures instead, for the caller to save.
"""

import numpy as np

from facecli import render as R
from facecli.limits import DISTANCE_SCALE_MM

DPI = 100
PART_TITLES = {"combined": "Combined model", "shape": "Shape model", "texture": "Texture model"}
LANDMARK_NAMES = ("chin", "mouth_left", "mouth_right", "nose_tip", "left_eye_left",
                  "left_eye_right", "nose_bridge", "right_eye_left", "right_eye_right")
INVALID_COLOR = (0.15, 0.45, 0.95)
DISTANCE_CMAP = "YlOrRd"
# matplotlib's YlOrRd: ColorBrewer's nine colours, interpolated linearly into 256 levels
# (distance_cmap draws it without matplotlib; tests/test_render.py compares the two)
YLORRD = ("#ffffcc", "#ffeda0", "#fed976", "#feb24c", "#fd8d3c", "#fc4e2a", "#e31a1c",
          "#bd0026", "#800026")
# top of the registration figures' colour scale, mm: one fixed scale, so that every scan's
# figure (each drawn in its own process) shows the same distance in the same colour. About a
# scanner's point spacing: a registration whose points lie on the scan stays pale, one that
# cuts corners by more than a point spacing shows red (beyond it: the darkest red, and the
# colourbar's arrow)


# ------------------------------------------------------------------------------- composition

class _Canvas:
    """A matplotlib figure of an exact pixel size, addressed in pixels from the top-left."""

    def __init__(self, width, height):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.w, self.h = int(width), int(height)
        self.fig = Figure(figsize=(self.w / DPI, self.h / DPI), dpi=DPI, facecolor="white")
        FigureCanvasAgg(self.fig)

    def image(self, x, y, img):
        """Paste image (h, w, 3|4) with its top-left corner at pixel (x, y), 1:1."""
        rgb = np.clip(np.asarray(img, np.float32)[:, :, :3], 0, 1)
        self.fig.figimage(rgb, xo=int(x), yo=int(self.h - y - rgb.shape[0]), origin="upper")

    def text(self, x, y, s, size=14, ha="center", va="center", **kw):
        return self.fig.text(x / self.w, 1 - y / self.h, s, fontsize=size, ha=ha, va=va, **kw)

    def line(self, x0, y0, x1, y1, color="0.75", lw=1.0):
        from matplotlib.lines import Line2D

        self.fig.add_artist(Line2D([x0 / self.w, x1 / self.w], [1 - y0 / self.h, 1 - y1 / self.h],
                                   transform=self.fig.transFigure, color=color, lw=lw))

    def axes(self, x, y, w, h):
        """Matplotlib axes filling the pixel box (x, y, w, h)."""
        return self.fig.add_axes([x / self.w, 1 - (y + h) / self.h, w / self.w, h / self.h])

    def array(self):
        self.fig.canvas.draw()
        rgba = np.asarray(self.fig.canvas.buffer_rgba())
        return rgba[:, :, :3].astype(np.float32) / 255.0


class _Picture:
    """An RGB image of an exact pixel size drawn by Pillow, addressed in pixels from the
    top-left like _Canvas (text sizes in points at DPI, DejaVu Sans as matplotlib's). The
    registration figure, drawn once per scan in its own process, uses it: Pillow imports in a
    few ms, matplotlib in about 0.4 s."""

    def __init__(self, width, height):
        from PIL import Image, ImageDraw

        self.w, self.h = int(width), int(height)
        self.im = Image.new("RGB", (self.w, self.h), "white")
        self.draw = ImageDraw.Draw(self.im)

    def image(self, x, y, img):
        """Paste image (h, w, 3|4) float in [0, 1] with its top-left corner at pixel (x, y), 1:1
        (truncated to 8 bits as matplotlib's figimage does)."""
        from PIL import Image

        rgb = (np.clip(np.asarray(img, np.float32)[:, :, :3], 0, 1) * 255).astype(np.uint8)
        self.im.paste(Image.fromarray(np.ascontiguousarray(rgb), "RGB"), (int(x), int(y)))

    def text(self, x, y, s, size=14, ha="center", va="center", color="black", weight="normal",
             rotation=0, stroke=0.0):
        """Text at (x, y) aligned as matplotlib's ha/va; rotation 0 or 90 (reading upwards);
        stroke: a white outline, its width in points (matplotlib's withStroke linewidth)."""
        font = _font(size, weight == "bold")
        fill = _rgb255(color)
        # matplotlib aligns the box from the line's descent to its ascent (ink, at least those of
        # "lp"), and ha the advance width; Pillow's anchors are the font's: place the baseline
        asc, desc = _extent(font, s)
        drop = {"top": asc, "center": (asc - desc) / 2, "bottom": -desc, "baseline": 0.0,
                "center_baseline": asc / 2}[va]
        h = {"left": "l", "center": "m", "right": "r"}[ha]
        if rotation == 0:
            self.draw.text((x, y + drop), s, font=font, fill=fill, anchor=h + "s",
                           stroke_width=stroke * DPI / 72 / 2, stroke_fill="white")
            return
        from PIL import Image, ImageDraw

        assert rotation == 90, rotation
        w = font.getlength(s)
        pad = 2
        mask = Image.new("L", (int(np.ceil(w)) + 2 * pad, int(np.ceil(asc + desc)) + 2 * pad))
        ImageDraw.Draw(mask).text((pad, pad + asc), s, font=font, fill=255, anchor="ls")
        mask = mask.transpose(Image.Transpose.ROTATE_90)  # counter-clockwise: reads upwards
        # the rotated box: asc + desc wide (its left edge the ascent), w high
        x0 = {"left": x, "center": x - (asc + desc) / 2, "right": x - asc - desc}[ha]
        y0 = {"top": y, "center": y - w / 2, "bottom": y - w}[va]
        self.im.paste(fill, (round(x0 - pad), round(y0 - (mask.height - pad - w))), mask)

    def array(self):
        return np.asarray(self.im, np.float32) / 255.0


def _font_file(bold=False):
    """DejaVu Sans (regular or bold): the TTF matplotlib ships and draws its text in, found
    without importing matplotlib; '' when there is no matplotlib."""
    import importlib.util
    import os

    spec = importlib.util.find_spec("matplotlib")
    if spec is None or not spec.submodule_search_locations:
        return ""
    return os.path.join(spec.submodule_search_locations[0], "mpl-data", "fonts", "ttf",
                        "DejaVuSans-Bold.ttf" if bold else "DejaVuSans.ttf")


_FONTS = {}


def _font(size, bold=False):
    """The Pillow font of `size` points at DPI (size * DPI / 72 px, as matplotlib sizes text):
    DejaVu Sans, or Pillow's own default font when its file is missing."""
    from PIL import ImageFont

    key = (float(size), bool(bold))
    if key not in _FONTS:
        px = size * DPI / 72
        try:
            _FONTS[key] = ImageFont.truetype(_font_file(bold), px,
                                             layout_engine=ImageFont.Layout.BASIC)
        except OSError:
            _FONTS[key] = ImageFont.load_default(px)
    return _FONTS[key]


def _extent(font, s):
    """The ascent and descent (px, ink) of text s, at least those of "lp": what matplotlib
    aligns a line of text by."""
    _, t, _, b = font.getbbox(s, anchor="ls")
    _, t0, _, b0 = font.getbbox("lp", anchor="ls")
    return float(max(-t, -t0)), float(max(b, b0))


def _rgb255(color):
    """A colour as matplotlib spells them here ('black', 'white', '0.3' grey, '#b2182b', or
    an RGB(A) tuple in [0, 1]) as an 8-bit RGB tuple."""
    if isinstance(color, str):
        named = {"black": (0, 0, 0), "white": (255, 255, 255)}
        if color in named:
            return named[color]
        if color.startswith("#"):
            return tuple(int(color[i:i + 2], 16) for i in (1, 3, 5))
        g = round(float(color) * 255)
        return (g, g, g)
    return tuple(round(float(v) * 255) for v in tuple(color)[:3])


def placeholder(title, message, width=1000, height=420):
    """An image that says `title` and, below it, `message` (e.g. 'no texture model in this
    file')."""
    c = _Canvas(width, height)
    c.text(width / 2, height * 0.32, title, size=22, weight="bold")
    c.text(width / 2, height * 0.58, message, size=17, color="0.25", wrap=True)
    return c.array()


# -------------------------------------------------------------------------------- mode sheets

def model_faces(model, part, params):
    """Vertices (p, n, 3) and texture images (p, H, W, 4) or None of `part` parameters (p, m)."""
    from facecli.geometry.layout import from_paper_layout

    shapes, textures = model.synthesize(part, params)
    verts = from_paper_layout(shapes)
    images = model.texture_image(textures) if textures is not None else None
    return verts, images


def landmarks_on(vertices, faces, triangle, barycentric):
    """Points (k, 3) at barycentric coordinates (k, 3) on triangles (k,) of a mesh (vertices
    (n, 3), faces (m, 3)); the way a landmark JSON's triangle and barycentric place its points on
    a mesh of the same topology. Raises ValueError for a triangle the mesh does not have."""
    tri = np.asarray(triangle, np.int64).reshape(-1)
    faces = np.asarray(faces)
    if len(tri) and (tri.min() < 0 or tri.max() >= len(faces)):
        raise ValueError(f"triangle {int(tri.max() if tri.max() >= len(faces) else tri.min())} "
                         f"is not one of the mesh's {len(faces)}")
    corners = np.asarray(vertices, np.float64)[faces[tri]]
    return np.einsum("kc,kcd->kd", np.asarray(barycentric, np.float64).reshape(-1, 3), corners)


def model_frame(model, landmarks=None):
    """The viewing frame of a model's mean face (a facecli.render.Frame).

    landmarks: None, or (triangle (9,), barycentric (9, 3)) of the template's nine landmarks on
    the model's template triangles (what OUT/template/template.json holds): then the frame is
    the landmarks' (render.landmark_frame) on the mean shape. Without them, the mean shape's
    own (render.shape_frame): never the texture layout alone.
    """
    verts, _ = model_faces(model, "shape", model.shape.parameters())
    if landmarks is not None:
        L = landmarks_on(verts[0], model.faces, *landmarks)
        return R.face_frame(verts[0], model.uv, L)
    return R.face_frame(verts[0], model.uv)


def variance_share(model, part):
    """Each mode's share (m,) of the part's total variance, in [0, 1]."""
    var = np.asarray(model.part(part).variance, np.float64)
    total = model.part(part).total_variance
    return var / total if total > 0 else np.zeros_like(var)


def mode_sheet(model, part, n_modes=3, sd=3.0, panel=(300, 360), source="", landmarks=None):
    """The paper's figure: the first `n_modes` modes of `part` at −sd, 0, +sd standard
    deviations, front and profile views, each row labelled with its share of the variance.

    model: an AppearanceModel; part: 'combined', 'shape' or 'texture'. A model without that
    part gives a placeholder saying so (`source` names the file in it). panel: (width, height)
    of one face view in pixels. landmarks: the template's (triangle, barycentric), which frame
    the views (model_frame). Returns (H, W, 3) float32.
    """
    title = PART_TITLES[part]
    if part not in model.parts():
        return placeholder(f"{title}: modes of variation", _missing(model, part, source))
    m = model.part(part).n_modes
    k = max(0, min(int(n_modes), m))
    if k == 0:
        return placeholder(f"{title}: modes of variation", "the model has no modes")
    share = variance_share(model, part)
    sds = (-sd, 0.0, sd)
    params = np.concatenate([model.part(part).parameters(mode=i + 1, sd=x) for i in range(k)
                             for x in sds])
    verts, textures = model_faces(model, part, params)
    frame = model_frame(model, landmarks)
    pw, ph = panel
    faces, uv = model.faces, model.uv
    views = []
    for view in R.VIEWS:
        cam = R.view_camera(frame, view, list(verts), pw / ph, margin=1.06)
        row = []
        for j in range(len(params)):
            if j % 3 == 1 and j > 1:  # the mean again
                row.append(row[1])
                continue
            tex = None if textures is None else textures[j]
            surf = R.Surface(verts[j], faces, uv if tex is not None else None, tex)
            row.append(R.render([surf], cam, pw, ph))
        views.append(row)
    left, top, gap, bottom = 190, 130, 24, 50
    width = left + 6 * pw + gap + 20
    height = top + k * ph + bottom
    c = _Canvas(width, height)
    c.text(width / 2, 30, f"{title}: modes 1–{k} at {_num(-sd)}, 0 and {_num(sd)} s.d."
           if k > 1 else f"{title}: mode 1 at {_num(-sd)}, 0 and {_num(sd)} s.d.",
           size=22, weight="bold")
    n_faces = len(model.names)
    c.text(width / 2, 62, f"{_faces(n_faces)}{m} modes kept, explaining "
           f"{100 * share.sum():.1f} % of the variance", size=14, color="0.3")
    for g, view in enumerate(("front view", "profile view")):
        x0 = left + g * (3 * pw + gap)
        c.text(x0 + 1.5 * pw, 92, view, size=16, weight="bold", color="0.2")
        for j, x in enumerate(sds):
            c.text(x0 + (j + 0.5) * pw, 116, "mean" if x == 0 else f"{_num(x)} s.d.", size=14)
    c.line(left + 3 * pw + gap / 2, 85, left + 3 * pw + gap / 2, height - bottom + 10)
    for i in range(k):
        y = top + i * ph
        c.text(left / 2 + 5, y + ph / 2 - 16, f"mode {i + 1}", size=20, weight="bold")
        c.text(left / 2 + 5, y + ph / 2 + 16, f"{100 * share[i]:.1f} % of variance", size=13)
        for g in range(2):
            x0 = left + g * (3 * pw + gap)
            for j in range(3):
                c.image(x0 + j * pw, y, views[g][3 * i + j])
        if i:
            c.line(left, y, width - 20, y, color="0.9")
    note = {"shape": "mean texture" if textures is not None else "no texture in the model: "
            "a neutral skin colour", "texture": "mean shape", "combined": "shape and texture"}
    c.text(width / 2, height - bottom / 2, f"{source + ' · ' if source else ''}"
           f"{note[part]}", size=12, color="0.45")
    return c.array()


def variance_plot(model, part, width=1000, height=600, source=""):
    """Variance explained by each mode of `part` (bars) and cumulatively (line), in % of the
    part's total variance. A model without that part gives a placeholder. Returns (H, W, 3)."""
    title = PART_TITLES[part]
    if part not in model.parts():
        return placeholder(f"{title}: variance explained", _missing(model, part, source),
                           width, 420)
    share = 100 * variance_share(model, part)
    m = len(share)
    c = _Canvas(width, height)
    ax = c.axes(95, 80, width - 130, height - 160)
    x = np.arange(1, m + 1)
    ax.bar(x, share, color="#4c78a8", label="per mode", zorder=2)
    cum = np.cumsum(share)
    ax.plot(x, cum, "o-", color="#e45756", lw=2, label="cumulative", zorder=3)
    if m <= 25:
        for xi, s in zip(x, share, strict=True):
            inside = s > 12  # a tall bar: the label goes inside it, clear of the line
            ax.annotate(f"{s:.1f}", (xi, s), textcoords="offset points",
                        xytext=(0, -16 if inside else 4), ha="center", fontsize=10,
                        color="white" if inside else "#2d4a6b")
    ax.set_xlim(0.4, m + 0.6)
    ax.set_ylim(0, 105)
    ax.set_xticks(x if m <= 30 else np.unique(np.linspace(1, m, 15).round().astype(int)))
    ax.set_xlabel("mode", fontsize=13)
    ax.set_ylabel("% of total variance", fontsize=13)
    ax.grid(axis="y", color="0.9", zorder=0)
    ax.legend(loc="center right", fontsize=12, frameon=False)
    for s in ("top", "right"):
        ax.spines[s].set_visible(False)
    c.text(width / 2, 28, f"{title}: variance explained", size=20, weight="bold")
    n_faces = len(model.names)
    c.text(width / 2, 56, f"{_faces(n_faces)}{m} modes kept, explaining {cum[-1]:.1f} % "
           f"(mode 1: {share[0]:.1f} %){' · ' + source if source else ''}", size=13, color="0.3")
    return c.array()


# ------------------------------------------------------------------------------------ meshes

def mesh_figure(vertices, faces, uv=None, texture=None, landmarks=None, title="",
                panel=(560, 640), frame=None, colors=None):
    """Front and profile views of one mesh with its texture, optionally its landmarks.

    vertices (n, 3) mm, faces (m, 3); uv (n, 2) and texture (H, W, 3|4) sRGB, or per-vertex
    colors (n, 3) sRGB in [0, 1], or neither (a neutral skin colour); landmarks (9, 3) in
    facecli's order, drawn as numbered spheres.
    Returns (H, W, 3) float32.
    """
    import matplotlib.patheffects as pe
    from matplotlib import colormaps

    V = np.asarray(vertices, np.float64)
    frame = frame or R.face_frame(V, uv, landmarks)
    pw, ph = panel
    surf = R.Surface(V, faces, uv if texture is not None else None, texture,
                     colors if texture is None else None)
    layers = [surf]
    colors = None
    if landmarks is not None:
        L = np.asarray(landmarks, np.float64)
        radius = 0.012 * np.linalg.norm(np.ptp(V, axis=0))
        sv, sf, owner = R.icospheres(L, radius)
        colors = np.array([colormaps["tab10"](i)[:3] for i in range(len(L))])
        layers.append(R.Surface(sv, sf, colors=colors[owner]))
    top, bottom = 70, (80 if landmarks is not None else 20)
    width, height = 2 * pw, top + ph + bottom
    c = _Canvas(width, height)
    c.text(width / 2, 28, title or "mesh", size=18, weight="bold")
    c.text(width / 2, 54, f"{len(V)} vertices, {len(faces)} faces"
           f"{', textured' if texture is not None else ', no texture'}", size=12, color="0.35")
    for g, view in enumerate(R.VIEWS):
        cam = R.view_camera(frame, view, V, pw / ph, margin=1.08)
        c.image(g * pw, top, R.render(layers, cam, pw, ph))
        if landmarks is not None and view == "front":
            xy = cam.project(L, pw, ph)
            for i, (x, y) in enumerate(xy):
                c.text(g * pw + x + 10, top + y - 10, str(i + 1), size=12, weight="bold",
                       color=colors[i], ha="left",
                       path_effects=[pe.withStroke(linewidth=3, foreground="white")])
    if landmarks is not None:
        names = [f"{i + 1} {n}" for i, n in enumerate(LANDMARK_NAMES[:len(L)])]
        per_row = 5
        for i, s in enumerate(names):
            r, q = divmod(i, per_row)
            c.text(40 + q * (width - 80) / per_row, top + ph + 22 + 26 * r, s, size=12,
                   ha="left", color=colors[i], weight="bold")
    return c.array()


def registration_distances(reg_vertices, reg_faces, scan_vertices, scan_faces):
    """Two-sided point-to-surface distance (n,) mm at each registered template point.

    Each template point's distance to the scan surface, or, when larger, the largest distance
    to the template surface of the scan points whose closest template point lies on a triangle
    of that point (scan points beyond the template's border are ignored). A registration whose
    points all lie on the scan can still cut corners between them: the second term sees that.
    """
    from facecli.geometry import meshops
    from facecli.geometry.closest import NearVertexSearch

    # around each point's nearest vertex (the surface's closest point for 99.8 % of them, the
    # others at most a fraction of an edge farther): no AABB tree to build for a figure
    d1 = NearVertexSearch(scan_faces, len(scan_vertices))(scan_vertices, reg_vertices)[0]
    d2, tri, _, bary = NearVertexSearch(reg_faces, len(reg_vertices))(reg_vertices, scan_vertices)
    labels = meshops.boundary_labels(np.asarray(reg_vertices), reg_faces)
    inside = meshops.point_boundary_label(reg_faces, labels, tri, bary) == meshops.INTERIOR
    per = np.zeros(len(reg_vertices))
    for k in range(3):
        np.maximum.at(per, reg_faces[tri[inside], k], d2[inside])
    return np.maximum(d1, per)


SCAN_LANDMARK_COLOR = (0.05, 0.05, 0.05)
REG_LANDMARK_COLOR = (1.0, 1.0, 1.0)


def registration_figure(reg_vertices, reg_faces, scan_vertices, scan_faces, scan_uv=None,
                        scan_texture=None, valid=None, max_distance=DISTANCE_SCALE_MM, title="",
                        panel=(440, 500), scan_landmarks=None, reg_landmarks=None,
                        scan_colors=None):
    """The registered template over the scan, coloured by the point-to-surface distance.

    reg_vertices (n, 3), reg_faces (m, 3): the registration (in the scan's frame); scan
    vertices/faces/uv/texture (or per-vertex scan_colors) as in mesh_figure; valid (n,) bool or None (points flagged not
    valid are drawn blue). Colour scale 0..max_distance mm (distance_colors: the same
    on every figure unless the caller varies it). Left: the scan with its texture; right: the template coloured by distance,
    over the scan in grey; front and profile rows, framed by scan_landmarks (9, 3) mm (the
    scan's own, facecli's order) when given, else by the scan's shape.
    reg_landmarks (9, 3) mm: where the registration puts the template's landmarks (landmarks_on
    with the template's triangles); with both, the nine landmark residuals |scan − reg| are
    drawn (the scan's landmarks black, the registration's white, numbered) and listed.
    Returns (image (H, W, 3) float32, stats dict: mean, p95, max mm, n, invalid, scale (the
    colour scale's top, mm), above (points beyond it); with both landmark sets also
    residuals (9,) mm, residual_mean, residual_max).
    """
    RV = np.asarray(reg_vertices, np.float64)
    SV = np.asarray(scan_vertices, np.float64)
    d = registration_distances(RV, reg_faces, SV, scan_faces)
    valid = np.ones(len(RV), bool) if valid is None else np.asarray(valid, bool)
    colors = distance_colors(d, max_distance, valid)
    SL = None if scan_landmarks is None else np.asarray(scan_landmarks, np.float64)
    RL = None if reg_landmarks is None else np.asarray(reg_landmarks, np.float64)
    frame = R.face_frame(SV, landmarks=SL)
    pw, ph = panel
    # each mesh's normals once, not once per layer and view
    scan_normals = R.vertex_normals(SV, scan_faces)
    scan_tex = R.Surface(SV, scan_faces, scan_uv if scan_texture is not None else None,
                         scan_texture, scan_colors if scan_texture is None else None,
                         normals=scan_normals)
    scan_grey = R.Surface(SV, scan_faces, color=(0.72, 0.72, 0.72), normals=scan_normals)
    reg = R.Surface(RV, reg_faces, colors=colors, depth_bias=2e-4,
                    normals=R.vertex_normals(RV, reg_faces))
    marks = []
    radius = 0.008 * np.linalg.norm(np.ptp(SV, axis=0))
    for pts, color in ((SL, SCAN_LANDMARK_COLOR), (RL, REG_LANDMARK_COLOR)):
        if pts is not None:
            sv, sf, _ = R.icospheres(pts, radius)
            marks.append(R.Surface(sv, sf, color=color, depth_bias=4e-4,
                                   normals=R.vertex_normals(sv, sf)))
    stats = {"n": int(len(d)), "mean": float(d.mean()), "p95": float(np.percentile(d, 95)),
             "max": float(d.max()), "invalid": int((~valid).sum()),
             "scale": float(max_distance), "above": int((d > max_distance).sum())}
    residuals = None
    if SL is not None and RL is not None:
        residuals = np.linalg.norm(SL - RL, axis=1)
        stats.update(residuals=residuals.tolist(), residual_mean=float(residuals.mean()),
                     residual_max=float(residuals.max()))
    left, top, bar_w = 110, 110, 190
    foot = 60 + (84 if residuals is not None else 0)
    width, height = left + 2 * pw + bar_w, top + 2 * ph + foot
    c = _Picture(width, height)
    c.text(width / 2, 26, title or "registration check", size=18, weight="bold")
    c.text(width / 2, 54, f"{stats['n']} template points: two-sided distance to the scan, mean "
           f"{stats['mean']:.2f} mm, p95 {stats['p95']:.2f} mm, max {stats['max']:.2f} mm; "
           f"{stats['invalid']} not valid", size=12, color="0.3")
    c.text(left + pw / 2, 88, "scan", size=15, weight="bold", color="0.2")
    c.text(left + 1.5 * pw, 88, "registered template over the scan", size=15, weight="bold",
           color="0.2")
    for r, view in enumerate(R.VIEWS):
        cam = R.view_camera(frame, view, [SV, RV], pw / ph, margin=1.05)
        c.image(left, top + r * ph, R.render([scan_tex] + marks[:1], cam, pw, ph))
        c.image(left + pw, top + r * ph, R.render([scan_grey, reg] + marks, cam, pw, ph))
        c.text(left / 2, top + (r + 0.5) * ph, view, size=15, rotation=90, color="0.2")
        if residuals is not None and view == "front":
            for i, (x, y) in enumerate(cam.project(SL, pw, ph)):
                c.text(left + pw + x + 8, top + y - 8, str(i + 1), size=11, weight="bold",
                       ha="left", color="0.1", stroke=3)
    _colorbar(c, left + 2 * pw + 30, top + 40, 22, 2 * ph - 160, max_distance,
              f"distance (mm), fixed scale 0–{max_distance:g} mm", d.max() > max_distance)
    bx, by = left + 2 * pw + 30, top + 2 * ph - 90
    c.draw.rectangle([bx, by, bx + 22, by + 22], fill=_rgb255(INVALID_COLOR),
                     outline=_rgb255("0.3"))
    c.text(bx + 30, by + 11, "not valid", size=12, ha="left")
    c.text(bx + 30, by + 31, "(over a hole)", size=10, ha="left", color="0.4")
    y0 = top + 2 * ph
    if residuals is not None:
        c.text(width / 2, y0 + 22, f"landmark residuals (black: the scan's landmarks, white: "
               f"where the registration puts the template's): mean {residuals.mean():.2f} mm, "
               f"max {residuals.max():.2f} mm", size=12, color="0.2")
        per_row = 5
        for i, (name, r) in enumerate(zip(LANDMARK_NAMES, residuals)):
            row, q = divmod(i, per_row)
            c.text(40 + q * (width - 80) / per_row, y0 + 48 + 22 * row,
                   f"{i + 1} {name} {r:.2f} mm", size=11, ha="left",
                   color="#b2182b" if r == residuals.max() else "0.15")
        y0 += 84
    c.text(width / 2, y0 + 30, "colour: two-sided point-to-surface distance between the "
           "registered template and the scan; grey: scan outside the template", size=11,
           color="0.45")
    return c.array(), stats


def distance_colors(distances, max_distance=DISTANCE_SCALE_MM, valid=None):
    """RGB colours (n, 3) in [0, 1] of distances (n,) mm on the fixed scale 0..max_distance mm
    (DISTANCE_CMAP; beyond it the top colour); points not valid (valid (n,) bool False) in
    INVALID_COLOR. A distance's colour depends on nothing else: the same mm is the same colour
    on every scan's figure."""
    d = np.asarray(distances, np.float64)
    colors = distance_cmap(np.clip(d / max_distance, 0, 1))
    if valid is not None:
        colors[~np.asarray(valid, bool)] = INVALID_COLOR
    return colors


def _distance_lut():
    anchors = np.array([_rgb255(h) for h in YLORRD], np.float64) / 255
    x, t = np.linspace(0, 1, len(anchors)), np.linspace(0, 1, 256)
    return np.stack([np.interp(t, x, anchors[:, k]) for k in range(3)], axis=1)


_DISTANCE_LUT = _distance_lut()


def distance_cmap(x):
    """DISTANCE_CMAP's RGB colours (..., 3) in [0, 1] of values x in [0, 1] (below: the first
    colour, above: the last; NaN: black), as matplotlib's colormaps["YlOrRd"](x)[..., :3]
    gives them (its 256-level table, level floor(256 x)) without importing matplotlib."""
    x = np.asarray(x, np.float64)
    bad = np.isnan(x)
    level = np.clip(np.floor(np.where(bad, 0, x) * 256), 0, 255).astype(np.intp)
    rgb = _DISTANCE_LUT[level]
    rgb[bad] = 0.0
    return rgb


def _ticks(vmax, nbins=9):
    """The ticks on 0..vmax that matplotlib's colour bar puts there (MaxNLocator: steps 1, 2,
    2.5, 5, 10 times a power of ten, at most nbins + 1 ticks; 9 bins for a long bar), and their
    labels as its ScalarFormatter writes them (one number of decimals for all)."""
    import math

    raw = vmax / nbins
    scale = 10.0 ** math.floor(math.log10(raw))
    step = next(k * scale for k in (0.1, 0.2, 0.25, 0.5, 1, 2, 2.5, 5, 10, 20)
                if k * scale >= raw * (1 - 1e-10))
    ticks = np.arange(0, vmax + step * 1e-9, step)
    ticks = ticks[ticks <= vmax * (1 + 1e-10)]
    locs = np.append(ticks, [0.0, vmax])
    oom = math.floor(math.log10(np.ptp(locs)))
    decimals = max(0, 3 - oom)
    while decimals >= 0 and np.abs(locs - np.round(locs, decimals)).max() < 1e-3 * 10.0 ** oom:
        decimals -= 1
    return ticks, [f"{t:.{decimals + 1}f}" for t in ticks]


def _colorbar(c, x, y, w, h, vmax, label, extend_max):
    """matplotlib's vertical colour bar of DISTANCE_CMAP on 0..vmax in the pixel box (x, y, w, h)
    of a _Picture: ticks and labels on the right, the label beside them reading upwards; with
    extend_max the bar is 1/1.05 of the box and a triangle in the top colour (matplotlib's
    'extend max', extendfrac 0.05) fills the rest."""
    from PIL import Image, ImageDraw

    bar_h = h / 1.05 if extend_max else h
    top, bottom = y + h - bar_h, y + h
    rows = np.arange(int(np.floor(top)), int(np.ceil(bottom)))
    v = (bottom - (rows + 0.5)) / bar_h
    strip = np.round(distance_cmap(np.clip(v, 0, 1)) * 255).astype(np.uint8)  # as Agg rounds
    c.im.paste(Image.fromarray(np.ascontiguousarray(np.repeat(strip[:, None], w, axis=1)), "RGB"),
               (x, int(rows[0])))
    black = (0, 0, 0)
    c.draw.line([(x - 1, top), (x - 1, bottom)], fill=black)
    c.draw.line([(x + w, top), (x + w, bottom)], fill=black)
    c.draw.line([(x - 1, bottom), (x + w, bottom)], fill=black)
    if not extend_max:
        c.draw.line([(x - 1, top - 1), (x + w, top - 1)], fill=black)
    else:  # the triangle, drawn 4x larger and scaled down (anti-aliased edges)
        k, x0, y0 = 4, x - 3, y - 3
        tri = Image.new("RGBA", ((w + 6) * k, int(np.ceil(top - y0 + 1)) * k), (255, 255, 255, 0))
        pts = [((x - 0.5 - x0) * k, (top - y0) * k), ((x + w / 2 - x0) * k, (y - y0) * k),
               ((x + w + 0.5 - x0) * k, (top - y0) * k)]
        g = ImageDraw.Draw(tri)
        g.polygon(pts, fill=_rgb255(distance_cmap(1.0)) + (255,))  # the 'over' colour
        g.line(pts, fill=black + (255,), width=k, joint="curve")
        tri = tri.resize((tri.width // k, tri.height // k), Image.Resampling.BOX)
        c.im.paste(tri, (x0, y0), tri)
    ticks, labels = _ticks(vmax)
    font = _font(11)
    right = x + w
    for t, s in zip(ticks, labels):
        ty = round(bottom - t / vmax * bar_h)
        c.draw.line([(x + w, ty), (x + w + 4, ty)], fill=black)  # 3.5 pt out
        c.text(x + w + 4.9 + 4.9, ty, s, size=11, ha="left", va="center_baseline")  # 3.5 pt pad
        right = max(right, x + w + 9.8 + font.getlength(s))
    c.text(right + 5.6, (top + bottom) / 2, label, size=13, ha="left", rotation=90)  # 4 pt pad


# ----------------------------------------------------------------------------------- helpers

def _num(x):
    """'−3', '+3', '0', '−1.5' with a true minus sign."""
    s = f"{x:+g}" if x else "0"
    return s.replace("-", "−")


def _faces(n):
    return f"{n} faces · " if n else ""


def _missing(model, part, source):
    has = model.parts()
    return (f"no {part} model in this file\n{source + ' holds ' if source else 'it holds '}"
            f"{' and '.join(f'the {p} model' for p in has) if has else 'no model'}")


# ------------------------------------------------------------------------- evaluation plots

EVALUATION_PLOTS = ("compactness", "generalization", "specificity")


def _plot_figure(figsize):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def _floats(values):
    """A float array of JSON values, None as NaN (rows of pairs for the combined model)."""
    return np.array([np.nan if v is None else v for v in values], float)


def _evaluated(M, mean, se):
    """The points (M, mean, se) where the measure was evaluated (mean not NaN): a large study's
    evaluation leaves the mode counts off its grid null, and the line joins the grid."""
    M, mean, se = np.asarray(M, float), np.asarray(mean, float), np.asarray(se, float)
    ok = np.isfinite(mean)
    return M[ok], mean[ok], np.where(np.isfinite(se[ok]), se[ok], 0.0)


def evaluation_figures(report):
    """The plots of an evaluation report (facecli.evaluate.evaluate_build): compactness,
    generalization and specificity against the number of modes M, one panel per model part.

    Returns {name: matplotlib Figure} for the names EVALUATION_PLOTS; the caller saves them
    (`fig.savefig(path, dpi=110)` writes what `facecli evaluate` writes).
    """
    parts = [p for p in ("shape", "texture", "combined") if report[p]["available"]]
    figs = {}
    fig = _plot_figure((5.5, 4))
    ax = fig.subplots()
    for p in parts:
        b = report[p]
        ax.plot(b["modes"], 100 * _floats(b["compactness_share"]), "o-", ms=3, label=p)
    ax.axhline(90, color="0.7", lw=0.8, ls="--")
    ax.set(xlabel="modes M", ylabel="compactness C(M) (% of total variance)",
           title="Compactness")
    ax.legend() if parts else ax.text(0.5, 0.5, "no model", ha="center", transform=ax.transAxes)
    figs["compactness"] = fig
    for measure in ("generalization", "specificity"):
        n = max(1, len(parts))
        fig = _plot_figure((4.2 * n, 3.8))
        axes = fig.subplots(1, n, squeeze=False)[0]
        for ax, p in zip(axes, parts):
            b = report[p]
            M = np.array(b["modes"])
            mean, se = b[measure]["mean"], b[measure]["se"]
            if p == "combined":
                def cols(values):
                    return np.array([[np.nan] * 2 if v is None else
                                     [np.nan if x is None else x for x in v] for v in values], float)
                arr, err = cols(mean), cols(se)
                ax.errorbar(*_evaluated(M, arr[:, 0], err[:, 0]), fmt="o-", ms=3, capsize=2,
                            color="C0")
                ax.set_ylabel("shape part (mm)", color="C0")
                ax2 = ax.twinx()
                ax2.errorbar(*_evaluated(M, arr[:, 1], err[:, 1]), fmt="s-", ms=3, capsize=2,
                             color="C3")
                ax2.set_ylabel("texture part (grey levels)", color="C3")
            else:
                ax.errorbar(*_evaluated(M, _floats(mean), _floats(se)), fmt="o-", ms=3,
                            capsize=2)
                ax.set_ylabel(f"mean distance ({b['units']['distance']})")
            ax.set(xlabel="modes M", title=f"{measure.capitalize()}: {p}")
        if not parts:
            axes[0].text(0.5, 0.5, "no model", ha="center", transform=axes[0].transAxes)
        fig.tight_layout()
        figs[measure] = fig
    return figs


# ---------------------------------------------------------------------------- statistics

def effect_figure(vertices, faces, effect, title="", subtitle="", panel=(360, 420), ends=3.0):
    """A term's effect on the mean face (facecli stats): left, front and profile views of the
    mean shape coloured by the effect's magnitude |dx dy dz| (mm, YlOrRd from 0 to the largest
    magnitude, colour bar); right, the ends of the effect, the mean shape − and + `ends` × the
    effect (exaggerated so that it shows), front views.

    vertices (n, 3) mm: the mean shape; faces (m, 3); effect (n, 3) mm per vertex (per unit of
    a numeric term, level − reference of a categorical one). Returns (H, W, 3) float32.
    """
    V = np.asarray(vertices, np.float64)
    E = np.asarray(effect, np.float64)
    mag = np.linalg.norm(E, axis=1)
    top_mm = float(mag.max()) if mag.size and mag.max() > 0 else 1.0
    colors = distance_colors(mag, top_mm)
    frame = R.face_frame(V)
    pw, ph = panel
    heat = R.Surface(V, faces, colors=colors)
    lo = R.Surface(V - ends * E, faces, color=(0.8, 0.8, 0.8))
    hi = R.Surface(V + ends * E, faces, color=(0.8, 0.8, 0.8))
    left, top, bar_w = 60, 110, 170
    width, height = left + 4 * pw + bar_w, top + ph + 60
    c = _Picture(width, height)
    c.text(width / 2, 26, title or "effect", size=18, weight="bold")
    c.text(width / 2, 54, (subtitle + "; " if subtitle else "") + f"largest displacement "
           f"{top_mm:.3g} mm, RMS {np.sqrt(np.mean(mag ** 2)):.3g} mm per vertex", size=12,
           color="0.3")
    c.text(left + pw, 88, "magnitude on the mean face", size=15, weight="bold", color="0.2")
    c.text(left + 2.5 * pw, 88, f"mean − {ends:g} × effect", size=15, weight="bold",
           color="0.2")
    c.text(left + 3.5 * pw, 88, f"mean + {ends:g} × effect", size=15, weight="bold",
           color="0.2")
    pts = [V, V - ends * E, V + ends * E]
    for g, (view, layer) in enumerate((("front", heat), ("profile", heat), ("front", lo),
                                       ("front", hi))):
        cam = R.view_camera(frame, view, pts, pw / ph, margin=1.08)
        c.image(left + g * pw, top, R.render([layer], cam, pw, ph))
    _colorbar(c, left + 4 * pw + 30, top + 20, 22, ph - 40, top_mm, "|effect| (mm)", False)
    c.text(width / 2, top + ph + 30, "colour: length of the per-vertex effect vector dx dy dz; "
           "grey faces: the effect added to and taken from the mean face, exaggerated",
           size=11, color="0.45")
    return c.array()


def texture_effect_figure(mean, effect, mask, title="", subtitle="", panel_width=360, ends=3.0):
    """A texture term's effect in the template's texture space (facecli stats --part
    texture): its magnitude |d(r, g, b)| per texel (YlOrRd from 0 to the largest, colour bar),
    and the mean texture minus and plus `ends` × the effect.

    mean, effect: (q, 3) sRGB values in [0, 1] and their change per unit (or level − reference)
    over the texels of mask (H, W) bool in row-major order (aligned.npz's layout). Texels
    outside the mask are white. Returns (H', W', 3) float32.
    """
    from PIL import Image

    mask = np.asarray(mask, bool)
    M, E = np.asarray(mean, np.float64), np.asarray(effect, np.float64)
    mag = np.linalg.norm(E, axis=1)
    top = float(mag.max()) if mag.size and mag.max() > 0 else 1.0
    h, w = mask.shape
    ph = max(1, round(panel_width * h / w))

    def image(rgb):
        img = np.ones((h, w, 3))
        img[mask] = np.clip(rgb, 0, 1)
        pil = Image.fromarray((img * 255 + 0.5).astype(np.uint8), "RGB")
        return np.asarray(pil.resize((panel_width, ph), Image.Resampling.BILINEAR),
                          np.float32) / 255

    left, head, bar_w = 30, 110, 170
    width, height = left + 3 * (panel_width + 10) + bar_w, head + ph + 60
    c = _Picture(width, height)
    c.text(width / 2, 26, title or "texture effect", size=18, weight="bold")
    c.text(width / 2, 54, (subtitle + "; " if subtitle else "") + f"largest change {top:.3g}, "
           f"RMS {np.sqrt(np.mean(mag ** 2)):.3g} per texel (sRGB units, 0–1)", size=12,
           color="0.3")
    panels = ((image(distance_colors(mag, top)), "magnitude"),
              (image(M - ends * E), f"mean − {ends:g} × effect"),
              (image(M + ends * E), f"mean + {ends:g} × effect"))
    for g, (img, label) in enumerate(panels):
        x = left + g * (panel_width + 10)
        c.text(x + panel_width / 2, 88, label, size=15, weight="bold", color="0.2")
        c.image(x, head, img)
    _colorbar(c, left + 3 * (panel_width + 10) + 30, head, 22, max(ph, 120), top,
              "|effect| (sRGB)", False)
    c.text(width / 2, head + max(ph, 120) + 30, "the template's texture space (row 0 at the "
           "top, v = 1); white: texels outside the model", size=11, color="0.45")
    return c.array()
