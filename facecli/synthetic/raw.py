"""Raw head-and-shoulders scans with ground truth (`facecli simulate --raw`).

The subject is the scan simulator's (facecli.synthetic.scans: the same warp, relief and albedo,
so the face of raw scan i is the face of cropped scan i), continued all around the head: a
closed radial surface over the subject's cylinder (theta in [-pi, pi), height h, mm) with the
back of the head, a domed scalp (the crown left open, as scanners miss it), ears, the neck and
shoulders. Over the scalp and part of the forehead lies a hair layer (5-18 mm thick, rough, in
the hair colour, with drop-outs where the scanner saw nothing); below a collar, clothing of a
colour unlike skin. Scanner noise along the normals, holes anywhere but near the landmarks,
any pose (a rotation drawn uniformly). Colour is per vertex.

Ground truth (DATA/gt/NAME_gt.npz): besides the keys of the cropped scans (gt_vertices_posed,
src_triangles, landmarks_gt_posed, R, t, …), `raw_label` (n,) uint8 each vertex's true label
(0 face, 1 hair, 2 other skin: ears, neck, scalp, 3 clothing), `raw_true_posed` (n, 3) its true
(noise-free) position in the scan's frame, and scan_src_tri / scan_src_bary its place on the
source grid (tri -1 where a vertex lies outside the simulator's face domain: the back of the
head, the shoulders). Face is what the dataset's template scan (a cropped scan) covers, where
the raw scan shows skin, not hair: a mask on the canonical face domain, the same anatomical
region on every subject.
"""

import json

import numpy as np
from scipy.ndimage import binary_closing, binary_fill_holes
from scipy.spatial.transform import Rotation
from scipy.special import expit

from facecli.formats.landmarks import LANDMARK_NAMES
from facecli.formats.mesh import Mesh
from facecli.geometry.closest import interpolate
from facecli.geometry.meshops import remove_unreferenced, vertex_normals
from facecli.synthetic import scans as sim

FACE, HAIR, SKIN, CLOTH = 0, 1, 2, 3
RAW_RANGES = {"noise_sigma_mm": (0.2, 0.4), "hair_thickness_mm": (5.0, 18.0),
              "hairline_mm": (10.0, 40.0), "hair_roughness_mm": (0.6, 1.5),
              "hair_dropout": (0.05, 0.2), "holes": (3, 8), "hole_radius_mm": (4.0, 10.0),
              "hole_landmark_clearance_mm": 15.0, "translation_mm": 200.0, "ear_mm": (10.0, 16.0),
              "shoulder_half_width_mm": (160.0, 195.0), "crown_mm": (115.0, 140.0)}
SHIRTS = np.array([[0.12, 0.2, 0.5], [0.65, 0.1, 0.12], [0.88, 0.88, 0.9], [0.1, 0.1, 0.11],
                   [0.18, 0.42, 0.22], [0.45, 0.47, 0.52], [0.75, 0.62, 0.2]])
JAW_XI_MAX = 105.0   # mm: beyond, the jaw line no longer rises (the nape, not the face's sides)


def face_mask(template_gt, src):
    """The canonical face region (src.nr, src.nc) bool: the source grid nodes the template scan
    covers (its vertices' canonical places, closed and with its holes filled)."""
    q = interpolate(src.q, src.triangles.astype(np.int64), template_gt["scan_src_tri"].astype(np.int64),
                    template_gt["scan_src_bary"].astype(np.float64))
    j = np.round((sim.ETA_RANGE[1] - q[:, 1]) / sim.SRC_STEP).astype(np.int64)
    i = np.round((q[:, 0] - sim.XI_RANGE[0]) / sim.SRC_STEP).astype(np.int64)
    mask = np.zeros((src.nr, src.nc), bool)
    mask[j, i] = True
    return binary_fill_holes(binary_closing(mask, iterations=2))


def _radius(face, theta, xi, eta):
    """face.radius with the jaw line held level beyond JAW_XI_MAX (around the back of the head)."""
    P = face.P
    head = (sim._superellipse(theta, face.a(eta), face.b(eta), sim.HEAD_EXPONENT)
            + face.relief(xi, eta))
    neck = sim._superellipse(theta, P["jaw_width"] / 2, P["depth"] - 24, 2.0)
    jaw_line = face.gn - 4 + 30 * (np.minimum(np.abs(xi), JAW_XI_MAX) / sim.R0) ** 2
    return neck + expit((eta - jaw_line) / 4.5) * (head - neck)


def _smooth_noise(rng, theta, h, scale, terms=12):
    """A smooth random field of unit-ish amplitude on the cylinder (periodic in theta)."""
    k = rng.integers(1, max(2, int(2 * np.pi * sim.R0 / scale)), terms)
    w = rng.uniform(0, 2 * np.pi / scale, terms)
    ph = rng.uniform(0, 2 * np.pi, (terms, 2))
    f = sum(np.sin(k[j] * theta + ph[j, 0]) * np.cos(w[j] * h + ph[j, 1]) for j in range(terms))
    return f / np.sqrt(terms / 4)


