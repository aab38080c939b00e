"""Simulated Minolta-Vivid-style textured face scans with ground-truth dense correspondence.

`simulate_dataset` writes a facecli dataset folder like the 2003 paper's (textured range scans of
about 30000 points, an 800x400 24-bit cylindrical texture, nine manual landmarks) plus, per scan,
a ground-truth sidecar with the keys of the shared simpop sets.

Face model. A subject is a radial height field over a vertical cylinder whose axis is x = z = 0
of the canonical frame (mm; y up, z towards the viewer, x to the observer's right):
point = (r sin theta, h, r cos theta), about 100 mm from the nose tip. It is defined on a
canonical parameter domain (xi, eta), the mean face's (R0 theta, h): the subject's warp W
(affine + Gaussian RBF through 19 anatomical control points) maps (xi, eta) to its own
(R0 theta, h) and so sets its proportions (anthropometric targets driven by correlated latent
factors), while the relief r(xi, eta) (a superellipse head per height plus nose, brow ridge,
orbits with closed eyelids, cheeks, lips and chin, blended into the neck below the jaw line) sets
its shape. The albedo is painted on (xi, eta) too. The source ("src") topology of the ground truth
is a regular 1 mm grid on (xi, eta), the same for every subject, so a grid vertex is the same
anatomical point on every face and the landmarks are the same grid vertices for every subject.

Everything is drawn from `np.random.default_rng([seed, i, k])` (scan i; k = 0 subject,
1 acquisition, 2 texture noise, 3 annotation), so the same call writes byte-identical files.
"""

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import RegularGridInterpolator
from scipy.ndimage import gaussian_filter, gaussian_filter1d, map_coordinates
from scipy.special import expit

from facecli.formats.archive import write_npz
from facecli.formats.atomic import write_text
from facecli.formats.images import write_image
from facecli.formats.landmarks import LANDMARK_NAMES, write_pp
from facecli.formats.mesh import Mesh, write_ply
from facecli.geometry.closest import closest_points, interpolate
from facecli.geometry.meshops import (
    OUTER_BORDER,
    boundary_edges,
    boundary_labels,
    components,
    remove_unreferenced,
    vertex_normals,
)

R0 = 90.0                                # mm: canonical xi = R0 * theta
XI_RANGE = (-125.0, 125.0)               # canonical domain (xi, eta), mm
ETA_RANGE = (-190.0, 80.0)
SRC_STEP = 1.5                           # source grid spacing, mm
NOISE_STEP = 0.5                         # texel of the procedural noise fields, mm
THETA_RANGE = (-np.pi / 2, np.pi / 2)    # cylindrical scan texture, rad
TEX_HEIGHT = 200.0                       # height the scan texture spans, mm
GT_TEX_SIZE = 512
BACKGROUND = 0.12                        # scan texture outside the scanned region (sRGB)
RBF_SIGMA = 18.0                         # warp kernel width, mm
HEAD_EXPONENT = 2.4                      # superellipse exponent of the head cross-section
RANGES = {"noise_sigma_mm": (0.15, 0.3), "rotation_deg": 15.0, "translation_mm": 40.0,
          "holes": (1, 3), "hole_radius_mm": (2.0, 4.0), "hole_landmark_clearance_mm": 15.0,
          "margin_side_mm": (12.0, 32.0), "margin_bottom_mm": (12.0, 30.0),
          "margin_top_mm": (30.0, 60.0), "min_landmark_border_mm": 10.0, "crop_wobble": 0.03,
          "grid_rotation_deg": 2.0, "colour_gain": (0.8, 1.2), "colour_offset_255": (-20.0, 20.0),
          "blur_px": (0.5, 1.0), "sensor_noise_255": 1.0, "missing_uv_fraction": (0.04, 0.06),
          "missing_uv_patches": (2, 4), "landmark_sigma_mm": 1.0}

LATENTS = ("size", "gender", "aspect", "nose", "eyes", "mouth", "fullness", "tone", "redness")
# name: (mean, scales with size, loadings on (gender, aspect, nose, eyes, mouth, fullness),
#        independent sd, clip range); lengths in mm
SHAPE_PARAMS = {
    "face_height": (120.0, True, (3.5, 4.0, 0, 0, 0, 0), 3.0, (107.0, 133.0)),  # sellion-gnathion
    "face_width": (137.0, True, (2.0, -2.0, 0, 0, 0, 1.5), 1.5, (127.0, 148.0)),  # bizygomatic
    "jaw_width": (108.0, True, (5.0, -2.0, 0, 0, 0, 3.0), 3.0, (95.0, 122.0)),  # bigonial
    "depth": (76.0, True, (1.0, 0, 0, 0, 0, 1.0), 1.2, (70.0, 82.0)),  # axis to cheek plane
    "nose_height": (52.0, True, (2.0, 1.5, 1.2, 0, 0, 0), 2.0, (46.0, 59.0)),  # sellion-subnasale
    "nose_width": (35.0, True, (1.5, 0, 1.5, 0, 0, 1.0), 1.5, (29.0, 42.0)),  # alare-alare
    "nose_protrusion": (21.0, True, (1.5, 0, 2.0, 0, 0, 0), 1.2, (15.0, 27.0)),  # tip over base
    "tip_ratio": (0.79, False, (0, 0, 0.01, 0, 0, 0), 0.015, (0.74, 0.84)),  # tip height / nose
    "bridge": (5.5, False, (0.8, 0, 1.0, 0, 0, -0.3), 0.6, (3.0, 9.0)),  # bridge at the sellion
    "hump": (0.6, False, (0.5, 0, 0.4, 0, 0, 0), 0.4, (0.0, 2.5)),
    "inner_eye": (33.0, True, (0.5, 0, 0, 1.8, 0, 0), 1.2, (29.5, 36.5)),  # endocanthion dist.
    "eye_length": (29.5, True, (0.5, 0, 0, 0.8, 0, 0), 0.8, (26.0, 33.0)),  # eye fissure
    "eye_drop": (3.0, False, (0.3, 0, 0, 0.3, 0, 0), 0.8, (0.5, 6.0)),  # sellion over endocanth.
    "canthal_tilt": (3.0, False, (-0.3, 0, 0, 0, 0, 0), 0.8, (0.5, 5.5)),
    "mouth_width": (52.0, True, (1.0, 0, 0, 0, 2.5, 0), 1.5, (46.5, 58.5)),  # cheilion dist.
    "upper_lip": (21.0, True, (1.2, 1.0, 0, 0, 0, 0), 1.2, (17.0, 25.0)),  # subnasale-stomion
    "lip_fullness": (1.0, False, (-0.08, 0, 0, 0, 0.12, 0.04), 0.07, (0.75, 1.3)),
    "brow_ridge": (3.5, False, (1.5, 0, 0, 0, 0, 0), 0.5, (1.0, 7.0)),
    "eye_depth": (8.0, False, (1.0, 0, 0, 0, 0, -1.0), 0.8, (5.0, 11.0)),
    "cheek": (4.5, False, (-0.5, 0, 0, 0, 0, 1.5), 0.6, (2.0, 8.0)),
    "chin": (5.0, False, (1.2, 0, 0, 0, 0, 0), 0.8, (2.0, 8.5)),
}
# warp control points (the nine landmarks first, in LANDMARK_NAMES order)
CONTROLS = LANDMARK_NAMES + ("subnasale", "alare_left", "alare_right", "cheek_left", "cheek_right",
                             "jaw_left", "jaw_right", "forehead", "forehead_left", "forehead_right")
