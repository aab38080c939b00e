"""Completing a partly observed face with the shape model: the Gaussian posterior of the face
given some of its points (or its landmarks), with pose and shape estimated together, and the
leave-one-out residual variance that calibrates the posterior's uncertainty.

The model of a face (paper layout, mm, the model's Procrustes frame):

    x = s̄ + Φ b + r,   b ~ N(0, Λ),   r ~ N(0, diag(ρ)),   y_v = x_v + ε_v,   ε_v ~ N(0, σ² I₃)

with Φ (3n, m), Λ the model's mode variances, ρ (n,) the per-vertex residual variance (per
coordinate, mm²; `shape_residual_variance` of model.npz: what the kept modes leave out on faces
the model has not seen, estimated by leave-one-out, see loo_residual_variance) and σ the
observation noise. This is a Gaussian process with covariance Φ Λ Φᵀ + diag(ρ) (scalismo's
low-rank model plus a diagonal), so the posterior is exact and closed-form:

    Σ_b = (Λ⁻¹ + Φ_Oᵀ W Φ_O)⁻¹,  b̂ = Σ_b Φ_Oᵀ W (y_O − s̄_O),  W = diag(1 / (ρ_v + σ²))

an unobserved point: mean s̄_v + Φ_v b̂, covariance Φ_v Σ_b Φ_vᵀ + ρ_v I₃; an observed point,
with α_v = ρ_v / (ρ_v + σ²): mean α_v y_v + (1 − α_v)(s̄_v + Φ_v b̂), covariance
(1 − α_v)² Φ_v Σ_b Φ_vᵀ + α_v σ² I₃.

Landmarks are observations too: landmark j is the point Σ_c β_jc x_{v_jc} of its template
triangle (barycentric coordinates β), with noise σ_L.
"""

import numpy as np

from facecli.geometry.procrustes import rigid_fit
from facecli.limits import COMPLETE_LANDMARK_NOISE_MM as DEFAULT_LANDMARK_NOISE_MM
from facecli.limits import COMPLETE_NOISE_MM as DEFAULT_NOISE_MM

POSE_TOL_MM = 1e-3          # pose iterations stop when no observed point moves more than this
MAX_POSE_ITERATIONS = 50


def loo_residual_variance(data, n_modes, missing=None, sample=None):
    """Per-entry variance (d,) of what an m-mode PCA leaves out of a face it was not built
    from: leave-one-out over the k rows of `data`.

    For each example i, the PCA of the other k − 1 (their mean and first `n_modes` modes) and
    the residual of example i after projecting it onto them; returns the mean squared residual
    of each column over the examples where that entry is observed (missing (k, d) bool, or
    None; entries missing in every example get the mean over the rest). Works through the k × k
    Gram matrix: each residual is a combination of the data rows (weights W (k, k)), so the
    data is read twice, by column blocks (`data` an array, or a facecli.outofcore ColumnStore /
    ArrayColumns with `missing` the same over a bool matrix). sample: column indices whose
    residuals (k, len(sample)) are also returned (then the result is (variance, residuals)).
    """
    from facecli.outofcore import ArrayColumns

    store = ArrayColumns(np.asarray(data)) if isinstance(data, np.ndarray) else data
    miss = ArrayColumns(np.asarray(missing, bool)) if isinstance(missing, np.ndarray) else missing
    k = store.k
    G = np.zeros((k, k))
    for b in range(store.n_blocks):
        X = store.block(b).astype(np.float64)
        X = X - X.mean(0)
        G += X @ X.T
    W = loo_weights(G, n_modes)
    total = np.zeros(store.d)
    count = np.zeros(store.d)
    picked = None if sample is None else np.zeros((k, len(sample)))
    sample = None if sample is None else np.asarray(sample)
    for b in range(store.n_blocks):
        cols = store.columns(b)
        Rb = W @ store.block(b).astype(np.float64)
        if sample is not None:
            hit = (sample >= cols.start) & (sample < cols.stop)
            picked[:, hit] = Rb[:, sample[hit] - cols.start]
        R2 = Rb ** 2
        seen = np.ones(R2.shape, bool) if miss is None else ~miss.block(b)
        total[cols] = np.where(seen, R2, 0.0).sum(0)
        count[cols] = seen.sum(0)
    out = np.full(store.d, np.nan)
    np.divide(total, count, out=out, where=count > 0)
    if np.isnan(out).any():
        out[np.isnan(out)] = np.nanmean(out) if np.isfinite(out).any() else 0.0
    return out if sample is None else (out, picked)


