"""Principal component analysis through the k × k Gram matrix (never a d × d covariance), the
least-squares fit of a model to the observed entries of an example, and the per-channel
gain/offset fit of the texture 1-D Procrustes."""

import numpy as np

from facecli.outofcore import ArrayColumns, block_bytes


def pca(data, variance_fraction=0.98, missing=None, em_iterations=100, tol=1e-2):
    """PCA of k examples (rows of `data`, (k, d)).

    Keeps the fewest modes whose variances sum to at least `variance_fraction` of the total
    (never more than k − 1). Variances are sample variances (÷ (k − 1)).
    missing: optional (k, d) bool of entries that are missing data. They are imputed by EM-style
    iterations, starting from the values given: PCA, then each example's parameters fitted to
    its observed entries only, then its missing entries set from that fit, until no entry
    changes by more than `tol` (data units) or after `em_iterations`. When the model keeps
    k − 1 modes, it fits every example exactly and the missing entries keep their start values.
    Returns dict: mean (d,), basis (d, m) orthonormal columns, variance (m,) descending,
    params (k, m) = basisᵀ (x − mean), total_variance, the imputed data (k, d).

    The in-memory case of pca_columns (which see), on one array.
    """
    X = np.array(data, np.float64)
    store = ArrayColumns(X)
    miss = None if missing is None else ArrayColumns(np.asarray(missing, bool))
    p = pca_columns(store, miss, variance_fraction, em_iterations, tol)
    basis = np.concatenate([B for _, B in basis_blocks(store, p["mean"], p["coef"])])
    return {"mean": p["mean"], "basis": basis, "variance": p["variance"], "params": p["params"],
            "total_variance": p["total_variance"], "data": X}


def pca_columns(store, missing=None, variance_fraction=0.98, em_iterations=100, tol=1e-2):
    """pca() of a (k, d) matrix swept by column blocks, never held whole.

    store: a facecli.outofcore ColumnStore or ArrayColumns (k, n_blocks, read(b) -> (k, db),
    write(b, block)); missing: the same over a bool matrix, or None. The imputed values are
    written back into `store`. Memory: one block, the k × k Gram matrix and O(d) vectors.
    Each EM iteration is two sweeps: the observed-entry fits, then the fill, which updates
    the Gram matrix by the (sparse) change rather than recomputing it. Returns dict: mean (d,), coef (k, m) with basis = (X − mean)ᵀ coef
    (basis_blocks writes it), variance (m,), params (k, m), total_variance.
    """
    k = store.k
    if k < 2:
        raise ValueError("PCA needs at least two examples")
    incomplete = np.zeros(k, bool)
    if missing is not None:
        for b in range(missing.n_blocks):
            incomplete |= missing.read(b).any(1)
    mean, G, sumsq, _ = _sweep(store)
    for _ in range(em_iterations if incomplete.any() else 1):
        coef, var, total = _modes(G, sumsq, store.d, variance_fraction)
        if coef.shape[1] >= k - 1 or not incomplete.any():
            break  # every example is fitted exactly: the observed entries leave the rest free
        fits = _fit_observed_columns(store, missing, mean, coef, np.flatnonzero(incomplete))
        mean, G, sumsq, change = _fill(store, missing, mean, coef, fits, G, sumsq)
        if change < tol:
            break
    coef, var, total = _modes(G, sumsq, store.d, variance_fraction)
    return {"mean": mean, "coef": coef, "variance": var, "params": G @ coef,
            "total_variance": total}


def basis_blocks(store, mean, coef):
    """The PCA basis (d, m) of pca_columns, block by block: yields (columns slice, basis rows
    (db, m)) with basis = (X − mean)ᵀ coef."""
    for b in range(store.n_blocks):
        cols = store.columns(b)
        yield cols, (store.read(b).astype(np.float64) - mean[cols]).T @ coef


def _sweep(store):
    """One pass over the blocks: the mean (d,), the centred Gram matrix (k, k), Σx² and 0.0
    (no entry changed)."""
    k, d = store.k, store.d
    mean, G, sumsq = np.empty(d), np.zeros((k, k)), 0.0
    for b in range(store.n_blocks):
        cols = store.columns(b)
        X = store.read(b).astype(np.float64)
        mu = X.mean(0)
        mean[cols] = mu
        Xc = X - mu
        G += Xc @ Xc.T
        sumsq += float(np.einsum("ij,ij->", X, X))
    return mean, G, sumsq, 0.0


def _fill(store, missing, mean, coef, fits, G, sumsq):
    """Set each incomplete example's missing entries to mean + basis · its parameters (`fits`:
    dict example -> (m,); the basis from the blocks as they were) and write the blocks back.

    The Gram matrix is updated, not recomputed: with Δ the (sparse) change of the data and
    Δc = Δ − 1 Δ̄ᵀ its centred form, G' = G + Xc Δcᵀ + Δc Xcᵀ + Δc Δcᵀ, O(k × missing) work
    per block instead of O(k² × columns). Returns (mean', G', Σx²', the largest change)."""
    from scipy import sparse

    k = store.k
    mean, G = mean.copy(), G.copy()
    rows = np.array(sorted(fits), int)
    P = np.array([fits[i] for i in rows])
    rounded = np.issubdtype(store.dtype, np.floating) and store.dtype != np.float64
    change = 0.0
    for b in range(store.n_blocks):
        cols = store.columns(b)
        mis = missing.read(b)[rows]
        hit = np.flatnonzero(mis.any(0))  # the block's columns where something is filled
        if not len(hit):
            continue
        X = store.read(b).astype(np.float64)
        Xc = X[:, hit] - mean[cols][hit]
        fill = mean[cols][hit] + P @ (Xc.T @ coef).T  # (len(rows), len(hit))
        if rounded:
            fill = fill.astype(store.dtype).astype(np.float64)  # as it will be stored
        r, c = np.nonzero(mis[:, hit])
        delta = fill[r, c] - X[rows[r], hit[c]]
        if not len(delta):
            continue
        change = max(change, float(np.abs(delta).max()))
        D = sparse.csr_matrix((delta, (rows[r], c)), shape=(k, len(hit)))
        dbar = np.asarray(D.sum(0)).ravel() / k
        XD = np.asarray((D @ Xc.T).T) - np.outer(Xc @ dbar, np.ones(k))  # Xc Δcᵀ
        Dd = D @ dbar
        DD = (D @ D.T).toarray() - np.outer(Dd, np.ones(k)) - np.outer(np.ones(k), Dd) \
            + float(dbar @ dbar)
        G += XD + XD.T + DD
        old = X[rows[r], hit[c]]
        sumsq += float(((old + delta) ** 2 - old ** 2).sum())
        X[rows[r], hit[c]] += delta
        mean[cols.start + hit] += dbar
        store.write(b, X)
    return mean, G, sumsq, change