SKIN_TONES = np.array([[0.93, 0.78, 0.68], [0.80, 0.60, 0.47], [0.50, 0.34, 0.25]])


def simulate_dataset(out_dir, n_scans=15, seed=0, n_vertices=30000, tex_size=(800, 400),
                     prefix="face", template_index=0, raw=False, openings=False):
    """Write a dataset folder of `n_scans` simulated scans with ground truth; returns their names.

    With `openings`, every scan has holes at the eyes and the mouth (openings_mask), as some
    face models' meshes have them (eye fissures and mouth slit left open); the random holes and
    everything else stay as they are.

    With `raw`, every scan but the template is a raw head-and-shoulders scan
    (facecli.synthetic.raw: per-vertex colour, no landmark file, `raw_label` and
    `raw_true_posed` in its sidecar); the template stays a cropped, annotated scan.

    out_dir/scans/NAME.ply (+ NAME.png, `tex_size` = (width, height) cylindrical texture),
    out_dir/landmarks/NAME.pp, out_dir/gt/NAME_gt.npz and NAME_gt_texture.png,
    out_dir/template.txt (the name of scan `template_index`) and out_dir/README.md;
    NAME = f"{prefix}{i + 1:02d}". Scans have about `n_vertices` vertices (+-7 %).
    """
    out = Path(out_dir)
    if not 0 <= template_index < n_scans:
        raise ValueError(f"template_index {template_index} outside 0..{n_scans - 1}")
    src = _SourceGrid()
    canon = _canonical_layout()
    names = [f"{prefix}{i + 1:02d}" for i in range(n_scans)]
    if raw and openings:
        raise ValueError("openings are made for cropped scans only, not raw ones")
    if raw:
        from facecli.synthetic.raw import face_mask, simulate_raw, write_raw

        template = _simulate_scan(names[template_index], seed, template_index, n_vertices,
                                  tex_size, src, canon)
        _write_scan(out, names[template_index], template)
        mask = face_mask(template["gt"], src)
        for i, name in enumerate(names):
            if i != template_index:
                write_raw(out, name, simulate_raw(name, seed, i, n_vertices, src, canon, mask))
    else:
        for i, name in enumerate(names):
            _write_scan(out, name, _simulate_scan(name, seed, i, n_vertices, tex_size, src, canon,
                                                  openings))
    write_text(out / "template.txt", names[template_index] + "\n")
    readme = _readme(names, seed, n_vertices, tex_size, template_index)
    if raw:
        readme += RAW_README
    if openings:
        readme += OPENINGS_README
    write_text(out / "README.md", readme)
    return names


# ------------------------------------------------------------------------------ subject model

def _draw_subject(rng):
    """Latent factors (len(LATENTS),), shape parameters (dict, mm) and appearance (dict)."""
    z = rng.standard_normal(len(LATENTS))
    z[1] = rng.choice([-1.0, 1.0]) + 0.4 * z[1]  # bimodal gender-like factor
    eps = rng.standard_normal(len(SHAPE_PARAMS))
    scale = np.exp(0.035 * z[0])
    P = {}
    for (name, (mean, sized, load, sd, (lo, hi))), e in zip(SHAPE_PARAMS.items(), eps):
        v = (mean + np.dot(load, z[1:7]) + sd * e) * (scale if sized else 1.0)
        P[name] = float(np.clip(v, lo, hi))
    tone = float(np.clip(0.35 + 0.22 * z[7], 0.0, 1.0))
    skin = np.array([np.interp(tone, [0, 0.5, 1], SKIN_TONES[:, c]) for c in range(3)])
    hair = np.array([0.30, 0.22, 0.16]) * rng.uniform(0.35, 1.0)
    app = {"tone": tone, "skin": (skin + rng.normal(0, 0.015, 3)).clip(0, 1).tolist(),
           "redness": float(np.clip(0.5 + 0.2 * z[8], 0.1, 1.0)),
           "hair": hair.tolist(), "brow_density": float(rng.uniform(0.75, 0.95)),
           "brow_thickness_mm": float(np.clip(6.2 + 0.8 * z[1] + 0.6 * rng.standard_normal(),
                                              4.5, 8.5)),
           "beard": float(np.clip(0.45 * z[1] + 0.15 * rng.standard_normal(), 0.0, 1.0)),
           "lip_tint": float(rng.uniform(0.9, 1.1))}
    n_moles = int(rng.integers(3, 13))
    app["moles"] = np.column_stack([rng.uniform(-80, 80, n_moles), rng.uniform(-130, 60, n_moles),
                                    rng.uniform(0.4, 1.0, n_moles),
                                    rng.uniform(0.25, 0.5, n_moles)]).tolist()  # xi, eta, r, dark
    app["noise"] = {s: _noise_field(rng, s) for s in (10.0, 3.0, 1.0, 0.35)}  # sigma mm -> field
    return z, P, app


def _mean_params():
    return {k: v[0] for k, v in SHAPE_PARAMS.items()}


def _targets(P, asym):
    """Control-point targets of a subject: (k, 2) array of (x, h) mm, in CONTROLS order.

    asym: (k, 2) small independent offsets (mm) for the lateral points (zeros for the mean face).
    """
    ic, oc = P["inner_eye"] / 2, P["inner_eye"] / 2 + P["eye_length"]
    he, hx = -P["eye_drop"], -P["eye_drop"] + P["canthal_tilt"]
    ns, st = -P["nose_height"], -P["nose_height"] - P["upper_lip"]
    H, W, J = P["face_height"], P["face_width"], P["jaw_width"]
    t = {"chin": (0, -H), "mouth_left": (-P["mouth_width"] / 2, st),
         "mouth_right": (P["mouth_width"] / 2, st), "nose_tip": (0, P["tip_ratio"] * ns),
         "left_eye_left": (-oc, hx), "left_eye_right": (-ic, he), "nose_bridge": (0, 0),
         "right_eye_left": (ic, he), "right_eye_right": (oc, hx), "subnasale": (0, ns),
         "alare_left": (-P["nose_width"] / 2, ns + 5), "alare_right": (P["nose_width"] / 2, ns + 5),
         "cheek_left": (-0.4 * W, -0.25 * H), "cheek_right": (0.4 * W, -0.25 * H),
         "jaw_left": (-0.4 * J, -0.82 * H), "jaw_right": (0.4 * J, -0.82 * H),
         "forehead": (0, 0.4 * H), "forehead_left": (-0.27 * W, 0.35 * H),
         "forehead_right": (0.27 * W, 0.35 * H)}
    xh = np.array([t[c] for c in CONTROLS], np.float64)
    return xh + np.where(xh[:, :1] != 0, asym, 0.0)


def _solve_theta(x, radius):
    """Angles theta (k,) with radius(theta) * sin(theta) = x (k,) (fixed-point iteration)."""
    theta = np.arcsin(np.clip(x / radius(np.zeros_like(x)), -0.95, 0.95))
    for _ in range(60):
        theta = np.arcsin(np.clip(x / radius(theta), -0.999, 0.999))
    return theta


