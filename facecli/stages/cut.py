"""A segment's labels and the part of a segmented scan the later stages work on.

`facecli segment` (stages.segment) labels every vertex of a cleaned scan; register,
landmark-auto and fit read those labels and work on the face and the skin beside it
(cut_to_face). Kept apart from the segmentation itself, which the stages that only read a
segment do not import (its imports cost register about 0.13 s a process).
"""

import numpy as np

from facecli.geometry import meshops

FACE, HAIR, SKIN, CLOTH = 0, 1, 2, 3
LABEL_NAMES = ("face", "hair", "other skin", "clothing")


def summary(label):
    """Counts per label (4,) and the one line that says what was cut."""
    n = np.bincount(label, minlength=4)
    total = max(int(n.sum()), 1)
    parts = [f"{LABEL_NAMES[k]} {n[k]} ({100 * n[k] / total:.0f} %)" for k in range(4)]
    return n, ", ".join(parts)


MARGIN_MM = 30.0        # cut_to_face: other skin kept this near the face (a face-cropped
                        # scan's band beyond the template's extent is up to about 20 mm wide)


def cut_to_face(mesh, label, margin=MARGIN_MM):
    """The part of a segmented scan the later stages work on: the face and the other skin within
    `margin` mm of it (never hair or clothing: they would pull the face), its largest piece.

    mesh: the cleaned scan (Mesh); label (n,) its segment's labels. Returns (Mesh, faces (r',)
    the indices of the kept faces in mesh.faces), or (mesh, None) when nothing would be cut: a
    face-cropped scan goes on exactly as it came. The cut mesh keeps the vertices' texture
    coordinates, colours and texture; its `boundary` labels are its own.
    """
    from facecli._imports import kdtree_class
    from facecli.formats.mesh import Mesh

    label = np.asarray(label)
    V, F = mesh.vertices, np.asarray(mesh.faces)
    if len(label) != len(V):
        raise ValueError(f"the segment has {len(label)} vertices, the scan {len(V)}")
    face = label == FACE
    if not face.any():
        raise ValueError("the segment labels no vertex face")
    near = np.zeros(len(V), bool)
    skin = np.flatnonzero(label == SKIN)
    if len(skin):
        near[skin] = kdtree_class()(V[face]).query(V[skin], distance_upper_bound=margin)[0] <= margin
    keep_v = face | near
    keep = keep_v[F].all(1)
    if keep.all():
        return mesh, None
    comp = meshops.components(F[keep], len(V))
    corner = comp[F[keep][:, 0]]
    kept = np.flatnonzero(keep)[corner == np.bincount(corner).argmax()]
    used, Fs = meshops.remove_unreferenced(V, F[kept])
    props = {"boundary": meshops.boundary_labels(V[used], Fs).astype(np.uint8)}
    sub = Mesh(V[used], Fs, uv=None if mesh.uv is None else mesh.uv[used],
               texture=mesh.texture, props=props,
               colors=None if mesh.colors is None else mesh.colors[used])
    return sub, kept
