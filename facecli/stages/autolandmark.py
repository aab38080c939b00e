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
from facecli.limits import AUTO_START_ITERATIONS as START_ITERATIONS
from facecli.stages import rigid
from facecli.timing import Steps

AFFINE_ITERATIONS = 30     # affine ICP iterations before them
AMBIGUOUS = 1.15           # a second pose this close (residual ratio) is followed through too
ANNOTATION_MM = 1.0        # a landmark's spread when only the template is annotated: a manual
                           # landmark's own error (sample_data's and simpop_dev's 1.2-1.4 mm)
PASSES = 2                 # find_landmarks: rounds of patch matching
REFINE = 20                # find_landmarks: refinement iterations of a later round's registration
OUTLIER_MM = 10.0          # landmark_prior: an annotation this far from the others is left out
NEIGHBOURHOOD_MM = 5.0     # the template points around a landmark whose fit residual counts


def register_free(template_vertices, template_faces, target, template_labels=None,
                  iterations=ITERATIONS, margin=rigid.MARGIN_MM, steps=None):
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
    steps: a facecli.timing.Steps that gets the CPU s of the pose search, the face region, the
    affine and the non-rigid ICP, or None.
    """
    step = steps if steps is not None else Steps()
    TV = np.asarray(template_vertices, np.float64)
    TF = np.asarray(template_faces, np.int64)
    if template_labels is None:
        template_labels = meshops.boundary_labels(TV, TF)
    labels = target.props.get("boundary")
    with step("pose search"):
        pose = rigid.pose_search(TV, TF, target.vertices, target.faces,
                                 None if labels is None else labels.astype(np.int8), scale=True)
    best = pose["poses"][0]
    tried = [best] + [p for p in pose["poses"][1:]
                      if rigid.rotation_angle(p[1], best[1]) > 30.0 and p[0] < AMBIGUOUS * best[0]][:1]
    out = None
    for _, R, s, t in tried:
        reg = _register_from(TV, TF, np.asarray(template_labels, np.int8), target,
                             s * R, t, iterations, margin, step)
        if out is None or reg["fit"] < out["fit"]:
            out = reg
    out["pose"] = pose
    out["poses_tried"] = len(tried)
    return out


MIN_REGION_FACES = 100  # a face region of fewer faces cannot carry the template


def _register_from(TV, TF, template_labels, target, A, b, iterations, margin, step=None):
    """register_free from the placement x -> A x + b: face region, affine ICP, non-rigid ICP
    (step: a Steps timing each, or None; facecli.fit calls it without)."""
    from facecli.stages.register import refine_warp

    step = step if step is not None else Steps()

    X = TV @ A.T + b
    with step("face region"):
        region = rigid.face_region(target.vertices, target.faces, X, TF, margin)
    if region.sum() < MIN_REGION_FACES:  # the placed template covers (almost) none of the scan
        raise ValueError(f"the template placed on the scan covers {int(region.sum())} of its "
                         f"{len(region)} faces: not a face the template's size and units")
    with step("face region"):
        used, F = rigid.submesh(target.vertices, target.faces, region)
        face = Mesh(target.vertices[used], F)
        face_labels = meshops.boundary_labels(face.vertices, face.faces)
    with step("affine ICP"):
        sample = rigid.subsample(TV, rigid.FINE_SAMPLE_MM)
        A, b, _ = rigid.affine_icp(TV[sample], meshops.vertex_normals(TV, TF)[sample],
                                   rigid.Target.of_mesh(face.vertices, face.faces, face_labels),
                                   A, b, AFFINE_ITERATIONS)
    with step("non-rigid ICP"):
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
COARSE_SAMPLE_MM = 1.5     # the patch sampled this sparsely for the coarse grid's energies
FINE_SAMPLE_MM = 1.0       # and this densely for the fine grid's
PRIOR_MM = 5.0             # s.d. of the Gaussian prior on the offset (the registration's slide)
GEOMETRY_MM = 0.5          # s.d. of the patch's normal residual after a normal shift
CORRELATION_MM = 2.0       # the patch's points (1 mm apart) count as independent this far apart
COLOUR_CORRELATION_MM = 3.0  # and the colours (texture features are coarser than the mesh)
COLOUR_BLUR = 0.7          # refine_landmarks: the template's colours blurred by this times
                           # the vertex spacing of a scan whose colours are its vertices'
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

        def at(tri, bary):
            return interpolate(colours, mesh.faces, tri, bary)
        at.spacing = _median_edge(mesh.vertices, mesh.faces)  # its colours' sample spacing
        return at
    return None


def _median_edge(vertices, faces):
    """The median edge length (mm) of a mesh's triangles (vertices (n, 3), faces (m, 3))."""
    return float(np.median(meshops.edge_lengths(np.asarray(vertices, np.float64),
                                                np.asarray(faces, np.int64))))


