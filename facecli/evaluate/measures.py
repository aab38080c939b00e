"""Model measures in the style of scalismo's ModelMetrics: compactness, generalization and
specificity of a shape, texture or combined model, as functions of the number of modes M.

Plain functions on arrays (no printing, no files). Data vectors use the paper's layout of
three blocks of p points: shape s = (x0…xp, y0…yp, z0…zp) in mm, texture t = (r0…rq, g0…gq,
b0…bq) sRGB in [0, 1]; `valid` (k, p) bool flags the points that are not missing data.

Distances (Styner et al. 2003, "Evaluation of 3D correspondence methods for model building")
are mean per-point Euclidean distances between two vectors over the valid points of the
reference vector (the left-out example for generalization, the training example for
specificity): mm for shape, per-texel RGB distance in 8-bit grey levels (× 255) for texture.

The principal modes and the combined model are computed here again, independently of
facecli.geometry.pca and facecli.model, on purpose: evaluation needs every non-zero mode (not
only the ones the model keeps), the k-space eigenvectors the leave-one-out algebra below
works in, and canonical mode signs; and as a second implementation it checks the pipeline's
(tests/test_evaluate.py compares the two to 1e-10).

Leave-one-out without rebuilding: the k × k Gram matrix G = Z Zᵀ of the centred data
Z = X − x̄ is formed once (k²·d work). The model without example i is the eigen-decomposition
of the (k−1) × (k−1) centred sub-Gram H G_AA H (A = the other examples, H the centring
matrix): basis Φ = Y_Aᵀ U Λ^-1/2 with Y_A = H Z_A, so the left-out example's parameters are
b = Λ^-1/2 Uᵀ H (G_Ai − G_AA 1/(k−1)), and its reconstruction residual with M modes is a
combination Zᵀ α of the training rows with a k-vector α computed in k-space. Only the final
distances touch d-space (one (k−2) × k by k × d product per left-out example).

Specificity: N random parameter vectors are drawn (seeded) from the model's Gaussian; the
draws are nested in M (draw n for M modes is the first M coordinates of one standard-normal
vector of the full model, scaled by the modes' standard deviations), so the curve is smooth in
M. The nearest training example of each sample is found exactly by facecli.evaluate.search.
Above `max_points` points (default 30 000: a texture of 10⁵–10⁶ texels) the distances of
specificity are evaluated on a fixed random subset of that many points (seeded): an unbiased
estimate of the mean per-point distance (measured on sample_data's 114 620 texels: 0.5 % per
distance, 0.1–0.25 % on S(M), about half its standard error at 1 000 samples). Those d-space
distances are computed in float32 by default (relative error ~1e-7, half the cost).
"""

import numpy as np

from facecli.evaluate.search import (
    evaluation_points,
    nearest,
    point_weights,
    residual_distances,
    search_space,
)
from facecli.limits import MAX_POINTS  # noqa: F401  (specificity's default)

GREY_LEVELS = 255.0
MODE_TOL = 1e-10  # modes with variance below this share of the total are numerically zero

# ----------------------------------------------------------------------------- training data


def training_data(data, valid, mean, basis, params):
    """The completed training data a model was built from: missing entries filled as the model
    fills them.

    data: (k, 3p) vectors; valid: (k, p) bool (False = missing point) or None; mean (3p,),
    basis (3p, m), params (k, m): the model part built from them (model.npz's {part}_mean,
    _basis, _params). Missing entries get the model's reconstruction x̄ + Φ b_i — the fixed
    point of pca's EM imputation (to its tolerance), and exact when the model keeps k − 1
    modes — so the evaluation sees the model's own training data, however it imputed.
    Returns (k, 3p) float64.
    """
    X = np.array(data, np.float64)
    if valid is None or np.all(valid):
        return X
    missing = np.tile(~np.asarray(valid, bool), (1, 3))
    B = np.asarray(basis, np.float64)
    for i in np.flatnonzero(missing.any(1)):
        cols = np.flatnonzero(missing[i])
        X[i, cols] = mean[cols] + B[cols] @ params[i]
    return X


# ------------------------------------------------------------------------- principal modes


def _centred(data):
    X = np.asarray(data, np.float64)
    mean = X.mean(0)
    Z = X - mean
    return mean, Z, Z @ Z.T


