"""Align the registered shapes (generalized partial Procrustes, size kept unless asked) and
their warped textures (1-D Procrustes: intensity and colour balance removed).

Out of core: the shapes and textures are read once each (textures twice: the mask, then the
texels) into scratch files (facecli.outofcore) and every iteration sweeps those a run of scans
at a time, so memory holds a few scans, the mean shape and the mean texture, never the stack.
The large outputs are facecli.formats.archive.RowStream values, computed run by run as they
are written.
"""

import numpy as np

from facecli.formats.archive import RowStream
from facecli.geometry.layout import to_paper_layout
from facecli.geometry.pca import gain_offset
from facecli.geometry.procrustes import rigid_fit
from facecli.outofcore import RowStore


def _store_rows(items, k, dtype):
    """A RowStore of k rows read one by one from the sequence `items`."""
    store = None
    for i in range(k):
        row = np.asarray(items[i])
        if store is None:
            store = RowStore(k, row.shape, dtype)
        elif row.shape != store.row:
            raise ValueError(f"item {i} has shape {row.shape}, item 0 {store.row}")
        store.write_rows(i, row)
    return store


def _weights(valid):
    """Missing points have zero weight."""
    return valid.astype(np.float64)


def align_shapes(shapes, valid, scale=False, tol=1e-9, max_iter=100):
    """Generalized Procrustes analysis of registered shapes with missing points.

    shapes: (k, n, 3) mm, each in its scan's frame — an array, or any sequence of k (n, 3)
    arrays read on demand (each item read once, shape i just before valid i); valid: (k, n)
    bool or a sequence of k (n,) bool (False = missing, given zero weight). scale: also remove size (full Procrustes);
    default keeps size. Each shape is rotated and translated (and scaled) onto the evolving
    mean, kept in the first shape's frame (with `scale`, its centroid size pinned to the
    inputs' mean centroid size), until the mean moves less than `tol` mm RMS.
    Returns dict: aligned (a RowStream of the (k, 3n) aligned shapes in the paper layout),
    mean (n, 3), rotations (k, 3, 3), scales (k,), translations (k, 3), rms_mm (RMS distance
    to the mean), with aligned_i = scale_i · R_i · shape_i + t_i.
    """
    k = len(shapes)
    raw = ok = None
    for i in range(k):  # shape i and its valid flags together: one file read per scan
        s, v = np.asarray(shapes[i], np.float64), np.asarray(valid[i], bool)
        if raw is None:
            raw, ok = RowStore(k, s.shape, np.float64), RowStore(k, v.shape, bool)
        elif s.shape != raw.row or v.shape != ok.row:
            raise ValueError(f"shape {i} is {s.shape} with {v.shape} flags, shape 0 "
                             f"{raw.row} with {ok.row}")
        raw.write_rows(i, s)
        ok.write_rows(i, v)
    n = raw.row[0]
    mean = raw.rows(0, 1)[0].copy()
    size0 = None
    if scale:
        sizes = [np.sqrt(((s - s.mean(0)) ** 2).sum()) for _, run in raw.numbered_runs() for s in run]
        size0 = float(np.mean(sizes))

    def fits(target):
        """The transforms onto `target`, and Σ w·aligned, Σ w, Σ aligned (for the next mean)."""
        tr, wsum_x, wsum, plain = [], np.zeros((n, 3)), np.zeros(n), np.zeros((n, 3))
        for i0, run in raw.numbered_runs():
            w = _weights(ok.rows(i0, i0 + len(run)))
            for s, wi in zip(run, w):
                R, c, t = rigid_fit(s, target, wi, scale)
                a = c * s @ R.T + t
                tr.append((R, c, t))
                wsum_x += a * wi[:, None]
                wsum += wi
                plain += a
        return tr, wsum_x, wsum, plain

    prev = np.inf
    for _ in range(max_iter):
        _, wsum_x, wsum, plain = fits(mean)
        new_mean = wsum_x / np.maximum(wsum, 1e-12)[:, None]
        new_mean[wsum == 0] = plain[wsum == 0] / k
        if scale:
            c = new_mean.mean(0)
            new_mean = c + (new_mean - c) * size0 / np.sqrt(((new_mean - c) ** 2).sum())
        change = np.sqrt(((new_mean - mean) ** 2).sum(1).mean())
        mean = new_mean
        if change < tol or abs(prev - change) < tol * 1e-3:
            break
        prev = change
    # the returned transforms are the fits onto the returned mean
    tr = fits(mean)[0]
    R = np.stack([t[0] for t in tr])
    s = np.array([t[1] for t in tr])
    t = np.stack([t[2] for t in tr])

    def aligned_runs():
        for i0, run in raw.numbered_runs():
            sl = slice(i0, i0 + len(run))
            pts = s[sl, None, None] * np.einsum("kij,knj->kni", R[sl], run) + t[sl, None]
            yield to_paper_layout(pts)

    sq = 0.0
    for i0, run in raw.numbered_runs():
        sl = slice(i0, i0 + len(run))
        pts = s[sl, None, None] * np.einsum("kij,knj->kni", R[sl], run) + t[sl, None]
        sq += float(((pts - mean) ** 2).sum())
    return {"aligned": RowStream((k, 3 * n), np.float64, aligned_runs), "mean": mean,
            "rotations": R, "scales": s, "translations": t,
            "rms_mm": float(np.sqrt(sq / (k * n))), "valid": ok}


