"""Model and registration measures: compactness, generalization, specificity; closest-point
displacement, border and hole shares, point-distribution uniformity, true correspondence error.

Plain functions on arrays (no printing, no files). Data vectors use the paper's layout of
three blocks of p points: shape s = (x0…xp, y0…yp, z0…zp) in mm, texture t = (r0…rq, g0…gq,
b0…bq) sRGB in [0, 1]; `valid` (k, p) bool flags the points that are not missing data.

Distances (Styner et al. 2003, "Evaluation of 3D correspondence methods for model building")
are mean per-point Euclidean distances between two vectors over the valid points of the
reference vector (the left-out example for generalization, the training example for
specificity): mm for shape, per-texel RGB distance in 8-bit grey levels (× 255) for texture.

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
M. The nearest training example of each sample is found exactly (with respect to the very
distance that is reported) without computing all k distances in d-space: the candidate nearest
by RMS distance (exact and cheap in k-space: an r × r quadratic form per example) is evaluated
first; every other example is then ruled out by a lower bound from patch means — for points
grouped into spatial patches, the mean of the norms over a patch is at least the norm of the
mean difference, tight for smooth difference fields and cheap in k-space — at a coarse (128
patches) and then a fine (2 048 patches) level, and only the survivors are evaluated in full
(about 1.1 evaluations per sample for shape, 3 for the noisier textures). Above `max_points`
points (default 30 000: a texture of 10⁵–10⁶ texels) the distances of specificity are
evaluated on a fixed random subset of that many points (seeded): an unbiased
estimate of the mean per-point distance (measured on sample_data's 114 620 texels: 0.5 % per
distance, 0.1–0.25 % on S(M), about half its standard error at 1 000 samples). Those d-space
distances are computed in float32 by default (relative error ~1e-7, half the cost).
"""

import numpy as np

GREY_LEVELS = 255.0

LAYOUT = """OUT/evaluation.json, written by `facecli evaluate` (all lengths in mm, texture distances
in 8-bit grey levels; null where a value is undefined; every list indexed by the number of modes
M = 1, 2, …, k − 1, k = the number of training faces):

  format "facecli-evaluation", version 1, build (OUT_DIR), examples k, names [k]
  shape, texture, combined — one block per model part, always present:
    available        false when the part cannot be evaluated; then `note` says why and the
                     lists below are empty
    note             null, or a remark (e.g. model.npz does not match aligned.npz)
    units            {distance, variance}: "mm", "mm²" (shape); "grey levels", "(sRGB value)²"
                     (texture); combined: distance ["mm", "grey levels"]
    examples         k;  points: vertices (shape) or texels (texture) per example
    model_modes      the modes model.npz keeps (its variance fraction)
    modes            [1 … k−1]
    variance         [λ1 …]  sample variances (÷ k − 1) of every principal mode, not only the
                     kept ones
    total_variance   Σ of all variances
    compactness      [C(M)] = Σ_{m≤M} λm
    compactness_share [C(M) / total_variance]
    modes_90         the fewest M with compactness_share ≥ 0.9
    generalization   {mean: [G(M)], se: [standard error over the k left-out faces],
                     per_example (shape and texture only): [k][k−1] each left-out face's error};
                     leave-one-out models have at most k − 2 modes, so G(k − 1) is null
    specificity      {mean: [S(M)], se: [standard error over the samples], samples N, seed,
                     points: points (texels) evaluated per distance (a random subset above
                     --max-points), for combined {shape, texture}}
    combined only: columns ["shape", "texture"] — every generalization/specificity entry is a
                     pair [shape part (mm), texture part (grey levels)]; shape_weight r;
                     shape_modes, texture_modes (the parameters the combined PCA is built on);
                     its variances are those of b = [r·bs; bt]
  registration:
    available, note  as above (note lists what could not be measured)
    template         the scan the template was cut from (its registration is the template:
                     left out of every pooled figure); scans [names]; pooled_scans (the others)
    closest_point_step  {mean, median, p95, max, count}: how far register's closest-point step
                     moved the TPS-warped template points (valid points of the pruned template),
                     pooled over the scans; closest_point_step_source ["stored" | "recomputed"]
    missing_share    {mean, max, min} over scans: share of pruned-template points not valid
    border_share     {mean, max, min}: share of full-template points on the scan's outer border
    hole_share       {mean, max, min}: share of full-template points over a hole (not valid,
                     not on the border)
    uniformity       {edge_cv_ratio, stretch_log_sd, flipped_share: each {mean, max, min}},
                     template_edge_cv, flipped (total count) — see per_scan
    ground_truth     null without DATA/gt; else {mean, median, p95, max, count, rms,
                     counted_share, worst_scan_mean}: true correspondence error over the
                     template points whose true correspondent lies on the scanned surface
    per_scan         {NAME: {missing_share, closest_point_step {mean, median, p95, max, count},
                     border_share, hole_share, uniformity {faces, edge_cv, template_edge_cv,
                     edge_cv_ratio (1 = as even as the template), stretch_log_sd (s.d. of
                     log edge-length ratios, global size removed), stretch_p5, stretch_p95,
                     flipped (faces whose normal opposes the template's after a rigid fit),
                     flipped_share}, ground_truth {…}}} (keys absent when not measurable)
"""
MODE_TOL = 1e-10  # modes with variance below this share of the total are numerically zero
CHUNK_ELEMENTS = 4_000_000  # float64 elements per d-space block (32 MB)
MAX_POINTS = 30_000  # specificity distances above this many points use a random subset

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


