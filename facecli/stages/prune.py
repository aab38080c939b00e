"""Prune the template to the extent every scan covers, and crop registrations to it."""

import numpy as np

from facecli.errors import InputError
from facecli.geometry import meshops


def prune_template(vertices, faces, border):
    """Which template vertices to keep: those that land on no scan's outer border.

    vertices (n, 3), faces (m, 3): the full template; border: (k, n) bool, True where registration i put
    vertex j on scan i's outer border. Keeps the largest connected piece of the faces whose
    three vertices all stay, and closes its holes (meshops.close_holes). Returns (kept vertex
    indices (n',) into the full template, pruned faces (m', 3) indexing the kept vertices).
    """
    n_vertices = len(vertices)
    keep = ~np.asarray(border, bool).any(axis=0)
    F = faces[keep[faces].all(axis=1)]
    if len(F) == 0:
        raise InputError("pruning left no template: no template point lies inside every scan")
    comp = meshops.components(F, n_vertices)
    largest = np.bincount(comp[F[:, 0]]).argmax()
    F = F[comp[F[:, 0]] == largest]
    kept, F = meshops.remove_unreferenced(np.arange(n_vertices), F)
    # the template scan's own holes would be holes in every face of the model: close them
    # (triangles over the rim, no new points), so its texture space covers them too
    return kept, np.concatenate([F, meshops.close_holes(F, vertices[kept])])
