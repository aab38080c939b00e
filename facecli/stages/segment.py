"""Segmentation of a scan: which of its vertices are the face, hair, other skin or clothing.

The face is found with the template alone (autolandmark.register_free: a rigid start in any
pose — a search over orientations against the template —, the scan cut to what the placed
template covers, an affine and then a regularized non-rigid ICP onto that region). A scan
vertex is face when it lies near the registered template's surface and its closest point there
is not on the template's outer border (the template's own holes count as face), unless it is
hair. Hair is told by colour, where the scan has colour: a skin model (mean and covariance of
the colours of the face's core, the part of the registered template well inside its border and
below the brows) marks the vertices whose colour is unlike skin; those above the template's
brows that connect, through such vertices, to the unlike-skin vertices outside the face are
hair over the forehead (eyebrows, lashes, lips and moles are islands and stay face). Beyond the
face, unlike-skin vertices above the chin are hair, below it clothing; skin-coloured ones other
skin (ears, neck, scalp). Without colour: face by shape, then other skin above the chin,
clothing below.

Plain functions on arrays (and Mesh values); lengths in mm.
"""

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from facecli.errors import InputError
from facecli.geometry import meshops
from facecli.geometry.closest import NearVertexSearch, interpolate
from facecli.geometry.procrustes import rigid_fit
from facecli.limits import SEGMENT_ITERATIONS, SEGMENT_NEAR_MM, SEGMENT_SKIN_SIGMA
from facecli.stages import autolandmark, rigid
from facecli.stages.cut import CLOTH, FACE, HAIR, SKIN

NEAR_MM = SEGMENT_NEAR_MM  # a scan vertex this near the registered template may be face
NEAR_FIT = 4.0          # ... or this many times the registration's robust residual
BORDER_MM = 2.0         # ... and, beyond the template's border, this near it
LANDMARK_MM = 15.0      # ... or, where its closest point lies this near a landmark,
LANDMARK_BORDER_MM = 6.0  # ... this near it (the registration slides along smooth skin)
HAIR_CLEAR_MM = 20.0    # no hair over the face this near a registered landmark (LANDMARK_MM
                        # and the registered eye corners' error, up to 5 mm)
CORE_MM = 15.0          # the skin model's vertices lie this far inside the template's border
SKIN_SIGMA = SEGMENT_SKIN_SIGMA  # a colour this many (Mahalanobis) sds from skin is not skin
BROW_MM = 8.0           # hair over the face only above the eyes' line by this much
CHIN_MM = 30.0          # beyond the face, below the chin by this much is clothing
ITERATIONS = SEGMENT_ITERATIONS  # non-rigid ICP iterations (30 label the same within 0.3 % IoU)
ISLAND = 30             # unlike-skin pieces off the face smaller than this (vertices) are skin
MAX_FIT_MM = 3.0        # a placement fitting worse than this cannot be trusted: an error
AMBIGUOUS = 1.3         # rigid poses this close to the best (residual ratio) are followed too
SCALE_RANGE = (0.75, 1.35)  # a face's size against the template's