def _superellipse(theta, a, b, n):
    """Radius (mm) at angle theta of the curve |x/a|^n + |z/b|^n = 1."""
    return (np.abs(np.sin(theta) / a) ** n + np.abs(np.cos(theta) / b) ** n) ** (-1.0 / n)


def _profile(knots, sigma, lo=-200.0, hi=100.0, step=0.1):
    """Smooth 1-D function through knots [(x, y), ...] (piecewise linear, then Gaussian-smoothed
    with `sigma` mm), as a vectorized callable."""
    kx, ky = np.array(sorted(knots), np.float64).T
    grid = np.arange(lo, hi + step / 2, step)
    values = gaussian_filter1d(np.interp(grid, kx, ky), sigma / step, mode="nearest")
    return lambda x: np.interp(x, grid, values)


def _head_profiles(P):
    """Half-width a(eta) and depth b(eta) (mm) of the head's superellipse cross-sections."""
    W, J, D = P["face_width"] / 2, P["jaw_width"] / 2, P["depth"]
    a = _profile([(80, 0.84 * W), (40, 0.87 * W), (12, 0.93 * W), (-20, W), (-55, (W + J) / 2),
                  (-95, J), (-135, 0.85 * J)], 14.0)
    b = _profile([(80, D - 14), (55, D - 5), (30, D), (10, D + 1.5), (0, D), (-20, D + 1),
                  (-50, D + 2), (-80, D + 1.5), (-105, D), (-130, D - 3)], 6.0)
    return a, b


def _canonical_layout():
    """Canonical (xi, eta) of the CONTROLS (k, 2), mm: the mean face's, landmarks on grid nodes."""
    P = _mean_params()
    a, b = _head_profiles(P)
    xh = _targets(P, np.zeros((len(CONTROLS), 2)))
    a, b = a(xh[:, 1]), b(xh[:, 1])
    theta = _solve_theta(xh[:, 0], lambda t: _superellipse(t, a, b, HEAD_EXPONENT))
    layout = np.column_stack([R0 * theta, xh[:, 1]])
    lm = slice(0, len(LANDMARK_NAMES))
    origin = np.array([XI_RANGE[0], ETA_RANGE[0]])
    layout[lm] = origin + np.round((layout[lm] - origin) / SRC_STEP) * SRC_STEP
    return layout


class _Warp:
    """Smooth bijection of the plane (xi, eta) -> (p, h), mm: affine + Gaussian RBF that
    interpolates the control points src (k, 2) -> dst (k, 2)."""

    def __init__(self, src, dst, sigma=RBF_SIGMA):
        k = len(src)
        self.centres, self.sigma = src, sigma
        Pm = np.column_stack([np.ones(k), src])
        M = np.zeros((k + 3, k + 3))
        M[:k, :k] = self._kernel(src)[0]
        M[:k, k:], M[k:, :k] = Pm, Pm.T
        sol = np.linalg.solve(M, np.vstack([dst, np.zeros((3, 2))]))
        self.weights, self.affine = sol[:k], sol[k:]  # (k, 2), (3, 2)

    def _kernel(self, q):
        """(n, k) kernel values and the offsets dx, dy (n, k) of q (n, 2) from the centres."""
        dx = q[:, :1] - self.centres[None, :, 0]
        dy = q[:, 1:] - self.centres[None, :, 1]
        return np.exp(-0.5 * (dx * dx + dy * dy) / self.sigma ** 2), dx, dy

    def __call__(self, q):
        """(n, 2) canonical -> (n, 2) subject (p, h)."""
        return self.affine[0] + q @ self.affine[1:] + self._kernel(q)[0] @ self.weights

    def jacobian(self, q):
        """(n, 2, 2) d(p, h) / d(xi, eta)."""
        k, dx, dy = self._kernel(q)
        g = -k / self.sigma ** 2
        return self.affine[1:].T[None] + np.stack([(g * dx) @ self.weights,
                                                   (g * dy) @ self.weights], axis=2)

    def inverse(self, y, tol=1e-9):
        """(n, 2) subject (p, h) -> (n, 2) canonical (xi, eta), by Newton's method."""
        q = np.linalg.solve(self.affine[1:].T, (y - self.affine[0]).T).T
        for _ in range(30):
            res = self(q) - y
            if np.abs(res).max(initial=0.0) < tol:
                return q
            q = q - np.linalg.solve(self.jacobian(q), res[:, :, None])[:, :, 0]
        raise RuntimeError("face warp inversion did not converge")


