"""Prune the template to the extent every scan covers (prune), and cut each registration to it (crop)."""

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


def prune(template, borders, landmarks):
    """The pruned template and its landmarks.

    template: the full (cleaned) template Mesh, with texture coordinates on every vertex it
    keeps; borders (k, n) bool from the k registrations (see prune_template); landmarks (9, 3)
    mm on the full template. Returns (pruned Mesh: the kept vertices, faces and uv, with
    property full_index (n',) = each vertex's index in the full template; the landmarks snapped
    onto it, a dict as stages.annotate.snap_landmarks returns). Raises InputError without
    texture coordinates, LandmarkError when pruning cut off a landmark.
    """
    from facecli.formats.mesh import Mesh
    from facecli.stages.annotate import snap_landmarks

    kept, faces = prune_template(template.vertices, template.faces, borders)
    if template.uv is None or not np.isfinite(template.uv[kept]).all():
        raise InputError("the template needs texture coordinates on every vertex")
    pruned = Mesh(template.vertices[kept], faces, template.uv[kept], None,
                  {"full_index": kept.astype(np.float64)})
    return pruned, snap_landmarks(landmarks, pruned)


def crop(registration, pruned):
    """A registration against the full template, cut to the pruned template.

    registration: Mesh in the full template's topology with per-vertex `valid` (and `moved`);
    pruned: the pruned template Mesh (property full_index). Returns the Mesh in the pruned
    topology: vertices (n', 3), pruned.faces, pruned.uv, props valid (and moved). Raises
    InputError when the two do not belong together.
    """
    from facecli.formats.mesh import Mesh

    if "full_index" not in pruned.props:
        raise InputError("the template is not a pruned template (no full_index property)")
    idx = pruned.props["full_index"].astype(np.int64)
    if idx.max() >= len(registration.vertices) or "valid" not in registration.props:
        raise InputError("not a registration against this template's full version")
    props = {k: registration.props[k][idx] for k in ("valid", "moved") if k in registration.props}
    return Mesh(registration.vertices[idx], pruned.faces, pruned.uv, None, props)
