"""Landmarks found automatically: a registration without landmarks, and the nine landmarks
carried over from where the annotated scans put them.

register_free places the template on a scan without landmarks (rigid.pose_search), cuts the
scan to its face region (rigid.face_region) and moves the template onto that region with the
regularized non-rigid ICP of the landmark registration (register.refine_warp). Every annotated
scan, registered so, tells where on the template its manual landmarks lie (landmark_prior);
auto_landmarks maps each of those template locations through a new scan's registration and
averages them, with a per-landmark confidence in mm.

Plain functions on arrays (and Mesh values); lengths in mm.
"""

import numpy as np

from facecli.formats.mesh import Mesh
from facecli.geometry import meshops
from facecli.geometry.closest import closest_points, interpolate, surface_tree
from facecli.limits import AUTO_ITERATIONS as ITERATIONS
from facecli.stages import rigid

AFFINE_ITERATIONS = 30     # affine ICP iterations before them
AMBIGUOUS = 1.15           # a second pose this close (residual ratio) is followed through too
DEFAULT_SPREAD_MM = 2.0    # a landmark's spread when only the template is annotated
OUTLIER_MM = 10.0          # landmark_prior: an annotation this far from the others is left out
NEIGHBOURHOOD_MM = 5.0     # the template points around a landmark whose fit residual counts


def register_free(template_vertices, template_faces, target, template_labels=None,
                  iterations=ITERATIONS, margin=rigid.MARGIN_MM):
    """Register the template onto `target` (a Mesh, any pose) without landmarks.

    template_vertices (n, 3), template_faces (m, 3), template_labels (n,) boundary labels
    (computed when None). The rigid start (rigid.pose_search, with scale) places the template;
    the scan is cut to the face region it covers (rigid.face_region); an affine ICP takes up
    the face's proportions; register.refine_warp (`iterations`, its default stiffness) moves
    the template onto the region. When another pose more than 30° away fits almost as well
    (residual within AMBIGUOUS of the best), both are followed through and the one whose
    registration fits the scan better wins.

    Returns a dict: vertices (n, 3) the moved template in the target's frame (not yet
    projected onto it); residual (n,) mm each point's distance to the face region's surface;
    fit (mm) the registration's robust residual (rigid.robust_residual of those distances,
    points landing on the region's border capped); region (r,) bool the target faces kept as
    the face region; pose the rigid start (rigid.pose_search's dict); poses_tried.
    """
    TV = np.asarray(template_vertices, np.float64)
    TF = np.asarray(template_faces, np.int64)
    if template_labels is None:
        template_labels = meshops.boundary_labels(TV, TF)
    labels = target.props.get("boundary")
    pose = rigid.pose_search(TV, TF, target.vertices, target.faces,
                             None if labels is None else labels.astype(np.int8), scale=True)
    best = pose["poses"][0]
    tried = [best] + [p for p in pose["poses"][1:]
                      if rigid.rotation_angle(p[1], best[1]) > 30.0 and p[0] < AMBIGUOUS * best[0]][:1]
    out = None
    for _, R, s, t in tried:
        reg = _register_from(TV, TF, np.asarray(template_labels, np.int8), target,
                             s * R, t, iterations, margin)
        if out is None or reg["fit"] < out["fit"]:
            out = reg
    out["pose"] = pose
    out["poses_tried"] = len(tried)
    return out


MIN_REGION_FACES = 100  # a face region of fewer faces cannot carry the template


def _register_from(TV, TF, template_labels, target, A, b, iterations, margin):
    """register_free from the placement x -> A x + b: face region, affine ICP, non-rigid ICP."""
    from facecli.stages.register import refine_warp

    X = TV @ A.T + b
    region = rigid.face_region(target.vertices, target.faces, X, TF, margin)
    if region.sum() < MIN_REGION_FACES:  # the placed template covers (almost) none of the scan
        raise ValueError(f"the template placed on the scan covers {int(region.sum())} of its "
                         f"{len(region)} faces: not a face the template's size and units")
    used, F = rigid.submesh(target.vertices, target.faces, region)
    face = Mesh(target.vertices[used], F)
    face_labels = meshops.boundary_labels(face.vertices, face.faces)
    sample = rigid.subsample(TV, rigid.FINE_SAMPLE_MM)
    A, b, _ = rigid.affine_icp(TV[sample], meshops.vertex_normals(TV, TF)[sample],
                               rigid.Target.of_mesh(face.vertices, face.faces, face_labels),
                               A, b, AFFINE_ITERATIONS)
    tree = surface_tree(face.vertices, face.faces)
    X = refine_warp(TV @ A.T + b, TF, template_labels, face, face_labels, tree, iterations)
    d, tri, _, bary = closest_points(face.vertices, face.faces, X, tree)
    inside = meshops.point_boundary_label(face.faces, face_labels, tri, bary) == meshops.INTERIOR
    return {"vertices": X, "residual": d, "fit": rigid.robust_residual(d, inside),
            "region": region}