class _Face:
    """One subject: warp (proportions), relief r(theta, xi, eta) and albedo(xi, eta)."""

    def __init__(self, P, app, layout, asym):
        self.P, self.app, self.L = P, app, {c: layout[k] for k, c in enumerate(CONTROLS)}
        self.a, self.b = _head_profiles(P)
        L = self.L
        self.eye_in, self.eye_out = L["right_eye_left"], L["right_eye_right"]
        self.eye = (self.eye_in + self.eye_out) / 2
        self.eye_half = (self.eye_out[0] - self.eye_in[0]) / 2
        self.tip, self.sn, self.al = L["nose_tip"][1], L["subnasale"][1], L["alare_right"]
        self.mouth, self.gn = L["mouth_right"], L["chin"][1]
        B, NP, hump = P["bridge"], P["nose_protrusion"], P["hump"]
        G = B + 2 + 0.6 * P["brow_ridge"]  # glabella, so the sellion is the deepest point
        t, sn = self.tip, self.sn
        self.nose_h = _profile([(28, 0), (12, G), (0, B), (t / 3, B + (NP - B) / 3 + 0.7 * hump),
                                (2 * t / 3, B + 2 * (NP - B) / 3 + hump), (t + 3, NP - 0.6),
                                (t, NP), (t - 3.5, NP - 2.5), (sn + 2.5, 0.25 * NP),
                                (sn, 0.1 * NP), (sn - 5, 0)], 1.8)
        self.nose_w = _profile([(28, 14), (12, 12), (0, 7.5), (t / 2, 6), (t + 8, 6.5), (t, 9),
                                (sn, 8), (sn - 5, 6)], 3.0)
        xh = _targets(P, asym)
        theta = _solve_theta(xh[:, 0], lambda th: self.radius(th, layout[:, 0], layout[:, 1]))
        self.warp = _Warp(layout, np.column_stack([R0 * theta, xh[:, 1]]))

    def radius(self, theta, xi, eta):
        """Radius (mm) of the surface at canonical (xi, eta) whose subject angle is theta (rad)."""
        P = self.P
        head = _superellipse(theta, self.a(eta), self.b(eta), HEAD_EXPONENT) + self.relief(xi, eta)
        neck = _superellipse(theta, P["jaw_width"] / 2, P["depth"] - 24, 2.0)
        jaw_line = self.gn - 4 + 30 * (xi / R0) ** 2
        return neck + expit((eta - jaw_line) / 4.5) * (head - neck)

    def relief(self, xi, eta):
        """Facial features (mm, radial) over the head at canonical (xi, eta) (n,)."""
        P, ax = self.P, np.abs(xi)
        ex, ey = self.eye
        f = P["brow_ridge"] * _bump(ax - ex, eta - ey - 13, 16, 6)
        # orbits, the eyeball under the closed lid, the lash line
        f -= P["eye_depth"] * _bump(ax - ex, eta - ey, 0.85 * self.eye_half, 8.5)
        f += 0.6 * P["eye_depth"] * _bump(ax - ex, eta - ey + 0.5, 0.6 * self.eye_half, 5)
        s, fissure = self._fissure(ax)
        f -= 0.5 * np.exp(-0.5 * ((eta - fissure) / 0.6) ** 2) * _window(s)
        crease = fissure + 6 + 2 * np.sin(np.pi * np.clip(s, 0, 1))  # upper-lid crease
        f -= 0.7 * np.exp(-0.5 * (eta - crease) ** 2) * _window(s)
        # glabella, nasal dorsum and tip; alae with the alar crease
        f += self.nose_h(eta) * np.exp(-0.5 * (xi / self.nose_w(eta)) ** 2)
        ac = self.al[0] - 4.5
        f += 0.2 * P["nose_protrusion"] * _bump(ax - ac, eta - self.al[1], 4.5, 4)
        rho = np.hypot(ax - ac, eta - self.al[1]) / 6.5
        f -= 1.0 * np.exp(-0.5 * ((rho - 1) / 0.15) ** 2) * expit((ax - ac) / 1.5)
        # cheeks, nasolabial folds, the dental arch under the mouth
        f += P["cheek"] * _bump(ax - 0.85 * self.eye_out[0], eta - ey + 30, 17, 13)
        mx, my = self.mouth
        d, u = _segment(ax, eta, (self.al[0] + 2, self.al[1] + 2), (mx + 6, my - 10))
        f -= 0.6 * np.exp(-0.5 * (d / 2.2) ** 2) * _window(u)
        f += 6.0 * _bump(xi, eta - my - 3, 0.8 * mx + 8, 20)
        # lips, mouth slit, philtrum, mentolabial sulcus, chin
        t = xi / mx
        w, up, lo = self._lips(t)
        lf = 3.5 * P["lip_fullness"] * w
        f += lf * np.exp(-0.5 * ((eta - my - 0.55 * up) / (0.4 * up + 0.8)) ** 2)
        f += lf * np.exp(-0.5 * ((eta - my + 0.5 * lo) / (0.4 * lo + 0.8)) ** 2)
        f -= 1.8 * w * np.exp(-0.5 * ((eta - my) / 0.8) ** 2)
        f -= 0.5 * np.exp(-0.5 * (xi / 2.2) ** 2) * _window((eta - my - 9) / (self.sn - my - 11))
        f -= 2.0 * _bump(xi, eta - my + 14, 14, 3.5)
        f += P["chin"] * _bump(xi, eta - self.gn - 12, 16, 9)
        return f

    def _fissure(self, ax):
        """Closed-eye lash line: position s (0 inner .. 1 outer corner) and its height eta (mm)."""
        (ix, iy), (ox, oy) = self.eye_in, self.eye_out
        s = (ax - ix) / (ox - ix)
        return s, iy + s * (oy - iy) - 1.5 * np.sin(np.pi * np.clip(s, 0, 1))

    def _lips(self, t):
        """Lip window (1 between the mouth corners t = +-1) and vermilion heights (mm) up/down."""
        c = np.clip(1 - t ** 2, 0.05, None)
        lip = 0.5 + 0.5 * self.P["lip_fullness"]
        return np.exp(-(t / 0.88) ** 8), 8.0 * lip * c ** 0.6, 9.5 * lip * c ** 0.7

    def albedo(self, xi, eta):
        """Ground-truth albedo (n, 3), sRGB-encoded in [0, 1], at canonical (xi, eta) (n,)."""
        A, ax = self.app, np.abs(xi)
        n = {s: _sample(f, xi, eta) for s, f in A["noise"].items()}
        c = np.asarray(A["skin"])[None] \
            * (1 + 0.035 * n[10.0] + 0.02 * n[3.0] + 0.015 * n[1.0])[:, None]
        ex, ey = self.eye
        red = A["redness"] * (0.7 * _bump(ax - 0.85 * self.eye_out[0], eta - ey + 30, 16, 12)
                              + 0.5 * _bump(xi, eta - self.tip, 8, 7)
                              + 0.4 * _bump(ax - self.al[0] + 4.5, eta - self.al[1], 6, 6))
        c *= 1 - red[:, None] * np.array([0.0, 0.18, 0.2])
        c *= 1 - 0.06 * _bump(ax - ex, eta - ey - 2, 0.7 * self.eye_half, 5)[:, None]  # eyelids
        c *= 1 - 0.75 * _bump(ax - 4.5, eta - self.sn - 2.5, 2.6, 1.6)[:, None]  # nostrils
        # lips
        mx, my = self.mouth
        t = xi / mx
        _, up, lo = self._lips(t)
        cupid = (0.8 * np.exp(-0.5 * ((np.abs(t) - 0.2) / 0.1) ** 2)
                 - 0.6 * np.exp(-0.5 * (t / 0.08) ** 2))
        m_lip = (expit((my + up + cupid - eta) / 0.4) * expit((eta - my + lo) / 0.4)
                 * expit((1 - np.abs(t)) / 0.02))
        lip_colour = (np.asarray(A["skin"]) * np.array([0.9, 0.66, 0.66]) * A["lip_tint"])[None] \
            * (1 + 0.04 * n[1.0] - 0.25 * np.exp(-0.5 * ((eta - my) / 0.9) ** 2))[:, None]
        c += m_lip[:, None] * (lip_colour - c)
        # beard shadow (moustache, chin, jaw, lower cheeks), stubble-textured
        (_, sy), (ox, _) = self.L["subnasale"], self.eye_out
        top = np.interp(ax, [0, self.al[0], mx + 3, mx + 25, ox + 20, 125],
                        [sy - 2, sy - 3, my + 2, my + 12, ey - 25, ey - 8])
        m_beard = (A["beard"] * expit((top - eta) / 2.5) * expit((eta - self.gn + 40) / 5)
                   * (1 - m_lip) * np.clip(0.7 + 0.15 * n[1.0] + 0.2 * n[0.35], 0, 1))
        c += 0.5 * m_beard[:, None] * (np.array([0.3, 0.28, 0.28]) - c)
        # eyebrows (hair-textured) and lash lines
        hair = np.asarray(A["hair"])
        s = (ax - self.eye_in[0] + 2) / (self.eye_out[0] - self.eye_in[0] + 8)
        centre = self.eye_in[1] + 11.5 + 4 * np.sin(np.pi * np.clip(s, 0, 1) ** 0.8) - 2 * s
        half = A["brow_thickness_mm"] * (1 - 0.55 * np.clip(s, 0, 1)) / 2
        strands = _sample(A["noise"][0.35], 0.3 * xi, eta)  # noise stretched along the brow
        m_brow = (expit((half - np.abs(eta - centre)) / 0.5) * expit(s / 0.04)
                  * expit((1 - s) / 0.06) * A["brow_density"] * np.clip(0.85 + 0.3 * strands, 0, 1))
        c += m_brow[:, None] * (hair - c)
        s, fissure = self._fissure(ax)
        m_lash = 0.85 * np.exp(-0.5 * ((eta - fissure) / 0.45) ** 2) * _window(s)
        c += m_lash[:, None] * (0.5 * hair - c)
        # moles
        moles = np.asarray(A["moles"])
        dark = sum(k * _bump(xi - cx, eta - cy, r, r) for cx, cy, r, k in moles)
        c *= 1 - dark[:, None] * np.array([1.0, 1.05, 1.15])
        return np.clip(c, 0.0, 1.0)


