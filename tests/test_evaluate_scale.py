"""facecli evaluate at study scale: the bounded mode (a seeded subset of left-out faces, a grid
of mode counts) against the exact computation, the streamed data path against the in-memory
one, and memory that does not grow with the data (docs/scale.md, docs/evaluation.md)."""

import tracemalloc

import numpy as np
import pytest
from test_evaluate import _smooth_stack, _texture_stack

from facecli.evaluate import measures as ev
from facecli.evaluate import report
from facecli.evaluate.stream import MisfitError, PartData


def test_mode_grid_and_fold_subset():
    assert list(ev.mode_grid(14, 20)) == list(range(1, 15))       # small studies: every M
    assert list(ev.mode_grid(14, 0)) == list(range(1, 15))
    g = ev.mode_grid(399, 20, extra=(57, 3, None, 500))
    assert list(g[:20]) == list(range(1, 21)) and g[-1] == 399 and 57 in g and 500 not in g
    assert np.all(np.diff(g) > 0) and np.all(g[20:] / np.r_[g[19:-1]] <= 1.25 + 1e-9 + 1 / 20)
    assert len(g) < 40
    assert list(ev.fold_subset(15, 40)) == list(range(15))
    f = ev.fold_subset(400, 40, seed=3)
    assert len(f) == 40 == len(set(f)) and np.all(np.diff(f) > 0)
    assert np.array_equal(f, ev.fold_subset(400, 40, seed=3))
    assert not np.array_equal(f, ev.fold_subset(400, 40, seed=4))


def test_bounded_generalization_is_the_exact_one_where_evaluated():
    X, valid = _smooth_stack(np.random.default_rng(21), 12, 300)
    exact = ev.generalization(X, valid)
    folds, grid = np.array([1, 4, 7, 10]), np.array([1, 2, 5, 9])
    g = ev.generalization(X, valid, folds=folds, grid=grid, all_folds=(10,))
    want = np.full_like(exact["errors"], np.nan)
    want[np.ix_(folds, grid - 1)] = exact["errors"][np.ix_(folds, grid - 1)]
    want[:, 9] = exact["errors"][:, 9]
    np.testing.assert_allclose(g["errors"], want, rtol=1e-12, equal_nan=True)
    np.testing.assert_allclose(g["mean"][grid - 1], exact["errors"][folds][:, grid - 1].mean(0),
                               rtol=1e-12)
    np.testing.assert_allclose(g["mean"][9], exact["mean"][9], rtol=1e-12)
    assert np.isnan(g["mean"][[2, 3, 5]]).all()
    # the combined model likewise
    rng = np.random.default_rng(22)
    Xs, vs = _smooth_stack(rng, 12, 150)
    Xt, vt = _texture_stack(rng, 12, 200)
    ce = ev.combined_generalization(Xs, Xt, 0.02, 5, 4, vs, vt)
    cb = ev.combined_generalization(Xs, Xt, 0.02, 5, 4, vs, vt, folds=folds, grid=grid)
    for part in ("shape", "texture"):
        sub = cb[part]["errors"][np.ix_(folds, grid - 1)]
        np.testing.assert_allclose(sub, ce[part]["errors"][np.ix_(folds, grid - 1)], rtol=1e-12)
        assert np.isnan(np.delete(cb[part]["errors"], folds, 0)).all()


def test_bounded_specificity_is_the_exact_one_on_its_grid():
    X, valid = _smooth_stack(np.random.default_rng(23), 10, 250)
    full = ev.specificity(X, valid, samples=30, seed=2, dtype=np.float64)
    grid = np.array([1, 3, 4, 9])
    s = ev.specificity(X, valid, samples=30, seed=2, dtype=np.float64, grid=grid)
    np.testing.assert_allclose(s["distances"][:, grid - 1], full["distances"][:, grid - 1],
                               rtol=1e-12)
    assert np.isnan(np.delete(s["distances"], grid - 1, 1)).all()
    # float32 (the default) on a random point subset, against float64 on the same subset
    s32 = ev.specificity(X, valid, samples=30, seed=2, grid=grid, max_points=120)
    s64 = ev.specificity(X, valid, samples=30, seed=2, grid=grid, max_points=120,
                         dtype=np.float64)
    assert s32["points"] == 120
    np.testing.assert_allclose(s32["distances"], s64["distances"], rtol=1e-5, equal_nan=True)


