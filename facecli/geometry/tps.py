"""Thin-plate splines in 2-D and 3-D (Bookstein): an exact interpolant through landmark pairs."""

import numpy as np

MAX_CONDITION = 1e12  # of the conditioned system: beyond it the landmarks are degenerate


def _kernel(r, dim):
    """TPS radial basis U(r): r in 3-D (biharmonic), r² log r in 2-D."""
    if dim == 2:
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(r > 0, r * r * np.log(np.where(r > 0, r, 1.0)), 0.0)
    return r


def tps_fit(source, target, regularization=0.0):
    """Fit a TPS mapping `source` landmarks onto `target` landmarks.

    source, target: (k, d) float64 with d = 2 or 3, in any frame (a scanner's world frame
    metres away from the origin is fine). regularization ≥ 0 relaxes interpolation (0: exact),
    in the units of the kernel over the source's coordinates.

    The system is solved in conditioned coordinates: the source centred on its mean and scaled
    to unit RMS radius (the same spline, since the TPS function space is invariant under
    translation and scaling; only the rounding differs), so a translated or scaled copy of the
    landmarks gives the same warp. Returns a dict with `centres` (k, d) the source, `shift`
    (d,) and `scale` (the conditioning: x → (x − shift) / scale), and, in conditioned
    coordinates, `weights` (k, d) and `affine` (d+1, d). Raises ValueError when the landmarks
    are degenerate (e.g. coincident, collinear, or all coplanar in 3-D).
    """
    source = np.asarray(source, np.float64)
    target = np.asarray(target, np.float64)
    k, d = source.shape
    shift = source.mean(0)
    scale = float(np.sqrt(((source - shift) ** 2).sum(1).mean()))
    if not scale > 0:
        raise ValueError("landmarks are degenerate (coincident or coplanar): no unique warp")
    S = (source - shift) / scale
    K = _kernel(np.linalg.norm(S[:, None] - S[None], axis=2), d)
    # U(r) scales as scale·U (3-D) and scale²·U (2-D, up to an affine term): so does the
    # regularization. The 3-D kernel is conditionally negative definite, the 2-D one
    # positive: smoothing adds to the bending energy in both cases
    lam = regularization / scale ** (1 if d == 3 else 2)
    K = K - lam * np.eye(k) if d == 3 else K + lam * np.eye(k)
    P = np.hstack([np.ones((k, 1)), S])
    A = np.zeros((k + d + 1, k + d + 1))
    A[:k, :k], A[:k, k:], A[k:, :k] = K, P, P.T
    b = np.zeros((k + d + 1, d))
    b[:k] = target
    if not np.linalg.cond(A) <= MAX_CONDITION:
        raise ValueError("landmarks are degenerate (coincident or coplanar): no unique warp")
    sol = np.linalg.solve(A, b)
    return {"centres": source, "shift": shift, "scale": scale, "weights": sol[:k],
            "affine": sol[k:]}


def tps_apply(tps, points):
    """Warp (n, d) `points` with a TPS from tps_fit; returns (n, d) float64."""
    X = (np.asarray(points, np.float64) - tps["shift"]) / tps["scale"]
    S = (tps["centres"] - tps["shift"]) / tps["scale"]
    U = _kernel(np.linalg.norm(X[:, None] - S[None], axis=2), S.shape[1])
    return tps["affine"][0] + X @ tps["affine"][1:] + U @ tps["weights"]