def _bump(dx, dy, sx, sy):
    return np.exp(-0.5 * ((dx / sx) ** 2 + (dy / sy) ** 2))


def _window(s):
    """Smooth window, about 1 for s in [0.15, 0.85] and fading to 0 outside [0, 1]."""
    return np.exp(-2.0 * (2 * s - 1) ** 6)


def _segment(x, y, a, b):
    """Distance (mm) of points (x, y) to the segment a-b, and their parameter along it (0..1)."""
    (ax, ay), (bx, by) = a, b
    dx, dy = bx - ax, by - ay
    u = ((x - ax) * dx + (y - ay) * dy) / (dx * dx + dy * dy)
    uc = np.clip(u, 0, 1)
    return np.hypot(x - ax - uc * dx, y - ay - uc * dy), u


def _noise_field(rng, sigma):
    """Unit-variance smooth noise over the canonical domain (eta rows, xi columns, NOISE_STEP)."""
    shape = (int(round((ETA_RANGE[1] - ETA_RANGE[0]) / NOISE_STEP)) + 1,
             int(round((XI_RANGE[1] - XI_RANGE[0]) / NOISE_STEP)) + 1)
    f = gaussian_filter(rng.standard_normal(shape), sigma / NOISE_STEP, mode="wrap")
    return f / f.std()


def _sample(field, xi, eta):
    coords = [(eta - ETA_RANGE[0]) / NOISE_STEP, (xi - XI_RANGE[0]) / NOISE_STEP]
    return map_coordinates(field, coords, order=1, mode="nearest")


# ------------------------------------------------------------------------------ source grid

class _SourceGrid:
    """The fixed source topology: a regular SRC_STEP grid on the canonical domain, rows from the
    top (eta max) down, columns left to right; two triangles per cell, facing the viewer."""

    def __init__(self):
        self.xi = np.arange(XI_RANGE[0], XI_RANGE[1] + SRC_STEP / 2, SRC_STEP)
        self.eta = np.arange(ETA_RANGE[1], ETA_RANGE[0] - SRC_STEP / 2, -SRC_STEP)
        self.nc, self.nr = len(self.xi), len(self.eta)
        xi, eta = np.meshgrid(self.xi, self.eta)
        self.q = np.column_stack([xi.ravel(), eta.ravel()])  # (n_src, 2) canonical
        self.uv = np.column_stack([(self.q[:, 0] - XI_RANGE[0]) / (XI_RANGE[1] - XI_RANGE[0]),
                                   (self.q[:, 1] - ETA_RANGE[0]) / (ETA_RANGE[1] - ETA_RANGE[0])])
        self.triangles = _grid_triangles(np.arange(self.nr * self.nc).reshape(self.nr, self.nc))

    def locate(self, q):
        """Triangle (p,) and barycentric coordinates (p, 3) of canonical points q (p, 2)."""
        fx = (q[:, 0] - XI_RANGE[0]) / SRC_STEP
        fy = (ETA_RANGE[1] - q[:, 1]) / SRC_STEP
        if fx.min() < 0 or fy.min() < 0 or fx.max() > self.nc - 1 or fy.max() > self.nr - 1:
            raise RuntimeError("scan region leaves the simulator's source domain")
        i = np.minimum(fx.astype(np.int64), self.nc - 2)
        j = np.minimum(fy.astype(np.int64), self.nr - 2)
        fx, fy = fx - i, fy - j
        lower = fy >= fx  # triangle (a, c, d) of cell (j, i); else (a, d, b)
        tri = 2 * (j * (self.nc - 1) + i) + (~lower)
        bary = np.where(lower[:, None], np.column_stack([1 - fy, fy - fx, fx]),
                        np.column_stack([1 - fx, fy, fx - fy]))
        return tri, bary


def _grid_triangles(idx):
    """Triangles (a, c, d), (a, d, b) of every cell of an index grid (rows top-down, -1 = no
    vertex), counter-clockwise seen from the viewer, interleaved per cell; cells with a missing
    corner drop that triangle."""
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    tris = np.stack([np.stack([a, c, d], -1), np.stack([a, d, b], -1)], 2).reshape(-1, 3)
    return tris[(tris >= 0).all(1)]


# ------------------------------------------------------------------------------ one scan

@dataclass
class _Crop:
    """Smooth, roughly elliptical scan region in (s, h) = (R_ref theta, h), mm."""
    sc: float
    hc: float
    a_left: float
    a_right: float
    b_top: float
    b_bottom: float
    wobble_amp: tuple
    wobble_phase: tuple

    def margin(self, s, h):
        """Approximate distance (mm) of points inside the border (negative outside)."""
        ds, dh = s - self.sc, h - self.hc
        a = np.where(ds < 0, self.a_left, self.a_right)
        b = np.where(dh > 0, self.b_top, self.b_bottom)
        phi = np.arctan2(dh / b, ds / a)
        lim = 1 + sum(m * (1 + np.cos(k * phi + p)) / 2
                      for k, m, p in zip((2, 3, 4), self.wobble_amp, self.wobble_phase))
        # along the ray from the centre: (ds, dh) = rho (a cos phi, b sin phi)
        return (lim - np.hypot(ds / a, dh / b)) * np.hypot(a * np.cos(phi), b * np.sin(phi))


def _draw_crop(rng, lm_sh, R_ref):
    """Random crop around the landmarks lm_sh (9, 2) in (s, h) mm, at most TEX_HEIGHT - 8 tall."""
    m_side = rng.uniform(*RANGES["margin_side_mm"], 2)
    m_bottom = rng.uniform(*RANGES["margin_bottom_mm"])
    m_top = rng.uniform(*RANGES["margin_top_mm"])
    amp = rng.uniform(0, RANGES["crop_wobble"] / 3, 3)
    phase = rng.uniform(0, 2 * np.pi, 3)
    k = {n: i for i, n in enumerate(LANDMARK_NAMES)}
    h_top, h_bottom = lm_sh[k["nose_bridge"], 1], lm_sh[k["chin"], 1]
    hc = lm_sh[[k["left_eye_left"], k["right_eye_right"]], 1].mean()
    excess = (h_top + m_top - h_bottom + m_bottom) * (1 + RANGES["crop_wobble"]) - (TEX_HEIGHT - 8)
    if excess > 0:  # shrink both vertical margins towards their minimum
        slack = np.array([m_top - RANGES["margin_top_mm"][0],
                          m_bottom - RANGES["margin_bottom_mm"][0]])
        m_top, m_bottom = np.array([m_top, m_bottom]) - slack * min(1.0, excess / slack.sum())
    crop = _Crop(0.0, float(hc), float(m_side[0] - lm_sh[k["left_eye_left"], 0]),
                 float(lm_sh[k["right_eye_right"], 0] + m_side[1]), float(h_top + m_top - hc),
                 float(hc - h_bottom + m_bottom), tuple(amp.tolist()), tuple(phase.tolist()))
    return crop, {"margin_side": m_side.tolist(), "margin_bottom": float(m_bottom),
                  "margin_top": float(m_top), "R_ref": float(R_ref)}


