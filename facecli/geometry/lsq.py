"""Robust nonlinear least squares without importing scipy.optimize (0.2–0.4 s of every texwarp
process, for a 4-parameter fit).

soft_l1_least_squares is scipy.optimize.least_squares(fun, x0, loss="soft_l1", ...) with its
defaults (method "trf" without bounds, a 2-point finite-difference Jacobian, the exact
trust-region solver, x_scale 1, ftol = xtol = gtol = 1e-8), step for step: the same arithmetic
in the same order (scipy 1.17's optimize/_lsq/trf.py and common.py, BSD licence). Only the SVD
is numpy's (scipy.linalg costs 0.12 s to import): with scipy.linalg.svd passed as `svd` the x
is scipy's to the bit (tests/test_geometry.py), with numpy's it differs in the last bits of the
SVD and so by up to about 3e-7 of x on the sample scans' cylinder fits, well inside the
solver's own tolerance (there, x is up to 2.5e-6 from the converged minimum).
"""

import numpy as np
from numpy.linalg import norm

EPS = np.finfo(float).eps


def soft_l1_least_squares(fun, x0, f_scale=1.0, max_nfev=None, tol=1e-8, svd=np.linalg.svd):
    """Minimize ½ Σ ρ(fᵢ(x)) with ρ the soft-L1 loss 2·s²·(√(1 + (f/s)²) − 1), s = f_scale.

    fun: x (n,) -> residuals (m,), m ≥ n; x0 (n,) float; svd: (J, full_matrices=False) ->
    (U, s, Vᵀ). Returns x (n,).
    """
    x = np.atleast_1d(np.asarray(x0, float)).copy()
    n = x.size
    max_nfev = max_nfev or 100 * n
    f = np.atleast_1d(fun(x))
    J = _jacobian(fun, x, f)
    m = f.size
    rho = _soft_l1(f, f_scale)
    cost = 0.5 * np.sum(rho[0])
    J, f = _scale(J, f, rho)
    g = J.T.dot(f)
    Delta = norm(x)
    if Delta == 0:
        Delta = 1.0
    alpha, nfev, status = 0.0, 1, None
    while True:
        if norm(g, ord=np.inf) < tol:
            status = 1
        if status is not None or nfev == max_nfev:
            break
        U, s, V = svd(J, full_matrices=False)
        V = V.T
        uf = U.T.dot(f)
        reduction = -1
        while reduction <= 0 and nfev < max_nfev:
            step, alpha = _trust_region_step(n, m, uf, s, V, Delta, alpha)
            Js = J.dot(step)
            predicted = -(0.5 * np.dot(Js, Js) + np.dot(step, g))
            x_new = x + step
            f_new = np.atleast_1d(fun(x_new))
            nfev += 1
            step_norm = norm(step)
            if not np.all(np.isfinite(f_new)):
                Delta = 0.25 * step_norm
                continue
            z = (f_new / f_scale) ** 2
            cost_new = 0.5 * f_scale ** 2 * np.sum(2 * ((1 + z) ** 0.5 - 1))
            reduction = cost - cost_new
            if predicted > 0:
                ratio = reduction / predicted
            elif predicted == reduction == 0:
                ratio = 1
            else:
                ratio = 0
            Delta_new = Delta
            if ratio < 0.25:
                Delta_new = 0.25 * step_norm
            elif ratio > 0.75 and step_norm > 0.95 * Delta:
                Delta_new = Delta * 2.0
            ftol_ok = reduction < tol * cost and ratio > 0.25
            xtol_ok = step_norm < tol * (tol + norm(x))
            if ftol_ok or xtol_ok:
                status = 2
                break
            alpha *= Delta / Delta_new
            Delta = Delta_new
        if reduction > 0:
            x, f, cost = x_new, f_new, cost_new
            J = _jacobian(fun, x, f)
            rho = _soft_l1(f, f_scale)
            J, f = _scale(J, f, rho)
            g = J.T.dot(f)
    return x


def _soft_l1(f, f_scale):
    """The loss and its first two derivatives (3, m), as scipy scales them."""
    z = (f / f_scale) ** 2
    t = 1 + z
    rho = np.empty((3, f.size))
    rho[0] = 2 * (t ** 0.5 - 1)
    rho[1] = t ** -0.5
    rho[2] = -0.5 * t ** -1.5
    rho[0] *= f_scale ** 2
    rho[2] /= f_scale ** 2
    return rho


def _scale(J, f, rho):
    """Jacobian (m, n) and residuals (m,) scaled for the robust loss (scipy's
    scale_for_robust_loss_function)."""
    J_scale = rho[1] + 2 * rho[2] * f ** 2
    J_scale[J_scale < EPS] = EPS
    J_scale **= 0.5
    return J * J_scale[:, None], f * (rho[1] / J_scale)


def _jacobian(fun, x0, f0):
    """Forward differences (m, n) at x0, scipy's steps: √EPS · max(1, |x|), sign of x."""
    h = EPS ** 0.5 * ((x0 >= 0).astype(float) * 2 - 1) * np.maximum(1.0, np.abs(x0))
    J = np.empty((x0.size, f0.size))
    for i in range(x0.size):  # n (4) function evaluations
        x1 = x0.copy()
        x1[i] = x0[i] + h[i]
        J[i] = (np.atleast_1d(fun(x1)) - f0) / ((x0[i] + h[i]) - x0[i])
    return J.T


def _trust_region_step(n, m, uf, s, V, Delta, alpha, rtol=0.01, max_iter=10):
    """The step (n,) minimizing ‖J p + f‖ within ‖p‖ ≤ Delta from J's SVD, and its
    Levenberg–Marquardt parameter (scipy's solve_lsq_trust_region)."""
    suf = s * uf
    full_rank = m >= n and s[-1] > EPS * m * s[0]
    if full_rank:
        p = -V.dot(uf / s)
        if norm(p) <= Delta:
            return p, 0.0

    def phi_and_derivative(a):
        denom = s ** 2 + a
        p_norm = norm(suf / denom)
        return p_norm - Delta, -np.sum(suf ** 2 / denom ** 3) / p_norm

    alpha_upper = norm(suf) / Delta
    if full_rank:
        phi, phi_prime = phi_and_derivative(0.0)
        alpha_lower = -phi / phi_prime
    else:
        alpha_lower = 0.0
    if not full_rank and alpha == 0:
        alpha = max(0.001 * alpha_upper, (alpha_lower * alpha_upper) ** 0.5)
    for _ in range(max_iter):
        if alpha < alpha_lower or alpha > alpha_upper:
            alpha = max(0.001 * alpha_upper, (alpha_lower * alpha_upper) ** 0.5)
        phi, phi_prime = phi_and_derivative(alpha)
        if phi < 0:
            alpha_upper = alpha
        ratio = phi / phi_prime
        alpha_lower = max(alpha_lower, alpha - ratio)
        alpha -= (phi + Delta) * ratio / Delta
        if np.abs(phi) < rtol * Delta:
            break
    p = -V.dot(suf / (s ** 2 + alpha))
    p *= Delta / norm(p)
    return p, alpha