def _fit_observed_columns(store, missing, mean, coef, rows):
    """fit_observed for each example in `rows` over the blocks: dict example -> (m,)."""
    m = coef.shape[1]
    group = max(1, block_bytes() // (8 * m * m))  # normal matrices held at once
    out = {}
    for g0 in range(0, len(rows), group):
        sel = rows[g0:g0 + group]
        V, N = np.zeros((len(sel), m)), np.zeros((len(sel), m, m))
        for b in range(store.n_blocks):
            cols = store.columns(b)
            Xc = store.read(b).astype(np.float64) - mean[cols]
            mis = missing.read(b)[sel]
            B = Xc.T @ coef  # (db, m) basis rows
            V += np.where(mis, 0.0, Xc[sel]) @ B
            for j in np.flatnonzero(mis.any(1)):
                Bm = B[mis[j]]
                N[j] += Bm.T @ Bm
        for j, i in enumerate(sel):
            out[int(i)] = np.linalg.lstsq(np.eye(m) - N[j], V[j], rcond=1e-10)[0]
    return out


def _modes(G, sumsq, d, variance_fraction):
    """The kept modes of a centred Gram matrix G (k, k): (coef (k, m), variances (m,), total).

    Xc Xcᵀ = U S² Uᵀ (eigh) gives the basis Φ = Xcᵀ U S⁻¹, as an SVD of Xc would; coef is
    U S⁻¹ times the inverse Cholesky factor of ΦᵀΦ = coefᵀ G coef, so that Φ = Xcᵀ coef is
    orthonormal to machine precision (the QR of Φ, without Φ).
    """
    k = len(G)
    w, U = np.linalg.eigh(G)
    order = np.argsort(w)[::-1]
    w, U = np.clip(w[order], 0.0, None), U[:, order]
    var = w / (k - 1)
    total = float(var.sum())
    # identical examples leave only rounding noise: below 1e-9 of the data's own scale (RMS)
    if total <= 1e-18 * max(sumsq / (k * d), 1e-300) * d:
        raise ValueError("all examples are identical: there is no variation to model")
    nonzero = int((var > total * 1e-12).sum())
    cum = np.cumsum(var) / total
    m = max(1, min(int(np.searchsorted(cum, variance_fraction - 1e-12) + 1), nonzero, k - 1))
    coef = U[:, :m] / np.sqrt(w[:m])
    R = np.linalg.cholesky(coef.T @ G @ coef).T  # upper, positive diagonal: ΦᵀΦ = RᵀR
    coef = np.linalg.solve(R.T, coef.T).T  # coef R⁻¹
    return coef, var[:m], total


def fit_observed(basis, mean, x, missing):
    """Least-squares parameters (m,) of x (d,) in the model (mean (d,), orthonormal basis
    (d, m)) over its observed entries only (missing (d,) bool). The normal matrix is I minus the
    missing rows' part, so the observed rows are never copied."""
    r = np.where(missing, 0.0, x - mean)
    Bm = basis[missing]
    normal = np.eye(basis.shape[1]) - Bm.T @ Bm
    return np.linalg.lstsq(normal, basis.T @ r, rcond=1e-10)[0]


def gram_pca(X, variance_fraction):
    """Mean (d,), basis (d, m), variances (m,) and total variance of the rows of X (k, d),
    through the k × k Gram matrix (no d × d matrix anywhere; see _modes)."""
    p = pca(X, variance_fraction)
    return p["mean"], p["basis"], p["variance"], p["total_variance"]


def gain_offset(x, y):
    """Per-channel least-squares gain and offset taking colours x (q, c) onto y (q, c):
    y ≈ gain · x + offset. Returns (gain (c,), offset (c,)).

    The closed form of the 2-parameter least squares (centred sums); a channel whose x is
    constant gets the minimum-norm solution, as lstsq would."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    c = x.shape[1]
    if len(x) == 0:
        return np.ones(c), np.zeros(c)
    mx, my = x.mean(0), y.mean(0)
    xc = x - mx
    sxx = np.einsum("ij,ij->j", xc, xc)
    sxy = np.einsum("ij,ij->j", xc, y - my)
    flat = sxx <= 1e-12 * np.maximum(np.einsum("ij,ij->j", x, x), 1e-300)
    gain = np.where(flat, 0.0, sxy / np.where(flat, 1.0, sxx))
    offset = my - gain * mx
    for j in np.flatnonzero(flat):  # rare: a constant channel
        (gain[j], offset[j]), *_ = np.linalg.lstsq(np.c_[x[:, j], np.ones(len(x))], y[:, j],
                                                   rcond=None)
    return gain, offset