def _simulate_scan(name, seed, i, n_vertices, tex_size, src, canon, openings=False):
    """Everything of one scan: the mesh, images, landmarks and gt arrays (dict); with
    `openings`, holes at the eyes and the mouth too (openings_mask)."""
    rng_subject, rng_scan, rng_tex, rng_lm = (np.random.default_rng([seed, i, k]) for k in range(4))
    z, P, app = _draw_subject(rng_subject)
    face = _Face(P, app, canon, rng_subject.normal(0, 0.3, (len(CONTROLS), 2)))
    G, min_jac = _surface(face, src, name)
    lm_vertex = _grid_vertex(src, canon[:len(LANDMARK_NAMES)])
    lm_canon = G[lm_vertex]

    # scan region (cylinder arc length s = R_ref theta at the outer eye corners), mesh, holes
    outer = [LANDMARK_NAMES.index("left_eye_left"), LANDMARK_NAMES.index("right_eye_right")]
    R_ref = float(np.hypot(lm_canon[outer, 0], lm_canon[outer, 2]).mean())
    lm_sh = np.column_stack([R_ref * np.arctan2(lm_canon[:, 0], lm_canon[:, 2]), lm_canon[:, 1]])
    crop, crop_meta = _draw_crop(rng_scan, lm_sh, R_ref)
    sigma = rng_scan.uniform(*RANGES["noise_sigma_mm"])
    X0, F, tri, bary, holes, grid_meta = _scan_mesh(rng_scan, face, G, src, crop, R_ref, lm_canon,
                                                    n_vertices, canon if openings else None)

    # rough surface, texture coordinates, vertices without texture coordinates
    X = X0 + rng_scan.normal(0, sigma, len(X0))[:, None] * vertex_normals(X0, F)
    h0 = (X0[:, 1].min() + X0[:, 1].max()) / 2 - TEX_HEIGHT / 2
    uv = np.column_stack([(np.arctan2(X0[:, 0], X0[:, 2]) - THETA_RANGE[0]) / np.ptp(THETA_RANGE),
                          (X0[:, 1] - h0) / TEX_HEIGHT])
    if uv.min() < 0 or uv.max() > 1:
        raise RuntimeError(f"{name}: scan leaves its texture map")
    missing, n_patches = _missing_blobs(rng_scan, X0)
    uv[missing] = np.nan

    # rigid pose about the landmark centroid
    angles = rng_scan.uniform(-RANGES["rotation_deg"], RANGES["rotation_deg"], 3)
    R = _rotation(np.radians(angles))
    centre = lm_canon.mean(0)
    shift = rng_scan.uniform(-RANGES["translation_mm"], RANGES["translation_mm"], 3)
    t = centre - R @ centre + shift

    def pose(p):
        return p @ R.T + t

    around = src.triangles[np.isin(src.triangles, lm_vertex).any(1)]
    scan_posed = pose(X)
    manual = _annotated(scan_posed, F, lm_canon, vertex_normals(G, around)[lm_vertex], pose,
                        rng_lm, RANGES["landmark_sigma_mm"])

    labels = boundary_labels(X0, F)
    border = X0[labels == OUTER_BORDER]
    min_border = float(np.sqrt(((lm_canon[:, None] - border[None]) ** 2).sum(-1)).min())
    # the crop keeps every landmark at least a drawn margin (≥ 12 mm) inside its edge, but the
    # mesh's border vertices lie up to about one scanner-grid spacing inside the crop's edge
    # (4-5 mm at 1 000 vertices): allow for that spacing, or coarse scans could never be made
    if min_border < RANGES["min_landmark_border_mm"] - grid_meta["spacing_mm"]:
        raise RuntimeError(f"{name}: a landmark is {min_border:.1f} mm from the scan border")

    gain = rng_tex.uniform(*RANGES["colour_gain"], 3)
    offset = rng_tex.uniform(*RANGES["colour_offset_255"], 3) / 255
    blur = rng_tex.uniform(*RANGES["blur_px"])
    texture = _scan_texture(rng_tex, face, crop, R_ref, h0, tex_size, gain, offset, blur)
    gt_texture = _gt_texture(face)

    anthro = _anthropometry(lm_canon, P)
    cyl = {"axis_x": 0.0, "axis_z": 0.0, "theta_range_rad": list(THETA_RANGE),
           "height_range_mm": [float(h0), float(h0 + TEX_HEIGHT)]}
    # the id keeps the simulator's first module name: sidecars stay byte-identical across moves
    meta = {"name": name, "source_id": f"facecli.simulate:seed={seed}:subject={i + 1}",
            "seed": [seed, i], "n_vertices": len(X), "n_faces": len(F), "noise_sigma_mm": sigma,
            **grid_meta, "rotation_deg_xyz": angles.tolist(), "rotation_centre_mm": centre.tolist(),
            "translation_mm": shift.tolist(), "colour_gain": gain.tolist(),
            "colour_offset_255": (offset * 255).tolist(), "blur_px": blur,
            "sensor_noise_255": RANGES["sensor_noise_255"],
            "missing_uv_fraction": float(missing.mean()), "n_missing_uv_patches": n_patches,
            "holes": [{"centre_posed": pose(c).tolist(), "radius_mm": rad} for c, rad in holes],
            "crop": {**asdict(crop), **crop_meta, "min_landmark_border_dist_mm": min_border},
            "cylinder": cyl, "latent_names": list(LATENTS), "latents": z.tolist(),
            "shape_params_mm": P, "anthropometry_mm": anthro,
            "appearance": {k: v for k, v in app.items() if k != "noise"},
            "warp_min_jacobian": min_jac, **({"openings": OPENINGS} if openings else {})}
    gt = {"R": R, "t": t, "source_id": np.array(meta["source_id"]),
          "gt_vertices_posed": pose(G), "src_triangles": src.triangles.astype(np.int32),
          "src_uv": src.uv.astype(np.float32), "src_tri_uv": src.triangles.astype(np.int32),
          "scan_src_tri": tri.astype(np.int32), "scan_src_bary": bary,
          "landmark_src_vertex": lm_vertex.astype(np.int32),
          "landmark_names": np.array(LANDMARK_NAMES), "landmarks_gt_posed": pose(lm_canon),
          "landmarks_manual_posed": manual, "missing_uv": missing,
          "canon_R": np.eye(3), "canon_t": np.zeros(3), "id_weights": z.astype(np.float64),
          "cyl_axis_xz": np.zeros(2), "cyl_theta_range": np.array(THETA_RANGE),
          "cyl_height_range": np.array([h0, h0 + TEX_HEIGHT]), "colour_gain": gain,
          "colour_offset": offset, "blur_px": np.array(blur), "noise_sigma_mm": np.array(sigma),
          "meta_json": np.array(json.dumps(meta))}
    return {"mesh": Mesh(scan_posed, F, uv), "texture": texture, "gt_texture": gt_texture,
            "landmarks": manual, "gt": gt}


