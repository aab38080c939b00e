"""The training data of one model part, streamed: read once by runs of scans into scratch files
laid out by blocks of points, then swept block by block (every scan's values of a few
thousand points, all three coordinates), completed as the model fills missing data, so that
no step holds more than a block of data (FACECLI_BLOCK_MB) besides k × k matrices.

PartData(data, valid, model) takes (k, 3p) vectors in the paper layout (x block, y block, z
block) and (k, p) valid flags as arrays or as archive members read by runs
(facecli.formats.archive.NpzMember); `scan` is the first sweep (column means, the k × k Gram
matrix of the centred data, the centred data at chosen evaluation points into a disk-backed
array); `sweep` yields the completed blocks for later ones.
"""

import numpy as np

from facecli.outofcore import ColumnStore, RowStore, block_bytes, disk_array, release


class MisfitError(ValueError):
    """The aligned vectors do not fit the model they are said to have built (or are too few)."""


def _runs(a, rows):
    """Consecutive runs of `rows` rows of an array or an NpzMember."""
    if hasattr(a, "runs"):
        yield from a.runs(rows)
        return
    for i in range(0, len(a), rows):
        yield np.asarray(a[i:i + rows])


def _coords(a, e, p):
    """Column indices (3(e − a),) of points a…e−1 in the paper layout of p points."""
    r = np.arange(a, e)
    return np.concatenate([r, r + p, r + 2 * p])