def simulate_raw(name, seed, i, n_vertices, src, canon, mask):
    """One raw scan: dict mesh (Mesh with per-vertex colours), gt (dict of arrays), landmarks
    (9, 3) true landmarks in the scan's frame. Subject i is the cropped simulator's subject i."""
    rng_subject = np.random.default_rng([seed, i, 0])
    rng = np.random.default_rng([seed, i, 5])
    z, P, app = sim._draw_subject(rng_subject)
    face = sim._Face(P, app, canon, rng_subject.normal(0, 0.3, (len(sim.CONTROLS), 2)))
    G, _ = sim._surface(face, src, name)
    lm_vertex = sim._grid_vertex(src, canon[:len(LANDMARK_NAMES)])
    lm = G[lm_vertex]
    R_ref = sim.R0
    crown = rng.uniform(*RAW_RANGES["crown_mm"])
    dome0 = 70.0
    h_sh = face.gn - 60.0          # shoulders begin below the chin
    h_bot = h_sh - 70.0
    h_top = dome0 + 0.97 * (crown - dome0)
    height = h_top - h_bot
    spacing = float(np.sqrt(2 * np.pi * R_ref * height * 1.15 / n_vertices))
    nc = int(round(2 * np.pi * R_ref / spacing))
    theta1 = -np.pi + (np.arange(nc) + rng.uniform()) * 2 * np.pi / nc
    h1 = np.arange(h_top, h_bot, -spacing)
    th, hh = np.meshgrid(theta1, h1)
    th, hh = th.ravel(), hh.ravel()
    q = face.warp.inverse(np.column_stack([R0_theta(th), hh]))
    xi, eta = q[:, 0], q[:, 1]
    r = _radius(face, th, xi, eta)
    # crown
    dome = np.sqrt(np.clip(1 - (np.maximum(hh - dome0, 0) / (crown - dome0)) ** 2, 0, 1))
    r = r * dome
    # ears
    ear = rng.uniform(*RAW_RANGES["ear_mm"])
    ey = face.eye[1]
    for side in (-1.0, 1.0):
        dth = np.angle(np.exp(1j * (th - side * (np.pi / 2 + 0.12))))
        r += ear * np.exp(-0.5 * ((dth * R_ref / 11.0) ** 2 + ((hh - ey + 28) / 17.0) ** 2))
    # shoulders
    sw = rng.uniform(*RAW_RANGES["shoulder_half_width_mm"])
    shoulder = sim._superellipse(th, sw, P["depth"] + 25, 2.6)
    sh = expit((h_sh - hh) / 9.0)
    r = r + sh * np.maximum(shoulder - r, 0)
    # hair: hairline per angle, per subject
    front = rng.uniform(*RAW_RANGES["hairline_mm"])
    fringe = rng.uniform(-10, 10)  # a side parting: the hairline lower on one side
    at = np.abs(np.angle(np.exp(1j * th)))
    hairline = np.interp(at, [0, 0.55, 0.95, 1.35, 1.8, 2.3, np.pi],
                         [front, front + 8, 42, 18, 14, -70, -85])
    hairline += fringe * np.sin(th) * np.exp(-(th / 0.7) ** 2) \
        + 4 * _smooth_noise(rng, th, hh * 0, 30.0)
    hairline = np.maximum(hairline, 18.0)  # never below the brows
    thick = rng.uniform(*RAW_RANGES["hair_thickness_mm"])
    hair_w = expit((hh - hairline) / 1.5)
    rough = rng.uniform(*RAW_RANGES["hair_roughness_mm"])
    r = r + hair_w * (thick * dome + rough * _smooth_noise(rng, th, hh, 6.0))
    # clothing: a collar, lower in front
    collar = h_sh + 22 - 28 * np.exp(-(th / 0.45) ** 2)
    cloth_w = expit((collar - hh) / 1.0)
    r = r + 4.0 * cloth_w
    X0 = np.column_stack([r * np.sin(th), hh, r * np.cos(th)])

    label = np.full(len(X0), SKIN, np.uint8)
    inside = ((xi >= sim.XI_RANGE[0]) & (xi <= sim.XI_RANGE[1])
              & (eta >= sim.ETA_RANGE[0]) & (eta <= sim.ETA_RANGE[1]))
    gj = np.clip(np.round((sim.ETA_RANGE[1] - eta) / sim.SRC_STEP).astype(np.int64), 0, src.nr - 1)
    gi = np.clip(np.round((xi - sim.XI_RANGE[0]) / sim.SRC_STEP).astype(np.int64), 0, src.nc - 1)
    label[inside & mask[gj, gi]] = FACE
    # hair and clothing down to where they lift the surface by a twentieth of their thickness
    label[hair_w > 0.05] = HAIR
    label[cloth_w > 0.05] = CLOTH

    # holes: hair drop-outs, scanner holes clear of the landmarks
    keep = ~((hair_w > 0.5) & (_smooth_noise(rng, th, hh, 12.0)
                               > _quantile_level(rng.uniform(*RAW_RANGES["hair_dropout"]))))
    holes = []
    for _ in range(int(rng.integers(RAW_RANGES["holes"][0], RAW_RANGES["holes"][1] + 1))):
        rad = float(rng.uniform(*RAW_RANGES["hole_radius_mm"]))
        for v in rng.integers(0, len(X0), 200):
            if (np.linalg.norm(lm - X0[v], axis=1).min()
                    >= RAW_RANGES["hole_landmark_clearance_mm"] + rad):
                holes.append((X0[v], rad))
                keep &= np.linalg.norm(X0 - X0[v], axis=1) >= rad
                break
    idx = np.where(keep, np.arange(len(X0)), -1).reshape(len(h1), nc)
    grid = np.concatenate([idx, idx[:, :1]], axis=1)  # wrap around theta
    F = sim._grid_triangles(grid)
    F = sim._clean_topology(F, len(X0))
    used, F = remove_unreferenced(X0, F)
    X0, label, xi, eta, inside = X0[used], label[used], xi[used], eta[used], inside[used]
    sigma = rng.uniform(*RAW_RANGES["noise_sigma_mm"])
    X = X0 + rng.normal(0, sigma, len(X0))[:, None] * vertex_normals(X0, F)

    # colour: skin albedo (clamped to the face domain), hair, shirt; a colour change
    qc = np.column_stack([np.clip(xi, *sim.XI_RANGE), np.clip(eta, *sim.ETA_RANGE)])
    colour = face.albedo(qc[:, 0], qc[:, 1])
    hair_c = np.asarray(app["hair"]) * (1 + 0.25 * rng.standard_normal(len(X0)))[:, None]
    shirt = (SHIRTS[rng.integers(len(SHIRTS))] + rng.normal(0, 0.04, 3)).clip(0, 1)
    colour = np.where((label == HAIR)[:, None], hair_c, colour)
    colour = np.where((label == CLOTH)[:, None], shirt * (1 + 0.05 * rng.standard_normal(
        len(X0)))[:, None], colour)
    gain = rng.uniform(*sim.RANGES["colour_gain"], 3)
    offset = rng.uniform(*sim.RANGES["colour_offset_255"], 3) / 255
    colour = np.clip(gain * colour + offset + rng.normal(0, 2 / 255, colour.shape), 0, 1)

    tri = np.full(len(X0), -1, np.int64)
    bary = np.zeros((len(X0), 3), np.float32)
    if inside.any():
        t_in, b_in = src.locate(np.column_stack([xi[inside], eta[inside]]))
        tri[inside], bary[inside] = t_in, b_in

    R = Rotation.random(random_state=rng).as_matrix()
    centre = lm.mean(0)
    t = centre - R @ centre + rng.uniform(-1, 1, 3) * RAW_RANGES["translation_mm"]

    def pose(p):
        return p @ R.T + t

    counts = np.bincount(label, minlength=4)
    meta = {"name": name, "source_id": f"facecli.simulate:seed={seed}:subject={i + 1}:raw",
            "seed": [seed, i], "raw": True, "n_vertices": len(X), "n_faces": len(F),
            "spacing_mm": spacing, "noise_sigma_mm": sigma, "hairline_mm": front,
            "hair_thickness_mm": thick, "crown_mm": crown, "shirt": shirt.tolist(),
            "holes": [{"centre_posed": pose(c).tolist(), "radius_mm": rad} for c, rad in holes],
            "label_counts": counts.tolist(), "shape_params_mm": P, "latents": z.tolist()}
    gt = {"R": R, "t": t, "source_id": np.array(meta["source_id"]),
          "gt_vertices_posed": pose(G), "src_triangles": src.triangles.astype(np.int32),
          "src_uv": src.uv.astype(np.float32), "scan_src_tri": tri.astype(np.int32),
          "scan_src_bary": bary, "landmark_src_vertex": lm_vertex.astype(np.int32),
          "landmark_names": np.array(LANDMARK_NAMES), "landmarks_gt_posed": pose(lm),
          "raw_label": label, "raw_true_posed": pose(X0), "id_weights": z.astype(np.float64),
          "meta_json": np.array(json.dumps(meta))}
    return {"mesh": Mesh(pose(X), F, colors=colour), "gt": gt, "landmarks": pose(lm)}


def R0_theta(theta):
    """The canonical xi-like coordinate (R0 theta, mm) of a subject angle."""
    return sim.R0 * theta


def _quantile_level(fraction):
    """The level a _smooth_noise field exceeds on about `fraction` of the surface (its values
    are roughly normal with sd 1)."""
    from scipy.special import ndtri  # the normal quantile (scipy.stats' norm.ppf, lighter)

    return float(ndtri(1 - fraction))


def write_raw(out, name, scan):
    """DATA/scans/NAME.ply (vertex colours) and DATA/gt/NAME_gt.npz of one raw scan."""
    from facecli.formats.archive import write_npz
    from facecli.formats.mesh import write_ply

    write_ply(out / "scans" / f"{name}.ply", scan["mesh"], single=True,
              comments=("simulated raw head-and-shoulders scan (facecli simulate --raw), units mm",))
    write_npz(out / "gt" / f"{name}_gt.npz", scan["gt"], compresslevel=1)