def _annotated(scan_posed, faces, points, normals, pose, rng, sigma):
    """An annotator's landmarks: the true points (k, 3) mm of the canonical frame moved by
    tangential noise (sigma mm, without its part along their unit normals (k, 3)), posed by
    `pose` and snapped onto the posed scan (scan_posed (n, 3), faces (m, 3))."""
    e = rng.normal(0, sigma, (len(points), 3))
    e -= (e * normals).sum(1, keepdims=True) * normals
    return closest_points(scan_posed, faces, pose(points + e))[2]


def _grid_vertex(src, q):
    """Index of the source grid vertex nearest to canonical points q (k, 2)."""
    i = np.round((q[:, 0] - XI_RANGE[0]) / SRC_STEP).astype(np.int64)
    j = np.round((ETA_RANGE[1] - q[:, 1]) / SRC_STEP).astype(np.int64)
    return j * src.nc + i


def _surface(face, src, name):
    """Ground-truth surface (n_src, 3) mm on the source grid (canonical frame), and the warp's
    smallest Jacobian determinant there (raises if the warp comes near folding)."""
    ph = face.warp(src.q)
    theta = ph[:, 0] / R0
    r = face.radius(theta, src.q[:, 0], src.q[:, 1])
    min_jac = float(np.linalg.det(face.warp.jacobian(src.q)).min())
    if min_jac < 0.2:
        raise RuntimeError(f"{name}: face warp folds (min Jacobian {min_jac:.3f})")
    return np.column_stack([r * np.sin(theta), ph[:, 1], r * np.cos(theta)]), min_jac


def _scan_mesh(rng, face, G, src, crop, R_ref, landmarks, n_vertices, openings=None):
    """Noise-free scan mesh over the crop, with holes, one manifold piece; with `openings` (the
    canonical layout, _canonical_layout), holes at the eyes and the mouth too (openings_mask).

    Returns vertices X0 (n, 3) on G (canonical frame), faces (m, 3), their source triangles (n,)
    and float32 barycentric coordinates (n, 3), the holes [(centre (3,), radius)] and the grid
    parameters (dict).
    """
    s, h, idx, grid_meta = _scanner_grid(rng, crop, n_vertices)
    q = face.warp.inverse(np.column_stack([R0 * s / R_ref, h]))
    tri, bary = src.locate(q)
    bary = bary.astype(np.float32)
    X0 = interpolate(G, src.triangles, tri, bary.astype(np.float64))
    holes = _draw_holes(rng, X0, crop.margin(s, h), landmarks)
    keep = np.ones(len(X0), bool) if openings is None else ~openings_mask(q, openings)
    for c, rad in holes:
        keep &= np.linalg.norm(X0 - c, axis=1) >= rad
    grid = np.full(idx.shape, -1, np.int64)
    grid[idx >= 0] = np.where(keep, np.arange(len(X0)), -1)
    used, F = remove_unreferenced(X0, _clean_topology(_grid_triangles(grid), len(X0)))
    return X0[used], F, tri[used], bary[used], holes, grid_meta


def _scanner_grid(rng, crop, n_vertices):
    """A range-scanner grid over the crop: (s, h) (n,) mm of the points inside, their index grid
    (rows top-down, -1 outside) and its parameters (dict)."""
    bbox = (np.array([-crop.a_left, crop.a_right, -crop.b_bottom, crop.b_top])
            * (1 + RANGES["crop_wobble"]))
    fs, fh = np.meshgrid(np.arange(bbox[0], bbox[1], 0.5), np.arange(bbox[2], bbox[3], 0.5))
    area = 0.25 * np.count_nonzero(crop.margin(crop.sc + fs, crop.hc + fh) > 0)
    spacing = float(np.sqrt(area / (n_vertices * rng.uniform(0.97, 1.03))))
    alpha = np.radians(rng.uniform(-RANGES["grid_rotation_deg"], RANGES["grid_rotation_deg"]))
    offset = rng.uniform(0, 1, 2)
    m = int(np.ceil(np.abs(bbox).max() * 1.05 / spacing)) + 1
    j, i = np.meshgrid(np.arange(-m, m + 1), np.arange(-m, m + 1), indexing="ij")
    ls, lh = (i + offset[0]) * spacing, -(j + offset[1]) * spacing
    s = crop.sc + np.cos(alpha) * ls - np.sin(alpha) * lh
    h = crop.hc + np.sin(alpha) * ls + np.cos(alpha) * lh
    inside = crop.margin(s, h) > 0
    idx = np.where(inside, np.cumsum(inside).reshape(inside.shape) - 1, -1)
    meta = {"spacing_mm": spacing, "grid_rotation_deg": float(np.degrees(alpha)),
            "grid_offset": offset.tolist()}
    return s[inside], h[inside], idx, meta


# openings (simulate --openings): (landmark a, landmark b, semi-axis along a-b, semi-axis
# across it), the axes as shares of the a-b distance: the eye fissures and the mouth slit
OPENINGS = (("left_eye_left", "left_eye_right", 0.38, 0.13),
            ("right_eye_left", "right_eye_right", 0.38, 0.13),
            ("mouth_left", "mouth_right", 0.40, 0.07))


def openings_mask(q, canon):
    """Which canonical points q (p, 2) mm lie in an opening at the eyes or the mouth: ellipses
    of the canonical domain (OPENINGS) between the corners' canonical places (canon, the
    layout of _canonical_layout), so that the eye and mouth corners stay on the surface, 3-5 mm
    from the opening's rim, on every face. Returns (p,) bool."""
    k = {n: i for i, n in enumerate(LANDMARK_NAMES)}
    out = np.zeros(len(q), bool)
    for a, b, along, across in OPENINGS:
        pa, pb = canon[k[a]], canon[k[b]]
        d = pb - pa
        length = float(np.hypot(*d))
        e1 = d / length
        e2 = np.array([-e1[1], e1[0]])
        x, y = (q - (pa + pb) / 2) @ e1, (q - (pa + pb) / 2) @ e2
        out |= (x / (along * length)) ** 2 + (y / (across * length)) ** 2 < 1
    return out


def _draw_holes(rng, X0, margin, landmarks):
    """1-3 holes [(centre (3,), radius mm)] centred on scan points, clear of the landmarks, the
    border and each other."""
    holes = []
    for _ in range(int(rng.integers(RANGES["holes"][0], RANGES["holes"][1] + 1))):
        rad = float(rng.uniform(*RANGES["hole_radius_mm"]))
        for v in rng.integers(0, len(X0), 500):
            c = X0[v]
            if (margin[v] > rad + 5
                    and np.linalg.norm(landmarks - c, axis=1).min()
                    >= RANGES["hole_landmark_clearance_mm"] + rad
                    and all(np.linalg.norm(c - c2) > rad + r2 + 5 for c2, r2 in holes)):
                holes.append((c, rad))
                break
    return holes


def _clean_topology(F, n):
    """Faces of the largest connected piece, without non-manifold (bow-tie) vertices."""
    while True:
        be = boundary_edges(F)
        bad = np.bincount(be.ravel(), minlength=n) > 2
        if not bad.any():
            break
        F = F[~bad[F].any(1)]
    label = components(F, n)
    count = np.bincount(label[F[:, 0]])
    return F[label[F[:, 0]] == np.argmax(count)]