def texture_mask(images, min_coverage=0.5):
    """The texels to model: (H, W) bool, valid (alpha > 0.5) in at least `min_coverage` of the
    scans. images: (k, H, W, 4) or a sequence of k (H, W, 4) (read once each)."""
    count = None
    for i in range(len(images)):
        ok = np.asarray(images[i])[..., 3] > 0.5
        count = ok.astype(np.int64) if count is None else count + ok
    return count / len(images) >= max(min_coverage, 1e-9)


def stack_textures(images, mask):
    """Scratch stores of the texels to model: (textures (k, q, 3) float32 sRGB-encoded in
    [0, 1] (what the paper's 8-bit images hold), valid (k, q) bool), from the images (k, H, W,
    4) linear RGB with alpha = mask (texwarp's EXRs), or a sequence of them (read once each)."""
    from facecli.formats.images import linear_to_srgb

    k, q = len(images), int(mask.sum())
    tex, ok = RowStore(k, (q, 3), np.float32), RowStore(k, (q,), bool)
    for i in range(k):
        im = np.asarray(images[i])
        if im.shape[:2] != mask.shape:
            raise ValueError(f"image {i} is {im.shape[1]}x{im.shape[0]}, the first "
                             f"{mask.shape[1]}x{mask.shape[0]}")
        tex.write_rows(i, linear_to_srgb(im[mask, :3]))
        ok.write_rows(i, im[mask, 3] > 0.5)
    return tex, ok


def align_textures(textures, valid, tol=1e-7, max_iter=100):
    """1-D Procrustes of textures: remove each one's intensity and colour balance.

    textures: (k, q, 3) sRGB values in [0, 1], or a RowStore of them; valid: (k, q) bool or a
    RowStore (False = missing texel, no weight). Each texture's channels get a gain and an
    offset fitted (least squares over its valid texels) to the evolving mean texture, until
    the mean settles. The mean is pinned so that it stays displayable: per channel, its mean
    and standard deviation over the texels are those of the inputs' plain average. Each
    iteration sweeps the textures a run at a time. Returns dict: aligned (k, q, 3) (for array
    inputs; for RowStores a RowStream of the (k, 3q) float32 aligned textures in the paper
    layout), mean (q, 3), gain (k, 3), offset (k, 3), with aligned = gain · texture + offset.
    """
    arrays = not isinstance(textures, RowStore)
    T = _store_rows(np.asarray(textures, np.float64), len(textures), np.float64) if arrays \
        else textures
    V = _store_rows(np.asarray(valid, bool), len(valid), bool) if arrays else valid
    k, q = T.k, T.row[0]

    def sweep(mean=None):
        """Σ w·aligned, Σ w over the texels (aligned by fits onto `mean`; none: as given),
        and the gains and offsets."""
        acc, wsum = np.zeros((q, 3)), np.zeros(q)
        gain, offset = np.ones((k, 3)), np.zeros((k, 3))
        for i0, run in T.numbered_runs():
            w = V.rows(i0, i0 + len(run))
            for j, (x, ok) in enumerate(zip(run, w)):
                x = x.astype(np.float64)
                if mean is not None:
                    gain[i0 + j], offset[i0 + j] = gain_offset(x[ok], mean[ok])
                acc[ok] += x[ok] * gain[i0 + j] + offset[i0 + j]
                wsum += ok
        return acc, wsum, gain, offset

    acc, wsum, _, _ = sweep()
    seen = wsum > 0
    average = acc / np.maximum(wsum, 1e-12)[:, None]
    target_mean, target_std = average[seen].mean(0), average[seen].std(0)
    mean = average
    for _ in range(max_iter):
        acc, _, gain, offset = sweep(mean)
        new = acc / np.maximum(wsum, 1e-12)[:, None]
        m, s = new[seen].mean(0), new[seen].std(0)
        new = (new - m) / np.where(s > 0, s, 1.0) * target_std + target_mean
        change = np.abs(new - mean)[seen].max(initial=0.0)
        mean = new
        if change < tol:
            break
    # one last fit onto the final mean
    gain, offset = np.ones((k, 3)), np.zeros((k, 3))
    for i0, run in T.numbered_runs():
        w = V.rows(i0, i0 + len(run))
        for j, (x, ok) in enumerate(zip(run, w)):
            gain[i0 + j], offset[i0 + j] = gain_offset(x[ok].astype(np.float64), mean[ok])

    def aligned_runs():
        for i0, run in T.numbered_runs():
            sl = slice(i0, i0 + len(run))
            a = run * gain[sl, None] + offset[sl, None]
            yield np.ascontiguousarray(a.transpose(0, 2, 1), np.float32).reshape(len(run), -1)

    out = {"mean": mean, "gain": gain, "offset": offset}
    if arrays:
        out["aligned"] = T.rows(0, k) * gain[:, None] + offset[:, None]
    else:
        out["aligned"] = RowStream((k, 3 * q), np.float32, aligned_runs)
    return out


