"""The paper's vector layout of point sets: s = (x0…xn, y0…yn, z0…zn)."""

import numpy as np


def to_paper_layout(points):
    """(k, n, 3) points to (k, 3n) vectors s = (x0…xn, y0…yn, z0…zn)."""
    return np.ascontiguousarray(np.transpose(points, (0, 2, 1)).reshape(len(points), -1))


def from_paper_layout(vectors):
    """(…, 3n) vectors (x0…xn, y0…yn, z0…zn) to (…, n, 3) points."""
    v = np.asarray(vectors)
    return np.swapaxes(v.reshape(v.shape[:-1] + (3, -1)), -1, -2)