def _missing_blobs(rng, X0):
    """Mask (n,) of 4-6 % of the vertices, in 2-4 compact blobs, and the number of blobs."""
    k = int(rng.integers(RANGES["missing_uv_patches"][0], RANGES["missing_uv_patches"][1] + 1))
    total = int(round(rng.uniform(*RANGES["missing_uv_fraction"]) * len(X0)))
    sizes = np.floor(total * rng.dirichlet(np.full(k, 4.0))).astype(np.int64)
    sizes[-1] += total - sizes.sum()
    missing = np.zeros(len(X0), bool)
    for size in sizes:
        c = X0[rng.choice(np.flatnonzero(~missing))]
        d = np.where(missing, np.inf, np.linalg.norm(X0 - c, axis=1))
        missing[np.argsort(d, kind="stable")[:size]] = True
    return missing, k


def _rotation(angles):
    """R = Rz Ry Rx for angles (3,) rad about x, y, z."""
    cx, cy, cz = np.cos(angles)
    sx, sy, sz = np.sin(angles)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _scan_texture(rng, face, crop, R_ref, h0, tex_size, gain, offset, blur):
    """The scan's cylindrical texture (H, W, 3) in [0, 1]: ground-truth albedo at the surface point
    each pixel sees, colour-changed, blurred, noisy, dark grey outside the scanned region."""
    w, hgt = tex_size
    theta = THETA_RANGE[0] + (np.arange(w) + 0.5) / w * np.ptp(THETA_RANGE)
    h = h0 + (1 - (np.arange(hgt) + 0.5) / hgt) * TEX_HEIGHT
    th, hh = np.meshgrid(theta, h)
    seen = crop.margin(R_ref * th, hh) > -2.0
    # the inverse warp is smooth on a scale of RBF_SIGMA: solve it on a ~4 px lattice, interpolate
    lat_t = np.linspace(theta[0], theta[-1], max(2, w // 4))
    lat_h = np.linspace(h[-1], h[0], max(2, hgt // 4))
    lt, lh = np.meshgrid(lat_t, lat_h)
    lat_q = face.warp.inverse(np.column_stack([R0 * lt.ravel(), lh.ravel()]))
    lookup = RegularGridInterpolator((lat_h, lat_t), lat_q.reshape(len(lat_h), len(lat_t), 2))
    q = lookup(np.column_stack([hh[seen], th[seen]]))
    ok = ((q[:, 0] >= XI_RANGE[0]) & (q[:, 0] <= XI_RANGE[1])
          & (q[:, 1] >= ETA_RANGE[0]) & (q[:, 1] <= ETA_RANGE[1]))
    img = np.full((hgt, w, 3), BACKGROUND)
    rows, cols = np.nonzero(seen)
    img[rows[ok], cols[ok]] = gain * face.albedo(q[ok, 0], q[ok, 1]) + offset
    img = gaussian_filter(img, (blur, blur, 0), mode="nearest")
    img += rng.normal(0, RANGES["sensor_noise_255"] / 255, img.shape)
    return np.clip(img, 0.0, 1.0)


def _gt_texture(face):
    """Ground-truth albedo (GT_TEX_SIZE, GT_TEX_SIZE, 3) on the source uv layout."""
    c = (np.arange(GT_TEX_SIZE) + 0.5) / GT_TEX_SIZE
    u, v = np.meshgrid(c, c[::-1])
    xi = XI_RANGE[0] + u.ravel() * (XI_RANGE[1] - XI_RANGE[0])
    eta = ETA_RANGE[0] + v.ravel() * (ETA_RANGE[1] - ETA_RANGE[0])
    return face.albedo(xi, eta).reshape(GT_TEX_SIZE, GT_TEX_SIZE, 3)


def _anthropometry(lm, P):
    """Measured distances (mm) between the exact landmarks lm (9, 3), and the parameter ones."""
    k = {n: i for i, n in enumerate(LANDMARK_NAMES)}
    dist = lambda a, b: float(np.linalg.norm(lm[k[a]] - lm[k[b]]))  # noqa: E731
    return {"face_height": dist("nose_bridge", "chin"),
            "inner_eye": dist("left_eye_right", "right_eye_left"),
            "outer_eye": dist("left_eye_left", "right_eye_right"),
            "mouth_width": dist("mouth_left", "mouth_right"),
            "nose_height_param": P["nose_height"], "face_width_param": P["face_width"]}


# ------------------------------------------------------------------------------ output

def _write_scan(out, name, scan):
    write_ply(out / "scans" / f"{name}.ply", scan["mesh"], texture_name=f"{name}.png", single=True,
              comments=("simulated Minolta-Vivid-like scan (facecli simulate), units mm",))
    write_image(out / "scans" / f"{name}.png", scan["texture"])
    write_pp(out / "landmarks" / f"{name}.pp", LANDMARK_NAMES, scan["landmarks"])
    write_image(out / "gt" / f"{name}_gt_texture.png", scan["gt_texture"])
    write_npz(out / "gt" / f"{name}_gt.npz", scan["gt"], compresslevel=1)


OPENINGS_README = """
Openings (`facecli simulate --openings`): every scan, the template's too, has holes at the eyes
and the mouth (ellipses of the canonical face domain between the eye corners and between the
mouth corners, facecli.synthetic.scans.OPENINGS), as face models whose eyes and mouth are open
have them; `meta_json` says `openings`.
"""

RAW_README = """
Raw scans (`facecli simulate --raw`): every scan but the template is a raw head-and-shoulders
scan (scalp under a hair layer with drop-outs, ears, neck, shoulders, clothing, holes, any pose)
with per-vertex colour and no landmark file; its sidecar adds `raw_label` (uint8 per vertex: 0
face, 1 hair, 2 other skin, 3 clothing) and `raw_true_posed` (its noise-free position), and
`scan_src_tri` is -1 where a vertex lies outside the face domain.
"""


def _readme(names, seed, n_vertices, tex_size, template_index):
    size = f"{tex_size[0]}x{tex_size[1]}"
    return f"""# Simulated face scans ({len(names)} scans)

Generated by `facecli simulate` (facecli.synthetic.scans.simulate_dataset) with seed {seed},
n_scans={len(names)}, n_vertices={n_vertices}, tex_size={size},
template_index={template_index} ({names[template_index]}). Synthetic faces (no real subjects),
Minolta-Vivid-style acquisition: units mm.

```
scans/NAME.ply     binary PLY scan: texture_u/texture_v per vertex (NaN = none), texture NAME.png
scans/NAME.png     {size} cylindrical texture (u: theta -90..90 deg, v: 200 mm height)
landmarks/NAME.pp  9 "manual" landmarks (MeshLab PickedPoints), in the scan's frame
gt/NAME_gt.npz     ground truth (simpop layout; never give it to the method under test)
gt/NAME_gt_texture.png  ground-truth albedo on the source uv layout ({GT_TEX_SIZE}x{GT_TEX_SIZE})
template.txt       the template scan
```

Source topology: a regular {SRC_STEP:g} mm grid on a canonical face parameter domain, the same
for every scan, so source vertex k is the same anatomical point on every face. True
correspondence of vertex v of scan A on scan B: interpolate B's `gt_vertices_posed` over
`src_triangles` at A's (`scan_src_tri[v]`, `scan_src_bary[v]`). Per-scan parameters (subject
factors and proportions, crop, holes, pose, colour change) are in each sidecar's `meta_json`.

Acquisition ranges: {json.dumps(RANGES)}
"""
