"""A second simulated population: faces of the Surrey Face Model, seen by a frontal range camera
(`facecli simulate --population sfm`).

Everything that makes sample_data's kind (facecli.synthetic.scans) is different here but the
dataset's contract and the albedo painter:

- face model: the Surrey Face Model (SFM, University of Surrey; the shape-only 3448-vertex
  model of github.com/patrikhuber/eos, facecli/synthetic/SFM_NOTICE.md): subject = the model's
  mean + its first 20 principal components with standard-normal coefficients (clipped at ±3),
  a PCA of real scans, not the simulator's anthropometric warp of one parametric face;
- mesh: the model's irregular triangulation, its mouth slit closed, Loop-subdivided twice (3448 →
  54 481 vertices, 0.8 mm edges) to the source ("src") surface of the ground truth; the scan is
  a range image of that surface from a frontal camera (a regular x-y grid, the front-most
  surface point under each grid point: what a structured-light scanner sees, no cylindrical
  scanner rows), triangulated on its grid, where triangles steeper than about 70° to the view
  (an edge over three grid spacings) are dropped;
- cropping: a ball (3-D distance) around a point 35 mm behind the nose tip, its radius the
  farthest landmark's distance plus 12-30 mm, inside the model's own border (which ends about
  15 mm under the chin and in front of the ears); the camera looks from 0-20° below the face and
  up to ±10° from the side; 1-3 holes;
- texture: a frontal photograph of the face (orthographic, the camera's own view, square
  pixels, the face centred), whose texture coordinates are each vertex's place in it; the
  albedo is facecli's simulator's (skin tone, lips, brows, moles, noise), painted through a
  fixed map of the SFM's surface onto the simulator's canonical face domain (an RBF warp
  through the nine landmarks, the subnasale and the alae);
- landmarks: CSV (`name,x,y,z`), the model's vertices for the nine (eos's ibug_to_sfm.txt; the
  nose bridge its deepest midline vertex between the eyes), with 1 mm of tangential noise.

Ground truth (DATA/gt/NAME_gt.npz): the keys of the simpop layout that correspondence needs
(gt_vertices_posed over src_triangles, scan_src_tri/scan_src_bary, landmarks_gt_posed, R, t, …),
`id_weights` the subject's model coefficients, and the camera (`camera_R`, `camera_scale_mm`,
`camera_centre_mm`) instead of the cylinder. Draws from `np.random.default_rng([seed, i, k])`
(k = 0 subject, 1 acquisition, 2 texture noise, 3 annotation), as the default population does,
so the same call writes byte-identical files.
"""

import json
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.spatial import cKDTree

from facecli.formats.archive import write_npz
from facecli.formats.atomic import write_text
from facecli.formats.images import write_image
from facecli.formats.landmarks import LANDMARK_NAMES
from facecli.formats.mesh import Mesh, write_ply
from facecli.geometry.closest import interpolate
from facecli.geometry.meshops import (
    OUTER_BORDER,
    boundary_edges,
    boundary_labels,
    remove_unreferenced,
    vertex_normals,
)
from facecli.geometry.raster import rasterize
from facecli.synthetic import scans as base

MODEL_FILE = Path(__file__).with_name("sfm_shape_3448.npz")
SUBDIVISIONS = 2
GT_TEX_SIZE = 512
RANGES = {"coefficient_clip": 3.0, "noise_sigma_mm": (0.1, 0.25), "rotation_deg": 15.0,
          "translation_mm": 40.0, "view_pitch_deg": (10.0, 25.0), "view_yaw_deg": 10.0,
          "grid_rotation_deg": 3.0, "crop_centre_behind_tip_mm": 35.0,
          "crop_centre_below_tip_mm": 15.0, "crop_centre_jitter_mm": 4.0,
          "crop_margin_mm": (12.0, 30.0), "max_edge_spacings": 3.0, "holes": (1, 3),
          "min_landmark_border_mm": 3.0, "attempts": 8, "colour_gain": (0.8, 1.2),
          "colour_offset_255": (-20.0, 20.0), "blur_px": (0.5, 1.0), "sensor_noise_255": 1.0,
          "landmark_sigma_mm": 1.0}


