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


def generalized_procrustes(shapes, weights=None, scale=False, tol=1e-9, max_iter=100):
    """Generalized (partial by default) Procrustes analysis of k shapes.

    shapes: (k, n, 3) mm; weights: (k, n) in [0, 1] (0 = missing point) or None.
    Each shape is rotated and translated (and scaled when `scale`) onto the evolving mean.
    The mean is kept in the frame of the first shape; with `scale` its centroid size is
    pinned to the inputs' mean centroid size. Returns (aligned (k, n, 3), mean (n, 3),
    transforms: list of (R, s, t) with aligned_i = s R shape_i + t).
    """
    shapes = np.asarray(shapes, np.float64)
    k, n, _ = shapes.shape
    w = np.ones((k, n)) if weights is None else np.asarray(weights, np.float64)
    mean = shapes[0].copy()
    size0 = None
    if scale:
        sizes = [np.sqrt(((s - s.mean(0)) ** 2).sum()) for s in shapes]
        size0 = float(np.mean(sizes))
    aligned = shapes.copy()
    transforms = [(np.eye(3), 1.0, np.zeros(3))] * k
    prev = np.inf
    for _ in range(max_iter):
        transforms = [rigid_fit(shapes[i], mean, w[i], scale) for i in range(k)]
        aligned = np.stack([s * shapes[i] @ R.T + t for i, (R, s, t) in enumerate(transforms)])
        wsum = w.sum(0)
        new_mean = (aligned * w[:, :, None]).sum(0) / np.maximum(wsum, 1e-12)[:, None]
        new_mean[wsum == 0] = aligned[:, wsum == 0].mean(0)
        if scale:
            c = new_mean.mean(0)
            new_mean = c + (new_mean - c) * size0 / np.sqrt(((new_mean - c) ** 2).sum())
        change = np.sqrt(((new_mean - mean) ** 2).sum(1).mean())
        mean = new_mean
        if change < tol or abs(prev - change) < tol * 1e-3:
            break
        prev = change
    # the returned transforms are the fits onto the returned mean
    transforms = [rigid_fit(shapes[i], mean, w[i], scale) for i in range(k)]
    aligned = np.stack([s * shapes[i] @ R.T + t for i, (R, s, t) in enumerate(transforms)])
    return aligned, mean, transforms
