"""Procrustes superimposition: rigid (optionally scaled) fits, never reflections."""

import numpy as np


def rigid_fit(source, target, weights=None, scale=False):
    """The rotation R (3, 3), scale s and translation t minimising Σ w |s R x + t − y|².

    source, target: (n, d) corresponding points; weights: (n,) ≥ 0 or None. det R = +1 always.
    Returns (R, s, t); s = 1 unless `scale`.
    """
    X = np.asarray(source, np.float64)
    Y = np.asarray(target, np.float64)
    w = np.ones(len(X)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    mx, my = w @ X, w @ Y
    Xc, Yc = X - mx, Y - my
    H = (Xc * w[:, None]).T @ Yc
    U, S, Vt = np.linalg.svd(H)
    D = np.eye(X.shape[1])
    D[-1, -1] = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ D @ U.T
    s = float((S * np.diag(D)).sum() / (w @ (Xc ** 2).sum(axis=1))) if scale else 1.0
    t = my - s * R @ mx
    return R, s, t