def shape_residual(data, n_modes, mean, missing=None, n_sample=800, seed=0):
    """The shape model's residual: per-vertex variance ρ (n,) (mm², per coordinate: the mean of
    the x, y and z columns' leave-one-out residual variance) and correlation length ℓ (mm).

    data (k, 3n) aligned shapes in the paper layout (array or column store, see
    loo_residual_variance), n_modes the model's, mean (3n,) its mean shape, missing (k, 3n)
    bool or None; ℓ from the residuals at n_sample vertices drawn with `seed`
    (residual_length)."""
    n = len(mean) // 3
    pick = np.sort(np.random.default_rng(seed).choice(n, min(n_sample, n), replace=False))
    cols = np.concatenate([pick, pick + n, pick + 2 * n])
    var, R = loo_residual_variance(data, n_modes, missing, sample=cols)
    rho = var.reshape(3, n).mean(0)
    pts = np.asarray(mean, np.float64).reshape(3, n).T[pick]
    return rho, residual_length(R.reshape(len(R), 3, len(pick)), pts)


def loo_weights(G, n_modes):
    """W (k, k): row i gives example i's leave-one-out residual as W[i] @ X (any centring of X).

    G (k, k) the Gram matrix of the centred examples. Without example i: the others' centring
    C = (I − 11ᵀ/(k − 1)) S_i (S_i selects them), their Gram C G Cᵀ = V Λ Vᵀ (top m), example i
    less their mean a = e_i − S_iᵀ1/(k − 1); the residual is (a − Cᵀ V Λ⁻¹ Vᵀ C G a)ᵀ X.
    One (k − 1) × (k − 1) eigendecomposition per example (a loop over examples, not points).
    """
    from scipy.linalg import eigh

    k = len(G)
    m = max(0, min(int(n_modes), k - 2))
    W = np.zeros((k, k))
    for i in range(k):
        others = np.delete(np.arange(k), i)
        C = np.zeros((k - 1, k))
        C[np.arange(k - 1), others] = 1.0
        C -= C.sum(0, keepdims=True) / (k - 1)
        a = np.zeros(k)
        a[others] = -1.0 / (k - 1)
        a[i] = 1.0
        w = a.copy()
        if m > 0:
            # the top m eigenpairs only (LAPACK's subset solver: k ≫ m costs far less)
            lam, V = eigh(C @ G @ C.T, subset_by_index=[k - 1 - m, k - 2])
            lam, V = lam[::-1], V[:, ::-1]
            keep = lam > 1e-12 * max(lam[0], 1e-300)
            lam, V = lam[keep], V[:, keep]
            w -= C.T @ (V @ ((V.T @ (C @ (G @ a))) / lam))
        W[i] = w
    return W