class _Source:
    """The SFM source surface: subdivision matrix, triangles, texture coordinates, landmark
    vertices and each source vertex's place (xi, eta) on the simulator's canonical domain."""

    def __init__(self):
        import igl

        if not MODEL_FILE.is_file():
            from facecli.errors import InputError

            raise InputError(f"--population sfm needs {MODEL_FILE.name} (non-commercial terms: "
                             "SFM_NOTICE.md), which only a facecli source checkout holds, not "
                             "the wheel")
        with np.load(MODEL_FILE, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        self.mean = d["mean"].astype(np.float64)                   # (3448, 3) mm
        self.components = d["components"].astype(np.float64)       # (k, 3448, 3) mm per sd
        self.sd = d["sd"].astype(np.float64)
        F = d["triangles"].astype(np.int64)
        S = None
        n = len(self.mean)
        for _ in range(SUBDIVISIONS):
            Sk, F = igl.loop_matrix(F, n)
            S = Sk if S is None else Sk @ S
            n = Sk.shape[0]
        self.S, self.triangles = S.tocsr(), np.ascontiguousarray(F, np.int64)
        self.uv = np.clip(self.S @ d["uv"].astype(np.float64), 0.0, 1.0)
        self.landmark_vertex = d["landmark_vertex"].astype(np.int64)  # the first vertices stay
        self.source = str(d["source"])
        self.xi_eta = self._canonical_map(d)

    @lru_cache(maxsize=1)  # noqa: B019 (one source per process: source() is cached too)
    def gt_texels(self):
        """The texels (GT_TEX_SIZE, GT_TEX_SIZE) bool of the model's uv layout that the
        surface covers, and their canonical (xi, eta) (p, 2)."""
        tri, bary = rasterize(self.uv, self.triangles, GT_TEX_SIZE, GT_TEX_SIZE)
        on = tri >= 0
        return on, interpolate(self.xi_eta, self.triangles, tri[on], bary[on])

    def surface(self, coefficients):
        """Source surface (n_src, 3) mm of a subject with these coefficients (k,) in sd units."""
        V = self.mean + np.tensordot(coefficients, self.components[:len(coefficients)], 1)
        return self.S @ V

    def _canonical_map(self, d):
        """(n_src, 2) canonical (xi, eta) of every source vertex of the mean face: its (R0 θ, h)
        about a vertical axis 100 mm behind the nose tip, warped so that the nine landmarks,
        the subnasale and the alae land on the simulator's canonical layout."""
        G = self.surface(np.zeros(0))
        lm = G[self.landmark_vertex]
        k = {n: i for i, n in enumerate(LANDMARK_NAMES)}
        axis_z = lm[k["nose_tip"], 2] - 100.0
        sh = np.column_stack([base.R0 * np.arctan2(G[:, 0], G[:, 2] - axis_z),
                              G[:, 1] - lm[k["nose_bridge"], 1]])
        # ibug 34 (nose-lip junction), 32 and 36 (below the nostrils: the observer's left, right)
        extra = {"subnasale": 270, "alare_left": 100, "alare_right": 537}
        src = np.vstack([sh[self.landmark_vertex], sh[list(extra.values())]])
        canon = base._canonical_layout()
        dst = np.vstack([canon[:len(LANDMARK_NAMES)],
                         canon[[base.CONTROLS.index(c) for c in extra]]])
        return base._Warp(src, dst)(sh)


@lru_cache(maxsize=1)
def source():
    """The SFM source surface (cached: the subdivision takes a fraction of a second)."""
    return _Source()


def simulate_dataset(out_dir, n_scans=12, seed=0, n_vertices=22000, tex_size=(600, 600),
                     prefix="sfm", template_index=0, openings=False):
    """Write a dataset folder of `n_scans` simulated SFM scans with ground truth; returns their
    names (f"{prefix}{i + 1:02d}").

    out_dir/scans/NAME.ply (+ NAME.png, the camera's `tex_size` = (width, height) photograph),
    out_dir/landmarks/NAME.csv, out_dir/gt/NAME_gt.npz and NAME_gt_texture.png (the albedo on
    the model's texture layout), out_dir/template.txt and out_dir/README.md. Scans have about
    `n_vertices` vertices (±10 %). With `openings`, holes at the eyes and the mouth of every
    scan too (facecli.synthetic.scans.openings_mask, on the canonical domain the SFM maps to).
    """
    out = Path(out_dir)
    if not 0 <= template_index < n_scans:
        raise ValueError(f"template_index {template_index} outside 0..{n_scans - 1}")
    src = source()
    canon = base._canonical_layout()
    names = [f"{prefix}{i + 1:02d}" for i in range(n_scans)]
    for i, name in enumerate(names):
        _write_scan(out, name, _simulate_scan(name, seed, i, n_vertices, tex_size, src, canon,
                                              openings))
    write_text(out / "template.txt", names[template_index] + "\n")
    write_text(out / "README.md", _readme(names, seed, n_vertices, tex_size, template_index, src)
               + (base.OPENINGS_README if openings else ""))
    return names


def _rotation_xy(pitch, yaw):
    """R = Ry(yaw) Rx(pitch), angles in degrees."""
    return base._rotation(np.radians([pitch, yaw, 0.0]))


def _range_image(G, F, view, spacing, angle, offset):
    """A range image of surface G (n, 3) from the camera `view` (3, 3; rows: image x, y and the
    direction towards the camera): grid points `spacing` mm apart, turned by `angle` rad about
    the view axis, shifted by `offset` (2,) spacings. Returns the source triangle (H, W) (-1
    where the ray misses) and barycentric coordinates (H, W, 3) of the front-most point."""
    c, s = np.cos(angle), np.sin(angle)
    P = G @ view.T
    P = np.column_stack([c * P[:, 0] + s * P[:, 1], -s * P[:, 0] + c * P[:, 1], P[:, 2]])
    lo = P[:, :2].min(0) - (offset + 1) * spacing
    W, H = (np.ceil((P[:, :2].max(0) - lo) / spacing).astype(int) + 2)
    uv = (P[:, :2] - lo) / (np.array([W, H]) * spacing)
    return rasterize(uv, F, int(W), int(H), depth=P[:, 2])


class _Redraw(Exception):
    """This acquisition left a landmark too near the scan's border: draw another."""


def _simulate_scan(name, seed, i, n_vertices, tex_size, src, canon, openings=False):
    """Everything of one scan: the mesh, images, landmarks and gt arrays (dict). An acquisition
    (camera, crop, holes) that leaves a landmark under RANGES["min_landmark_border_mm"] from the
    scan's border is drawn again (attempt a ≥ 1 from default_rng([seed, i, 1, a])), and from
    the fourth attempt the subject too (default_rng([seed, i, 0, a])): some of the model's faces
    have their chin within millimetres of its border."""
    for attempt in range(RANGES["attempts"]):
        try:
            return _simulate_once(name, seed, i, n_vertices, tex_size, src, canon, attempt,
                                  openings)
        except _Redraw as e:
            why = str(e)
    raise RuntimeError(f"{name}: {why} in {RANGES['attempts']} acquisitions")


def _simulate_once(name, seed, i, n_vertices, tex_size, src, canon, attempt, openings=False):
    rng_subject, rng_scan, rng_tex, rng_lm = (np.random.default_rng([seed, i, k]) for k in range(4))
    if attempt:
        rng_scan = np.random.default_rng([seed, i, 1, attempt])
    if attempt >= 3:
        rng_subject = np.random.default_rng([seed, i, 0, attempt])
    k_modes = len(src.sd)
    clip = RANGES["coefficient_clip"]
    alpha = np.clip(rng_subject.standard_normal(k_modes), -clip, clip)
    _, _, app = base._draw_subject(rng_subject)  # the simulator's appearance (its shape unused)
    face = base._Face(base._mean_params(), app, canon, np.zeros((len(base.CONTROLS), 2)))
    G, F = src.surface(alpha), src.triangles
    lm_vertex = src.landmark_vertex
    lm_canon = G[lm_vertex]
    k = {n: j for j, n in enumerate(LANDMARK_NAMES)}
    tip = lm_canon[k["nose_tip"]]

    # the ball crop around a point behind and below the nose tip
    centre = tip + np.array([0.0, -RANGES["crop_centre_below_tip_mm"],
                             -RANGES["crop_centre_behind_tip_mm"]]) \
        + rng_scan.normal(0, RANGES["crop_centre_jitter_mm"], 3)
    radius = float(np.linalg.norm(lm_canon - centre, axis=1).max()
                   + rng_scan.uniform(*RANGES["crop_margin_mm"]))
    # the camera: from below and the side; its grid spacing for about n_vertices points
    pitch = rng_scan.uniform(*RANGES["view_pitch_deg"])
    yaw = rng_scan.uniform(-RANGES["view_yaw_deg"], RANGES["view_yaw_deg"])
    view = _rotation_xy(pitch, yaw).T  # rows: the camera's x, y, z in the face's frame
    tri1, bary1 = _range_image(G, F, view, 2.0, 0.0, np.zeros(2))
    seen = tri1 >= 0
    P1 = interpolate(G, F, tri1[seen], bary1[seen])
    area = 4.0 * np.count_nonzero(np.linalg.norm(P1 - centre, axis=1) < radius)  # mm²
    spacing = float(np.sqrt(area / (n_vertices * rng_scan.uniform(0.97, 1.03))))
    angle = np.radians(rng_scan.uniform(-RANGES["grid_rotation_deg"], RANGES["grid_rotation_deg"]))
    offset = rng_scan.uniform(0, 1, 2)

    def grid_mesh(spacing):
        tri_g, bary_g = _range_image(G, F, view, spacing, angle, offset)
        on = tri_g >= 0
        Pg = np.zeros(tri_g.shape + (3,))
        Pg[on] = interpolate(G, F, tri_g[on], bary_g[on])
        inside = on & (np.linalg.norm(Pg - centre, axis=2) < radius)
        idx = np.where(inside, np.cumsum(inside).reshape(inside.shape) - 1, -1)
        tri, bary = tri_g[inside], bary_g[inside].astype(np.float32)
        X0 = interpolate(G, F, tri, bary.astype(np.float64))
        T = base._grid_triangles(idx)
        e = np.linalg.norm(X0[T] - X0[T[:, [1, 2, 0]]], axis=2).max(1)
        return X0, tri, bary, T[e <= RANGES["max_edge_spacings"] * spacing]

    # the steep triangles dropped take some points with them: correct the spacing once
    X0, tri, bary, T = grid_mesh(spacing)
    spacing *= float(np.sqrt(len(np.unique(T)) / (area / spacing ** 2)))
    X0, tri, bary, T = grid_mesh(spacing)

    # holes, away from the border and the landmarks; one manifold piece
    border = np.unique(boundary_edges(T))
    margin = cKDTree(X0[border]).query(X0)[0]
    holes = _draw_holes(rng_scan, X0, margin, lm_canon)
    keep = (~base.openings_mask(interpolate(src.xi_eta, F, tri, bary.astype(np.float64)), canon)
            if openings else np.ones(len(X0), bool))
    for c, rad in holes:
        keep &= np.linalg.norm(X0 - c, axis=1) >= rad
    T = base._clean_topology(T[keep[T].all(1)], len(X0))
    used, T = remove_unreferenced(X0, T)
    X0, tri, bary = X0[used], tri[used], bary[used]

    sigma = rng_scan.uniform(*RANGES["noise_sigma_mm"])
    X = X0 + rng_scan.normal(0, sigma, len(X0))[:, None] * vertex_normals(X0, T)
    # the photograph: orthographic in the camera's frame, square pixels, the scan centred
    w, h = tex_size
    Xv = X0 @ view.T
    box_lo, box_hi = Xv[:, :2].min(0) - 5.0, Xv[:, :2].max(0) + 5.0
    cam_centre = (box_lo + box_hi) / 2
    scale = float(max((box_hi[0] - box_lo[0]) / w, (box_hi[1] - box_lo[1]) / h))  # mm per px

    def photo_uv(p):
        q = p @ view.T
        return np.column_stack([0.5 + (q[:, 0] - cam_centre[0]) / (scale * w),
                                0.5 + (q[:, 1] - cam_centre[1]) / (scale * h)])

    uv = photo_uv(X0)
    missing, n_patches = base._missing_blobs(rng_scan, X0)
    uv[missing] = np.nan

    # rigid pose about the landmark centroid
    angles = rng_scan.uniform(-RANGES["rotation_deg"], RANGES["rotation_deg"], 3)
    R = base._rotation(np.radians(angles))
    lc = lm_canon.mean(0)
    shift = rng_scan.uniform(-RANGES["translation_mm"], RANGES["translation_mm"], 3)
    t = lc - R @ lc + shift

    def pose(p):
        return p @ R.T + t

    scan_posed = pose(X)
    manual = base._annotated(scan_posed, T, lm_canon, vertex_normals(G, F)[lm_vertex], pose,
                             rng_lm, RANGES["landmark_sigma_mm"])

    labels = boundary_labels(X0, T)
    min_border = float(np.linalg.norm(lm_canon[:, None] - X0[labels == OUTER_BORDER][None],
                                      axis=2).min())
    if min_border < RANGES["min_landmark_border_mm"]:
        raise _Redraw(f"a landmark {min_border:.1f} mm from the scan border")

    gain = rng_tex.uniform(*RANGES["colour_gain"], 3)
    offset_c = rng_tex.uniform(*RANGES["colour_offset_255"], 3) / 255
    blur = rng_tex.uniform(*RANGES["blur_px"])
    texture = _photograph(rng_tex, face, src, G, photo_uv(G), G @ view[2], tex_size, gain,
                          offset_c, blur)
    gt_texture = _gt_texture(face, src)

    meta = {"name": name, "population": "sfm",
            "source_id": f"facecli.simulate:population=sfm:seed={seed}:subject={i + 1}",
            "model": src.source, "seed": [seed, i], "n_vertices": len(X), "n_faces": len(T),
            "noise_sigma_mm": sigma, "spacing_mm": spacing,
            "grid_rotation_deg": float(np.degrees(angle)), "grid_offset": offset.tolist(),
            "view_pitch_deg": pitch, "view_yaw_deg": yaw, "rotation_deg_xyz": angles.tolist(),
            "rotation_centre_mm": lc.tolist(), "translation_mm": shift.tolist(),
            "colour_gain": gain.tolist(), "colour_offset_255": (offset_c * 255).tolist(),
            "blur_px": blur, "sensor_noise_255": RANGES["sensor_noise_255"],
            "missing_uv_fraction": float(missing.mean()), "n_missing_uv_patches": n_patches,
            "holes": [{"centre_posed": pose(c).tolist(), "radius_mm": rad} for c, rad in holes],
            "crop": {"ball_centre_mm": centre.tolist(), "ball_radius_mm": radius,
                     "min_landmark_border_dist_mm": min_border, "attempt": attempt},
            "coefficients": alpha.tolist(), **({"openings": base.OPENINGS} if openings else {}),
            "appearance": {key: v for key, v in app.items() if key != "noise"}}
    gt = {"R": R, "t": t, "source_id": np.array(meta["source_id"]),
          "gt_vertices_posed": pose(G), "src_triangles": F.astype(np.int32),
          "src_uv": src.uv.astype(np.float32), "src_tri_uv": F.astype(np.int32),
          "scan_src_tri": tri.astype(np.int32), "scan_src_bary": bary,
          "landmark_src_vertex": lm_vertex.astype(np.int32),
          "landmark_names": np.array(LANDMARK_NAMES), "landmarks_gt_posed": pose(lm_canon),
          "landmarks_manual_posed": manual, "missing_uv": missing,
          "canon_R": np.eye(3), "canon_t": np.zeros(3), "id_weights": alpha.astype(np.float64),
          "camera_R": view, "camera_scale_mm": np.array(scale),
          "camera_centre_mm": cam_centre.astype(np.float64), "colour_gain": gain,
          "colour_offset": offset_c, "blur_px": np.array(blur), "noise_sigma_mm": np.array(sigma),
          "meta_json": np.array(json.dumps(meta))}
    return {"mesh": Mesh(scan_posed, T, uv), "texture": texture, "gt_texture": gt_texture,
            "landmarks": manual, "gt": gt}


def _draw_holes(rng, X0, margin, landmarks):
    """1-3 holes [(centre (3,), radius mm)] centred on scan points, clear of the landmarks (15 mm
    + radius), the border (radius + 5 mm) and each other: the default population's rule."""
    return base._draw_holes(rng, X0, margin, landmarks)


def _photograph(rng, face, src, G, uvG, depth, tex_size, gain, offset, blur):
    """The camera's photograph (H, W, 3) in [0, 1]: the albedo of the front-most surface point
    under each pixel, colour-changed, blurred, noisy; dark grey where the face is not."""
    w, h = tex_size
    tri, bary = rasterize(uvG, src.triangles, w, h, depth=depth)
    img = np.full((h, w, 3), base.BACKGROUND)
    on = tri >= 0
    q = interpolate(src.xi_eta, src.triangles, tri[on], bary[on])
    img[on] = gain * face.albedo(q[:, 0], q[:, 1]) + offset
    img = gaussian_filter(img, (blur, blur, 0), mode="nearest")
    img += rng.normal(0, RANGES["sensor_noise_255"] / 255, img.shape)
    return np.clip(img, 0.0, 1.0)


def _gt_texture(face, src):
    """Ground-truth albedo (GT_TEX_SIZE, GT_TEX_SIZE, 3) on the model's texture layout (src_uv);
    dark grey off the layout."""
    on, q = src.gt_texels()
    img = np.full((GT_TEX_SIZE, GT_TEX_SIZE, 3), base.BACKGROUND)
    img[on] = face.albedo(q[:, 0], q[:, 1])
    return img


def _write_scan(out, name, scan):
    write_ply(out / "scans" / f"{name}.ply", scan["mesh"], texture_name=f"{name}.png", single=True,
              comments=("simulated frontal range scan of a Surrey Face Model face "
                        "(facecli simulate --population sfm), units mm",))
    write_image(out / "scans" / f"{name}.png", scan["texture"])
    rows = ["name,x,y,z"] + [f"{n},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}"
                             for n, p in zip(LANDMARK_NAMES, scan["landmarks"])]
    write_text(out / "landmarks" / f"{name}.csv", "\n".join(rows) + "\n")
    write_image(out / "gt" / f"{name}_gt_texture.png", scan["gt_texture"])
    write_npz(out / "gt" / f"{name}_gt.npz", scan["gt"], compresslevel=1)


def _readme(names, seed, n_vertices, tex_size, template_index, src):
    size = f"{tex_size[0]}x{tex_size[1]}"
    return f"""# Simulated frontal range scans of Surrey Face Model faces ({len(names)} scans)

Generated by `facecli simulate --population sfm` (facecli.synthetic.sfm.simulate_dataset) with
seed {seed}, n_scans={len(names)}, n_vertices={n_vertices}, tex_size={size},
template_index={template_index} ({names[template_index]}). Synthetic faces (the model's mean and
principal components with random coefficients, no real subject), units mm.
Face model: {src.source}; see facecli/synthetic/SFM_NOTICE.md for its terms.

```
scans/NAME.ply     binary PLY range scan: texture_u/texture_v per vertex (NaN = none), NAME.png
scans/NAME.png     {size} frontal photograph (orthographic, the scanner's view)
landmarks/NAME.csv 9 "manual" landmarks (name,x,y,z), in the scan's frame
gt/NAME_gt.npz     ground truth (simpop layout; never give it to the method under test)
gt/NAME_gt_texture.png  ground-truth albedo on the model's uv layout ({GT_TEX_SIZE}x{GT_TEX_SIZE})
template.txt       the template scan
```

Source topology: the SFM's 3448-vertex mesh, mouth closed, Loop-subdivided {SUBDIVISIONS} times
(the same for every scan), so source vertex k is the same anatomical point on every face. True
correspondence of vertex v of scan A on scan B: interpolate B's `gt_vertices_posed` over
`src_triangles` at A's (`scan_src_tri[v]`, `scan_src_bary[v]`). Per-scan parameters (model
coefficients, camera, crop ball, holes, pose, colour change) are in each sidecar's `meta_json`.

Acquisition ranges: {json.dumps(RANGES)}
"""
