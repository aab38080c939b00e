"""The projection behind a scan's texture map, recovered from its vertices and texture coordinates.

Scanners like the Minolta Vivid merge their views into a cylindrical texture: u grows with the
angle about a (roughly vertical) axis, v with the height along it, and each texel shows the
outermost surface along its ray. Knowing the axis tells which surface points the texture shows.
"""

import numpy as np

from facecli.geometry.lsq import soft_l1_least_squares


def fit_cylinder(vertices, uv):
    """Fit u = c0 + c1·θ, v = d0 + d1·h to a scan's vertices (n, 3) mm and uv (n, 2) (NaN skipped).

    θ is the angle about the axis (direction `axis`, through `point`), h the height along it.
    Returns dict(axis (3,), point (3,), rms_u, rms_v) — rms in texture units — or None when there
    are too few texture coordinates.
    """
    ok = np.isfinite(uv).all(1)
    V, UV = vertices[ok], uv[ok]
    if len(V) < 50:
        return None
    # v is linear in position: its gradient is the axis direction (scaled)
    A = np.c_[V, np.ones(len(V))]
    coef, *_ = np.linalg.lstsq(A, UV[:, 1], rcond=None)
    axis = coef[:3] / np.linalg.norm(coef[:3])
    rms_v = float(np.sqrt(np.mean((A @ coef - UV[:, 1]) ** 2)))
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    origin = V.mean(0)
    X = np.c_[(V - origin) @ e1, (V - origin) @ e2]  # positions in the plane ⊥ axis
    u = UV[:, 0] - UV[:, 0].mean()
    # θ = α·u + β: for each (α, β) on a grid the axis point c solves a linear least squares
    # problem (every point lies on the ray from c in direction θ); keep the best, then refine
    sub = np.linspace(0, len(X) - 1, min(len(X), 1000)).astype(np.int64)
    Xs, us = X[sub], u[sub]
    best = (np.inf, None)
    betas = np.radians(np.arange(0, 360, 10))[:, None]
    spans = np.radians(np.linspace(30, 360, 23))
    for alpha in np.r_[spans, -spans]:
        theta = alpha * us[None] + betas  # (β, p)
        dx, dy = np.cos(theta), np.sin(theta)
        b = Xs[None, :, 0] * dy - Xs[None, :, 1] * dx  # rows A = (dy, −dx), right side X × d
        AtA = np.stack([np.stack([(dy * dy).sum(1), -(dy * dx).sum(1)], -1),
                        np.stack([-(dy * dx).sum(1), (dx * dx).sum(1)], -1)], -2)
        Atb = np.stack([(dy * b).sum(1), -(dx * b).sum(1)], -1)
        c = np.linalg.solve(AtA + 1e-9 * np.eye(2), Atb[..., None])[..., 0]  # (β, 2)
        r = (Xs[None, :, 0] - c[:, :1]) * dx + (Xs[None, :, 1] - c[:, 1:]) * dy
        err = ((dy * c[:, :1] - dx * c[:, 1:] - b) ** 2).mean(1)
        err[(r <= 0).mean(1) > 0.01] = np.inf  # every point in front of the axis
        k = int(np.argmin(err))
        if err[k] < best[0]:
            best = (err[k], np.r_[c[k], alpha, betas[k, 0]])
    if best[1] is None:
        return None

    X, u = X[::max(1, len(X) // 5000)], u[::max(1, len(X) // 5000)]

    def resid(p):
        d = X - p[:2]
        theta = np.arctan2(d[:, 1], d[:, 0])
        theta = np.angle(np.exp(1j * (theta - p[3]))) + p[3]  # unwrap about β
        return (theta - p[3]) / p[2] - u

    x = soft_l1_least_squares(resid, best[1], f_scale=0.01, max_nfev=100)
    centre = origin + x[0] * e1 + x[1] * e2
    rms_u = float(np.sqrt(np.mean(resid(x) ** 2)))
    return {"axis": axis, "point": centre, "rms_u": rms_u, "rms_v": rms_v}


def radial_depth(cylinder, points):
    """Distance (p,) mm of points (p, 3) from the cylinder's axis: the larger, the more outward."""
    d = points - cylinder["point"]
    d -= np.outer(d @ cylinder["axis"], cylinder["axis"])
    return np.linalg.norm(d, axis=1)
