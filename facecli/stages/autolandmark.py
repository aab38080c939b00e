"""Landmarks found automatically: a registration without landmarks, and the nine landmarks
carried over from where the annotated scans put them.

register_free places the template on a scan without landmarks (rigid.pose_search), cuts the
scan to its face region (rigid.face_region) and moves the template onto that region with the
regularized non-rigid ICP of the landmark registration (register.refine_warp). Every annotated
scan, registered so, tells where on the template its manual landmarks lie (landmark_prior);
auto_landmarks maps each of those template locations through a new scan's registration and
averages them, with a per-landmark confidence in mm. refine_landmarks corrects the
registration's slide along the surface at each landmark (a patch of the template matched to
the scan in shape and colour); find_landmarks is the whole of landmark-auto's method.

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
ANNOTATION_MM = 1.0        # a landmark's spread when only the template is annotated: a manual
                           # landmark's own error (sample_data's and simpop_dev's 1.2-1.4 mm)
PASSES = 2                 # find_landmarks: rounds of patch matching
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
                   prior_barycentric, target, use=None, correction=None, localization=None,
                   agreement=None):
    """The nine landmarks of a scan from its landmark-free registration and the prior.

    registered_vertices (n, 3), template_faces (m, 3): the template moved onto the scan
    (register_free); residual (n,) mm its points' distances to the scan; prior_triangle (k, 9),
    prior_barycentric (k, 9, 3): each annotated scan's landmarks on the template; use (k, 9)
    bool or None: which of them count (landmark_prior). Each of the template locations is
    mapped through the registration and moved by `correction` (9, 3) mm (refine_landmarks'
    points minus where the registration put the template's own landmarks: the registration's
    local slide, the same for every annotated scan's location; None: none); their mean is
    snapped onto the scan (target, a Mesh). localization (9,) mm: how well refine_landmarks
    pinned each landmark down (its spread), or None; agreement (9,) mm: how far apart two
    independent estimates of each landmark are (find_landmarks: its last two rounds), or None.

    Returns a dict: points (9, 3) on the scan, triangle (9,), barycentric (9, 3); spread (9,)
    mm, the RMS distance of the k mapped points from their mean (how far the annotated scans
    disagree on the landmark, their annotation and registration errors together;
    ANNOTATION_MM, a manual landmark's own error, when k = 1); fit (9,) mm, the
    registration's RMS residual within NEIGHBOURHOOD_MM of the landmark plus the snap;
    localization (9,) mm and agreement (9,) mm (0 when not given); confidence (9,) mm =
    sqrt(spread² + fit² + localization² + agreement²), the error to expect.
    """
    k = len(prior_triangle)
    X = np.asarray(registered_vertices, np.float64)
    F = np.asarray(template_faces, np.int64)
    mapped = interpolate(X, F, np.asarray(prior_triangle).ravel(),
                         np.asarray(prior_barycentric).reshape(-1, 3)).reshape(k, 9, 3)
    if correction is not None:
        mapped = mapped + np.asarray(correction, np.float64)[None]
    w = np.ones((k, 9)) if use is None else np.asarray(use, np.float64)
    count = w.sum(0)
    mean = (w[:, :, None] * mapped).sum(0) / np.maximum(count, 1)[:, None]
    sq = (w * ((mapped - mean) ** 2).sum(2)).sum(0)
    spread = np.where(count > 1, np.sqrt(sq / np.maximum(count, 1)), ANNOTATION_MM)
    d, tri, snapped, bary = closest_points(target.vertices, target.faces, mean)
    near = np.linalg.norm(X[None, :, :] - mean[:, None, :], axis=2) < NEIGHBOURHOOD_MM
    local = (near * np.asarray(residual)[None] ** 2).sum(1) / np.maximum(near.sum(1), 1)
    fit = np.sqrt(local + d ** 2)
    loc = np.zeros(9) if localization is None else np.asarray(localization, np.float64)
    agree = np.zeros(9) if agreement is None else np.asarray(agreement, np.float64)
    return {"points": snapped, "triangle": tri, "barycentric": bary, "spread": spread,
            "fit": fit, "localization": loc, "agreement": agree,
            "confidence": np.sqrt(spread ** 2 + fit ** 2 + loc ** 2 + agree ** 2)}


# refine_landmarks: a patch of the template around each landmark, slid over the scan's surface
PATCH_MM = 10.0            # template points within this of a landmark form its patch
SEARCH_MM = 8.0            # the farthest a landmark moves from where the registration put it
STEP_MM = 1.0              # the coarse grid of offsets (then a finer one around the best)
PRIOR_MM = 5.0             # s.d. of the Gaussian prior on the offset (the registration's slide)
GEOMETRY_MM = 0.5          # s.d. of the patch's normal residual after a normal shift
CORRELATION_MM = 2.0       # the patch's points (1 mm apart) count as independent this far apart
COLOUR_CORRELATION_MM = 3.0  # and the colours (texture features are coarser than the mesh)
COLOUR_NOISE = 0.03        # s.d. of a colour (sRGB value) the gain and offset do not explain:
                           # skin, moles, lighting differ between people and scanners


def colour_at(mesh, image):
    """A function (triangle (q,), barycentric (q, 3)) -> colour (q, 3) on `mesh` (NaN where
    it has none): its texture `image` (H, W, 3) through its texture coordinates, or its vertex
    colours when image is None; None when the mesh has neither."""
    from facecli.geometry.raster import sample_bilinear
    from facecli.stages.texwarp import scan_uv_at

    if image is not None and mesh.uv is not None:
        def at(tri, bary):
            uv = scan_uv_at(mesh, tri, bary)
            ok = np.isfinite(uv).all(1)
            rgb = sample_bilinear(image, np.where(ok[:, None], uv, 0.5))[0].astype(np.float64)
            rgb[~ok] = np.nan
            return rgb
        return at
    if mesh.colors is not None:
        colours = np.asarray(mesh.colors, np.float64)
        return lambda tri, bary: interpolate(colours, mesh.faces, tri, bary)
    return None


def vertex_colours(mesh, image):
    """The colour (n, 3) at each vertex of `mesh` (NaN where it has none): its texture `image`
    (H, W, 3) at its texture coordinates, or its vertex colours when image is None; None when
    it has neither."""
    from facecli.geometry.raster import sample_bilinear

    if image is not None and mesh.uv is not None:
        ok = np.isfinite(mesh.uv).all(1)
        rgb = sample_bilinear(image, np.where(ok[:, None], mesh.uv, 0.5))[0].astype(np.float64)
        rgb[~ok] = np.nan
        return rgb
    return None if mesh.colors is None else np.asarray(mesh.colors, np.float64)


def _ncc(a, b):
    """Per-candidate normalized cross-correlation of colours a (p, 3) with b (g, p, 3) over
    the points finite in both, per channel: ((g, 3) in [-1, 1], 0 where undefined; the
    fraction (g,) of points finite in both)."""
    ok = np.isfinite(b).all(2) & np.isfinite(a).all(1)[None]
    cnt = np.maximum(ok.sum(1), 1)[:, None]
    A = np.where(ok[:, :, None], a[None], 0.0)
    B = np.where(ok[:, :, None], b, 0.0)
    A = A - A.sum(1, keepdims=True) / cnt[:, :, None]
    B = B - B.sum(1, keepdims=True) / cnt[:, :, None]
    A, B = A * ok[:, :, None], B * ok[:, :, None]
    num = (A * B).sum(1)
    den = np.sqrt((A * A).sum(1) * (B * B).sum(1))
    r = np.where(den > 1e-12, num / np.maximum(den, 1e-12), 0.0)
    return r, ok.mean(1), (A * A).sum(1) / cnt


def _patch_energy(P, normal, offsets, target, tree, labels, colour, target_colour):
    """The energy (g,) of the patch P (p, 3) moved by each offset (g, 3) onto the scan, a
    negative log-likelihood over the patch's effective samples (p · (1 mm / CORRELATION_MM)²):
    its points' residual along `normal` after the best shift along it (Gaussian, GEOMETRY_MM,
    capped at 3 s.d.), plus, with colours, that of the template's colours (p, 3) given the
    scan's at the points' closest points under a per-channel gain and offset, ½ log(1 − r²)
    per channel for r their correlation (≥ 0); and the fraction (g,) of points with both
    colours."""
    g, p = len(offsets), len(P)
    Q = (P[None] + offsets[:, None]).reshape(-1, 3)
    _, tri, C, bary = closest_points(target.vertices, target.faces, Q, tree)
    inside = (meshops.point_boundary_label(target.faces, labels, tri, bary)
              == meshops.INTERIOR).reshape(g, p)
    s = ((Q - C) @ normal).reshape(g, p)
    s = s - np.median(np.where(inside, s, np.nan), axis=1, keepdims=True) if inside.any() else s
    cap = 3.0 * GEOMETRY_MM
    s = np.where(inside & np.isfinite(s), np.minimum(np.abs(s), cap), cap)
    samples = p / CORRELATION_MM ** 2
    e = samples * (s ** 2).mean(1) / (2 * GEOMETRY_MM ** 2)
    seen = np.zeros(g)
    if colour is not None and target_colour is not None:
        theirs = target_colour(tri, bary).reshape(g, p, 3)
        theirs[~inside] = np.nan
        r, seen, var = _ncc(colour, theirs)
        r = np.clip(r, 0.0, 1.0)
        e = e + (p * seen / COLOUR_CORRELATION_MM ** 2) * (var * (1.0 - r ** 2)).sum(1) \
            / (2 * COLOUR_NOISE ** 2)
    return e, seen


def _disc(radius, step):
    g = np.arange(-radius, radius + step / 2, step)
    u, v = np.meshgrid(g, g)
    keep = u ** 2 + v ** 2 <= radius ** 2 + 1e-9
    return np.stack([u[keep], v[keep]], 1)


def refine_landmarks(template_vertices, template_faces, template_colour, triangle, barycentric,
                     registered_vertices, target, target_colour=None, tree=None,
                     search=SEARCH_MM):
    """Each landmark moved to where a patch of the template around it fits the scan best.

    template_vertices (n, 3), template_faces (m, 3); template_colour (n, 3) or None: the
    template's colour at its vertices; triangle (9,), barycentric (9, 3): the landmarks on
    the template; registered_vertices (n, 3): the template registered onto the scan (the
    dense correspondence the landmarks start from); target: the scan (a Mesh);
    target_colour: colour_at(target, …) or None; tree: the scan's surface_tree.

    For each landmark, the registered template points within PATCH_MM of it on the template
    are slid over the scan by offsets in the tangent plane (within `search` mm, a STEP_MM grid
    then a finer one around the best); each offset's energy is the patch's shape residual
    along the normal, the colour disagreement (normalized cross-correlation, so the scans'
    gain and offset do not count) and a Gaussian prior (PRIOR_MM) on the offset. The best
    offset moves the landmark; the energies, as a posterior over the offsets, give its
    spread.

    Returns a dict: points (9, 3) on the scan (not snapped); offset (9,) mm how far each
    moved; spread (9,) mm the RMS distance of the posterior over the coarse grid from the
    chosen point (how well the patch pins the landmark down); energy (9,) at the best.
    """
    TV = np.asarray(template_vertices, np.float64)
    TF = np.asarray(template_faces, np.int64)
    X = np.asarray(registered_vertices, np.float64)
    tree = tree if tree is not None else surface_tree(target.vertices, target.faces)
    on_template = interpolate(TV, TF, triangle, barycentric)
    start = interpolate(X, TF, triangle, barycentric)
    normals = meshops.vertex_normals(X, TF)
    labels = target.props.get("boundary")
    labels = (meshops.boundary_labels(target.vertices, target.faces) if labels is None
              else np.asarray(labels, np.int8))
    coarse = _disc(search, STEP_MM)
    fine = _disc(STEP_MM, STEP_MM / 4)
    points, offset, spread, energy = [], [], [], []
    for j in range(len(triangle)):
        idx = np.flatnonzero(np.linalg.norm(TV - on_template[j], axis=1) < PATCH_MM)
        idx = idx[rigid.subsample(TV[idx], 1.0)] if len(idx) > 400 else idx
        n = normals[idx].sum(0)
        n /= max(np.linalg.norm(n), 1e-12)
        e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        frame = np.stack([e1, e2])
        col = None if template_colour is None else np.asarray(template_colour)[idx]
        P = X[idx]
        e, _ = _patch_energy(P, n, coarse @ frame, target, tree, labels, col, target_colour)
        e = e + (coarse ** 2).sum(1) / (2 * PRIOR_MM ** 2)
        best = coarse[np.argmin(e)]
        w = np.exp(-(e - e.min()))
        w /= w.sum()
        cand = best + fine
        ef, _ = _patch_energy(P, n, cand @ frame, target, tree, labels, col, target_colour)
        ef = ef + (cand ** 2).sum(1) / (2 * PRIOR_MM ** 2)
        k = int(np.argmin(ef))
        d = cand[k] if ef[k] <= e.min() else best
        points.append(start[j] + d @ frame)
        offset.append(float(np.linalg.norm(d)))
        spread.append(float(np.sqrt((w * ((coarse - d) ** 2).sum(1)).sum())))
        energy.append(float(min(ef[k], e.min())))
    return {"points": np.asarray(points), "offset": np.asarray(offset),
            "spread": np.asarray(spread), "energy": np.asarray(energy)}


def find_landmarks(template_vertices, template_faces, prior_triangle, prior_barycentric, target,
                   template_colour=None, target_colour=None, template_labels=None, use=None,
                   iterations=ITERATIONS, passes=PASSES, refine=20):
    """The nine landmarks of a scan without a landmark file: register_free, then `passes`
    rounds of refine_landmarks (the template's own landmarks, prior row 0, slid to where
    patches of the template around them fit the scan best in shape and colour), each round
    after the first from a registration through the last round's landmarks (register.register,
    `refine` iterations: the dense correspondence the pipeline will use), then auto_landmarks
    with the last round's correction and localization, and as agreement the distance between
    the last two rounds' landmarks (a landmark that the registration through the first
    round's points does not keep there is unsure: a match the scan's surface cannot hold).
    Without colours one round (for the localization): the shape alone does not move the
    landmarks.

    template_vertices (n, 3), template_faces (m, 3); prior_triangle (k, 9), prior_barycentric
    (k, 9, 3), use (k, 9) bool or None: the prior; target: the scan (Mesh); template_colour
    (n, 3) or None and target_colour (colour_at) or None: colours to match (shape alone
    without them); template_labels (n,) boundary labels or None.

    Returns auto_landmarks' dict plus registration (register_free's dict), passes (how many
    rounds ran: a registration through a round's landmarks that fails register's checks ends
    them) and offset (9,) mm, how far the last round moved each landmark.
    """
    from facecli.stages.register import register

    TV = np.asarray(template_vertices, np.float64)
    TF = np.asarray(template_faces, np.int64)
    tri0 = np.asarray(prior_triangle, np.int64)[0]
    bary0 = np.asarray(prior_barycentric, np.float64)[0]
    reg = register_free(TV, TF, target, template_labels, iterations)
    tree = surface_tree(target.vertices, target.faces)
    X, residual, ran, ref, before = reg["vertices"], reg["residual"], 0, None, None
    if template_colour is None or target_colour is None:
        passes = 1  # shape alone: the patch fits where the registration put it (it is that
        # registration's own surface), so a second round would only re-register the same
    for p in range(max(passes, 1)):
        if p > 0:
            points = closest_points(target.vertices, target.faces, ref["points"], tree)[2]
            try:
                again = register(TV, TF, interpolate(TV, TF, tri0, bary0), target, points,
                                 refine=refine, template_labels=template_labels)
            except ValueError:
                break
            X, residual, before = again["vertices"], again["moved"], ref["points"]
        ref = refine_landmarks(TV, TF, template_colour, tri0, bary0, X, target, target_colour,
                               tree, search=SEARCH_MM if p == 0 else SEARCH_MM / 2)
        ran = p + 1
    out = auto_landmarks(X, TF, residual, prior_triangle, prior_barycentric, target, use,
                         correction=ref["points"] - interpolate(X, TF, tri0, bary0),
                         localization=ref["spread"],
                         agreement=(None if before is None
                                    else np.linalg.norm(ref["points"] - before, axis=1)))
    out.update(registration=reg, passes=ran, offset=ref["offset"])
    return out
