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
