"""Principal component analysis through the k × k Gram matrix (never a d × d covariance), the
least-squares fit of a model to the observed entries of an example, and the per-channel
gain/offset fit of the texture 1-D Procrustes."""

import numpy as np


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
    """
    X = np.array(data, np.float64)
    k = len(X)
    if k < 2:
        raise ValueError("PCA needs at least two examples")
    incomplete = [] if missing is None else [i for i in range(k) if missing[i].any()]
    for _ in range(em_iterations if incomplete else 1):
        mean, basis, var, total = gram_pca(X, variance_fraction)
        if basis.shape[1] >= k - 1:
            break  # every example is fitted exactly: the observed entries leave the rest free
        change = 0.0
        for i in incomplete:
            mis = missing[i]
            fill = mean[mis] + basis[mis] @ fit_observed(basis, mean, X[i], mis)
            change = max(change, float(np.abs(fill - X[i, mis]).max()))
            X[i, mis] = fill
        if change < tol:
            break
    if incomplete:
        mean, basis, var, total = gram_pca(X, variance_fraction)
    return {"mean": mean, "basis": basis, "variance": var, "params": (X - mean) @ basis,
            "total_variance": total, "data": X}


def fit_observed(basis, mean, x, missing):
    """Least-squares parameters (m,) of x (d,) in the model (mean (d,), orthonormal basis
    (d, m)) over its observed entries only (missing (d,) bool). The normal matrix is I minus the
    missing rows' part, so the observed rows are never copied."""
    r = np.where(missing, 0.0, x - mean)
    Bm = basis[missing]
    normal = np.eye(basis.shape[1]) - Bm.T @ Bm
    return np.linalg.lstsq(normal, basis.T @ r, rcond=1e-10)[0]


def gram_pca(X, variance_fraction):
    """Mean (d,), basis (d, m), variances (m,) and total variance of the rows of X (k, d).

    The eigenvectors of the k × k Gram matrix of the centred data (k ≪ d), Xc Xcᵀ = U S² Uᵀ
    (numpy's eigh), give the basis Φ = Xcᵀ U S⁻¹, as an SVD of Xc would — O(k² d) work, no
    d × d matrix anywhere.
    """
    k = len(X)
    mean = X.mean(0)
    Xc = X - mean
    w, U = np.linalg.eigh(Xc @ Xc.T)
    order = np.argsort(w)[::-1]
    w, U = np.clip(w[order], 0.0, None), U[:, order]
    var = w / (k - 1)
    total = float(var.sum())
    # identical examples leave only rounding noise: below 1e-9 of the data's own scale (RMS)
    if total <= 1e-18 * max(float((X ** 2).mean()), 1e-300) * X.shape[1]:
        raise ValueError("all examples are identical: there is no variation to model")
    nonzero = int((var > total * 1e-12).sum())
    cum = np.cumsum(var) / total
    m = max(1, min(int(np.searchsorted(cum, variance_fraction - 1e-12) + 1), nonzero, k - 1))
    basis = Xc.T @ (U[:, :m] / np.sqrt(w[:m]))
    # one Gram–Schmidt pass (QR) restores orthonormality to machine precision; keep signs
    q, r = np.linalg.qr(basis)
    basis = q * np.sign(np.diag(r))
    return mean, basis, var[:m], total


def gain_offset(x, y):
    """Per-channel least-squares gain and offset taking colours x (q, c) onto y (q, c):
    y ≈ gain · x + offset. Returns (gain (c,), offset (c,))."""
    c = x.shape[1]
    gain, offset = np.ones(c), np.zeros(c)
    ones = np.ones(len(x))
    for j in range(c):
        (gain[j], offset[j]), *_ = np.linalg.lstsq(np.c_[x[:, j], ones], y[:, j], rcond=None)
    return gain, offset