def blur_colours(vertices, colours, points, sigma):
    """Colours (p, 3) at points (p, 3) of a mesh: the Gaussian-weighted (sigma mm, over 3-D
    distance, out to 2.5 sigma) mean of the colours (n, 3) of its vertices (n, 3), NaN ones
    left out (NaN where none is near). What a scan that samples colour every ~sigma / 0.7 mm
    (its vertices) sees of the same skin."""
    from facecli._imports import kdtree_class

    KD = kdtree_class()
    C = np.asarray(colours, np.float64)
    pairs = KD(np.asarray(points, np.float64)).sparse_distance_matrix(
        KD(np.asarray(vertices, np.float64)), 2.5 * sigma, output_type="ndarray")
    ok = np.isfinite(C[pairs["j"]]).all(1)
    i, j, d = pairs["i"][ok], pairs["j"][ok], pairs["v"][ok]
    w = np.exp(-d ** 2 / (2 * sigma * sigma))
    total = np.bincount(i, w, len(points))
    out = np.stack([np.bincount(i, w * C[j, c], len(points)) for c in range(C.shape[1])], 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total[:, None] > 0, out / total[:, None], np.nan)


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


def _patch_energies(patches, offsets, target, tree, labels, target_colour):
    """The energy (g_j,) of each patch moved by each of its offsets onto the scan, all
    patches' candidates in one closest-point query: a negative log-likelihood over the patch's
    effective samples (its area / CORRELATION_MM²): its points' residual along its normal after
    the best shift along it (Gaussian, GEOMETRY_MM, capped at 3 s.d.), plus, with colours, that
    of the template's colours given the scan's at the points' closest points under a
    per-channel gain and offset, ½ log(1 − r²) per channel for r their correlation (≥ 0).

    patches: a list of dicts with points (p, 3) (the patch as the registration placed it, an
    even sample of it), normal (3,), area (mm², the whole patch's) and colour (p, 3) or None;
    offsets: a list of (g, 3) per patch; target, tree, labels (boundary labels of the scan),
    target_colour (colour_at or None). Returns a list of (g_j,) energies."""
    sizes = [len(o) * len(pt["points"]) for pt, o in zip(patches, offsets)]
    Q = np.concatenate([(pt["points"][None] + o[:, None]).reshape(-1, 3)
                        for pt, o in zip(patches, offsets)])
    _, tri, C, bary = closest_points(target.vertices, target.faces, Q, tree)
    inside_all = meshops.point_boundary_label(target.faces, labels, tri, bary) == meshops.INTERIOR
    colours = (target_colour(tri, bary) if target_colour is not None
               and any(pt["colour"] is not None for pt in patches) else None)
    out, start = [], 0
    cap = 3.0 * GEOMETRY_MM
    for pt, o, size in zip(patches, offsets, sizes):
        g, p = len(o), len(pt["points"])
        part = slice(start, start + size)
        start += size
        inside = inside_all[part].reshape(g, p)
        sd = ((Q[part] - C[part]) @ pt["normal"]).reshape(g, p)
        if inside.any():
            sd = sd - np.median(np.where(inside, sd, np.nan), axis=1, keepdims=True)
        sd = np.where(inside & np.isfinite(sd), np.minimum(np.abs(sd), cap), cap)
        e = pt["area"] / CORRELATION_MM ** 2 * (sd ** 2).mean(1) / (2 * GEOMETRY_MM ** 2)
        if colours is not None and pt["colour"] is not None:
            theirs = colours[part].reshape(g, p, 3).copy()
            theirs[~inside] = np.nan
            r, seen, var = _ncc(pt["colour"], theirs)
            r = np.clip(r, 0.0, 1.0)
            e = e + (pt["area"] * seen / COLOUR_CORRELATION_MM ** 2) \
                * (var * (1.0 - r ** 2)).sum(1) / (2 * COLOUR_NOISE ** 2)
        out.append(e)
    return out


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
    are slid over the scan by offsets in the tangent plane (within `search` mm: a STEP_MM grid
    with the patch sampled every COARSE_SAMPLE_MM, then a finer grid around the best with it
    sampled every FINE_SAMPLE_MM; the energy counts the patch's area, not its points, so the
    two samplings weigh alike); each offset's energy is the patch's shape residual along the
    normal, the colour disagreement (normalized cross-correlation, so the scans' gain and
    offset do not count) and a Gaussian prior (PRIOR_MM) on the offset. The best offset moves
    the landmark; the energies, as a posterior over the coarse offsets, give its spread.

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
    area = np.zeros(len(TV))
    np.add.at(area, TF.ravel(), np.repeat(meshops.face_areas(TV, TF) / 3.0, 3))
    labels = target.props.get("boundary")
    labels = (meshops.boundary_labels(target.vertices, target.faces) if labels is None
              else np.asarray(labels, np.int8))
    colour = None if template_colour is None else np.asarray(template_colour, np.float64)
    # a scan whose colours are its vertices' (colour_at's `spacing`) sees the skin blurred
    # over its triangles: the template's colours are compared blurred alike (COLOUR_BLUR times
    # that spacing, where it is coarser than the template's own)
    spacing = getattr(target_colour, "spacing", 0.0)
    blur = COLOUR_BLUR * spacing if spacing > _median_edge(TV, TF) else 0.0
    coarse = _disc(search, STEP_MM)
    fine = _disc(STEP_MM, STEP_MM / 4)
    frames, sparse, dense = [], [], []
    for j in range(len(triangle)):  # the nine patches (a loop over landmarks, not points)
        idx = np.flatnonzero(np.linalg.norm(TV - on_template[j], axis=1) < PATCH_MM)
        n = normals[idx].sum(0)
        n /= max(np.linalg.norm(n), 1e-12)
        e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        frames.append(np.stack([e1, np.cross(n, e1)]))
        for spacing, into in ((COARSE_SAMPLE_MM, sparse), (FINE_SAMPLE_MM, dense)):
            pick = idx[rigid.subsample(TV[idx], spacing)]
            into.append({"points": X[pick], "normal": n, "area": float(area[idx].sum()),
                         "colour": None if colour is None else
                         (blur_colours(TV, colour, TV[pick], blur) if blur else colour[pick])})
    prior = (coarse ** 2).sum(1) / (2 * PRIOR_MM ** 2)
    energies = [e + prior for e in _patch_energies(sparse, [coarse @ f for f in frames], target,
                                                   tree, labels, target_colour)]
    best = [coarse[np.argmin(e)] for e in energies]
    cands = [b + fine for b in best]
    # the coarse optimum again with the dense sample (the fine grid's centre), so that the two
    # are compared on the same sampling
    fine_e = _patch_energies(dense, [c @ f for c, f in zip(cands, frames)], target, tree,
                             labels, target_colour)
    points, offset, spread, energy = [], [], [], []
    for j, (e, c, ef) in enumerate(zip(energies, cands, fine_e)):
        ef = ef + (c ** 2).sum(1) / (2 * PRIOR_MM ** 2)
        k = int(np.argmin(ef))
        d = c[k]
        w = np.exp(-(e - e.min()))
        w /= w.sum()
        points.append(start[j] + d @ frames[j])
        offset.append(float(np.linalg.norm(d)))
        spread.append(float(np.sqrt((w * ((coarse - d) ** 2).sum(1)).sum())))
        energy.append(float(ef[k]))
    return {"points": np.asarray(points), "offset": np.asarray(offset),
            "spread": np.asarray(spread), "energy": np.asarray(energy)}


