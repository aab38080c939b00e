"""Mean per-point distances and the exact, bounded nearest-training-example search behind
specificity.

Vectors use the paper's layout of three blocks of p points (x block, y block, z block; r, g, b
for texture). A distance between two vectors is the mean per-point Euclidean distance over the
valid points of the reference vector (Styner et al. 2003): `mean_point_distance` with the
per-point weights of `point_weights`.

The search (`SearchPart`, `nearest`) finds the nearest of k training examples to each random
model instance exactly — with respect to the very distance that is reported — without
computing all k distances: the candidate nearest by RMS distance over all evaluated points
(exact and cheap in k-space, from the k × k Gram matrix of the evaluated columns) is evaluated
first; every other example j is then ruled out by a lower bound from patch sums — for the
points of a spatial patch valid in j, the sum of the difference norms is at least the norm of
the summed differences, and that sum is the sample's sum over the whole patch minus its part
at j's missing points, itself at most (j's missing points in the patch) × (the sample's largest
norm in the patch) — at a coarse (128 patches) and then a fine (2 048 patches) level, and only
the survivors are evaluated in full. Everything kept per example is O(patches) (the patch sums
of its own data, its missing counts); the examples' data at the evaluated points stay in a
disk-backed array and are read one example at a time, so memory does not grow with k beyond
k × patches. Plain functions on arrays: no printing, no files.
"""

import numpy as np

COARSE_PATCHES, FINE_PATCHES = 128, 2048


def _chunk():
    """Elements of one temporary block: facecli.outofcore.block_bytes() as float64 (4 M by
    default)."""
    from facecli.outofcore import block_bytes

    return block_bytes() // 8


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


def evaluation_points(p, max_points, rng):
    """The (m,) sorted point indices distances are evaluated on: all p points, or a random
    subset of max_points of them (drawn from rng) when there are more."""
    if max_points is None or p <= max_points:
        return np.arange(p)
    return np.sort(rng.choice(p, int(max_points), replace=False))


# ----------------------------------------------------------------------- nearest-example search


class _Level:
    """Patch operators of one level: points sorted by patch (order, starts), per-example patch
    sums of the example's own valid data E (k, 3, g), missing counts miss (k, g); the points
    some example misses, sorted by patch (q_order, q_starts, q_patch), for the samples'
    largest norms; DA (R, 3, g) the patch sums of the sampled directions (set_directions)."""

    def __init__(self, labels, k, dtype, ever_missing):
        self.order = np.argsort(labels, kind="stable")
        lab = labels[self.order]
        self.starts = np.r_[0, np.flatnonzero(np.diff(lab)) + 1]
        self.g = len(self.starts)
        self.E = np.zeros((k, 3, self.g), dtype)
        self.miss = np.zeros((k, self.g), dtype)
        patch = np.empty(len(labels), np.int64)
        patch[self.order] = np.cumsum(np.r_[0, np.diff(lab) != 0])  # 0…g−1 by sorted label
        q = np.flatnonzero(ever_missing)
        self.q_order = q[np.argsort(patch[q], kind="stable")]
        qp = patch[self.q_order]
        self.q_starts = np.r_[0, np.flatnonzero(np.diff(qp)) + 1].astype(np.int64)
        self.q_patch = qp[self.q_starts] if qp.size else np.zeros(0, np.int64)
        self.DA = None

    def add(self, j, x, valid):
        """Example j's terms from its data x (3m,) and valid points (m,)."""
        x = x.reshape(3, -1) * valid
        self.E[j] = np.add.reduceat(x[:, self.order], self.starts, axis=1)
        self.miss[j] = np.add.reduceat(~valid[self.order], self.starts)

    def sums(self, rows):
        """Patch sums (n, 3, g) of rows (n, 3m)."""
        return np.add.reduceat(rows.reshape(len(rows), 3, -1)[:, :, self.order], self.starts,
                               axis=2)

    def sample_terms(self, C, V):
        """Patch sums S (c, 3, g) and largest point norms X (c, g) over the points some
        example misses (0 elsewhere) of samples V (c, 3m) = C DA[:M] (C (c, M))."""
        c, M = C.shape
        S = (C @ self.DA[:M].reshape(M, -1)).reshape(c, 3, self.g)
        X = np.zeros((c, self.g))
        if self.q_order.size:
            m = V.shape[1] // 3
            sq = V[:, :m] ** 2
            sq += V[:, m:2 * m] ** 2
            sq += V[:, 2 * m:] ** 2
            X[:, self.q_patch] = np.sqrt(np.maximum.reduceat(sq[:, self.q_order], self.q_starts,
                                                             axis=1))
        return S, X