def _modes(C, limit):
    """Eigenvectors U (s, r) and eigenvalues (r,) descending of a centred Gram matrix C (s, s):
    the non-zero ones (above MODE_TOL of the trace), at most `limit`."""
    lam, U = np.linalg.eigh((C + C.T) / 2)
    order = np.argsort(lam)[::-1]
    lam, U = lam[order], U[:, order]
    total = max(float(np.trace(C)), np.finfo(float).tiny)
    keep = lam > MODE_TOL * total
    keep[limit:] = False
    return U[:, keep], lam[keep]


def canonical_signs(basis):
    """(m,) signs ±1 making each column's entry of largest magnitude positive (a reproducible
    choice of the sign of a PCA mode)."""
    basis = np.asarray(basis)
    if basis.shape[1] == 0:
        return np.ones(0)
    top = basis[np.argmax(np.abs(basis), axis=0), np.arange(basis.shape[1])]
    return np.where(top < 0, -1.0, 1.0)


def principal_modes(data):
    """All principal modes of k examples (k, d), by the Gram matrix.

    Returns dict: mean (d,), basis (d, r) orthonormal with canonical signs, variance (r,)
    sample variances (÷ k − 1) descending, params (k, r) = (x − mean) basis, total_variance,
    r ≤ k − 1 the number of non-zero modes. The first modes equal facecli's pca (up to sign).
    """
    mean, Z, G = _centred(data)
    k = len(Z)
    U, lam = _modes(G, k - 1)
    basis = Z.T @ (U / np.sqrt(lam))
    s = canonical_signs(basis)
    basis *= s
    U = U * s
    return {"mean": mean, "basis": basis, "variance": lam / (k - 1), "params": U * np.sqrt(lam),
            "total_variance": float(np.trace(G)) / (k - 1)}


# --------------------------------------------------------------------------------- compactness


def compactness(variance, total_variance=None):
    """Compactness C(M) = Σ_{m≤M} λm for M = 1…len(variance), and its share of the total.

    variance: (m,) per-mode variances; total_variance defaults to their sum.
    Returns (C (m,), share (m,)).
    """
    variance = np.asarray(variance, np.float64)
    total = float(variance.sum()) if total_variance is None else float(total_variance)
    c = np.cumsum(variance)
    return c, c / total if total > 0 else np.zeros_like(c)


def modes_for_share(share, fraction=0.9):
    """The fewest modes M (1-based) whose compactness share reaches `fraction`."""
    share = np.asarray(share)
    if share.size == 0:
        return 0
    return int(min(np.searchsorted(share, fraction - 1e-12) + 1, share.size))


# --------------------------------------------------------------------- leave-one-out models


def leave_one_out(gram):
    """The k leave-one-out models of a centred Gram matrix, each in k-space.

    gram: (k, k) Z Zᵀ of the centred data. Returns a list of k dicts (one per left-out i):
    others (k−1,) indices, U (k−1, r) eigenvectors and lam (r,) eigenvalues of the others'
    centred Gram (r ≤ k − 2, variances lam / (k − 2)), b (r,) the left-out example's parameters
    in that model, and params (k−1, r) = U √lam the others' parameters.
    """
    G = np.asarray(gram, np.float64)
    k = len(G)
    folds = []
    for i in range(k):
        A = np.delete(np.arange(k), i)
        GAA = G[np.ix_(A, A)]
        C = GAA - GAA.mean(0) - GAA.mean(1)[:, None] + GAA.mean()
        U, lam = _modes(C, k - 2)
        g = G[A, i] - GAA.mean(1)   # Z_A (z_i − mean Z_A)
        g = g - g.mean()            # H …: Y_A r with Y_A = H Z_A
        b = (U.T @ g) / np.sqrt(lam)
        folds.append({"others": A, "U": U, "lam": lam, "b": b, "params": U * np.sqrt(lam)})
    return folds


def _alpha(k, i, others, V):
    """Row coefficients α (M, k) of residuals z_i − mean Z_A − Z_Aᵀ H v for rows v of V (M, k−1)."""
    V = V - V.mean(1, keepdims=True)
    alpha = np.zeros((len(V), k))
    alpha[:, i] = 1.0
    alpha[:, others] = -1.0 / (k - 1) - V
    return alpha


