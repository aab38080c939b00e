"""Prune the template to the extent every scan covers (prune), and cut each registration to it (crop)."""

import numpy as np

from facecli.errors import InputError
from facecli.geometry import meshops
from facecli.geometry.flatten import flatten


def prune_template(vertices, faces, border, over_hole=None):
    """Which template vertices to keep: those that land on no scan's outer border.

    vertices (n, 3), faces (m, 3): the full template; border: (k, n) bool, True where registration i put
    vertex j on scan i's outer border; over_hole (k, n) bool or None: where it put vertex j over
    a hole of scan i (not valid, not on the border). Keeps the largest connected piece of the
    faces whose three vertices all stay, and closes its holes (meshops.close_holes) but those
    the scans share (with over_hole: the registrations put at least a tenth of the hole's rim
    over holes of theirs, as at open eyes and mouth), which stay holes of the model. Returns
    (kept vertex indices (n',) into the full template, pruned faces (m', 3) indexing the kept
    vertices).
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
    # (triangles over the rim, no new points), so its texture space covers them too; a hole
    # the scans have too (open eyes, an open mouth) stays one
    share = None if over_hole is None else np.asarray(over_hole, bool).mean(axis=0)[kept]
    return kept, np.concatenate([F, meshops.close_holes(F, vertices[kept], over_hole=share)])




def has_colour(mesh):
    """Whether a scan Mesh carries colour: a texture image with texture coordinates, or
    per-vertex colours."""
    return mesh.colors is not None or (mesh.texture is not None and mesh.uv is not None)


def _own_texture_space(template, kept):
    """Whether the template's own texture coordinates can be the model's texture space on the
    kept vertices (n',): present on each, and one per vertex there (no seam among the faces
    between kept vertices)."""
    if template.uv is None or not np.isfinite(template.uv[kept]).all():
        return False
    if template.faces_uv is None:
        return True
    inside = np.zeros(len(template.vertices), bool)
    inside[kept] = True
    sel = inside[template.faces].all(axis=1)
    corners = template.uv_table[template.faces_uv[sel]]
    return bool(np.allclose(corners, template.uv[template.faces[sel]], atol=1e-9))


def prune(template, borders, landmarks, over_hole=None):
    """The pruned template and its landmarks.

    template: the full (cleaned) template Mesh; borders (k, n) bool and over_hole (k, n) bool
    or None from the k registrations (see prune_template); landmarks (9, 3) mm on the full template. Returns (pruned Mesh: the
    kept vertices and faces, with property full_index (n',) = each vertex's index in the full
    template; the landmarks snapped onto it, a dict as stages.annotate.snap_landmarks returns;
    space: what its texture coordinates (pruned.uv) are). space is "template" when the
    template's own texture coordinates are on every kept vertex without seams (they stay the
    model's texture space), "made" when the template carries colour (has_colour) but no such
    coordinates (vertex colours, an atlas with seams): then pruned.uv is a seam-free flattening
    of the pruned template (geometry.flatten) that texture_in_space fills, and None for a
    template without colour (a shape-only model; pruned.uv None). Pruning itself never needs
    texture coordinates; a template that keeps holes (those the scans share) gets one too, its
    holes filled for the flattening only. Raises LandmarkError when pruning cut off a landmark,
    InputError when a texture space must be made and the pruned template is no disc with its
    holes filled.
    """
    from facecli.formats.mesh import Mesh
    from facecli.stages.annotate import snap_landmarks

    kept, faces = prune_template(template.vertices, template.faces, borders, over_hole)
    V = template.vertices[kept]
    if _own_texture_space(template, kept):
        uv, space = template.uv[kept], "template"
    elif has_colour(template):
        uv, space = flatten(V, faces, landmarks), "made"
    else:
        uv, space = None, None
    pruned = Mesh(V, faces, uv, None, {"full_index": kept.astype(np.float64)})
    return pruned, snap_landmarks(landmarks, pruned), space


def texture_in_space(pruned, template, image, size):
    """The template's own colour in the pruned template's texture space (prune's made one),
    for the image beside template.ply: RGBA (H, W, 4) float32, sRGB-encoded colour, alpha = the
    texels the template supplies.

    pruned: the pruned Mesh (uv, property full_index); template: the full template Mesh, its
    colour in `image` (h, w, 3) linear RGB through its texture coordinates, or on its vertices
    (image None); size (W, H).
    """
    from facecli.formats.images import linear_to_srgb
    from facecli.formats.mesh import Mesh
    from facecli.stages.texwarp import warp_texture

    itself = Mesh(pruned.vertices, pruned.faces, None, None,
                  {"valid": np.ones(len(pruned.vertices))})
    out, _ = warp_texture(pruned, template, image, size, "dense", itself)
    out[:, :, :3] = linear_to_srgb(out[:, :, :3])
    return out


def crop(registration, pruned):
    """A registration against the full template, cut to the pruned template.

    registration: Mesh in the full template's topology with per-vertex `valid` (and `moved`,
    `confidence`);
    pruned: the pruned template Mesh (property full_index). Returns the Mesh in the pruned
    topology: vertices (n', 3), pruned.faces, props valid (and moved, confidence); no texture coordinates
    (the model's texture space is the pruned template's). Raises InputError when the two do not
    belong together.
    """
    from facecli.formats.mesh import Mesh

    if "full_index" not in pruned.props:
        raise InputError("the template is not a pruned template (no full_index property)")
    idx = pruned.props["full_index"].astype(np.int64)
    if idx.max() >= len(registration.vertices) or "valid" not in registration.props:
        raise InputError("not a registration against this template's full version")
    props = {k: registration.props[k][idx] for k in ("valid", "moved", "confidence")
             if k in registration.props}
    return Mesh(registration.vertices[idx], pruned.faces, None, None, props)
