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
    written back into `store`. Memory: one block, the k × k Gram matrix and O(d + k·m)
    vectors. Each EM iteration: the basis rows at the missed columns, the observed-entry fits
    (_fit_observed_columns: conjugate gradients over those rows), then the fill, which updates
    the Gram matrix by the (sparse) change rather than recomputing it. Returns dict: mean (d,),
    coef (k, m) with basis = (X − mean)ᵀ coef (basis_blocks writes it), variance (m,),
    params (k, m), total_variance.
    """
    k = store.k
    if k < 2:
        raise ValueError("PCA needs at least two examples")
    incomplete = np.zeros(k, bool)
    if missing is not None:
        for b in range(missing.n_blocks):
            incomplete |= missing.block(b).any(1)
    mean, G, sumsq, _ = _sweep(store)
    for _ in range(em_iterations if incomplete.any() else 1):
        coef, var, total = _modes(G, sumsq, store.d, variance_fraction)
        if coef.shape[1] >= k - 1 or not incomplete.any():
            break  # every example is fitted exactly: the observed entries leave the rest free
        fits, missed = _fit_observed_columns(store, missing, mean, coef, G,
                                             np.flatnonzero(incomplete))
        mean, G, sumsq, change = _fill(store, missed, mean, fits, G, sumsq)
        missed.close()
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
        yield cols, (store.block(b).astype(np.float64) - mean[cols]).T @ coef


def _sweep(store):
    """One pass over the blocks: the mean (d,), the centred Gram matrix (k, k), Σx² and 0.0
    (no entry changed)."""
    k, d = store.k, store.d
    mean, G, sumsq = np.empty(d), np.zeros((k, k)), 0.0
    for b in range(store.n_blocks):
        cols = store.columns(b)
        X = store.block(b).astype(np.float64)
        mu = X.mean(0)
        mean[cols] = mu
        Xc = X - mu
        G += Xc @ Xc.T
        sumsq += float(np.einsum("ij,ij->", X, X))
    return mean, G, sumsq, 0.0


def _fill(store, missed, mean, fits, G, sumsq):
    """Set each incomplete example's missing entries to mean + basis · its parameters (`fits`
    (len(missed.rows), m); the basis rows of `missed`, from the blocks as they were) and write
    the blocks back.

    The Gram matrix is updated, not recomputed: with Δ the (sparse) change of the data and
    Δc = Δ − 1 Δ̄ᵀ its centred form, G' = G + Xc Δcᵀ + Δc Xcᵀ + Δc Δcᵀ, O(k × missing) work
    per block instead of O(k² × columns). Returns (mean', G', Σx²', the largest change)."""
    from scipy import sparse

    k = store.k
    mean, G = mean.copy(), G.copy()
    rows = missed.rows
    rounded = np.issubdtype(store.dtype, np.floating) and store.dtype != np.float64
    change = 0.0
    for b, hit, Bh, (r, c) in missed.blocks():
        cols = store.columns(b)
        X = store.block(b).astype(np.float64)
        fill = mean[cols][hit[c]] + _rowdots(Bh, c, fits, r)
        if rounded:
            fill = fill.astype(store.dtype).astype(np.float64)  # as it will be stored
        Xc = X[:, hit] - mean[cols][hit]
        delta = fill - X[rows[r], hit[c]]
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
        store.write_block(b, X)
    return mean, G, sumsq, change


def _rowdots(B, c, P, r):
    """(len(c),) dot products B[c[e]] · P[r[e]] of basis rows B (h, m) and parameter rows
    P (n, m), a bounded run of entries at a time."""
    out = np.empty(len(c))
    step = max(1, block_bytes() // (16 * max(B.shape[1], 1)))
    for a in range(0, len(c), step):
        out[a:a + step] = np.einsum("ij,ij->i", B[c[a:a + step]], P[r[a:a + step]])
    return out


class _MissedRows:
    """The basis rows (d, m) at the columns where some incomplete example misses an entry, block
    by block in a scratch file, with where those examples miss: what the observed-entry fits and
    the fill need, never more than a block in memory.

    rows: the incomplete examples (n,); per block b: hit (h,) the block's columns that some
    example misses, and the missing entries as (example among rows (e,), column among hit (e,)),
    kept in a second scratch file (int32)."""

    def __init__(self, store, missing, rows, mean, coef):
        from scipy import sparse

        from facecli.outofcore import RowStore

        self.rows, self.m = rows, coef.shape[1]
        self.index = []  # (block, hit, first basis row, first entry, entries)
        nb = ne = 0
        for b in range(store.n_blocks):
            mis = missing.block(b)[rows]
            hit = np.flatnonzero(mis.any(0))
            if len(hit):
                n = int(np.count_nonzero(mis[:, hit]))
                self.index.append((b, hit, nb, ne, n))
                nb, ne = nb + len(hit), ne + n
        self.basis = RowStore(max(nb, 1), (self.m,), np.float64)
        self.entries = RowStore(max(ne, 1), (2,), np.int32)
        #: Σ over each example's missing entries of (x − x̄) times the basis row: (n, m)
        self.missing_part = np.zeros((len(rows), self.m))
        for b, hit, b0, e0, _ in self.index:
            r, c = np.nonzero(missing.block(b)[rows][:, hit])
            self.entries.write_rows(e0, np.c_[r, c])
            cols = store.columns(b)
            Xc = store.block(b)[:, hit].astype(np.float64) - mean[cols][hit]
            Bh = Xc.T @ coef
            self.basis.write_rows(b0, Bh)
            self.missing_part += sparse.csr_matrix(
                (Xc[rows[r], c], (r, c)), shape=(len(rows), len(hit))) @ Bh

    def blocks(self):
        """(block, hit (h,), basis rows (h, m), (examples (e,), columns among hit (e,)))."""
        for b, hit, b0, e0, n in self.index:
            rc = self.entries.rows(e0, e0 + n)
            yield b, hit, self.basis.rows(b0, b0 + len(hit)), (rc[:, 0], rc[:, 1])

    def gram_product(self, P, active):
        """Σ over each active example's missing entries of Bm_iᵀ (Bm_i p_i): (len(active), m)
        for parameter rows P (len(active), m); active: indices among rows (sorted)."""
        from scipy import sparse

        where = np.full(len(self.rows), -1)
        where[active] = np.arange(len(active))
        out = np.zeros((len(active), self.m))
        for _, hit, Bh, (r, c) in self.blocks():
            a = where[r]
            keep = a >= 0
            a, c = a[keep], c[keep]
            if not len(a):
                continue
            w = _rowdots(Bh, c, P, a)
            out += sparse.csr_matrix((w, (a, c)), shape=(len(active), len(hit))) @ Bh
        return out

    def close(self):
        self.basis.close()
        self.entries.close()


def _fit_observed_columns(store, missing, mean, coef, G, rows, rtol=1e-11):
    """fit_observed for each example in `rows` over the blocks: (fits (len(rows), m), the
    _MissedRows of the basis, for the fill).

    Example i's normal equations (I − Bm_iᵀ Bm_i) b = Bᵀ r_i (Bm_i: the basis rows of its
    missing entries, r_i its residual with the missing entries zeroed) are solved by conjugate
    gradients from b = 0, every example in step: a step costs one sweep over the basis rows of
    the missed columns, O(missing entries × m), and no m × m matrix is ever formed (that cost
    O(missing entries × m²)). From b = 0 CG stays in the range of the normal matrix, so a
    singular one gets the minimum-norm solution, as lstsq does. The right-hand sides come from
    the Gram matrix: Bᵀ(x_i − x̄) over every entry is (G coef)_i, less the missing entries' part.
    Stops when an example's residual is below `rtol` of its right-hand side (or after 3m + 20
    steps)."""
    m = coef.shape[1]
    missed = _MissedRows(store, missing, rows, mean, coef)
    V = (G @ coef)[rows] - missed.missing_part
    fits = np.zeros_like(V)
    res, p = V.copy(), V.copy()
    rs = np.einsum("ij,ij->i", res, res)
    goal = rtol ** 2 * rs
    active = np.flatnonzero(rs > goal)
    for _ in range(3 * m + 20):
        if not len(active):
            break
        pa = p[active]
        q = pa - missed.gram_product(pa, active)
        pq = np.einsum("ij,ij->i", pa, q)
        ok = pq > 0  # pq = 0: p lies in the normal matrix's null space (b = 0 there)
        alpha = np.where(ok, rs[active] / np.where(ok, pq, 1.0), 0.0)
        fits[active] += alpha[:, None] * pa
        res[active] -= alpha[:, None] * q
        new = np.einsum("ij,ij->i", res[active], res[active])
        beta = new / rs[active]
        rs[active] = new
        p[active] = res[active] + beta[:, None] * pa
        active = active[ok & (new > goal[active])]
    return fits, missed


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
