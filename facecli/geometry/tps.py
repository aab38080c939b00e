"""Thin-plate splines in 2-D and 3-D (Bookstein): an exact interpolant through landmark pairs,
or a smoothing one that passes within a given distance of them (tps_fit_within)."""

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


def tps_fit_within(source, target, rms):
    """The smoothest TPS that maps `source` (k, d) within `rms` of `target` (k, d): tps_fit
    with the largest regularization whose landmark residual |warp(source) − target| has a
    root mean square (over the k landmarks, the points' units) of at most rms; the exact
    interpolant when rms is 0, the affine least-squares fit when that one is already within
    rms. Returns tps_fit's dict, with `regularization` (inf for the affine fit) and `rms` (the
    residual reached) added.

    Landmarks placed by hand are off by about a millimetre each (annotate.py): a spline forced
    through both sets' errors bends the template to follow them (Morozov's discrepancy
    principle: fit no closer than the data's noise). The residual grows with the
    regularization, so a bisection on its logarithm finds it (to 0.1 %); the same rms gives a
    stiffer spline where the landmark pairs need little bending and a softer one where the
    faces differ more. Raises ValueError as tps_fit does.
    """
    exact = tps_fit(source, target)
    if not rms > 0:
        return {**exact, "regularization": 0.0, "rms": 0.0}
    target = np.asarray(target, np.float64)

    def fit(lam):
        tps = tps_fit(source, target, lam)
        return tps, float(np.sqrt(((tps_apply(tps, source) - target) ** 2).sum(1).mean()))

    scale = exact["scale"]
    stiff, reached = fit(1e5 * scale)  # the affine fit, to 1e-5 of the bending
    if reached <= rms:
        return {**stiff, "regularization": float("inf"), "rms": reached}
    lo, hi = np.log(1e-6 * scale), np.log(1e5 * scale)
    best = ({**exact, "regularization": 0.0, "rms": 0.0})
    while hi - lo > 1e-3:
        mid = (lo + hi) / 2
        tps, reached = fit(float(np.exp(mid)))
        if reached <= rms:
            lo, best = mid, {**tps, "regularization": float(np.exp(mid)), "rms": reached}
        else:
            hi = mid
    return best