class CountingMember:
    """An archive member stand-in: shape, dtype, runs(rows) that counts what is read; read()
    (the whole array) is refused."""

    def __init__(self, array):
        self.array, self.shape, self.dtype = array, array.shape, array.dtype
        self.rows_read, self.largest_run = 0, 0

    def runs(self, rows=None):
        for i in range(0, len(self.array), rows):
            run = self.array[i:i + rows]
            self.rows_read += len(run)
            self.largest_run = max(self.largest_run, len(run))
            yield run.copy()

    def read(self):
        raise AssertionError("the whole member was read")


def _lazy_part(k, p, seed=0):
    X, valid = _smooth_stack(np.random.default_rng(seed), k, p, missing=0.05)
    from facecli.geometry.pca import pca

    m = pca(X, 1.0, np.tile(~valid, (1, 3)), tol=1e-6)
    member, vmember, bmember = CountingMember(X), CountingMember(valid), \
        CountingMember(m["basis"])
    part = PartData(member, vmember, (m["mean"], bmember, m["params"]))
    return part, (member, vmember, bmember), (X, valid, m)


def test_streamed_part_reads_each_member_once_by_runs_and_matches_in_memory(monkeypatch):
    monkeypatch.setenv("FACECLI_BLOCK_MB", "0.02")  # many blocks and runs
    part, members, (X, valid, m) = _lazy_part(9, 400)
    for mem in members:
        assert mem.rows_read == len(mem.array) and mem.largest_run < len(mem.array)
    assert len(part.ranges) > 3
    filled = ev.training_data(X, valid, m["mean"], m["basis"], m["params"])
    got = report.part_report(part, samples=15, model_modes=3)
    want = report.part_report(filled, valid, samples=15, model_modes=3)
    for key in ("variance", "compactness", "modes_90"):
        np.testing.assert_allclose(np.array(got[key], float), np.array(want[key], float),
                                   rtol=1e-9)
    np.testing.assert_allclose(np.array(got["generalization"]["per_example"], float),
                               np.array(want["generalization"]["per_example"], float),
                               rtol=1e-9, equal_nan=True)
    np.testing.assert_allclose(np.array(got["specificity"]["mean"], float),
                               np.array(want["specificity"]["mean"], float), rtol=1e-5)
    assert part.scan()["gram"].shape == (9, 9)


def _peak(k, p):
    part, _, _ = _lazy_part(k, p, seed=k)
    tracemalloc.start()
    report.part_report(part, samples=10, model_modes=3)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def test_memory_does_not_grow_with_the_number_of_examples(monkeypatch):
    """The measures of 40 examples of 30 000 values (9.6 MB as float64) peak at less than half
    of that, and at most 1.5x the peak of 10 examples (a quarter of the data). (The search
    keeps O(patches) per example: fewer patches here, as real parts have 15x more points than
    its 2 048.)"""
    from facecli.evaluate import search

    monkeypatch.setenv("FACECLI_BLOCK_MB", "0.25")
    monkeypatch.setattr(search, "FINE_PATCHES", 256)
    p = 10000
    small, large = _peak(10, p), _peak(40, p)
    data = 40 * 3 * p * 8
    assert large < 0.5 * data, (small, large, data)
    assert large < 1.5 * small, (small, large)


def test_non_finite_or_misfit_data_is_refused_in_one_line():
    X, valid = _smooth_stack(np.random.default_rng(3), 5, 50)
    X[2, 7] = np.nan
    with pytest.raises(MisfitError, match="^texture vectors hold non-finite values$"):
        PartData(X, valid, part="texture")
    with pytest.raises(MisfitError, match=r"^shape vectors \(5, 149\) are not \(k, 3p\)$"):
        PartData(X[:, :-1], valid)
    with pytest.raises(MisfitError, match="do not fit"):
        PartData(X, valid[:, :-1])