def locate(registered_vertices, template_faces, points):
    """Where on the template points (p, 3) on a scan lie, through the scan's registration
    (registered_vertices (n, 3), template topology): triangle (p,), barycentric (p, 3) on the
    template, and distance (p,) mm from each point to the registered surface."""
    d, tri, _, bary = closest_points(registered_vertices, template_faces, points)
    return tri, bary, d


def landmark_prior(template_vertices, template_faces, template_triangle, template_barycentric,
                   annotated, template_labels=None, iterations=ITERATIONS):
    """Where the annotated scans put the nine landmarks, on the template.

    template_vertices (n, 3), template_faces (m, 3); template_triangle (9,),
    template_barycentric (9, 3): the template's own landmarks on it; annotated: a list of
    (Mesh, landmarks (9, 3)) of the other annotated scans, each registered without its
    landmarks (register_free) so that its landmarks can be located on the template.

    Returns a dict: triangle (k, 9), barycentric (k, 9, 3) with k = 1 + len(annotated), the
    template first; use (k, 9) bool, False for a landmark farther than OUTLIER_MM from the
    median of the k on the template (an annotation its surface disagrees with: swapped,
    misplaced; with k ≥ 3, else all True: two cannot tell which is wrong), which
    auto_landmarks leaves out; disagreement (k, 9) mm those distances;
    fit (k,) mm each annotated scan's registration residual (0 for the template).
    """
    TV = np.asarray(template_vertices, np.float64)
    TF = np.asarray(template_faces, np.int64)
    tris, barys, fits = [np.asarray(template_triangle, np.int64)], \
        [np.asarray(template_barycentric, np.float64)], [0.0]
    for mesh, points in annotated:
        reg = register_free(TV, TF, mesh, template_labels, iterations)
        tri, bary, _ = locate(reg["vertices"], TF, points)
        tris.append(tri)
        barys.append(bary)
        fits.append(reg["fit"])
    tri, bary = np.stack(tris), np.stack(barys)
    on_template = interpolate(TV, TF, tri.ravel(), bary.reshape(-1, 3)).reshape(len(tri), 9, 3)
    disagreement = np.linalg.norm(on_template - np.median(on_template, axis=0), axis=2)
    use = disagreement <= OUTLIER_MM if len(tri) > 2 else np.ones(disagreement.shape, bool)
    return {"triangle": tri, "barycentric": bary, "use": use, "disagreement": disagreement,
            "fit": np.asarray(fits)}


def auto_landmarks(registered_vertices, template_faces, residual, prior_triangle,
                   prior_barycentric, target, use=None):
    """The nine landmarks of a scan from its landmark-free registration and the prior.

    registered_vertices (n, 3), template_faces (m, 3): the template moved onto the scan
    (register_free); residual (n,) mm its points' distances to the scan; prior_triangle (k, 9),
    prior_barycentric (k, 9, 3): each annotated scan's landmarks on the template; use (k, 9)
    bool or None: which of them count (landmark_prior). Each of the template locations is
    mapped through the registration; their mean is snapped onto the scan (target, a Mesh).

    Returns a dict: points (9, 3) on the scan, triangle (9,), barycentric (9, 3); spread (9,)
    mm, the RMS distance of the k mapped points from their mean (how far the annotated scans
    disagree on the landmark, their annotation and registration errors together;
    DEFAULT_SPREAD_MM when k = 1); fit (9,) mm, the registration's RMS residual within
    NEIGHBOURHOOD_MM of the landmark plus the snap; confidence (9,) mm = sqrt(spread² + fit²),
    the error to expect.
    """
    k = len(prior_triangle)
    X = np.asarray(registered_vertices, np.float64)
    F = np.asarray(template_faces, np.int64)
    mapped = interpolate(X, F, np.asarray(prior_triangle).ravel(),
                         np.asarray(prior_barycentric).reshape(-1, 3)).reshape(k, 9, 3)
    w = np.ones((k, 9)) if use is None else np.asarray(use, np.float64)
    count = w.sum(0)
    mean = (w[:, :, None] * mapped).sum(0) / np.maximum(count, 1)[:, None]
    sq = (w * ((mapped - mean) ** 2).sum(2)).sum(0)
    spread = np.where(count > 1, np.sqrt(sq / np.maximum(count, 1)), DEFAULT_SPREAD_MM)
    d, tri, snapped, bary = closest_points(target.vertices, target.faces, mean)
    near = np.linalg.norm(X[None, :, :] - mean[:, None, :], axis=2) < NEIGHBOURHOOD_MM
    local = (near * np.asarray(residual)[None] ** 2).sum(1) / np.maximum(near.sum(1), 1)
    fit = np.sqrt(local + d ** 2)
    return {"points": snapped, "triangle": tri, "barycentric": bary, "spread": spread,
            "fit": fit, "confidence": np.sqrt(spread ** 2 + fit ** 2)}