# ------------------------------------------------------------------------------- distances


def mean_point_distance(residuals, weights):
    """Mean per-point Euclidean distance of residual vectors.

    residuals: (r, 3p) differences in the paper layout; weights: (p,) per-point weights that
    sum to 1 (valid / number valid). Returns (r,).
    """
    R = np.asarray(residuals)
    p = R.shape[1] // 3
    sq = R[:, :p] ** 2
    sq += R[:, p:2 * p] ** 2
    sq += R[:, 2 * p:] ** 2
    np.sqrt(sq, out=sq)
    return sq @ weights


def _weights(valid):
    """(k, p) per-point weights valid / number valid of each row (zero rows stay zero)."""
    v = np.asarray(valid, np.float64)
    n = v.sum(1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def _residual_distances(alpha, Z, weights):
    """Mean point distances (r,) of the residuals alpha @ Z (alpha (r, k)), chunked in d-space."""
    out = np.empty(len(alpha))
    step = max(1, CHUNK_ELEMENTS // max(Z.shape[1], 1))
    for a in range(0, len(alpha), step):
        out[a:a + step] = mean_point_distance(alpha[a:a + step] @ Z, weights)
    return out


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
    W = _weights(np.ones((k, d // 3), bool) if valid is None else valid)
    errors = np.full((k, k - 1), np.nan)
    for i, f in enumerate(leave_one_out(G)):
        r = len(f["lam"])
        if r == 0:
            continue
        C = f["U"] * (f["b"] / np.sqrt(f["lam"]))    # (k−1, r): mode m's term of U Λ^-1/2 b
        V = np.cumsum(C, axis=1).T                    # (r, k−1): M = 1…r
        errors[i, :r] = scale * _residual_distances(_alpha(k, i, f["others"], V), Z, W[i])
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
    Ws = _weights(np.ones((k, Zs.shape[1] // 3), bool) if shape_valid is None else shape_valid)
    Wt = _weights(np.ones((k, Zt.shape[1] // 3), bool) if texture_valid is None else texture_valid)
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
        err_s[i, :mc] = _residual_distances(_alpha(k, i, fs["others"], Vs), Zs, Ws[i])
        alpha_t = _alpha(k, i, ft["others"], Vt)
        err_t[i, :mc] = texture_scale * _residual_distances(alpha_t, Zt, Wt[i])
    return {"shape": _summary(err_s) | {"errors": err_s},
            "texture": _summary(err_t) | {"errors": err_t}}


# ------------------------------------------------------------------------------ specificity


def point_groups(points, count):
    """Labels (p,) grouping points (p, dim) into about `count` spatial patches (a regular grid
    over their bounding box), for the lower bounds of the specificity search."""
    P = np.asarray(points, np.float64)
    p, dim = P.shape
    lo, hi = P.min(0), P.max(0)
    ext = np.maximum(hi - lo, 1e-9 * max(float((hi - lo).max()), 1e-12))
    # cells of equal size over the extent, ~count of them over the occupied part
    cell = (np.prod(ext) / max(count, 1)) ** (1.0 / dim)
    for _ in range(30):
        n = np.maximum(1, np.ceil(ext / cell)).astype(np.int64)
        cells = np.minimum(((P - lo) / cell).astype(np.int64), n - 1)
        key = np.ravel_multi_index(cells.T, n)
        labels, used = np.unique(key, return_inverse=True)[1].ravel(), len(np.unique(key))
        if used >= 0.7 * min(count, p) or cell < 1e-12:
            return labels
        cell *= (used / max(count, 1)) ** (1.0 / dim)  # a surface fills few cells: refine
    return labels


def _groups(positions, points, count):
    """Patch labels (m,) of the evaluated points: spatial when positions are known, else runs
    of consecutive points."""
    m = len(points)
    if positions is None:
        return (np.arange(m) * min(count, m)) // m
    return point_groups(np.asarray(positions, np.float64)[points], count)


def _patch_means(basis3, params, valid, lab):
    """Per-example patch means of the basis rows over the valid points (the lower bound's
    operators): F (k, r, 3g), q (k, 3g) the patch means of x_j − x̄, wg (k, g) patch weights."""
    import scipy.sparse as sp

    k, m = valid.shape
    r = basis3.shape[2]
    g = int(lab.max()) + 1
    flat = basis3.transpose(1, 0, 2).reshape(m, 3 * r)
    F = np.zeros((k, r, 3 * g))
    wg = np.zeros((k, g))
    for j in range(k):
        vj = valid[j].astype(np.float64)
        cnt = np.bincount(lab, weights=vj, minlength=g)
        avg = sp.csr_matrix((vj / np.maximum(cnt, 1)[lab], (lab, np.arange(m))), shape=(g, m))
        F[j] = (avg @ flat).reshape(g, 3, r).transpose(2, 1, 0).reshape(r, 3 * g)
        wg[j] = cnt / max(cnt.sum(), 1.0)
    q = np.einsum("jr,jrc->jc", params, F)
    return {"F": F, "q": q, "wg": wg, "g": g,
            "F_all": np.ascontiguousarray(F.transpose(1, 0, 2).reshape(r, k * 3 * g)),
            "q_all": q.ravel()}


COARSE_PATCHES, FINE_PATCHES = 128, 2048


def _space(modes, data, valid, points, positions=None, dtype=np.float32):
    """Precomputed arrays of one model part for the nearest-example search.

    modes: principal_modes(data); points: the (m,) evaluated point indices; positions: optional
    (p, dim) point positions (mean shape vertices, texel coordinates) for spatial patches;
    dtype: of the exact d-space distances (float32 halves their cost at ~1e-7 relative error).
    """
    k, d = data.shape
    p = d // 3
    r = modes["basis"].shape[1]
    m = len(points)
    cols = np.concatenate([points, points + p, points + 2 * p])
    basis3 = modes["basis"][cols].reshape(3, m, r)
    valid = np.ones((k, p), bool) if valid is None else np.asarray(valid, bool)
    W = _weights(valid[:, points])                                    # (k, m)
    # exact mean squared point distance of sample b to example j: (b − p_j)ᵀ K_j (b − p_j)
    basis_t = np.ascontiguousarray(basis3.reshape(3 * m, r).T)
    K = np.stack([(basis_t * np.tile(W[j], 3)) @ basis_t.T for j in range(k)])
    P = modes["params"]
    levels = [_patch_means(basis3, P, valid[:, points], _groups(positions, points, n))
              for n in (COARSE_PATCHES, FINE_PATCHES)]
    return {"basis_t": basis_t.astype(dtype), "examples": (P @ basis_t).astype(dtype),
            "params": P, "W": W.astype(dtype), "K": K,
            "KP": np.einsum("jrs,js->jr", K, P), "PKP": np.einsum("jr,jr->j", P,
                                                                    np.einsum("jrs,js->jr", K, P)),
            "coarse": levels[0], "fine": levels[1], "m": m}


def _rms(S, B):
    """(c, k) exact root-mean-square point distances of samples B (c, r) to every example."""
    k, r, _ = S["K"].shape
    BK = (B @ S["K"].transpose(1, 0, 2).reshape(r, k * r)).reshape(len(B), k, r)
    sq = (BK * B[:, None, :]).sum(2) - 2 * B @ S["KP"].T + S["PKP"]
    return np.sqrt(np.maximum(sq, 0.0))


def _bounds(L, B, ns=None, js=None):
    """Lower bounds of mean point distances from patch means (level L of _space): for every
    sample × example (c, k), or for the pairs (ns, js) only."""
    g = L["g"]

    def norms(T, j):
        sq = T[:, :g] ** 2 + T[:, g:2 * g] ** 2 + T[:, 2 * g:] ** 2
        return np.sqrt(sq) @ L["wg"][j]

    k = len(L["F"])
    used = np.flatnonzero(np.any(B != 0, axis=0))
    u = int(used[-1]) + 1 if used.size else 0  # modes beyond u carry no weight in any sample
    B = B[:, :u]
    if ns is None:
        T = (B @ L["F_all"][:u] - L["q_all"]).reshape(len(B), k, 3, g)
        sq = T[:, :, 0] ** 2 + T[:, :, 1] ** 2 + T[:, :, 2] ** 2
        return np.einsum("ckg,kg->ck", np.sqrt(sq), L["wg"])
    out = np.empty(len(ns))
    for j in np.unique(js):
        rows = np.flatnonzero(js == j)
        out[rows] = norms(B[ns[rows]] @ L["F"][j][:u] - L["q"][j], j)
    return out


def _exact(S, vecs, ns, js):
    """Exact mean point distances (len(ns),) of samples vecs[ns] to examples js.

    vecs: (c, 3m) the samples minus the mean at the evaluated points (dtype of S)."""
    out = np.empty(len(ns))
    step = max(1, CHUNK_ELEMENTS // max(3 * S["m"], 1))
    order = np.argsort(js, kind="stable")
    bounds = np.r_[0, np.flatnonzero(np.diff(js[order])) + 1, len(js)]
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        j = js[order[lo]]
        for a in range(lo, hi, step):
            sel = order[a:min(a + step, hi)]
            out[sel] = mean_point_distance(vecs[ns[sel]] - S["examples"][j], S["W"][j])
    return out


def _nearest(spaces, weights, coeffs, vecs):
    """Exact nearest training example of each sample under Σ_parts weight·distance.

    spaces: list of _space; weights: per-part factors; coeffs: per-part (c, r) sample
    coefficients, vecs: per-part (c, 3m) the same samples at the evaluated points (minus the
    mean). The first candidate is the nearest by RMS distance (cheap, exact); every
    other example is ruled out by a coarse patch bound, else by a fine one (a lower bound at
    or above the first candidate's distance cannot win), else evaluated.
    Returns per-part distances (n_parts, c) to the nearest example and the number of exact
    evaluations.
    """
    c = len(coeffs[0])
    ar = np.arange(c)
    w = np.asarray(weights, np.float64)

    def exact(ns, js):
        parts = np.array([_exact(S, V, ns, js) for S, V in zip(spaces, vecs)])
        return w @ parts, parts

    first = np.argmin(sum(wi * _rms(S, B) for S, wi, B in zip(spaces, w, coeffs)), axis=1)
    best, best_parts = exact(ar, first)
    evaluated = c
    coarse = sum(wi * _bounds(S["coarse"], B) for S, wi, B in zip(spaces, w, coeffs))
    coarse[ar, first] = np.inf
    ns, js = np.nonzero(coarse < best[:, None])
    if ns.size:
        fine = sum(wi * _bounds(S["fine"], B, ns, js) for S, wi, B in zip(spaces, w, coeffs))
        keep = fine < best[ns]
        ns, js = ns[keep], js[keep]
        if ns.size:  # one round for every survivor: few enough, and far fewer calls
            total, parts = exact(ns, js)
            evaluated += ns.size
            order = np.lexsort((total, ns))
            first_of = order[np.r_[True, np.diff(ns[order]) != 0]]
            rows = ns[first_of]
            better = total[first_of] < best[rows]
            best[rows[better]] = total[first_of][better]
            best_parts[:, rows[better]] = parts[:, first_of[better]]
    return best_parts, evaluated


def _evaluation_points(p, max_points, rng):
    if max_points is None or p <= max_points:
        return np.arange(p)
    return np.sort(rng.choice(p, int(max_points), replace=False))


def _draws(samples, modes, seed):
    return np.random.default_rng(seed).standard_normal((samples, modes))


def specificity(data, valid=None, samples=1000, seed=0, scale=1.0, max_points=MAX_POINTS,
                positions=None, chunk=100, dtype=np.float32):
    """Specificity S(M), M = 1…k−1: distance from random model instances to the nearest
    training example.

    data: (k, 3p) completed training vectors; valid: (k, p) bool or None. The model is
    principal_modes(data) (its first modes are the pipeline's model). Draw n for M modes is
    x̄ + Σ_{m≤M} z_nm √λm φm with z = default_rng(seed).standard_normal((samples, r)); its
    distance to training example j is the mean per-point distance over j's valid points (× scale);
    the minimum over j is found exactly (see the module docstring). max_points: above this many
    points, distances use a fixed random subset of that many (seeded by `seed`); positions:
    optional (p, dim) point positions (mean shape vertices, texel coordinates) that make the
    search's patches spatial (faster, same result); dtype: of the d-space distance
    evaluations (float64 for bit-level checks).

    Returns dict: mean (k−1,), se (k−1,) standard error over the samples, distances
    (samples, k−1), points (the number of points evaluated), evaluated (exact distance
    evaluations done, ≥ samples·(k−1)); NaN beyond the model's modes.
    """
    X = np.asarray(data, np.float64)
    k, d = X.shape
    modes = principal_modes(X)
    r = len(modes["variance"])
    rng = np.random.default_rng([seed, 1])
    pts = _evaluation_points(d // 3, max_points, rng)
    S = _space(modes, X, valid, pts, positions, dtype)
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
            parts, n = _nearest([S], [1.0], [B], [V])
            dist[a:a + c, M - 1] = scale * parts[0]
            evaluated += n
    return _summary(dist) | {"distances": dist, "points": len(pts), "evaluated": evaluated}


def combined_modes(shape_modes, texture_modes, shape_weight, shape_count, texture_count):
    """The combined model of full-data principal modes: PCA of [r·bs; bt] over the first
    shape_count / texture_count modes (as model.npz builds it).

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
                         texture_positions=None, chunk=100, dtype=np.float32):
    """Specificity of the combined model, M = 1…rc.

    Samples c = z·√λc on the first M combined modes (z as in specificity) give b = Φc c, shape
    s̄ + Φs bs/r and texture t̄ + Φt bt. The nearest training face minimises r·Ds + Dt — the
    shape distance (mm) put into texture units by the model's own shape weight r, the weighting
    the combined model is built with — and both parts of that face's distance are reported.
    Other arguments as for specificity.

    Returns dict: shape {mean, se, distances (samples, k−1)} mm, texture {…} grey levels,
    points {shape, texture}, evaluated.
    """
    Xs = np.asarray(shape_data, np.float64)
    Xt = np.asarray(texture_data, np.float64)
    k = len(Xs)
    ms_modes, mt_modes = principal_modes(Xs), principal_modes(Xt)
    comb = combined_modes(ms_modes, mt_modes, shape_weight, shape_modes, texture_modes)
    ms, mt = comb["ms"], comb["mt"]
    rs, rt, rc = len(ms_modes["variance"]), len(mt_modes["variance"]), len(comb["variance"])
    rng = np.random.default_rng([seed, 1])
    Ss = _space(ms_modes, Xs, shape_valid, _evaluation_points(Xs.shape[1] // 3, max_points, rng),
                shape_positions, dtype)
    St = _space(mt_modes, Xt, texture_valid, _evaluation_points(Xt.shape[1] // 3, max_points, rng),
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
            parts, n = _nearest([Ss, St], [r, 1.0], [Bs, Bt], [Vs, Vt])
            dist_s[a:a + c, M - 1] = parts[0]
            dist_t[a:a + c, M - 1] = texture_scale * parts[1]
            evaluated += n
    return {"shape": _summary(dist_s) | {"distances": dist_s},
            "texture": _summary(dist_t) | {"distances": dist_t},
            "points": {"shape": Ss["m"], "texture": St["m"]}, "evaluated": evaluated}


# ------------------------------------------------------------------- model report (JSON-ready)


def _list(x):
    """A JSON-ready list: floats, NaN as None (nested for 2-D)."""
    a = np.asarray(x, np.float64)
    if a.ndim > 1:
        return [_list(row) for row in a]
    return [None if not np.isfinite(v) else float(v) for v in a]


def _pad(x, n):
    a = np.full(n, np.nan)
    a[:min(n, len(x))] = np.asarray(x, np.float64)[:n]
    return a


def empty_part(note):
    """The JSON block of a model part that cannot be evaluated (lists empty, `note` says why)."""
    return {"available": False, "note": note, "modes": [], "variance": [], "compactness": [],
            "compactness_share": [], "generalization": {"mean": [], "se": []},
            "specificity": {"mean": [], "se": []}}


def part_report(data, valid=None, *, scale=1.0, units=("mm", "mm²"), model_modes=None,
                samples=1000, seed=0, max_points=MAX_POINTS, positions=None):
    """Every model measure of one part (shape or texture) as a JSON-ready dict.

    data: (k, 3p) completed training vectors (training_data); valid (k, p); scale and units:
    the distance factor and (distance, variance) unit names; model_modes: the modes the
    pipeline's model keeps (reported). Lists are indexed by M = 1…k−1 (see LAYOUT).
    """
    X = np.asarray(data, np.float64)
    k = len(X)
    modes = principal_modes(X)
    c, share = compactness(modes["variance"], modes["total_variance"])
    gen = generalization(X, valid, scale)
    spe = specificity(X, valid, samples, seed, scale, max_points, positions=positions)
    n = k - 1
    return {
        "available": True, "note": None,
        "units": {"distance": units[0], "variance": units[1]},
        "examples": k, "points": X.shape[1] // 3,
        "model_modes": None if model_modes is None else int(model_modes),
        "modes": list(range(1, n + 1)),
        "variance": _list(_pad(modes["variance"], n)),
        "total_variance": modes["total_variance"],
        "compactness": _list(_pad(c, n)),
        "compactness_share": _list(_pad(share, n)),
        "modes_90": modes_for_share(share, 0.9),
        "generalization": {"mean": _list(gen["mean"]), "se": _list(gen["se"]),
                           "per_example": _list(gen["errors"])},
        "specificity": {"mean": _list(spe["mean"]), "se": _list(spe["se"]), "samples": samples,
                        "seed": seed, "points": spe["points"]},
    }


def combined_report(shape_data, texture_data, shape_weight, shape_modes, texture_modes,
                    shape_valid=None, texture_valid=None, *, model_modes=None, samples=1000,
                    seed=0, max_points=MAX_POINTS, shape_positions=None, texture_positions=None):
    """Every measure of the combined model as a JSON-ready dict; generalization and
    specificity entries are [shape (mm), texture (grey levels)] pairs."""
    Xs = np.asarray(shape_data, np.float64)
    Xt = np.asarray(texture_data, np.float64)
    k = len(Xs)
    n = k - 1
    comb = combined_modes(principal_modes(Xs), principal_modes(Xt), shape_weight, shape_modes,
                          texture_modes)
    c, share = compactness(comb["variance"], comb["total_variance"])
    gen = combined_generalization(Xs, Xt, shape_weight, shape_modes, texture_modes, shape_valid,
                                  texture_valid)
    spe = combined_specificity(Xs, Xt, shape_weight, shape_modes, texture_modes, shape_valid,
                               texture_valid, samples, seed, max_points=max_points,
                               shape_positions=shape_positions,
                               texture_positions=texture_positions)

    def pairs(block, key):  # [shape, texture] per M; null where the M-mode model is undefined
        rows = _list(np.stack([block["shape"][key], block["texture"][key]], 1))
        return [None if row == [None, None] else row for row in rows]

    return {
        "available": True, "note": None,
        "units": {"distance": ["mm", "grey levels"], "variance": "(sRGB value)² of b = [r·bs; bt]"},
        "columns": ["shape", "texture"],
        "examples": k, "shape_weight": float(shape_weight),
        "shape_modes": comb["ms"], "texture_modes": comb["mt"],
        "model_modes": None if model_modes is None else int(model_modes),
        "modes": list(range(1, n + 1)),
        "variance": _list(_pad(comb["variance"], n)),
        "total_variance": comb["total_variance"],
        "compactness": _list(_pad(c, n)),
        "compactness_share": _list(_pad(share, n)),
        "modes_90": modes_for_share(share, 0.9),
        "generalization": {"mean": pairs(gen, "mean"), "se": pairs(gen, "se")},
        "specificity": {"mean": pairs(spe, "mean"), "se": pairs(spe, "se"), "samples": samples,
                        "seed": seed, "points": spe["points"]},
    }


# ------------------------------------------------------------------------ registration


def recompute_closest_point_step(template_vertices, template_landmarks, scan_vertices, scan_faces,
                                 scan_landmarks):
    """How far register's closest-point step moved each TPS-warped template point (p,) mm.

    template_vertices (p, 3), landmarks (9, 3) each; scan_vertices (n, 3), scan_faces (m, 3):
    the cleaned scan. Repeats register's warp and projection (for builds whose registrations
    do not store `moved`).
    """
    from facecli.geometry.closest import closest_points
    from facecli.geometry.tps import tps_apply, tps_fit

    warped = tps_apply(tps_fit(template_landmarks, scan_landmarks), template_vertices)
    return closest_points(scan_vertices, scan_faces, warped)[0]


def distribution(values):
    """{mean, median, p95, max, count} of a 1-D sample (None for an empty one)."""
    v = np.asarray(values, np.float64).ravel()
    if v.size == 0:
        return {"mean": None, "median": None, "p95": None, "max": None, "count": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)),
            "p95": float(np.percentile(v, 95)), "max": float(v.max()), "count": int(v.size)}


def mesh_uniformity(template_vertices, vertices, faces, valid=None):
    """How evenly a registration distributes the template's points, relative to the template.

    template_vertices, vertices (n, 3) in any frames; faces (m, 3); valid (n,) bool: only faces
    with three valid corners count. Returns dict: edge_cv (coefficient of variation of edge
    lengths), template_edge_cv, edge_cv_ratio (1 = as even as the template), stretch_log_sd
    (s.d. of log(edge length / template edge length), global size removed), stretch_p5 and
    stretch_p95 (those ratios over their median), flipped (faces whose normal opposes the
    template's after a rigid fit of the registration onto the template), flipped_share, faces.
    """
    from facecli.geometry.meshops import edge_lengths, face_normals
    from facecli.geometry.procrustes import rigid_fit

    T = np.asarray(template_vertices, np.float64)
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    ok = np.ones(len(V), bool) if valid is None else np.asarray(valid, bool)
    F = F[ok[F].all(1)]
    if len(F) == 0:
        return {"faces": 0, "edge_cv": None, "template_edge_cv": None, "edge_cv_ratio": None,
                "stretch_log_sd": None, "stretch_p5": None, "stretch_p95": None, "flipped": 0,
                "flipped_share": None}
    lt, lr = edge_lengths(T, F).ravel(), edge_lengths(V, F).ravel()
    cv_t, cv_r = float(lt.std() / lt.mean()), float(lr.std() / lr.mean())
    good = (lt > 0) & (lr > 0)
    logs = np.log(lr[good] / lt[good])
    logs -= np.median(logs)
    R, s, t = rigid_fit(V[ok], T[ok])
    nr = face_normals(V @ R.T, F)
    nt = face_normals(T, F)
    flipped = int(((nr * nt).sum(1) < 0).sum())
    return {"faces": int(len(F)), "edge_cv": cv_r, "template_edge_cv": cv_t,
            "edge_cv_ratio": cv_r / cv_t if cv_t > 0 else None,
            "stretch_log_sd": float(logs.std()),
            "stretch_p5": float(np.exp(np.percentile(logs, 5))),
            "stretch_p95": float(np.exp(np.percentile(logs, 95))),
            "flipped": flipped, "flipped_share": flipped / len(F)}


def registration_report(template_vertices, faces, scans, template_name=None):
    """Registration measures of a build, as a JSON-ready dict.

    template_vertices (n, 3), faces (m, 3): the pruned template. scans: {NAME: dict} with
    vertices (n, 3) the registration (pruned), valid (n,) bool, and optionally moved (n,) mm the
    closest-point step of the pruned template's points, full_valid / full_border (N,) bool
    the flags of the registration against the full template, gt_error (n,) mm and gt_counted
    (n,) bool the true correspondence error. template_name: the scan the template was cut
    from (excluded from pooled figures: its registration is the template itself).
    Layout: see LAYOUT.
    """
    names = list(scans)
    pooled = [n for n in names if n != template_name]
    per_scan = {}
    for n in names:
        s = scans[n]
        valid = np.asarray(s["valid"], bool)
        e = {"missing_share": float((~valid).mean())}
        if s.get("moved") is not None:
            e["closest_point_step"] = distribution(np.asarray(s["moved"])[valid])
        if s.get("full_valid") is not None:
            fv, fb = np.asarray(s["full_valid"], bool), np.asarray(s["full_border"], bool)
            e["border_share"] = float(fb.mean())
            e["hole_share"] = float((~fv & ~fb).mean())
        e["uniformity"] = mesh_uniformity(template_vertices, s["vertices"], faces, valid)
        if s.get("gt_error") is not None:
            err = np.asarray(s["gt_error"])[np.asarray(s["gt_counted"], bool)]
            e["ground_truth"] = distribution(err) | {
                "rms": float(np.sqrt((err ** 2).mean())) if err.size else None,
                "counted_share": float(np.mean(s["gt_counted"]))}
        per_scan[n] = e

    def pooled_values(key, sub=None):
        vals = [per_scan[n][key] if sub is None else per_scan[n][key][sub]
                for n in pooled if key in per_scan[n]]
        return [v for v in vals if v is not None]

    def spread(vals):
        return None if not vals else {"mean": float(np.mean(vals)), "max": float(np.max(vals)),
                                      "min": float(np.min(vals))}

    out = {"available": True, "note": None, "template": template_name, "scans": names,
           "pooled_scans": len(pooled)}
    moved = [np.asarray(scans[n]["moved"])[np.asarray(scans[n]["valid"], bool)]
             for n in pooled if scans[n].get("moved") is not None]
    out["closest_point_step"] = distribution(np.concatenate(moved)) if moved else None
    out["missing_share"] = spread(pooled_values("missing_share"))
    out["border_share"] = spread(pooled_values("border_share"))
    out["hole_share"] = spread(pooled_values("hole_share"))
    out["uniformity"] = {key: spread(pooled_values("uniformity", key)) for key in
                         ("edge_cv_ratio", "stretch_log_sd", "flipped_share")}
    out["uniformity"]["template_edge_cv"] = (
        per_scan[names[0]]["uniformity"]["template_edge_cv"] if names else None)
    out["uniformity"]["flipped"] = int(sum(pooled_values("uniformity", "flipped")))
    gt = [(np.asarray(scans[n]["gt_error"]), np.asarray(scans[n]["gt_counted"], bool))
          for n in pooled if scans[n].get("gt_error") is not None]
    if gt:
        err = np.concatenate([e[c] for e, c in gt])
        out["ground_truth"] = distribution(err) | {
            "rms": float(np.sqrt((err ** 2).mean())) if err.size else None,
            "counted_share": float(np.mean(np.concatenate([c for _, c in gt]))),
            "worst_scan_mean": max((per_scan[n]["ground_truth"]["mean"] or 0.0)
                                   for n in pooled if "ground_truth" in per_scan[n])}
    else:
        out["ground_truth"] = None
    out["per_scan"] = per_scan
    return out


def empty_registration(note):
    """The registration block when the build holds no registrations (`note` says why)."""
    return {"available": False, "note": note, "template": None, "scans": [], "per_scan": {},
            "closest_point_step": None, "ground_truth": None}