def posterior(mean, basis, variance, residual, observed, targets, noise,
              landmark_rows=None, landmark_targets=None, landmark_noise=None, pose=False,
              around=None, inflation=None, variances=True):
    """The shape posterior given observed points (and landmarks), in the model's frame.

    mean (3n,), basis (3n, m), variance (m,): the shape model (paper layout, mm); residual (n,)
    per-vertex residual variance (per coordinate, mm²); observed (n,) bool; targets (n, 3) the
    observations, read only where observed; noise σ (mm). Landmarks: landmark_rows (L, n) the
    linear map from vertices to landmark points (barycentric weights), landmark_targets (L, 3),
    landmark_noise σ_L (mm). pose: also estimate a small rigid correction of the observations
    (rotation vector ω, translation τ, flat prior), linearized at the current model face: the
    parameters are then θ = (b, ω, τ) and the covariances include the pose's uncertainty;
    around (n, 3): the face the rotation is linearized at (default the mean). inflation (n,):
    κ_v ≥ 1, the residual variance of observed point v counts κ_v times in the likelihood of
    the parameters (not in its own posterior): the residual is spatially correlated, so n
    neighbouring points carry less than n points' information (residual_inflation).
    Returns dict: b (m,), cov_b (m, m), delta (6,) the pose correction (ω, τ; zeros without
    pose: the model face moves by x → x + ω × x + τ), mean (n, 3) the posterior mean of every
    vertex, var (n,) the trace of each vertex's 3 × 3 posterior covariance (mm²; None with
    variances=False: the pose iterations need only b̂ and the pose, and the n vertices'
    covariances are most of a call's time), model_fit (n, 3) s̄ + Φ b̂ (the model part of the
    mean, before the pose correction).
    """
    n = len(mean) // 3
    m = len(variance)
    zero = ~(np.asarray(variance, np.float64) > 0)
    if zero.any():  # a mode of variance 0: its coefficient is 0 for certain (prior precision ∞)
        keep = ~zero
        out = posterior(mean, np.asarray(basis, np.float64)[:, keep],
                        np.asarray(variance, np.float64)[keep], residual, observed, targets,
                        noise, landmark_rows, landmark_targets, landmark_noise, pose, around,
                        inflation, variances)
        b, cov = np.zeros(m), np.zeros((m, m))
        b[keep], cov[np.ix_(keep, keep)] = out["b"], out["cov_b"]
        out.update(b=b, cov_b=cov)
        return out
    B = np.asarray(basis, np.float64).reshape(3, n, m)
    mu = np.asarray(mean, np.float64).reshape(3, n)
    rho = np.asarray(residual, np.float64)
    obs = np.asarray(observed, bool)
    s2 = float(noise) ** 2
    Y = np.asarray(targets, np.float64)[obs].T  # (3, no): the only read of the targets
    if pose:
        B = _with_pose(B, mu if around is None else np.asarray(around, np.float64).T)
    p = B.shape[2]
    prior = np.zeros((p, p))
    prior[np.arange(m), np.arange(m)] = 1.0 / np.asarray(variance, np.float64)
    kappa = np.ones(int(obs.sum())) if inflation is None else np.asarray(inflation)[obs]
    w = 1.0 / (kappa * rho[obs] + s2)
    # Φ_Oᵀ W Φ_O and Φ_Oᵀ W (y − s̄) as matrix products (BLAS), not three-operand einsums
    Bw = B[:, obs] * np.sqrt(w)[:, None]
    A = prior + Bw.reshape(-1, p).T @ Bw.reshape(-1, p)
    rhs = Bw.reshape(-1, p).T @ ((Y - mu[:, obs]) * np.sqrt(w)).ravel()
    if landmark_rows is not None:
        L = np.asarray(landmark_rows, np.float64)
        BL = np.einsum("lv,cvm->clm", L, B)                      # (3, L, p)
        muL = mu @ L.T                                            # (3, L)
        # a landmark point's residual: Σ β² ρ per coordinate (independent per vertex)
        wL = 1.0 / ((L ** 2) @ rho + float(landmark_noise) ** 2)
        A += np.einsum("clm,l,clk->mk", BL, wL, BL)
        rhs += np.einsum("clm,l,cl->m", BL, wL, np.asarray(landmark_targets, np.float64).T - muL)
    cov = np.linalg.inv(A)
    cov = (cov + cov.T) / 2
    theta = cov @ rhs
    fit = mu + B @ theta                                          # (3, n), pose included
    out_mean = fit.copy()
    alpha = np.divide(rho[obs], rho[obs] + s2, out=np.zeros(int(obs.sum())),
                      where=(rho[obs] + s2) > 0)
    out_mean[:, obs] = alpha * Y + (1.0 - alpha) * fit[:, obs]
    var = None
    if variances:
        model_var = np.einsum("cvm,cvm->v", B @ cov, B)           # trace J_v Σ J_vᵀ
        var = model_var + 3.0 * rho
        var[obs] = (1.0 - alpha) ** 2 * model_var[obs] + 3.0 * alpha * s2
    delta = theta[m:] if pose else np.zeros(6)
    return {"b": theta[:m], "cov_b": cov[:m, :m], "delta": delta, "mean": out_mean.T,
            "var": var, "model_fit": (mu + B[:, :, :m] @ theta[:m]).T}


