"""A simulated study for `facecli stats`: faces in one topology with a known group effect, a known
age effect and covariates of pure noise, written as aligned.npz (facecli's own writer) and a
covariates CSV. The tests and bench/bench_stats.py use it."""

import csv
import io

import numpy as np


def grid_face(nx, ny):
    """A curved grid 'face' (nx·ny points, ~1.5 mm spacing): vertices (n, 3) mm, faces (m, 3),
    uv (n, 2)."""
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    theta = (u - 0.5) * 2.0
    bump = 25 * np.exp(-((u - 0.5) ** 2 + (v - 0.5) ** 2) / 0.02)  # a nose
    V = np.c_[80 * np.sin(theta).ravel(), (v.ravel() - 0.5) * 110,
              (80 * np.cos(theta) + bump).ravel() - 60]
    i = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    return V, F, np.c_[u.ravel(), v.ravel()]


def smooth_field(V, rng, scale=20.0, centres=12):
    """A smooth random displacement field (n, 3) on points V (n, 3): a sum of Gaussian bumps."""
    C = V[rng.choice(len(V), centres, replace=False)]
    W = np.exp(-((V[:, None, :] - C[None]) ** 2).sum(-1) / (2 * scale ** 2))  # (n, centres)
    return W @ rng.normal(size=(centres, 3))


def rms(field):
    """RMS per point of a displacement field (n, 3): sqrt(mean |d|²), mm."""
    return float(np.sqrt(np.mean(np.sum(np.asarray(field) ** 2, axis=1))))


def simulate_study(k=120, nx=30, ny=20, n_noise=10, group_mm=1.0, age_mm=1.0, noise_mm=2.0,
                   seed=0):
    """The study: k faces of nx·ny points.

    Face i = mean + group_i · G + (age_i − mean age) / sd(age) · A + noise, where G (n, 3) is
    the group effect (group 'b' minus 'a') of RMS `group_mm` per point and A the age effect per
    standard deviation of age (RMS `age_mm`; per year A / sd); noise: smooth per-face fields of
    RMS about noise_mm plus 0.3 mm independent jitter per coordinate. Covariates: group (a/b),
    age (years), sex (f/m, no effect), noise1… noise`n_noise` (numbers, no effect).

    Returns dict: names (k,), vertices (k, n, 3), faces, uv, group_effect (n, 3) (b − a),
    age_effect (n, 3) per year, covariates (list of dict rows, str values).
    """
    rng = np.random.default_rng(seed)
    V0, F, uv = grid_face(nx, ny)
    G = smooth_field(V0, rng)
    G *= group_mm / rms(G)
    A = smooth_field(V0, rng)
    A *= age_mm / rms(A)
    group = rng.permutation(np.arange(k) % 2)
    age = rng.uniform(20, 70, k)
    za = (age - age.mean()) / age.std()
    basis = np.stack([smooth_field(V0, rng, 30.0, 8) for _ in range(6)])  # (6, n, 3)
    basis *= noise_mm / np.sqrt(np.sum([rms(b) ** 2 for b in basis]))
    shapes = (V0[None] + group[:, None, None] * G[None] + za[:, None, None] * A[None]
              + np.einsum("kb,bnd->knd", rng.normal(size=(k, len(basis))), basis)
              + rng.normal(0, 0.3, (k, len(V0), 3)))
    names = np.array([f"face{i:03d}" for i in range(k)])
    rows = []
    for i in range(k):
        row = {"name": str(names[i]), "group": "ab"[group[i]], "age": f"{age[i]:.3f}",
               "sex": "fm"[rng.integers(2)]}
        row.update({f"noise{j + 1}": f"{rng.normal():.6f}" for j in range(n_noise)})
        rows.append(row)
    return {"names": names, "vertices": shapes, "faces": F, "uv": uv, "group_effect": G,
            "age_effect": A / age.std(), "covariates": rows}


def covariates_csv(rows):
    """The covariate rows as CSV text (header: the first row's keys)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def aligned_arrays(study):
    """The aligned.npz arrays (docs/formats.md) of a study's faces (already in one frame)."""
    from facecli.geometry.layout import to_paper_layout

    X = study["vertices"]
    k, n = X.shape[:2]
    shapes = to_paper_layout(X)
    return {"names": study["names"], "shapes": shapes, "valid": np.ones((k, n), bool),
            "mean_shape": shapes.mean(0), "rotations": np.tile(np.eye(3), (k, 1, 1)),
            "scales": np.ones(k), "translations": np.zeros((k, 3)),
            "faces": study["faces"].astype(np.int64), "uv": study["uv"],
            "scaled": np.array(False)}


def write_study(study, aligned_path, csv_path):
    """Write a study's aligned.npz (facecli.formats.archive.save_npz) and covariates CSV."""
    from facecli.formats.archive import save_npz
    from facecli.formats.atomic import write_text

    save_npz(aligned_path, "aligned", aligned_arrays(study))
    write_text(csv_path, covariates_csv(study["covariates"]))
