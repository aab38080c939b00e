"""Faces in dense correspondence straight from the simulator: every subject's ground-truth
surface sampled at the same canonical grid points, so vertex v is the same anatomical point on
every face (no scanning, no registration). What the completion tests and bench build small
models from (facecli.completion)."""

import numpy as np

from facecli.formats.landmarks import LANDMARK_NAMES
from facecli.synthetic.scans import (
    CONTROLS,
    SRC_STEP,
    _canonical_layout,
    _draw_subject,
    _Face,
    _grid_triangles,
)


def face_population(n_faces, seed=0, step=4.5, xi=(-66.0, 66.0), eta=(-105.0, 45.0),
                    noise_mm=0.2):
    """n_faces simulated faces in one topology, in the simulator's canonical frame (mm).

    The surface is sampled on a regular `step` mm grid of the canonical domain over `xi` × `eta`
    (the face: chin to forehead, outer eye corners and beyond), plus `noise_mm` of independent
    Gaussian noise per coordinate (a registration's). Subject i is the simulator's subject
    drawn from `np.random.default_rng([seed, i, 0])`, as `simulate_dataset` draws scan i's.
    Returns dict: points (k, n, 3) float64, faces (f, 3) int64, landmark_vertex (9,) (the
    grid vertex nearest each landmark, LANDMARK_NAMES order), nose_tip (int, a vertex index).
    """
    canon = _canonical_layout()
    gx = np.arange(xi[0], xi[1] + step / 2, step)
    gy = np.arange(eta[1], eta[0] - step / 2, -step)
    q = np.column_stack([np.tile(gx, len(gy)), np.repeat(gy, len(gx))])
    faces = _grid_triangles(np.arange(len(q)).reshape(len(gy), len(gx)))
    lm = canon[:len(LANDMARK_NAMES)]
    landmark_vertex = np.argmin(((lm[:, None] - q[None]) ** 2).sum(-1), axis=1)
    pts = np.empty((n_faces, len(q), 3))
    for i in range(n_faces):
        rng = np.random.default_rng([seed, i, 0])
        _, P, app = _draw_subject(rng)
        face = _Face(P, app, canon, rng.normal(0, 0.3, (len(CONTROLS), 2)))
        ph = face.warp(q)
        theta = ph[:, 0] / 90.0
        r = face.radius(theta, q[:, 0], q[:, 1])
        pts[i] = np.column_stack([r * np.sin(theta), ph[:, 1], r * np.cos(theta)])
    pts += np.random.default_rng([seed, 1]).normal(0, noise_mm, pts.shape)
    return {"points": pts, "faces": faces.astype(np.int64), "landmark_vertex": landmark_vertex,
            "nose_tip": int(landmark_vertex[LANDMARK_NAMES.index("nose_tip")]),
            "step": float(step), "grid_step": SRC_STEP}