def generalization(data, valid=None, scale=1.0):
    """Generalization G(M), M = 1…k−1, by leave-one-out, keeping the Procrustes frame.

    data: (k, 3p) completed training vectors (see training_data) in the model's frame;
    valid: (k, p) bool or None; scale: distance unit factor (1 for mm, GREY_LEVELS for
    texture in [0, 1]). For each example i the model of the other k − 1 (at most k − 2 modes)
    reconstructs x_i from its projection b = Φᵀ(x_i − x̄_A) on the first M modes, and the error
    is the mean per-point distance to x_i over its valid points (its missing entries hold the
    imputed values; they are projected but never counted).

    The Procrustes frame is kept rather than re-aligned without example i: at the generalized
    Procrustes optimum each example's deviation from the mean has no first-order rigid
    component (the stationarity conditions of the fit), and removing one example moves the mean
    by (x̄ − x_i)/(k − 1), itself rigid-free to first order, so re-aligning changes the frame only
    at second order — a rigid motion of 6 parameters against 3p coordinates. (Measured on
    sample_data: re-running the generalized Procrustes alignment per fold and fitting the
    left-out face to that fold's mean changes G(M) by at most 0.02 % for any example.)

    Returns dict: mean (k−1,), se (k−1,) standard error over the k examples, errors (k, k−1);
    NaN where the left-out model has fewer than M modes (always at M = k − 1).
    """
    _, Z, G = _centred(data)
    k, d = Z.shape
    W = point_weights(np.ones((k, d // 3), bool) if valid is None else valid)
    errors = np.full((k, k - 1), np.nan)
    for i, f in enumerate(leave_one_out(G)):
        r = len(f["lam"])
        if r == 0:
            continue
        C = f["U"] * (f["b"] / np.sqrt(f["lam"]))    # (k−1, r): mode m's term of U Λ^-1/2 b
        V = np.cumsum(C, axis=1).T                    # (r, k−1): M = 1…r
        errors[i, :r] = scale * residual_distances(_alpha(k, i, f["others"], V), Z, W[i])
    return _summary(errors) | {"errors": errors}


def _summary(errors):
    """Mean and standard error over axis 0 of (n, m) values, NaN-aware columnwise."""
    errors = np.asarray(errors, np.float64)
    ok = np.isfinite(errors)
    n = ok.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, np.nansum(np.where(ok, errors, 0), 0) / np.maximum(n, 1), np.nan)
        dev = np.where(ok, errors - mean, 0.0)
        sd = np.sqrt((dev ** 2).sum(0) / np.maximum(n - 1, 1))
        se = np.where(n > 1, sd / np.sqrt(np.maximum(n, 1)), np.nan)
    return {"mean": mean, "se": se}


def combined_generalization(shape_data, texture_data, shape_weight, shape_modes, texture_modes,
                            shape_valid=None, texture_valid=None, texture_scale=GREY_LEVELS):
    """Generalization of the combined model, M = 1…k−1, by leave-one-out.

    shape_data (k, 3n) mm and texture_data (k, 3q) completed training vectors; shape_weight r
    of b = [r·bs; bt]; shape_modes/texture_modes: the numbers of shape and texture modes the
    combined model is built on (those of model.npz). For each example i: the shape and texture
    models of the other examples (by the Gram matrix, truncated to those mode counts), the
    combined PCA of their parameters [r·bs; bt], the left-out example's parameters (its
    projections onto both models) projected onto the first M combined modes, and its shape and
    texture rebuilt from them (s = s̄ + Φs bs/r, t = t̄ + Φt bt). The Procrustes frame and r
    are kept (see generalization).

    Returns dict: shape {mean, se, errors (k, k−1)} in mm and texture {…} in grey levels
    (texture_scale), NaN where the left-out combined model has fewer than M modes.
    """
    _, Zs, Gs = _centred(shape_data)
    _, Zt, Gt = _centred(texture_data)
    k = len(Zs)
    Ws = point_weights(np.ones((k, Zs.shape[1] // 3), bool) if shape_valid is None else shape_valid)
    Wt = point_weights(np.ones((k, Zt.shape[1] // 3), bool) if texture_valid is None else texture_valid)
    r = float(shape_weight)
    err_s = np.full((k, k - 1), np.nan)
    err_t = np.full((k, k - 1), np.nan)
    for i, (fs, ft) in enumerate(zip(leave_one_out(Gs), leave_one_out(Gt))):
        ms, mt = min(shape_modes, len(fs["lam"])), min(texture_modes, len(ft["lam"]))
        B = np.hstack([r * fs["params"][:, :ms], ft["params"][:, :mt]])
        if B.shape[1] == 0:
            continue
        Uc, lam_c = _modes(B @ B.T, k - 2)
        if len(lam_c) == 0:
            continue
        Vc = B.T @ (Uc / np.sqrt(lam_c))              # (ms + mt, mc) combined basis
        c = Vc.T @ np.r_[r * fs["b"][:ms], ft["b"][:mt]]
        bhat = np.cumsum(Vc * c, axis=1).T            # (mc, ms + mt): M = 1…mc
        mc = len(lam_c)
        Vs = (bhat[:, :ms] / r) @ (fs["U"][:, :ms] / np.sqrt(fs["lam"][:ms])).T
        Vt = bhat[:, ms:] @ (ft["U"][:, :mt] / np.sqrt(ft["lam"][:mt])).T
        err_s[i, :mc] = residual_distances(_alpha(k, i, fs["others"], Vs), Zs, Ws[i])
        alpha_t = _alpha(k, i, ft["others"], Vt)
        err_t[i, :mc] = texture_scale * residual_distances(alpha_t, Zt, Wt[i])
    return {"shape": _summary(err_s) | {"errors": err_s},
            "texture": _summary(err_t) | {"errors": err_t}}


def _draws(samples, modes, seed):
    return np.random.default_rng(seed).standard_normal((samples, modes))


def specificity(data, valid=None, samples=1000, seed=0, scale=1.0, max_points=MAX_POINTS,
                positions=None, chunk=100, dtype=np.float32, modes=None):
    """Specificity S(M), M = 1…k−1: distance from random model instances to the nearest
    training example.

    data: (k, 3p) completed training vectors; valid: (k, p) bool or None. The model is
    principal_modes(data) (its first modes are the pipeline's model). Draw n for M modes is
    x̄ + Σ_{m≤M} z_nm √λm φm with z = default_rng(seed).standard_normal((samples, r)); its
    distance to training example j is the mean per-point distance over j's valid points (× scale);
    the minimum over j is found exactly (facecli.evaluate.search). max_points: above this many
    points, distances use a fixed random subset of that many (seeded by `seed`); positions:
    optional (p, dim) point positions (mean shape vertices, texel coordinates) that make the
    search's patches spatial (faster, same result); dtype: of the d-space distance
    evaluations (float64 for bit-level checks); modes: principal_modes(data), when the caller
    has it already.

    Returns dict: mean (k−1,), se (k−1,) standard error over the samples, distances
    (samples, k−1), points (the number of points evaluated), evaluated (exact distance
    evaluations done, ≥ samples·(k−1)); NaN beyond the model's modes.
    """
    X = np.asarray(data, np.float64)
    k, d = X.shape
    modes = principal_modes(X) if modes is None else modes
    r = len(modes["variance"])
    rng = np.random.default_rng([seed, 1])
    pts = evaluation_points(d // 3, max_points, rng)
    S = search_space(modes, X, valid, pts, positions, dtype)
    z = _draws(samples, r, seed)
    sd = np.sqrt(modes["variance"])
    dist = np.full((samples, k - 1), np.nan)
    evaluated = 0
    for a in range(0, samples, chunk):
        c = min(chunk, samples - a)
        B = np.zeros((c, r))
        V = np.empty((c, 3 * S["m"]), S["basis_t"].dtype)
        for M in range(1, r + 1):
            B[:, M - 1] = z[a:a + c, M - 1] * sd[M - 1]
            np.matmul(B[:, :M].astype(V.dtype), S["basis_t"][:M], out=V)
            parts, n = nearest([S], [1.0], [B], [V])
            dist[a:a + c, M - 1] = scale * parts[0]
            evaluated += n
    return _summary(dist) | {"distances": dist, "points": len(pts), "evaluated": evaluated}


def combined_modes(shape_modes, texture_modes, shape_weight, shape_count, texture_count):
    """The combined model of full-data principal modes: PCA of [r·bs; bt] over the first
    shape_count / texture_count modes, as facecli.model builds model.npz's (an independent
    implementation on purpose, see the module docstring).

    shape_modes, texture_modes: principal_modes of the shape and texture data; shape_weight r.

    Returns dict: basis (ms + mt, rc) canonical signs, variance (rc,), params (k, rc),
    total_variance, ms, mt.
    """
    ms = min(shape_count, len(shape_modes["variance"]))
    mt = min(texture_count, len(texture_modes["variance"]))
    B = np.hstack([shape_weight * shape_modes["params"][:, :ms], texture_modes["params"][:, :mt]])
    k = len(B)
    U, lam = _modes(B @ B.T, k - 1)
    basis = B.T @ (U / np.sqrt(lam))
    s = canonical_signs(basis)
    return {"basis": basis * s, "variance": lam / (k - 1), "params": U * s * np.sqrt(lam),
            "total_variance": float((B ** 2).sum()) / (k - 1), "ms": ms, "mt": mt}


def combined_specificity(shape_data, texture_data, shape_weight, shape_modes, texture_modes,
                         shape_valid=None, texture_valid=None, samples=1000, seed=0,
                         texture_scale=GREY_LEVELS, max_points=MAX_POINTS, shape_positions=None,
                         texture_positions=None, chunk=100, dtype=np.float32, principal=None):
    """Specificity of the combined model, M = 1…rc.

    Samples c = z·√λc on the first M combined modes (z as in specificity) give b = Φc c, shape
    s̄ + Φs bs/r and texture t̄ + Φt bt. The nearest training face minimises r·Ds + Dt — the
    shape distance (mm) put into texture units by the model's own shape weight r, the weighting
    the combined model is built with — and both parts of that face's distance are reported.
    principal: (principal_modes(shape_data), principal_modes(texture_data)), when the caller has
    them already. Other arguments as for specificity.

    Returns dict: shape {mean, se, distances (samples, k−1)} mm, texture {…} grey levels,
    points {shape, texture}, evaluated.
    """
    Xs = np.asarray(shape_data, np.float64)
    Xt = np.asarray(texture_data, np.float64)
    k = len(Xs)
    ms_modes, mt_modes = principal or (principal_modes(Xs), principal_modes(Xt))
    comb = combined_modes(ms_modes, mt_modes, shape_weight, shape_modes, texture_modes)
    ms, mt = comb["ms"], comb["mt"]
    rs, rt, rc = len(ms_modes["variance"]), len(mt_modes["variance"]), len(comb["variance"])
    rng = np.random.default_rng([seed, 1])
    Ss = search_space(ms_modes, Xs, shape_valid, evaluation_points(Xs.shape[1] // 3, max_points, rng),
                shape_positions, dtype)
    St = search_space(mt_modes, Xt, texture_valid, evaluation_points(Xt.shape[1] // 3, max_points, rng),
                texture_positions, dtype)
    z = _draws(samples, rc, seed)
    sd = np.sqrt(comb["variance"])
    r = float(shape_weight)
    dist_s = np.full((samples, k - 1), np.nan)
    dist_t = np.full((samples, k - 1), np.nan)
    evaluated = 0
    # combined mode M in each part's coordinates and at its evaluated points
    dir_s = np.zeros((rc, rs))
    dir_t = np.zeros((rc, rt))
    dir_s[:, :ms] = comb["basis"][:ms].T / r
    dir_t[:, :mt] = comb["basis"][ms:].T
    pts_s = (dir_s @ Ss["basis_t"]).astype(Ss["basis_t"].dtype)
    pts_t = (dir_t @ St["basis_t"]).astype(St["basis_t"].dtype)
    for a in range(0, samples, chunk):
        c = min(chunk, samples - a)
        Vs = np.empty((c, 3 * Ss["m"]), pts_s.dtype)
        Vt = np.empty((c, 3 * St["m"]), pts_t.dtype)
        for M in range(1, rc + 1):
            C = z[a:a + c, :M] * sd[:M]
            Bs, Bt = C @ dir_s[:M], C @ dir_t[:M]
            np.matmul(C.astype(Vs.dtype), pts_s[:M], out=Vs)
            np.matmul(C.astype(Vt.dtype), pts_t[:M], out=Vt)
            parts, n = nearest([Ss, St], [r, 1.0], [Bs, Bt], [Vs, Vt])
            dist_s[a:a + c, M - 1] = parts[0]
            dist_t[a:a + c, M - 1] = texture_scale * parts[1]
            evaluated += n
    return {"shape": _summary(dist_s) | {"distances": dist_s},
            "texture": _summary(dist_t) | {"distances": dist_t},
            "points": {"shape": Ss["m"], "texture": St["m"]}, "evaluated": evaluated}