def find_landmarks(template_vertices, template_faces, prior_triangle, prior_barycentric, target,
                   template_colour=None, target_colour=None, template_labels=None, use=None,
                   iterations=None, passes=PASSES, refine=REFINE, steps=None):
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
    without them); template_labels (n,) boundary labels or None; iterations: register_free's
    non-rigid ICP iterations (None: START_ITERATIONS with more than one round, whose second
    registration replaces the first, else ITERATIONS); steps: a facecli.timing.Steps that gets
    the CPU s of each step, or None.

    Returns auto_landmarks' dict plus registration (register_free's dict), passes (how many
    rounds ran: a registration through a round's landmarks that fails register's checks ends
    them), offset (9,) mm, how far the last round moved each landmark, iterations (register_free's)
    and timings ({step: CPU s}: the pose search, face region, affine and non-rigid ICP, each
    round's patch matching and registration, the transfer).
    """
    from facecli.stages.register import register

    step = steps if steps is not None else Steps()
    TV = np.asarray(template_vertices, np.float64)
    TF = np.asarray(template_faces, np.int64)
    tri0 = np.asarray(prior_triangle, np.int64)[0]
    bary0 = np.asarray(prior_barycentric, np.float64)[0]
    if template_colour is None or target_colour is None:
        passes = 1  # shape alone: the patch fits where the registration put it (it is that
        # registration's own surface), so a second round would only re-register the same
    if iterations is None:
        iterations = START_ITERATIONS if passes > 1 else ITERATIONS
    reg = register_free(TV, TF, target, template_labels, iterations, steps=step)
    with step("scan tree"):
        tree = surface_tree(target.vertices, target.faces)
    X, residual, ran, ref, before = reg["vertices"], reg["residual"], 0, None, None
    for p in range(max(passes, 1)):
        if p > 0:
            points = closest_points(target.vertices, target.faces, ref["points"], tree)[2]
            try:
                with step("register through round 1"):
                    again = register(TV, TF, interpolate(TV, TF, tri0, bary0), target, points,
                                     refine=refine, template_labels=template_labels)
            except ValueError:
                break
            X, residual, before = again["vertices"], again["moved"], ref["points"]
        with step(f"patch matching round {p + 1}"):
            ref = refine_landmarks(TV, TF, template_colour, tri0, bary0, X, target,
                                   target_colour, tree,
                                   search=SEARCH_MM if p == 0 else SEARCH_MM / 2)
        ran = p + 1
    with step("transfer"):
        out = auto_landmarks(X, TF, residual, prior_triangle, prior_barycentric, target, use,
                             correction=ref["points"] - interpolate(X, TF, tri0, bary0),
                             localization=ref["spread"],
                             agreement=(None if before is None
                                        else np.linalg.norm(ref["points"] - before, axis=1)))
    out.update(registration=reg, passes=ran, offset=ref["offset"], iterations=iterations,
               timings=step.seconds)
    return out
