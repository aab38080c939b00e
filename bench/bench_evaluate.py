"""Benchmark: leave-one-out generalization against one `pca` run (the yardstick: the k models
of k − 1 examples should cost at most about twice one model build).

    .venv/bin/python bench/bench_evaluate.py [--examples 15] [--points 30000] [--repeats 5]

From bench/bench.py: `from bench_evaluate import time_leave_one_out` (with bench/ on sys.path)
and print its rows.
"""

import argparse
import time

import numpy as np


def _data(k, points, seed=0, missing=0.003):
    """k smooth random 'shapes' of `points` points (k, 3·points) mm, and a valid mask."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, points)
    freq = rng.normal(size=(k, 3, 1)) * 4
    phase = rng.normal(size=(k, 3, 1))
    X = 80 * np.sin(freq * t * 6 + phase) * rng.normal(1, 0.1, (k, 3, 1))
    X = X.reshape(k, 3 * points) + rng.normal(0, 0.2, (k, 3 * points))
    return X, rng.random((k, points)) > missing


def _best(f, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return min(times)


def time_leave_one_out(examples=15, points=30_000, repeats=5, seed=0):
    """Time one pca build and the leave-one-out computations on (examples, 3·points) data.

    Returns a list of (what, seconds, ratio to one pca run) rows:
      pca                       facecli.geometry.pca.pca, complete data (the yardstick)
      pca, 0.3 % missing        the same with EM imputation, as `facecli pca` runs it
      loo models + projections  the k leave-one-out models (Gram matrix once, k small
                                eigen-decompositions) and each left-out example's parameters
      generalization curve      all of G(M), M = 1…k−2: also each left-out example's
                                reconstruction and mean point distances in d-space
      naive rebuild             k pca runs on k − 1 examples + projections (what it replaces)
    Best of `repeats` wall times, one process, whatever BLAS threading the caller set.
    """
    from facecli.evaluate import measures as ev
    from facecli.geometry.pca import pca

    X, valid = _data(examples, points, seed)
    missing = np.tile(~valid, (1, 3))
    t_pca = _best(lambda: pca(X, 0.98), repeats)
    t_em = _best(lambda: pca(X, 0.98, missing), 1)

    def loo_models():
        Z = X - X.mean(0)
        return ev.leave_one_out(Z @ Z.T)

    def naive():
        for i in range(examples):
            m = pca(np.delete(X, i, 0), 1.0)
            m["basis"].T @ (X[i] - m["mean"])

    t_loo = _best(loo_models, repeats)
    t_gen = _best(lambda: ev.generalization(X, valid), repeats)
    t_naive = _best(naive, 1)
    return [("pca", t_pca, 1.0), ("pca, 0.3 % missing (EM)", t_em, t_em / t_pca),
            ("loo models + projections", t_loo, t_loo / t_pca),
            ("generalization curve", t_gen, t_gen / t_pca),
            ("naive rebuild (k pca runs)", t_naive, t_naive / t_pca)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=15)
    ap.add_argument("--points", type=int, default=30_000)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    rows = time_leave_one_out(a.examples, a.points, a.repeats)
    print(f"leave-one-out, {a.examples} examples x {a.points} points")
    print(f"{'what':<30} {'seconds':>8} {'x pca':>6}")
    for what, t, ratio in rows:
        print(f"{what:<30} {t:>8.3f} {ratio:>6.2f}")


if __name__ == "__main__":
    main()
