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
Z = X − x̄ is formed once (k²·d work), block by block of points (facecli.evaluate.stream: the
data are read once into scratch files and never held whole). The model without example i is
the eigen-decomposition of the (k−1) × (k−1) centred sub-Gram H G_AA H (A = the other
examples, H the centring matrix): basis Φ = Y_Aᵀ U Λ^-1/2 with Y_A = H Z_A, so the left-out
example's parameters are b = Λ^-1/2 Uᵀ H (G_Ai − G_AA 1/(k−1)), and its reconstruction
residual with M modes is a combination Zᵀ α of the training rows with a k-vector α computed in
k-space. Only the final distances touch d-space: one sweep of the blocks for all the α rows.

Large studies: all k folds × all k − 1 mode counts would be O(k³·d). `fold_subset` (at most
MAX_FOLDS left-out examples, seeded) and `mode_grid` (every M up to DENSE_MODES, then a
geometric grid, plus M90 and the model's own mode count) bound the work to about
(folds × grid + k) × k × d; M = k − 2 is evaluated for every fold (the outlier test's
reconstruction error). Small studies (k ≤ MAX_FOLDS, k − 1 ≤ DENSE_MODES) are computed
exactly as before. Lists stay indexed by M = 1…k−1, NaN where not evaluated.

Specificity: N random parameter vectors are drawn (seeded) from the model's Gaussian; the
draws are nested in M (draw n for M modes is the first M coordinates of one standard-normal
vector of the full model, scaled by the modes' standard deviations), so the curve is smooth in
M, and a grid of M evaluates exactly the draws the full computation does at those M. The
nearest training example of each sample is found exactly by facecli.evaluate.search.
Above `max_points` points (default 30 000: a texture of 10⁵–10⁶ texels) the distances of
specificity are evaluated on a fixed random subset of that many points (seeded): an unbiased
estimate of the mean per-point distance (measured on sample_data's 114 620 texels: 0.5 % per
distance, 0.1–0.25 % on S(M), about half its standard error at 1 000 samples). The data at
those points and the sampled directions there live in disk-backed arrays; those d-space
distances are computed in float32 by default (relative error ~1e-7, half the cost).
"""

import numpy as np

from facecli.evaluate.search import SearchPart, evaluation_points, nearest
from facecli.evaluate.stream import PartData, directions
from facecli.limits import DENSE_MODES, MAX_FOLDS, MAX_POINTS, MODE_STEP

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


def fold_model(gram, i):
    """The leave-one-out model without example i of a centred Gram matrix, in k-space.

    gram: (k, k) Z Zᵀ of the centred data. Returns dict: others (k−1,) indices, U (k−1, r)
    eigenvectors and lam (r,) eigenvalues of the others' centred Gram (r ≤ k − 2, variances
    lam / (k − 2)), b (r,) the left-out example's parameters in that model, and params
    (k−1, r) = U √lam the others' parameters.
    """
    G = np.asarray(gram, np.float64)
    k = len(G)
    A = np.delete(np.arange(k), i)
    GAA = G[np.ix_(A, A)]
    C = GAA - GAA.mean(0) - GAA.mean(1)[:, None] + GAA.mean()
    U, lam = _modes(C, k - 2)
    g = G[A, i] - GAA.mean(1)   # Z_A (z_i − mean Z_A)
    g = g - g.mean()            # H …: Y_A r with Y_A = H Z_A
    b = (U.T @ g) / np.sqrt(lam)
    return {"others": A, "U": U, "lam": lam, "b": b, "params": U * np.sqrt(lam)}


def leave_one_out(gram):
    """The k leave-one-out models (fold_model) of a centred Gram matrix (k, k), as a list."""
    return [fold_model(gram, i) for i in range(len(gram))]


def _alpha(k, i, others, V):
    """Row coefficients α (M, k) of residuals z_i − mean Z_A − Z_Aᵀ H v for rows v of V (M, k−1)."""
    V = V - V.mean(1, keepdims=True)
    alpha = np.zeros((len(V), k))
    alpha[:, i] = 1.0
    alpha[:, others] = -1.0 / (k - 1) - V
    return alpha


def mode_grid(n, dense=DENSE_MODES, extra=()):
    """The numbers of modes M (sorted, 1…n) a measure is evaluated at: every M when dense is
    None or 0 or at least n; else every M ≤ dense, then a geometric grid (ratio MODE_STEP) up to
    n, n itself and the members of `extra` (e.g. M90, the model's modes) in 1…n."""
    if not dense or dense >= n:
        return np.arange(1, n + 1)
    grid = set(range(1, dense + 1)) | {n}
    x = float(dense)
    while x < n:
        x *= MODE_STEP
        grid.add(min(n, int(round(x))))
    grid |= {int(e) for e in extra if e is not None and 1 <= int(e) <= n}
    return np.array(sorted(grid))


def fold_subset(k, folds=MAX_FOLDS, seed=0):
    """The left-out examples (sorted indices) generalization averages over: all k when folds is
    None or 0 or at least k, else a random subset of `folds` of them (seeded)."""
    if not folds or folds >= k:
        return np.arange(k)
    return np.sort(np.random.default_rng([seed, 2]).choice(k, int(folds), replace=False))


def _part(data, valid=None):
    """data as a stream.PartData (an array is taken as completed training vectors)."""
    return data if isinstance(data, PartData) else PartData(np.asarray(data, np.float64), valid)


def part_modes(data, valid=None):
    """The principal modes of a part in k-space (cached on the PartData): U (k, r) unit
    eigenvectors of the centred Gram matrix with the canonical signs of the d-space basis
    Φ = Zᵀ U Λ^-1/2 (which is never formed), lam (r,), variance lam / (k − 1), params U √lam
    (k, r), total_variance, mean (3p,). Equal to principal_modes' (up to rounding)."""
    pd = _part(data, valid)
    if getattr(pd, "_modes", None) is None:
        scan = pd.scan()
        G = scan["gram"]
        k = len(G)
        U, lam = _modes(G, k - 1)
        U = U * pd.basis_signs(U / np.sqrt(lam))
        pd._modes = {"U": U, "lam": lam, "variance": lam / (k - 1), "params": U * np.sqrt(lam),
                     "total_variance": float(np.trace(G)) / (k - 1), "mean": scan["mean"]}
    return pd._modes


def _measured(errors, folds, grid):
    return _summary(errors) | {"folds": np.asarray(folds), "modes": np.asarray(grid)}


def generalization(data, valid=None, scale=1.0, folds=None, grid=None, all_folds=()):
    """Generalization G(M), M = 1…k−1, by leave-one-out, keeping the Procrustes frame.

    data: (k, 3p) completed training vectors (see training_data) in the model's frame, or a
    stream.PartData; valid: (k, p) bool or None; scale: distance unit factor (1 for mm,
    GREY_LEVELS for texture in [0, 1]). For each example i the model of the other k − 1 (at most
    k − 2 modes) reconstructs x_i from its projection b = Φᵀ(x_i − x̄_A) on the first M modes,
    and the error is the mean per-point distance to x_i over its valid points (its missing
    entries hold the imputed values; they are projected but never counted). folds: the
    left-out examples (indices; None: all k) and grid: the M evaluated (None: all); all_folds:
    M evaluated for every example besides.

    The Procrustes frame is kept rather than re-aligned without example i: at the generalized
    Procrustes optimum each example's deviation from the mean has no first-order rigid
    component (the stationarity conditions of the fit), and removing one example moves the mean
    by (x̄ − x_i)/(k − 1), itself rigid-free to first order, so re-aligning changes the frame only
    at second order — a rigid motion of 6 parameters against 3p coordinates. (Measured on
    sample_data: re-running the generalized Procrustes alignment per fold and fitting the
    left-out face to that fold's mean changes G(M) by at most 0.02 % for any example.)

    Returns dict: mean (k−1,), se (k−1,) standard error over the examples evaluated, errors
    (k, k−1), folds, modes (the M of grid); NaN where not evaluated or where the left-out
    model has fewer than M modes (always at M = k − 1).
    """
    pd = _part(data, valid)
    G = pd.scan()["gram"]
    k = len(G)
    folds = np.arange(k) if folds is None else np.asarray(folds)
    grid = np.arange(1, k) if grid is None else np.asarray(grid)
    chosen = np.zeros(k, bool)
    chosen[folds] = True
    rows, fold, M = [], [], []
    for i in range(k):
        want = np.union1d(grid if chosen[i] else [], all_folds).astype(int)
        if not want.size:
            continue
        f = fold_model(G, i)
        want = want[(want >= 1) & (want <= len(f["lam"]))]
        if not want.size:
            continue
        C = f["U"] * (f["b"] / np.sqrt(f["lam"]))    # (k−1, r): mode m's term of U Λ^-1/2 b
        rows.append(_alpha(k, i, f["others"], np.cumsum(C, axis=1).T[want - 1]))
        fold.append(np.full(len(want), i))
        M.append(want)
    errors = np.full((k, k - 1), np.nan)
    if rows:
        fold, M = np.concatenate(fold), np.concatenate(M)
        errors[fold, M - 1] = scale * pd.residual_distances([np.vstack(rows)], [fold])[0]
    return _measured(errors, folds, grid) | {"errors": errors}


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
                            shape_valid=None, texture_valid=None, texture_scale=GREY_LEVELS,
                            folds=None, grid=None):
    """Generalization of the combined model, M = 1…k−1, by leave-one-out.

    shape_data (k, 3n) mm and texture_data (k, 3q) completed training vectors (or
    stream.PartData); shape_weight r of b = [r·bs; bt]; shape_modes/texture_modes: the numbers
    of shape and texture modes the combined model is built on (those of model.npz). For each
    example i: the shape and texture models of the other examples (by the Gram matrix,
    truncated to those mode counts), the combined PCA of their parameters [r·bs; bt], the
    left-out example's parameters (its projections onto both models) projected onto the first
    M combined modes, and its shape and texture rebuilt from them (s = s̄ + Φs bs/r,
    t = t̄ + Φt bt). The Procrustes frame and r are kept (see generalization). folds, grid: as
    for generalization.

    Returns dict: shape {mean, se, errors (k, k−1)} in mm and texture {…} in grey levels
    (texture_scale), folds, modes; NaN where not evaluated or where the left-out combined
    model has fewer than M modes.
    """
    ps, pt = _part(shape_data, shape_valid), _part(texture_data, texture_valid)
    Gs, Gt = ps.scan()["gram"], pt.scan()["gram"]
    k = len(Gs)
    folds = np.arange(k) if folds is None else np.asarray(folds)
    grid = np.arange(1, k) if grid is None else np.asarray(grid)
    r = float(shape_weight)
    rows_s, rows_t, fold, M = [], [], [], []
    for i in folds:
        fs, ft = fold_model(Gs, i), fold_model(Gt, i)
        ms, mt = min(shape_modes, len(fs["lam"])), min(texture_modes, len(ft["lam"]))
        B = np.hstack([r * fs["params"][:, :ms], ft["params"][:, :mt]])
        if B.shape[1] == 0:
            continue
        Uc, lam_c = _modes(B @ B.T, k - 2)
        want = grid[grid <= len(lam_c)]
        if not want.size:
            continue
        Vc = B.T @ (Uc / np.sqrt(lam_c))              # (ms + mt, mc) combined basis
        c = Vc.T @ np.r_[r * fs["b"][:ms], ft["b"][:mt]]
        bhat = np.cumsum(Vc * c, axis=1).T[want - 1]  # (len(want), ms + mt)
        Vs = (bhat[:, :ms] / r) @ (fs["U"][:, :ms] / np.sqrt(fs["lam"][:ms])).T
        Vt = bhat[:, ms:] @ (ft["U"][:, :mt] / np.sqrt(ft["lam"][:mt])).T
        rows_s.append(_alpha(k, i, fs["others"], Vs))
        rows_t.append(_alpha(k, i, ft["others"], Vt))
        fold.append(np.full(len(want), i))
        M.append(want)
    err_s = np.full((k, k - 1), np.nan)
    err_t = np.full((k, k - 1), np.nan)
    if fold:
        fold, M = np.concatenate(fold), np.concatenate(M)
        err_s[fold, M - 1] = ps.residual_distances([np.vstack(rows_s)], [fold])[0]
        err_t[fold, M - 1] = texture_scale * pt.residual_distances([np.vstack(rows_t)], [fold])[0]
    return {"shape": _summary(err_s) | {"errors": err_s},
            "texture": _summary(err_t) | {"errors": err_t}, "folds": folds, "modes": grid}


def _draws(samples, modes, seed):
    return np.random.default_rng(seed).standard_normal((samples, modes))


def _search_part(pd, points, positions, dtype):
    """The SearchPart of a PartData at evaluation points (sorted indices)."""
    sub = next(s for s in pd.scan([points], dtype)["subsets"]
               if np.array_equal(s["points"], points))
    pos = None if positions is None else np.asarray(positions, np.float64)[points]
    return sub, SearchPart(sub["Z"], sub["valid"], sub["gram"], pos, dtype)


def sample_distances(parts, weights, variance, grid, samples, seed, chunk=100):
    """Distances from random model instances to their nearest training example (exact).

    parts: per model part (SearchPart, D (R, 3m) the sampled modes at its evaluated points,
    T (R, k) the same as combinations of the example rows: D = T Z); weights: per-part factors
    of the nearest-example criterion; variance (R,) of the sampled modes; grid: the M
    evaluated. Draw n for M modes is Σ_{m≤M} z_nm √variance_m D_m with
    z = default_rng(seed).standard_normal((samples, R)) (nested in M).
    Returns (per-part distances (samples, k − 1) NaN where not evaluated, exact evaluations).
    """
    from facecli.outofcore import release

    R = len(variance)
    k = parts[0][0].k
    z = _draws(samples, R, seed)
    sd = np.sqrt(variance)
    out = [np.full((samples, k - 1), np.nan) for _ in parts]
    Ms = [int(M) for M in grid if 1 <= M <= R]
    for S, D, _ in parts:
        S.set_directions(D)
    evaluated = 0
    for a in range(0, samples, chunk):
        c = min(chunk, samples - a)
        V = [np.zeros((c, 3 * S.m), S.dtype) for S, _, _ in parts]
        prev = 0
        for M in Ms:
            C = z[a:a + c, :M] * sd[:M]
            for (S, D, _), Vp in zip(parts, V):
                Vp += C[:, prev:M].astype(S.dtype) @ np.asarray(D[prev:M], S.dtype)
                release(D)
            prev = M
            d, n = nearest([S for S, _, _ in parts], weights, C,
                           [C @ T[:M] for _, _, T in parts], V)
            for o, dp in zip(out, d):
                o[a:a + c, M - 1] = dp
            evaluated += n
    return out, evaluated


def specificity(data, valid=None, samples=1000, seed=0, scale=1.0, max_points=MAX_POINTS,
                positions=None, chunk=100, dtype=np.float32, modes=None, grid=None):
    """Specificity S(M), M = 1…k−1: distance from random model instances to the nearest
    training example.

    data: (k, 3p) completed training vectors or a stream.PartData; valid: (k, p) bool or None.
    The model is the data's principal modes (part_modes; its first modes are the pipeline's
    model). Draw n for M modes is x̄ + Σ_{m≤M} z_nm √λm φm with
    z = default_rng(seed).standard_normal((samples, r)); its distance to training example j is
    the mean per-point distance over j's valid points (× scale); the minimum over j is found
    exactly (facecli.evaluate.search). max_points: above this many points, distances use a
    fixed random subset of that many (seeded by `seed`); positions: optional (p, dim) point
    positions (mean shape vertices, texel coordinates) that make the search's patches spatial
    (faster, same result); dtype: of the d-space distance evaluations (float64 for bit-level
    checks); modes: part_modes(data), when the caller has it already; grid: the M evaluated
    (None: all).

    Returns dict: mean (k−1,), se (k−1,) standard error over the samples, distances
    (samples, k−1), points (the number of points evaluated), evaluated (exact distance
    evaluations done, ≥ samples × evaluated M), modes; NaN beyond the model's modes and off
    the grid.
    """
    pd = _part(data, valid)
    m = part_modes(pd) if modes is None else modes
    k = pd.k
    grid = np.arange(1, k) if grid is None else np.asarray(grid)
    pts = evaluation_points(pd.p, max_points, np.random.default_rng([seed, 1]))
    sub, S = _search_part(pd, pts, positions, dtype)
    T = (m["U"] / np.sqrt(m["lam"])).T
    (dist,), evaluated = sample_distances([(S, directions(sub["Z"], T, dtype), T)], [1.0],
                                          m["variance"], grid, samples, seed, chunk)
    dist = scale * dist
    return _summary(dist) | {"distances": dist, "points": len(pts), "evaluated": evaluated,
                             "modes": grid}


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
                         texture_positions=None, chunk=100, dtype=np.float32, principal=None,
                         grid=None):
    """Specificity of the combined model, M = 1…rc.

    Samples c = z·√λc on the first M combined modes (z as in specificity) give b = Φc c, shape
    s̄ + Φs bs/r and texture t̄ + Φt bt. The nearest training face minimises r·Ds + Dt — the
    shape distance (mm) put into texture units by the model's own shape weight r, the weighting
    the combined model is built with — and both parts of that face's distance are reported.
    principal: (part_modes of the shape, of the texture data), when the caller has them. Other
    arguments as for specificity.

    Returns dict: shape {mean, se, distances (samples, k−1)} mm, texture {…} grey levels,
    points {shape, texture}, evaluated, modes.
    """
    ps, pt = _part(shape_data, shape_valid), _part(texture_data, texture_valid)
    k = ps.k
    ms_modes, mt_modes = principal or (part_modes(ps), part_modes(pt))
    comb = combined_modes(ms_modes, mt_modes, shape_weight, shape_modes, texture_modes)
    ms, mt = comb["ms"], comb["mt"]
    rs, rt, rc = len(ms_modes["variance"]), len(mt_modes["variance"]), len(comb["variance"])
    grid = np.arange(1, k) if grid is None else np.asarray(grid)
    rng = np.random.default_rng([seed, 1])
    r = float(shape_weight)
    parts = []
    # combined mode M in each part's coordinates, then as combinations of the example rows
    for pd, modes, positions, lo, hi, count, w in (
            (ps, ms_modes, shape_positions, 0, ms, rs, 1 / r),
            (pt, mt_modes, texture_positions, ms, ms + mt, rt, 1.0)):
        direction = np.zeros((rc, count))
        direction[:, :hi - lo] = comb["basis"][lo:hi].T * w
        sub, S = _search_part(pd, evaluation_points(pd.p, max_points, rng), positions, dtype)
        T = direction @ (modes["U"] / np.sqrt(modes["lam"])).T
        parts.append((S, directions(sub["Z"], T, dtype), T))
    (dist_s, dist_t), evaluated = sample_distances(parts, [r, 1.0], comb["variance"], grid,
                                                   samples, seed, chunk)
    dist_t = texture_scale * dist_t
    return {"shape": _summary(dist_s) | {"distances": dist_s},
            "texture": _summary(dist_t) | {"distances": dist_t},
            "points": {"shape": parts[0][0].m, "texture": parts[1][0].m},
            "evaluated": evaluated, "modes": grid}
