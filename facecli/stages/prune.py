"""Prune the template to the extent every scan covers, and crop registrations to it."""

import numpy as np

from facecli.errors import InputError
from facecli.geometry import meshops


def prune_template(faces, n_vertices, border):
    """Which template vertices to keep: those that land on no scan's outer border.

    faces: (m, 3) template triangles; border: (k, n) bool, True where registration i put
    vertex j on scan i's outer border. Keeps the largest connected piece of the faces whose
    three vertices all stay. Returns (kept vertex indices (n',) into the full template,
    pruned faces (m', 3) indexing the kept vertices).
    """
    keep = ~np.asarray(border, bool).any(axis=0)
    F = faces[keep[faces].all(axis=1)]
    if len(F) == 0:
        raise InputError("pruning left no template: no template point lies inside every scan")
    comp = meshops.components(F, n_vertices)
    largest = np.bincount(comp[F[:, 0]]).argmax()
    F = F[comp[F[:, 0]] == largest]
    kept, F = meshops.remove_unreferenced(np.arange(n_vertices), F)
    return kept, F
