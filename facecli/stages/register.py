"""Dense correspondence: warp the template onto a scan and project it onto the scan's surface."""

import numpy as np

from facecli.geometry import meshops
from facecli.geometry.closest import closest_points, surface_tree
from facecli.geometry.tps import tps_apply, tps_fit

ON_SURFACE_MM = 1e-4


def register(template_vertices, template_faces, template_landmarks, target, target_landmarks):
    """Register the template onto `target` (a Mesh) by the paper's method.

    The target's per-vertex `boundary` property (from clean) is used when present.
    A 3-D thin-plate spline through the nine landmark pairs warps the template
    (vertices (n, 3), faces (m, 3), landmarks (9, 3)) onto the target (landmarks (9, 3)); every
    warped point is then replaced by its closest point on the target surface.

    Returns a dict:
      vertices (n, 3)   registered points in the target's frame, all finite;
      valid (n,) bool   False where the closest point fell on a border or hole rim: the point
                        keeps a finite estimate (the warp plus the neighbours' harmonic-filled
                        projection offset) and is missing data for align and pca;
      border (n,) bool  the closest point lies on the target's outer border (pruning uses it);
      moved (n,) mm     how far the closest-point step moved each warped point.
    """
    tps = tps_fit(template_landmarks, target_landmarks)
    warped = tps_apply(tps, template_vertices)
    tree = surface_tree(target.vertices, target.faces)
    moved, tri, closest, bary = closest_points(target.vertices, target.faces, warped, tree)
    labels = target.props.get("boundary")
    labels = (meshops.boundary_labels(target.vertices, target.faces) if labels is None
              else labels.astype(np.int8))
    # a point already on the surface (e.g. the template registered onto itself) stays valid
    # even at the border; one pulled onto a border or a hole rim lies beyond the scanned surface
    where = meshops.point_boundary_label(target.faces, labels, tri, bary)
    where[moved < ON_SURFACE_MM] = meshops.INTERIOR
    valid = where == meshops.INTERIOR
    border = where == meshops.OUTER_BORDER
    # points over a hole: the warp plus the projection offset of their neighbours, filled in
    # harmonically (border points keep their closest point; pruning removes them anyway)
    offset = meshops.harmonic_fill(template_faces, closest - warped, valid | border)
    vertices = np.where(valid[:, None], closest, warped + offset)
    return {"vertices": vertices, "valid": valid, "border": border, "moved": moved}
