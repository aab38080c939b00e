"""Align the registered shapes: generalized partial Procrustes (size kept unless asked)."""

import numpy as np

from facecli.geometry.procrustes import generalized_procrustes


def align_shapes(shapes, valid, scale=False):
    """Generalized Procrustes analysis of registered shapes with missing points.

    shapes: (k, n, 3) mm, each in its scan's frame; valid: (k, n) bool (False = missing, given
    zero weight). scale: also remove size (full Procrustes); default keeps size.
    Returns dict: aligned (k, n, 3), mean (n, 3), rotations (k, 3, 3), scales (k,),
    translations (k, 3), with aligned_i = scale_i · R_i · shape_i + t_i.
    """
    aligned, mean, tr = generalized_procrustes(shapes, valid.astype(np.float64), scale=scale)
    return {"aligned": aligned, "mean": mean,
            "rotations": np.stack([R for R, _, _ in tr]),
            "scales": np.array([s for _, s, _ in tr]),
            "translations": np.stack([t for _, _, t in tr])}


def to_paper_layout(points):
    """(k, n, 3) points to (k, 3n) vectors s = (x0…xn, y0…yn, z0…zn)."""
    return np.ascontiguousarray(np.transpose(points, (0, 2, 1)).reshape(len(points), -1))


def from_paper_layout(vectors):
    """(…, 3n) vectors (x0…xn, y0…yn, z0…zn) to (…, n, 3) points."""
    v = np.asarray(vectors)
    return np.swapaxes(v.reshape(v.shape[:-1] + (3, -1)), -1, -2)


def align_textures(textures, valid, tol=1e-7, max_iter=100):
    """1-D Procrustes of textures: remove each one's intensity and colour balance.

    textures: (k, q, 3) sRGB values in [0, 1]; valid: (k, q) bool (False = missing texel, no
    weight). Each texture's channels get a gain and an offset fitted (least squares over its
    valid texels) to the evolving mean texture, until the mean settles. The mean is pinned so
    that it stays displayable: per channel, its mean and standard deviation over the texels are
    those of the inputs' plain average. Returns dict: aligned (k, q, 3), mean (q, 3),
    gain (k, 3), offset (k, 3), with aligned = gain · texture + offset.
    """
    T = np.asarray(textures, np.float64)
    w = np.asarray(valid, np.float64)
    k = len(T)
    wsum = np.maximum(w.sum(0), 1e-12)[:, None]
    average = (T * w[:, :, None]).sum(0) / wsum
    seen = w.sum(0) > 0
    target_mean, target_std = average[seen].mean(0), average[seen].std(0)
    mean = average.copy()
    gain, offset = np.ones((k, 3)), np.zeros((k, 3))
    for _ in range(max_iter):
        for i in range(k):
            ok = w[i] > 0
            for c in range(3):
                A = np.c_[T[i, ok, c], np.ones(int(ok.sum()))]
                (gain[i, c], offset[i, c]), *_ = np.linalg.lstsq(A, mean[ok, c], rcond=None)
        aligned = T * gain[:, None] + offset[:, None]
        new = (aligned * w[:, :, None]).sum(0) / wsum
        m, s = new[seen].mean(0), new[seen].std(0)
        new = (new - m) / np.where(s > 0, s, 1.0) * target_std + target_mean
        change = np.abs(new - mean)[seen].max(initial=0.0)
        mean = new
        if change < tol:
            break
    # one last fit onto the final mean
    for i in range(k):
        ok = w[i] > 0
        for c in range(3):
            A = np.c_[T[i, ok, c], np.ones(int(ok.sum()))]
            (gain[i, c], offset[i, c]), *_ = np.linalg.lstsq(A, mean[ok, c], rcond=None)
    return {"aligned": T * gain[:, None] + offset[:, None], "mean": mean, "gain": gain,
            "offset": offset}
