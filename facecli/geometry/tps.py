"""Thin-plate splines in 2-D and 3-D (Bookstein): an exact interpolant through landmark pairs."""

import numpy as np


def _kernel(r, dim):
    """TPS radial basis U(r): r in 3-D (biharmonic), r² log r in 2-D."""
    if dim == 2:
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(r > 0, r * r * np.log(np.where(r > 0, r, 1.0)), 0.0)
    return r


def tps_fit(source, target, regularization=0.0):
    """Fit a TPS mapping `source` landmarks onto `target` landmarks.

    source, target: (k, d) float64 with d = 2 or 3. regularization ≥ 0 relaxes interpolation
    (0: exact). Returns a dict with `centres` (k, d), `weights` (k, d) and `affine` (d+1, d).
    Raises ValueError when the landmarks are degenerate (e.g. coincident or all coplanar in 3-D).
    """
    source = np.asarray(source, np.float64)
    target = np.asarray(target, np.float64)
    k, d = source.shape
    K = _kernel(np.linalg.norm(source[:, None] - source[None], axis=2), d)
    # the 3-D kernel is conditionally negative definite, the 2-D one positive: smoothing
    # adds to the bending energy in both cases
    K = K - regularization * np.eye(k) if d == 3 else K + regularization * np.eye(k)
    P = np.hstack([np.ones((k, 1)), source])
    A = np.zeros((k + d + 1, k + d + 1))
    A[:k, :k], A[:k, k:], A[k:, :k] = K, P, P.T
    b = np.zeros((k + d + 1, d))
    b[:k] = target
    if np.linalg.cond(A) > 1e12:
        raise ValueError("landmarks are degenerate (coincident or coplanar): no unique warp")
    sol = np.linalg.solve(A, b)
    return {"centres": source, "weights": sol[:k], "affine": sol[k:]}


def tps_apply(tps, points):
    """Warp (n, d) `points` with a TPS from tps_fit; returns (n, d) float64."""
    points = np.asarray(points, np.float64)
    c = tps["centres"]
    U = _kernel(np.linalg.norm(points[:, None] - c[None], axis=2), c.shape[1])
    return tps["affine"][0] + points @ tps["affine"][1:] + U @ tps["weights"]
