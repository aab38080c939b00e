"""Mean per-point distances and the exact, bounded nearest-training-example search behind
specificity.

Vectors use the paper's layout of three blocks of p points (x block, y block, z block; r, g, b
for texture). A distance between two vectors is the mean per-point Euclidean distance over the
valid points of the reference vector (Styner et al. 2003): `mean_point_distance` with the
per-point weights of `point_weights`.

The search (`search_space`, `nearest`) finds the nearest of k training examples to each random
model instance exactly — with respect to the very distance that is reported — without
computing all k distances in d-space: the candidate nearest by RMS distance (exact and cheap in
k-space: an r × r quadratic form per example) is evaluated first; every other example is then
ruled out by a lower bound from patch means — for points grouped into spatial patches, the mean
of the norms over a patch is at least the norm of the mean difference, tight for smooth
difference fields and cheap in k-space — at a coarse (128 patches) and then a fine (2 048
patches) level, and only the survivors are evaluated in full (about 1.1 evaluations per sample
for shape, 3 for the noisier textures). Plain functions on arrays: no printing, no files.
"""

import numpy as np

CHUNK_ELEMENTS = 4_000_000  # float64 elements per d-space block (32 MB)
COARSE_PATCHES, FINE_PATCHES = 128, 2048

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


def point_weights(valid):
    """(k, p) per-point weights valid / number valid of each row (zero rows stay zero)."""
    v = np.asarray(valid, np.float64)
    n = v.sum(1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def residual_distances(alpha, Z, weights):
    """Mean point distances (r,) of the residuals alpha @ Z (alpha (r, k)), chunked in d-space."""
    out = np.empty(len(alpha))
    step = max(1, CHUNK_ELEMENTS // max(Z.shape[1], 1))
    for a in range(0, len(alpha), step):
        out[a:a + step] = mean_point_distance(alpha[a:a + step] @ Z, weights)
    return out


# ----------------------------------------------------------------------- nearest-example search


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


def search_space(modes, data, valid, points, positions=None, dtype=np.float32):
    """Precomputed arrays of one model part for the nearest-example search.

    modes: {basis (d, r), params (k, r)} of the part's principal modes (measures.principal_modes
    of data (k, d)); valid: (k, p) bool or None; points: the (m,) evaluated point indices;
    positions: optional (p, dim) point positions (mean shape vertices, texel coordinates) for
    spatial patches; dtype: of the exact d-space distances (float32 halves their cost at ~1e-7
    relative error). Returns a dict of arrays for nearest.
    """
    k, d = data.shape
    p = d // 3
    r = modes["basis"].shape[1]
    m = len(points)
    cols = np.concatenate([points, points + p, points + 2 * p])
    basis3 = modes["basis"][cols].reshape(3, m, r)
    valid = np.ones((k, p), bool) if valid is None else np.asarray(valid, bool)
    W = point_weights(valid[:, points])                               # (k, m)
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
    """Lower bounds of mean point distances from patch means (level L of search_space): for every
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


def nearest(spaces, weights, coeffs, vecs):
    """Exact nearest training example of each sample under Σ_parts weight·distance.

    spaces: list of search_space results; weights: per-part factors; coeffs: per-part (c, r) sample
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


def evaluation_points(p, max_points, rng):
    """The (m,) sorted point indices distances are evaluated on: all p points, or a random
    subset of max_points of them (drawn from rng) when there are more."""
    if max_points is None or p <= max_points:
        return np.arange(p)
    return np.sort(rng.choice(p, int(max_points), replace=False))