def segment(template, template_landmarks, scan, *, landmarks=None, near=NEAR_MM,
            border=BORDER_MM, skin_sigma=SKIN_SIGMA, iterations=ITERATIONS,
            max_fit=MAX_FIT_MM, landmark_border=LANDMARK_BORDER_MM, reach=LANDMARK_MM,
            hair_reach=HAIR_CLEAR_MM):
    """Label every vertex of `scan` (a cleaned Mesh, any pose).

    template: the cleaned template Mesh; template_landmarks (9, 3) its landmarks (LANDMARK_NAMES
    order: they give the template's up direction, its eyes and chin); landmarks (9, 3) the
    scan's own, when it has them: the template is then placed by them (a similarity fit of the
    nine pairs) instead of by a search over orientations. Returns a dict: label (n,)
    uint8 (FACE, HAIR, SKIN, CLOTH), registered (t, 3) the template moved onto the scan, fit
    (mm) the registration's robust residual, coloured (whether colour was used).
    near, border, landmark_border, reach, hair_reach (mm): a vertex is face within `near` of
    the registered template, beyond its outer border within `border`, or `landmark_border`
    where the vertex or its border point lies within `reach` of a registered landmark; hair
    over the face is never taken within `hair_reach` of one.
    Raises InputError when the template cannot be placed on the scan (fit above max_fit).
    """
    TV, TF = template.vertices, template.faces
    t_labels = meshops.boundary_labels(TV, TF)
    start = None
    if landmarks is not None:
        R, s, t = rigid_fit(np.asarray(template_landmarks, np.float64),
                            np.asarray(landmarks, np.float64), scale=True)
        start = (R, s, t)
    reg = place(TV, TF, t_labels, scan, iterations, start)
    if not reg["fit"] <= max_fit:
        raise InputError(f"the template fits the scan nowhere (residual {reg['fit']:.1f} mm, "
                         f"at most {max_fit:g}): no face found")
    X = reg["vertices"]
    V = scan.vertices
    near_template = NearVertexSearch(TF, len(TV))
    d, tri, _, bary = near_template(X, V)
    where = meshops.point_boundary_label(TF, t_labels, tri, bary)
    tol = max(near, NEAR_FIT * reg["fit"])
    lm_t = np.asarray(template_landmarks, np.float64)
    lm = _through(near_template, TV, TF, X, lm_t)
    # beyond the template's border a vertex is face within `border` of it, or, where it or its
    # border point lies within `reach` of a registered landmark, within `landmark_border`:
    # along smooth skin the registered border may fall short of the true one by a few mm, and
    # the face around the landmarks is what landmark-auto and register need whole
    from facecli._imports import kdtree_class

    lm_tree = kdtree_class()(lm)
    to_landmark = lm_tree.query(V)[0]  # (n,) mm: each vertex's distance to the nearest one
    near_lm = to_landmark < reach
    beyond = np.full(len(V), float(border))
    out_b = (where == meshops.OUTER_BORDER) & (d <= tol)
    if out_b.any() and landmark_border > border:
        at = interpolate(X, TF, tri[out_b], bary[out_b])
        beyond[out_b] = np.where((lm_tree.query(at)[0] < reach) | near_lm[out_b],
                                 landmark_border, border)
    face = (d <= tol) & ((where != meshops.OUTER_BORDER) | (d <= beyond))
    face = _largest_piece(scan.faces, face, len(V))

    # the template's frame on the scan: up (chin -> nose bridge), the eyes' and the chin's height
    up = lm[6] - lm[0]
    up /= np.linalg.norm(up)
    height = (V - lm[6]) @ up                    # above the nose bridge
    eyes = float(((lm[[4, 5, 7, 8]] - lm[6]) @ up).mean())
    chin = float((lm[0] - lm[6]) @ up)
    # each scan vertex's distance inside the template's border, through its closest point
    inside_t = _inside_distance(TV, TF, t_labels)
    depth = (inside_t[TF[tri]] * bary).sum(1)

    label = np.where(height > chin - CHIN_MM, SKIN, CLOTH).astype(np.uint8)
    C = vertex_colours(scan)
    coloured = C is not None
    if coloured:
        core = face & (depth > CORE_MM) & (height < eyes)
        if core.sum() < 20:
            core = face
        unlike = _unlike(C, core, skin_sigma)
        # off the face, a few unlike-skin vertices alone are colour noise (a mole, a texel of
        # the background at a border), not hair or cloth
        unlike &= ~_small_pieces(scan.faces, unlike & ~face, len(V), ISLAND)
        # hair over the face: unlike-skin face vertices above the brows joined to unlike-skin
        # vertices off the face
        above = height > eyes + BROW_MM
        cand = unlike & (~face | above)
        joined = _joined_to(scan.faces, cand, cand & ~face, len(V))
        # ... but never within `hair_reach` of a registered landmark: the eyebrows are hair-
        # coloured, and where a low hairline touches them they join the hair beyond the face;
        # the face around the landmarks is what landmark-auto and register need whole
        hair_on_face = face & joined & (to_landmark >= hair_reach)
        face &= ~hair_on_face
        label[:] = SKIN
        label[unlike & (height > chin - CHIN_MM)] = HAIR
        label[unlike & (height <= chin - CHIN_MM)] = CLOTH
        label[hair_on_face] = HAIR
    label[face] = FACE
    return {"label": label, "registered": X, "fit": reg["fit"], "coloured": coloured,
            "region": reg["region"]}


def place(TV, TF, t_labels, scan, iterations=ITERATIONS, start=None):
    """The template registered onto a scan in any pose, without landmarks.

    rigid.pose_search's refined poses whose residual is within AMBIGUOUS of the best are each
    cut to their face region (rigid.face_region) and fitted by the affine ICP; the one whose
    affine fit is best (its size within SCALE_RANGE of the template's: a fit that shrinks the
    template onto a patch is no face) wins, and register.refine_warp moves the template onto
    its region (with iterations > 0). On a raw bust the rigid residual alone misleads (the
    forehead under hair, look-alike patches of the head); the affine fit of the whole face
    does not.

    Returns a dict: vertices (t, 3), fit (mm, the winner's affine residual), region (r,) bool
    the scan faces of the face region, pose (pose_search's dict, None with `start`), tried
    (poses followed). start: (R, s, t), a known placement (from landmarks): no search.
    """
    from facecli.formats.mesh import Mesh
    from facecli.geometry.closest import surface_tree
    from facecli.stages.register import refine_warp

    if start is None:
        labels = scan.props.get("boundary")
        pose = rigid.pose_search(TV, TF, scan.vertices, scan.faces,
                                 None if labels is None else labels.astype(np.int8), scale=True)
        poses = pose["poses"]
    else:
        pose, poses = None, [(0.0, *start)]
    best_res = poses[0][0]
    sample = rigid.subsample(TV, rigid.FINE_SAMPLE_MM)
    tn = meshops.vertex_normals(TV, TF)[sample]
    best = None
    tried = 0
    for res, R, s, t in poses:
        if res > AMBIGUOUS * best_res:
            continue
        tried += 1
        A, b = s * R, t
        region = rigid.face_region(scan.vertices, scan.faces, TV @ A.T + b, TF, rigid.MARGIN_MM)
        if not region.any():
            continue
        used, F = rigid.submesh(scan.vertices, scan.faces, region)
        face = Mesh(scan.vertices[used], F)
        fl = meshops.boundary_labels(face.vertices, F)
        A, b, fit = rigid.affine_icp(TV[sample], tn, rigid.Target.of_mesh(face.vertices, F, fl),
                                     A, b, autolandmark.AFFINE_ITERATIONS)
        size = float(np.exp(np.log(np.maximum(np.linalg.svd(A)[1], 1e-12)).mean()))
        if not SCALE_RANGE[0] <= size <= SCALE_RANGE[1]:
            continue
        if best is None or fit < best["fit"]:
            best = {"A": A, "b": b, "fit": fit, "region": region, "face": face, "fl": fl}
    if best is None:
        raise InputError("the template fits the scan nowhere: no face found")
    face, fl = best["face"], best["fl"]
    X = TV @ best["A"].T + best["b"]
    if iterations:
        X = refine_warp(X, TF, t_labels, face, fl, surface_tree(face.vertices, face.faces),
                        iterations)
    return {"vertices": X, "fit": best["fit"], "region": best["region"], "pose": pose,
            "tried": tried}


