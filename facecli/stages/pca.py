"""Principal component analysis by SVD of the data matrix (never a dense d×d covariance)."""

import numpy as np


def pca(data, variance_fraction=0.98, missing=None, em_iterations=20):
    """PCA of k examples (rows of `data`, (k, d)).

    Keeps the fewest modes whose variances sum to at least `variance_fraction` of the total
    (never more than k − 1). Variances are sample variances (÷ (k − 1)).
    missing: optional (k, d) bool of entries that are missing data: they are imputed by
    iterating fill → PCA → reconstruct (EM-style), starting from the values given.
    Returns dict: mean (d,), basis (d, m) orthonormal columns, variance (m,) descending,
    params (k, m) = basisᵀ (x − mean), imputed data (k, d).
    """
    X = np.array(data, np.float64)
    k = len(X)
    if k < 2:
        raise ValueError("PCA needs at least two examples")
    iterations = em_iterations if missing is not None and missing.any() else 1
    for _ in range(iterations):
        mean = X.mean(0)
        U, S, Vt = np.linalg.svd(X - mean, full_matrices=False)
        var = S ** 2 / (k - 1)
        nonzero = var > var.sum() * 1e-12 if var.sum() > 0 else np.zeros_like(var, bool)
        cum = np.cumsum(var) / max(var.sum(), 1e-300)
        m = min(int(np.searchsorted(cum, variance_fraction - 1e-12) + 1), int(nonzero.sum()), k - 1)
        m = max(m, 1)
        basis = Vt[:m].T
        params = (X - mean) @ basis
        if iterations > 1:
            recon = mean + params @ basis.T
            change = np.abs(X[missing] - recon[missing]).max(initial=0.0)
            X[missing] = recon[missing]
            if change < 1e-6:
                break
    return {"mean": mean, "basis": basis, "variance": var[:m], "params": params,
            "total_variance": float(var.sum()), "data": X}