def _with_pose(B, x):
    """The basis (3, n, m) extended by the rigid motions' columns at points x (3, n): rotation
    ω (x + ω × x: ∂/∂ω = −[x]×) and translation τ; (3, n, m + 6)."""
    n = B.shape[1]
    J = np.zeros((3, n, 6))
    X, Yc, Z = x
    # ω × x = (ωy z − ωz y, ωz x − ωx z, ωx y − ωy x)
    J[0, :, 1], J[0, :, 2] = Z, -Yc
    J[1, :, 0], J[1, :, 2] = -Z, X
    J[2, :, 0], J[2, :, 1] = Yc, -X
    J[0, :, 3] = J[1, :, 4] = J[2, :, 5] = 1.0
    return np.concatenate([B, J], axis=2)


def residual_inflation(points, observed, length, n_sample=1500, chunk=2048, seed=0):
    """κ (n,): for each observed vertex, the number of observed vertices within the residual's
    correlation length, weighted by the correlation exp(−d² / 2ℓ²) (itself included; 1 for the
    rest). points (n, 3) mm (the mean shape), observed (n,) bool, length ℓ mm (0: all 1).

    Counted against a seeded sample of at most n_sample observed vertices (those within 3ℓ),
    scaled by how many they stand for, `chunk` query vertices at a time: memory and time do not
    grow with the square of the number of points. The weights are computed densely, in single
    precision (the exponent −d²/2ℓ² from one matrix product in units of ℓ: κ to about 1e-6 of
    itself), 0.6 s -> 0.1 s for 24 000 observed points against the k-d tree's sparse distance
    matrix it replaces."""
    kappa = np.ones(len(points))
    idx = np.flatnonzero(observed)
    if length <= 0 or len(idx) == 0:
        return kappa
    sample = idx if len(idx) <= n_sample else \
        np.sort(np.random.default_rng(seed).choice(idx, n_sample, replace=False))
    centre = np.asarray(points, np.float64)[idx].mean(0)
    S = ((np.asarray(points, np.float64)[sample] - centre) / length).astype(np.float32)
    half = 0.5 * (S ** 2).sum(1)
    count = np.empty(len(idx))
    for a in range(0, len(idx), chunk):  # blocks of vertices, bounded memory
        Q = ((points[idx[a:a + chunk]] - centre) / length).astype(np.float32)
        e = Q @ S.T                               # −d²/2ℓ² = q·s − |q|²/2 − |s|²/2
        e -= half
        e -= 0.5 * (Q ** 2).sum(1)[:, None]
        np.minimum(e, 0.0, out=e)
        far = e < -4.5                            # beyond 3ℓ
        np.exp(e, out=e)
        e[far] = 0.0
        count[a:a + chunk] = e.sum(1, dtype=np.float64)
    kappa[idx] = np.maximum(count * (len(idx) / len(sample)), 1.0)
    return kappa