def vertex_colours(mesh):
    """Per-vertex colour (n, 3) in [0, 1] (sRGB-encoded): the mesh's vertex colours, or its
    texture sampled (bilinear) at its texture coordinates (missing ones: the median colour);
    None for a mesh without colour."""
    if mesh.colors is not None:
        return np.asarray(mesh.colors, np.float64)
    if mesh.uv is None or mesh.texture is None:
        return None
    from scipy.ndimage import map_coordinates

    from facecli.formats.images import read_image

    img = read_image(mesh.texture, rgb=True)
    h, w = img.shape[:2]
    uv = np.asarray(mesh.uv, np.float64)
    ok = np.isfinite(uv).all(1)
    x = uv[ok, 0] * w - 0.5  # raster.uv_to_pixel, pixel centres at half-integers
    y = (1.0 - uv[ok, 1]) * h - 0.5
    C = np.empty((len(uv), 3))
    for c in range(3):
        C[ok, c] = map_coordinates(img[:, :, c], [y, x], order=1, mode="nearest")
    C[~ok] = np.median(C[ok], 0) if ok.any() else 0.5
    return C


def _through(search, TV, TF, X, points):
    """Points (k, 3) on the template (TV, TF), carried to the scan by its registration X
    (search: a NearVertexSearch of TF)."""
    _, tri, _, bary = search(TV, points)
    return interpolate(X, TF, tri, bary)


def _inside_distance(V, F, labels):
    """Each vertex's distance (n,) mm to the mesh's outer border (straight line, nearest border
    vertex)."""
    from facecli._imports import kdtree_class

    border = labels == meshops.OUTER_BORDER
    if not border.any():
        return np.full(len(V), np.inf)
    return kdtree_class()(V[border]).query(V)[0]


def _unlike(C, core, sigma):
    """Vertices (n,) bool whose colour is more than `sigma` Mahalanobis sds from the skin model
    fitted (trimmed: the 80 % nearest the median) to the colours of `core`."""
    S = C[core]
    med = np.median(S, 0)
    r = np.linalg.norm(S - med, axis=1)
    S = S[r <= np.quantile(r, 0.8)]
    mu = S.mean(0)
    cov = np.cov(S.T) + np.eye(3) * 1e-5
    # the trimmed sample's spread is narrower than skin's: a normal trimmed to 80 % of its
    # radius has about 0.7 of its sd
    inv = np.linalg.inv(cov / 0.7 ** 2)
    D = C - mu
    return np.sqrt(np.einsum("ij,jk,ik->i", D, inv, D)) > sigma


def _adjacency(F, n, mask):
    """Vertex adjacency (n, n) sparse over the edges whose both ends are in mask."""
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    E = E[mask[E[:, 0]] & mask[E[:, 1]]]
    return coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))


def _joined_to(F, mask, seeds, n):
    """Vertices of `mask` connected (through `mask`) to a vertex of `seeds`."""
    _, comp = connected_components(_adjacency(np.asarray(F), n, mask), directed=False)
    hit = np.zeros(comp.max() + 1, bool)
    hit[comp[seeds & mask]] = True
    return mask & hit[comp]


def _small_pieces(F, mask, n, size):
    """The vertices of `mask` in connected pieces (through `mask`) of fewer than `size`."""
    if not mask.any():
        return mask
    _, comp = connected_components(_adjacency(np.asarray(F), n, mask), directed=False)
    count = np.bincount(comp[mask], minlength=comp.max() + 1)
    return mask & (count[comp] < size)


def _largest_piece(F, mask, n):
    """The largest connected piece of the vertices `mask`."""
    if not mask.any():
        return mask
    _, comp = connected_components(_adjacency(np.asarray(F), n, mask), directed=False)
    count = np.bincount(comp[mask])
    return mask & (comp == np.argmax(count))