class SearchPart:
    """One model part's arrays for the nearest-example search.

    examples: (k, 3m) array-like of the examples' centred data x_j − x̄ at the evaluated points
    (a disk-backed np.memmap is read one row at a time); valid: (k, m) bool; gram: (k, k) the
    Gram matrix of those rows; positions: optional (m, dim) point positions for spatial patches
    (else runs of consecutive points); dtype: of the exact distances (float32 halves their cost
    at ~1e-7 relative error).
    """

    def __init__(self, examples, valid, gram, positions=None, dtype=np.float32):
        from facecli.outofcore import release

        self.examples, self.dtype = examples, np.dtype(dtype)
        self.valid = np.asarray(valid, bool)
        self.k, self.m = self.valid.shape
        self.count = self.valid.sum(1).astype(np.float64)           # n_j
        self.gram = np.asarray(gram, np.float64)
        pts = np.arange(self.m)
        pos = None if positions is None else np.asarray(positions, np.float64)
        ever = ~self.valid.all(0)
        self.levels = [_Level(_groups(pos, pts, n), self.k, self.dtype, ever)
                       for n in (COARSE_PATCHES, FINE_PATCHES)]
        for j in range(self.k):
            x = self.row(j)
            for L in self.levels:
                L.add(j, x, self.valid[j])
            if j % 32 == 31:
                release(examples)
        release(examples)

    def set_directions(self, D):
        """Patch sums of the sampled directions D (R, 3m) (disk-backed: read by runs)."""
        from facecli.outofcore import release

        step = max(1, _chunk() // max(3 * self.m, 1))
        for L in self.levels:
            L.DA = np.concatenate([L.sums(np.asarray(D[a:a + step], np.float64))
                                   for a in range(0, len(D), step)]) if len(D) else \
                np.zeros((0, 3, L.g))
            release(D)

    def row(self, j):
        """Example j's data at the evaluated points (3m,) in the search's dtype."""
        return np.asarray(self.examples[j], self.dtype)

    def weights(self, j):
        return (self.valid[j] / max(self.count[j], 1.0)).astype(self.dtype)

    def rms(self, beta):
        """(c, k) RMS distances over all evaluated points (the first candidate's criterion) of
        samples β Z (β (c, k) coefficients of the example rows)."""
        BG = beta @ self.gram
        sq = (BG * beta).sum(1)[:, None] - 2 * BG + np.diag(self.gram)
        return np.sqrt(np.maximum(sq, 0.0) / max(self.m, 1))

    def bounds(self, level, terms, ns, js):
        """Lower bounds (len(ns),) of the distances of samples ns to examples js from the
        patch terms of level `level` (sample_terms of the samples)."""
        L, (S, X) = self.levels[level], terms
        out = np.empty(len(ns))
        step = max(1, _chunk() // (3 * L.g))
        for a in range(0, len(ns), step):
            n, j = ns[a:a + step], js[a:a + step]
            T = np.sqrt(((S[n] - L.E[j]) ** 2).sum(1)) - L.miss[j] * X[n]
            out[a:a + step] = np.maximum(T, 0).sum(1) / np.maximum(self.count[j], 1.0)
        return out

    def all_bounds(self, level, terms):
        """(c, k) lower bounds of every sample × example at level `level`."""
        L, (S, X) = self.levels[level], terms
        c = len(S)
        out = np.empty((c, self.k))
        step = max(1, _chunk() // max(3 * L.g * c, 1))
        for a in range(0, self.k, step):
            E, miss = L.E[a:a + step], L.miss[a:a + step]
            T = np.sqrt(((S[:, None] - E[None]) ** 2).sum(2)) - miss[None] * X[:, None]
            out[:, a:a + step] = np.maximum(T, 0).sum(2) / np.maximum(self.count[a:a + step], 1.0)
        return out

    def exact(self, V, ns, js):
        """Exact mean point distances (len(ns),) of samples V[ns] (V (c, 3m): samples minus
        the mean at the evaluated points) to examples js."""
        from facecli.outofcore import release

        out = np.empty(len(ns))
        order = np.argsort(js, kind="stable")
        cuts = np.r_[0, np.flatnonzero(np.diff(js[order])) + 1, len(js)]
        step = max(1, _chunk() // max(3 * self.m, 1))
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            j = js[order[lo]]
            x, w = self.row(j), self.weights(j)
            for a in range(lo, hi, step):
                sel = order[a:min(a + step, hi)]
                out[sel] = mean_point_distance(V[ns[sel]] - x, w)
        release(self.examples)
        return out


def nearest(parts, weights, coeffs, betas, vecs):
    """Exact nearest training example of each sample under Σ_parts weight·distance.

    parts: list of SearchPart (set_directions D done); weights: per-part factors; coeffs:
    (c, M) the samples' coefficients of the first M directions; betas: per-part (c, k) the
    samples as combinations of the example rows (sample − mean = β Z); vecs: per-part (c, 3m)
    the samples at the evaluated points (minus the mean): V = coeffs D[:M]. The first candidate is the nearest by
    RMS distance (cheap, exact); every other example is ruled out by a coarse patch bound,
    else by a fine one (a lower bound at or above the first candidate's distance cannot win),
    else evaluated. Returns per-part distances (n_parts, c) to the nearest example and the
    number of exact evaluations.
    """
    c = len(betas[0])
    ar = np.arange(c)
    w = np.asarray(weights, np.float64)
    slack = 1 - max(1e-12 if S.dtype == np.float64 else 1e-5 for S in parts)  # rounding

    def exact(ns, js):
        d = np.array([S.exact(V, ns, js) for S, V in zip(parts, vecs)])
        return w @ d, d

    first = np.argmin(sum(wi * S.rms(b) for S, wi, b in zip(parts, w, betas)), axis=1)
    best, best_parts = exact(ar, first)
    evaluated = c
    terms = [[L.sample_terms(coeffs, V) for L in S.levels] for S, V in zip(parts, vecs)]
    coarse = sum(wi * S.all_bounds(0, t[0]) for S, wi, t in zip(parts, w, terms))
    coarse[ar, first] = np.inf
    ns, js = np.nonzero(coarse * slack < best[:, None])
    if ns.size:
        fine = sum(wi * S.bounds(1, t[1], ns, js) for S, wi, t in zip(parts, w, terms))
        keep = fine * slack < best[ns]
        ns, js = ns[keep], js[keep]
        if ns.size:  # one round for every survivor: few enough, and far fewer calls
            total, d = exact(ns, js)
            evaluated += ns.size
            order = np.lexsort((total, ns))
            first_of = order[np.r_[True, np.diff(ns[order]) != 0]]
            rows = ns[first_of]
            better = total[first_of] < best[rows]
            best[rows[better]] = total[first_of][better]
            best_parts[:, rows[better]] = d[:, first_of[better]]
    return best_parts, evaluated