def align(shapes, valid, faces, uv, names, scale=False, images=None, min_coverage=0.5):
    """Align registered shapes (k, n, 3) mm with valid (k, n) bool and, given, their warped
    textures `images` (k, H, W, 4) (see stack_textures); faces (m, 3), uv (n, 2) and names (k,)
    are the stack's topology, texture coordinates (zeros: none) and face names. shapes, valid
    and images may be sequences of k items read on demand (facecli.outofcore.Lazy: one scan's
    file at a time); shapes and valid are read once, images twice.

    Returns (arrays, report): the aligned.npz arrays of docs/formats.md in the file's order but
    for provenance (shapes (k, 3n) float64 and mean_shape (3n,) in the paper layout, valid,
    rotations, scales, translations, scaled; with images also textures (k, 3q) float32,
    texture_valid, mean_texture (3q,), texture_gain, texture_offset (k, 3), texture_mask
    (H, W)); shapes, valid, textures and texture_valid are RowStreams, computed as they are
    written (archive.save_npz). report: rms_mm (RMS distance to the mean); missing_points;
    texels; missing_texels.
    """
    k = len(shapes)
    res = align_shapes(shapes, valid, scale=scale)
    ok = res["valid"]
    missing_points = sum(int((~run).sum()) for _, run in ok.numbered_runs())
    arrays = {"names": names, "shapes": res["aligned"],
              "valid": RowStream(ok.shape, bool, lambda: (run for _, run in ok.numbered_runs())),
              "mean_shape": to_paper_layout(res["mean"][None])[0],
              "rotations": res["rotations"], "scales": res["scales"],
              "translations": res["translations"], "faces": faces, "uv": uv,
              "scaled": np.array(scale)}
    report = {"rms_mm": res["rms_mm"], "missing_points": missing_points}
    if images is not None:
        if len(images) != k:
            raise ValueError(f"{len(images)} textures for {k} shapes")
        mask = texture_mask(images, min_coverage)
        tex, tvalid = stack_textures(images, mask)
        tres = align_textures(tex, tvalid)
        arrays.update({
            "textures": tres["aligned"],
            "texture_valid": RowStream(tvalid.shape, bool,
                                       lambda: (run for _, run in tvalid.numbered_runs())),
            "mean_texture": tres["mean"].T.ravel(),
            "texture_gain": tres["gain"], "texture_offset": tres["offset"],
            "texture_mask": mask})
        report.update({"texels": int(mask.sum()),
                       "missing_texels": sum(int((~run).sum()) for _, run in tvalid.numbered_runs())})
    return arrays, report