def residual_length(R, points, n_sample=800, seed=0, bin_mm=2.0):
    """The residual's correlation length ℓ (mm) from leave-one-out residuals.

    R (k, 3, s) the residuals at s sampled vertices whose positions are points (s, 3) (the
    mean shape). The correlation of two vertices' residuals (over examples and coordinates) as
    a function of their distance, in bins of bin_mm, integrated over the plane up to its first
    bin at or below 0.02: the area A one residual "covers"; ℓ = sqrt(A / 2π), the Gaussian
    correlation exp(−d² / 2ℓ²) of the same area.
    """
    from scipy.spatial.distance import pdist, squareform

    Z = np.asarray(R, np.float64).transpose(1, 0, 2).reshape(-1, R.shape[2])  # (3k, s)
    norm = np.sqrt((Z ** 2).sum(0))
    norm[norm == 0] = 1.0
    Z = Z / norm
    C = Z.T @ Z
    D = squareform(pdist(points))
    iu = np.triu_indices(len(points), 1)
    d, c = D[iu], C[iu]
    bins = np.floor(d / bin_mm).astype(np.int64)
    nb = int(bins.max()) + 1 if len(bins) else 0
    cnt = np.bincount(bins, minlength=nb)
    mean_c = np.bincount(bins, weights=c, minlength=nb) / np.maximum(cnt, 1)
    area = 0.0
    for j in range(nb):  # over distance bins (tens), not points
        if cnt[j] == 0:
            continue
        if mean_c[j] <= 0.02:
            break
        r = (j + 0.5) * bin_mm
        area += mean_c[j] * 2 * np.pi * r * bin_mm
    # the first bin's disc (distance < bin_mm) counts with correlation 1 at its centre
    return float(np.sqrt(max(area, 0.0) / (2 * np.pi)))


def landmark_rows(faces, triangle, barycentric, n):
    """(L, n) the map from a shape's vertices to its landmark points: landmark j lies at
    barycentric[j] of template triangle triangle[j] (faces (f, 3))."""
    tri = np.asarray(faces)[np.asarray(triangle, np.int64)]      # (L, 3)
    L = np.zeros((len(tri), n))
    np.add.at(L, (np.repeat(np.arange(len(tri)), 3), tri.ravel()),
              np.asarray(barycentric, np.float64).ravel())
    return L