class PartData:
    """One part's training vectors (k, 3p), kept in scratch files by blocks of points.

    data: (k, 3p) array or NpzMember (float32 stays float32 on disk, else float64); valid:
    (k, p) bool (array or NpzMember) or None (all valid); model: None when data is complete,
    else (mean (3p,), basis (3p, m) array or NpzMember, params (k, m)) of the model built from
    it — each missing entry is then filled with x̄ + Φ b_i (measures.training_data), as the
    block is read. part: the part's name in error messages. Non-finite values raise
    MisfitError (an NpzMember raises InputError naming its file).
    """

    def __init__(self, data, valid=None, model=None, part="shape"):
        if len(data.shape) != 2 or data.shape[1] % 3:
            raise MisfitError(f"{part} vectors {tuple(data.shape)} are not (k, 3p)")
        self.k, self.d = (int(n) for n in data.shape)
        self.p = self.d // 3
        if valid is not None and tuple(valid.shape) != (self.k, self.p):
            raise MisfitError(f"{part} vectors {tuple(data.shape)} and valid mask "
                              f"{tuple(valid.shape)} do not fit")
        k, p = self.k, self.p
        dtype = np.float32 if np.dtype(data.dtype) == np.float32 else np.float64
        pb = max(1, block_bytes() // (24 * max(k, 1)))          # points per block
        self.ranges = [(a, min(a + pb, p)) for a in range(0, p, pb)]
        self.store = ColumnStore(k, self.d, dtype, block_cols=3 * pb)
        self.valid = ColumnStore(k, p, np.uint8, block_cols=pb)
        perm = np.concatenate([_coords(a, e, p) for a, e in self.ranges])
        rows = max(1, block_bytes() // (8 * self.d))
        vruns = _runs(valid, rows) if valid is not None else None
        self.any_missing = False
        i0 = 0
        for run in _runs(data, rows):
            if not np.isfinite(run).all():
                raise MisfitError(f"{part} vectors hold non-finite values")
            v = np.ones((len(run), p), bool) if vruns is None else np.asarray(next(vruns), bool)
            self.any_missing |= not v.all()
            self.store.write_rows(i0, np.asarray(run)[:, perm])
            self.valid.write_rows(i0, v.view(np.uint8))
            i0 += len(run)
        self.model = None
        if model is not None and self.any_missing:
            mean, basis, params = model
            self.mean = np.asarray(mean, np.float64)
            self.params = np.asarray(params, np.float64)
            m = self.params.shape[1]
            if hasattr(basis, "runs"):  # an archive member: rows copied into a scratch file
                store = RowStore(self.d, (m,), np.float64)
                j = 0
                for run in basis.runs(max(1, block_bytes() // (8 * max(m, 1)))):
                    store.write_rows(j, run)
                    j += len(run)
                basis = store
            self.model = basis
        self._scan = None

    def _basis_rows(self, a, e):
        if isinstance(self.model, RowStore):
            p = self.p
            return np.concatenate([self.model.rows(a + c * p, e + c * p) for c in range(3)])
        return np.asarray(self.model, np.float64)[_coords(a, e, self.p)]

    def sweep(self):
        """Blocks in point order: (a, e, X (k, 3(e − a)) completed float64 vectors of points
        a…e−1 (x, y, z columns), invalid (k, e − a) bool)."""
        for b, (a, e) in enumerate(self.ranges):
            X = np.array(self.store.block(b), np.float64)
            invalid = self.valid.block(b) == 0
            if self.model is not None and invalid.any():
                rows = np.flatnonzero(invalid.any(1))
                fill = self.mean[_coords(a, e, self.p)] + self.params[rows] @ \
                    self._basis_rows(a, e).T
                sub = X[rows]
                miss = np.tile(invalid[rows], (1, 3))
                sub[miss] = fill[miss]
                X[rows] = sub
            yield a, e, X, invalid

    def scan(self, subsets=(), dtype=np.float32):
        """The first sweep (cached; swept again only for new subsets): dict mean (3p,), gram (k, k) of the centred data, count
        (k,) valid points, and per evaluation-point subset (sorted point indices (m,)) a dict
        points, Z (k, 3m) disk-backed centred data at those points (dtype), valid (k, m),
        gram (k, k) of those columns."""
        have = [] if self._scan is None else [s["points"] for s in self._scan["subsets"]]
        new = [np.asarray(q) for q in subsets
               if not any(np.array_equal(h, q) for h in have)]
        if self._scan is not None and not new:
            return self._scan
        subsets = have + new
        k, p = self.k, self.p
        G = np.zeros((k, k))
        mean = np.empty(self.d)
        count = np.zeros(k)
        subs = []
        for pts in subsets:
            Z, _ = disk_array((k, 3 * len(pts)), dtype)
            subs.append({"points": np.asarray(pts), "Z": Z, "valid": np.zeros((k, len(pts)), bool),
                         "gram": np.zeros((k, k))})
        for a, e, X, invalid in self.sweep():
            mu = X.mean(0)
            Z = X - mu
            G += Z @ Z.T
            mean[_coords(a, e, p)] = mu
            count += (~invalid).sum(1)
            nb = e - a
            for s in subs:
                pts, m = s["points"], len(s["points"])
                lo, hi = np.searchsorted(pts, [a, e])
                if hi == lo:
                    continue
                sel = pts[lo:hi] - a
                Zs = Z[:, np.concatenate([sel, sel + nb, sel + 2 * nb])]
                n = hi - lo
                for c in range(3):
                    s["Z"][:, c * m + lo:c * m + hi] = Zs[:, c * n:(c + 1) * n]
                release(s["Z"])
                s["valid"][:, lo:hi] = ~invalid[:, sel]
                s["gram"] += Zs @ Zs.T
        self._scan = {"mean": mean, "gram": G, "count": count, "subsets": subs}
        return self._scan

    def residual_distances(self, alphas, folds):
        """Mean per-point distances of residuals α Z (Z the centred data) over the valid
        points of the row's fold: for each (alpha (R, k), fold (R,)) pair a (R,) array."""
        scan = self.scan()
        out = [np.zeros(len(al)) for al in alphas]
        for a, e, X, invalid in self.sweep():
            Z = X - X.mean(0)
            nb = e - a
            step = max(1, block_bytes() // (8 * 3 * nb))
            for al, fold, o in zip(alphas, folds, out):
                for s in range(0, len(al), step):
                    R = al[s:s + step] @ Z
                    sq = R[:, :nb] ** 2 + R[:, nb:2 * nb] ** 2 + R[:, 2 * nb:] ** 2
                    o[s:s + step] += (np.sqrt(sq) * ~invalid[fold[s:s + step]]).sum(1)
        for fold, o in zip(folds, out):
            n = scan["count"][fold]
            o /= np.where(n > 0, n, 1.0)
        return out

    def basis_signs(self, coef):
        """(r,) signs ±1 making each column of the basis Zᵀ coef (coef (k, r)) positive at its
        entry of largest magnitude (measures.canonical_signs, without the (3p, r) basis)."""
        r = coef.shape[1]
        best = np.full(r, -1.0)
        sign = np.ones(r)
        for *_, X, _ in self.sweep():
            B = (X - X.mean(0)).T @ coef
            i = np.argmax(np.abs(B), axis=0)
            top = B[i, np.arange(r)]
            upd = np.abs(top) > best
            best[upd] = np.abs(top[upd])
            sign[upd] = np.where(top[upd] < 0, -1.0, 1.0)
        return sign


def directions(Z, T, dtype):
    """The disk-backed (R, 3m) rows T Z (T (R, k), Z (k, 3m) disk-backed), by column runs."""
    R, k = T.shape
    m3 = Z.shape[1]
    D, _ = disk_array((R, m3), dtype)
    step = max(1, block_bytes() // (8 * max(R, k, 1)))
    for a in range(0, m3, step):
        D[:, a:a + step] = T @ np.asarray(Z[:, a:a + step], np.float64)
        release(D)
        release(Z)
    return D
