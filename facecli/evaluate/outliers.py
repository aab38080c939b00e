"""Outlier scans of a build: a scan whose registration residual or whose distance from the
model of the others lies far from the rest's (the `outliers` block of evaluation.json,
docs/evaluation.md).

Distances (registration residuals, reconstruction errors) follow a robust rule, so that the
outlier cannot hide itself by inflating the spread: a value is an outlier when it exceeds both
median + OUTLIER_Z · 1.4826 · MAD (the modified z-score of Iglewicz and Hoaglin; 1.4826 · MAD
estimates the standard deviation of normal data, and 3.5 is their cut-off) and OUTLIER_RATIO ×
the median: twice the typical value, so that values a tight cluster separates by a few
hundredths of a millimetre are not called far, nor the natural right tail of a distance
(measured: the largest leave-one-out reconstruction error of a clean build is 1.7× the median
on sample_data, 2.05× on simpop_dev, where the MAD term is the larger, and up to 1.8× in 60
simulated normal populations of 14). It needs at least MIN_SCANS values. Only large values
count: a scan fitting better than the rest is no outlier.

The leave-one-out Mahalanobis distance has a known distribution instead, with tails far
heavier than a normal's when the others are few (their covariance is itself an estimate):
were the k faces drawn from one normal population, D² · n(n − p) / ((n + 1)(n − 1) p) follows
Fisher's F(p, n − p), n = k − 1 the others, p the modes (Hotelling's prediction region). A
face is an outlier when its D exceeds the F quantile 1 − MAHALANOBIS_ALPHA / k (Bonferroni: a
clean build of any size lists one by chance with probability under MAHALANOBIS_ALPHA).

Plain functions on arrays (no printing, no files).
"""

import numpy as np

from facecli.evaluate.measures import _centred, fold_model

OUTLIER_Z = 3.5
OUTLIER_RATIO = 2.0
MIN_SCANS = 5
MAHALANOBIS_ALPHA = 0.01
MAD_SD = 1.4826  # the standard deviation of normal data over its median absolute deviation


def robust_threshold(values, z=OUTLIER_Z, ratio=OUTLIER_RATIO):
    """The outlier threshold of non-negative values (n,): max(median + z · 1.4826 · MAD,
    ratio · median). NaN values are ignored; None for fewer than MIN_SCANS finite values."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size < MIN_SCANS:
        return None
    med = float(np.median(v))
    mad = float(np.median(np.abs(v - med)))
    return max(med + z * MAD_SD * mad, ratio * med)


def mahalanobis_threshold(k, modes, alpha=MAHALANOBIS_ALPHA):
    """The outlier threshold of a leave-one-out Mahalanobis distance over `modes` modes among
    k examples (the F quantile 1 − alpha / k, as a distance in standard deviations); None when
    the others are too few for the test (n − p < 2, or k < MIN_SCANS)."""
    from scipy.special import fdtri  # the F quantile (scipy.stats' f.ppf; a second lighter)

    n, p = k - 1, int(modes)
    if k < MIN_SCANS or p < 1 or n - p < 2:
        return None
    q = float(fdtri(p, n - p, 1.0 - alpha / k))
    return float(np.sqrt(q * (n + 1) * (n - 1) * p / (n * (n - p))))


def loo_mahalanobis(data, modes, gram=None):
    """Each example's Mahalanobis distance (k,) from the model of the other k − 1, over that
    model's first `modes` modes (in its standard deviations): D_i = √(Σ_m b_m² / σ_m²), b the
    left-out example's parameters, σ_m² the others' variances. The model an example helped
    build cannot measure it (with all k − 1 modes every in-sample distance is the same), hence
    leave-one-out. data: (k, d) completed training vectors, or None and gram: their centred
    Gram matrix (k, k)."""
    G = _centred(data)[2] if gram is None else np.asarray(gram, np.float64)
    k = len(G)
    out = np.full(k, np.nan)
    for i in range(k):
        f = fold_model(G, i)
        m = min(int(modes), len(f["lam"]))
        if m > 0:  # b in data units; the others' variances lam / (k − 2)
            out[i] = float(np.sqrt((f["b"][:m] ** 2 * (k - 2) / f["lam"][:m]).sum()))
    return out


def find_outliers(names, measures):
    """The outlier scans of a build by each measure.

    names: the k scan names; measures: {KEY: dict(values (k,) float, NaN where not measured
    (the template's own registration), unit, what: a phrase naming the measure, and
    optionally threshold and rule: a threshold of its own (else robust_threshold's) and the
    text of its rule)}. Returns the JSON-ready `outliers` block: rule (the robust rule), measures
    {KEY: {what, unit, count, median, mad, threshold, rule}} and scans [{name, measure,
    value, threshold, unit, why}] (one entry per scan and measure, largest excess first),
    note (why nothing was tested, or None).
    """
    robust = (f"value > max(median + {OUTLIER_Z:g} × 1.4826 × MAD, {OUTLIER_RATIO:g} × median) "
              "over the scans measured")
    block = {"rule": {"z": OUTLIER_Z, "ratio": OUTLIER_RATIO, "min_scans": MIN_SCANS,
                      "mahalanobis_alpha": MAHALANOBIS_ALPHA, "text": robust},
             "measures": {}, "scans": [], "note": None}
    found = []
    for key, m in measures.items():
        v = np.asarray(m["values"], np.float64)
        ok = np.isfinite(v)
        thr = m["threshold"] if "threshold" in m else robust_threshold(v)
        med = float(np.median(v[ok])) if ok.any() else None
        mad = float(np.median(np.abs(v[ok] - med))) if ok.any() else None
        block["measures"][key] = {"what": m["what"], "unit": m["unit"], "count": int(ok.sum()),
                                  "median": med, "mad": mad, "threshold": thr,
                                  "rule": m.get("rule", robust)}
        if thr is None:
            continue
        for i in np.flatnonzero(ok & (v > thr)):
            found.append((v[i] / thr, {
                "name": str(names[i]), "measure": key, "value": float(v[i]), "threshold": thr,
                "unit": m["unit"],
                "why": f"{m['what']} {v[i]:.3g} {m['unit']} > {thr:.3g} {m['unit']} ("
                       + (m["rule"] if "rule" in m else
                          f"the larger of median {med:.3g} + {OUTLIER_Z:g} × 1.4826 × MAD "
                          f"{mad:.3g} and {OUTLIER_RATIO:g} × median, over {int(ok.sum())} "
                          "scans") + ")"}))
    block["scans"] = [e for _, e in sorted(found, key=lambda t: -t[0])]
    if all(b["threshold"] is None for b in block["measures"].values()):
        block["note"] = f"fewer than {MIN_SCANS} scans measured: no outlier test"
    return block