def complete(shape, residual, points=None, observed=None, noise=DEFAULT_NOISE_MM,
             landmarks=None, landmark_map=None, landmark_noise=DEFAULT_LANDMARK_NOISE_MM,
             scaled=False, length=0.0, sd=True):
    """Complete a face from its observed points and/or landmarks, in any rigid pose.

    shape: the model's shape PCAModel (mean (3n,), basis (3n, m), variance (m,)); residual (n,)
    per-vertex residual variance (mm², per coordinate) and length its correlation length ℓ (mm;
    its observed points' residual variances are inflated by residual_inflation in the
    likelihood); points (n, 3) in the face's own frame
    with observed (n,) bool (the rest never read), or None; landmarks (L, 3) in the same frame
    with landmark_map (L, n) (landmark_rows), or None; noise and landmark_noise σ in mm; scaled:
    the model's shapes had their size removed (then the pose includes a scale, fixed by the
    first Procrustes fit).

    Pose and shape are estimated together: a Procrustes fit of the mean's observed points onto
    the observations starts the pose; then Gauss–Newton on the joint posterior of the shape
    parameters and a small rigid correction (posterior with pose=True, linearized at the current
    model face), the correction applied to the pose, until it moves no observed point more than
    POSE_TOL_MM. The sd includes the pose's uncertainty. Returns dict: mean (n, 3) the posterior
    mean in the face's frame, sd (n,) mm (sqrt of the trace of each vertex's posterior
    covariance; None with sd=False, for a caller that needs only the parameters), b (m,), cov_b (m, m), rotation (3, 3), scale, translation (3,) (model frame =
    scale R face + t), iterations, moved_rms (mm: how far the observed points moved, RMS; 0
    without points). Raises ValueError when there is nothing to fit (no observed point and no
    landmarks, or fewer than three observations in all).
    """
    n = len(shape.mean) // 3
    observed = np.zeros(n, bool) if observed is None or points is None \
        else np.asarray(observed, bool)
    n_lm = 0 if landmarks is None else len(landmarks)
    if observed.sum() + n_lm < 3:
        raise ValueError("no observed points to complete from" if n_lm == 0 and not observed.any()
                         else "fewer than three observed points: the pose is undetermined")
    P = np.asarray(points, np.float64)[observed] if observed.any() else np.zeros((0, 3))
    Lm = np.zeros((0, 3)) if landmarks is None else np.asarray(landmarks, np.float64)
    src = np.vstack([P, Lm])                  # observations in the face's frame
    rho = np.asarray(residual, np.float64)
    weights = np.r_[1.0 / (rho[observed] + noise ** 2),
                    (1.0 / ((landmark_map ** 2) @ rho + landmark_noise ** 2)) if n_lm else []]
    mean_pts = np.asarray(shape.mean, np.float64).reshape(3, n).T
    obs_pts = [mean_pts[observed]] + ([landmark_map @ mean_pts] if n_lm else [])
    R, s, t = rigid_fit(src, np.vstack(obs_pts), weights, scale=scaled)
    kappa = residual_inflation(mean_pts, observed, length)

    def solve(R, s, t, around, variances=False):
        moved = s * src @ R.T + t             # observations in the model's frame
        full = np.zeros((n, 3))
        full[observed] = moved[:len(P)]
        return posterior(shape.mean, shape.basis, shape.variance, rho, observed, full,
                         noise * s, landmark_map, moved[len(P):] if n_lm else None,
                         landmark_noise * s, pose=True, around=around, inflation=kappa,
                         variances=variances)

    around = mean_pts
    extent = float(np.sqrt(((src - src.mean(0)) ** 2).sum(1).max())) * s
    iterations = 0
    while iterations < MAX_POSE_ITERATIONS:
        iterations += 1
        post = solve(R, s, t, around)
        omega, tau = post["delta"][:3], post["delta"][3:]
        # the model face moved by (ω, τ) is the observations moved by the inverse
        Q = _rotation(omega).T
        R, t = Q @ R, Q @ (t - tau)
        around = post["model_fit"]
        if np.linalg.norm(omega) * extent + np.linalg.norm(tau) < POSE_TOL_MM * s:
            break
    post = solve(R, s, t, around, variances=sd)
    mean = ((post["mean"] - t) @ R) / s       # back into the face's frame
    moved_rms = float(np.sqrt(((mean[observed] - P) ** 2).sum(1).mean())) if len(P) else 0.0
    return {"mean": mean, "sd": None if post["var"] is None else np.sqrt(post["var"]) / s,
            "b": post["b"], "cov_b": post["cov_b"],
            "rotation": R, "scale": s, "translation": t, "iterations": iterations,
            "moved_rms": moved_rms}


def _rotation(omega):
    """The rotation (3, 3) of rotation vector omega (3,) (Rodrigues)."""
    a = float(np.linalg.norm(omega))
    if a < 1e-15:
        return np.eye(3)
    k = np.asarray(omega) / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def conditional_texture(model, b_shape):
    """The most likely texture parameters bt (m_t,) given shape parameters bs (m_s,) under the
    combined model: [Ws bs; bt] ~ N(0, Φc Λc Φcᵀ), bt = C_ts C_ss⁺ Ws bs (the texture that the
    training faces' shape–texture correlation predicts; None without a combined model)."""
    if model.combined is None:
        return None
    ms = model.shape.n_modes
    Pc = np.asarray(model.combined.basis, np.float64)
    C = (Pc * model.combined.variance) @ Pc.T
    Css, Cts = C[:ms, :ms], C[ms:, :ms]
    return Cts @ np.linalg.lstsq(Css, model.shape_weight * np.asarray(b_shape), rcond=1e-10)[0]
