"""A texture space for a mesh that has none: a seam-free flattening of a disc onto [0, 1]².

Used for a template scan without usable texture coordinates (vertex-coloured, plain, or an OBJ
atlas with seams): the pruned template, a disc once its holes are filled (for the flattening only:
a template may keep holes, e.g. open eyes and mouth), is mapped harmonically (cotangent weights,
libigl) onto the unit square with its outer boundary on the square's edges, so the whole
texture is used and no triangle folds. Orientation follows the face: u grows towards the
observer's right, v upwards (from the landmarks when given).
"""

import numpy as np

from facecli.errors import InputError


def face_axes(vertices, landmarks=None):
    """Unit (right, up) axes (3,) each of a face mesh, orthogonal: from the landmarks (9, 3) in
    facecli's order when given (right: the observer's left eye to the right eye; up: chin to
    nose bridge), else the two main axes of the vertices (n, 3)."""
    if landmarks is not None and np.isfinite(landmarks).all():
        L = np.asarray(landmarks, np.float64)
        right = L[7:9].mean(0) - L[4:6].mean(0)
        up = L[6] - L[0]
    else:
        X = vertices - vertices.mean(0)
        _, _, vt = np.linalg.svd(X[:: max(1, len(X) // 20000)], full_matrices=False)
        right, up = vt[0], vt[1]
    right = right / np.linalg.norm(right)
    up = up - (up @ right) * right
    return right, up / np.linalg.norm(up)


def _square_boundary(vertices, loop, right, up):
    """Positions (b, 2) on the edges of [0, 1]² of the boundary loop (b,): counterclockwise as
    seen with (right, up); the four vertices nearest the corners of the loop's bounding box in
    that view go to the square's corners, the rest by arc length (mm) between them."""
    P = vertices[loop]
    xy = np.c_[(P - P.mean(0)) @ right, (P - P.mean(0)) @ up]
    area = np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
    if area < 0:  # make the loop counterclockwise in the (right, up) view
        loop, P, xy = loop[::-1], P[::-1], xy[::-1]
    lo, hi = xy.min(0), xy.max(0)
    box = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    anchors = np.array([int(np.argmin(((xy - c) ** 2).sum(1))) for c in box])
    b = len(loop)
    seg = np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)  # edge i -> i+1
    # walk from the bottom-left anchor: arc length s along the loop
    order = (np.arange(b) + anchors[0]) % b
    s = np.r_[0.0, np.cumsum(seg[order])[:-1]]
    total = seg.sum()
    pos = (anchors - anchors[0]) % b  # the anchors' places along the walk
    corners = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    if not (np.all(np.diff(pos) > 0) and pos[0] == 0):
        pos = np.array([0, b // 4, b // 2, 3 * b // 4])  # a tangled outline: quarters
    knots_s = np.r_[s[pos], total]
    out = np.empty((b, 2))
    for k in range(4):  # side k: from corner k to corner k + 1
        a, e = knots_s[k], knots_s[k + 1]
        sel = (s >= a) & (s < e) if k < 3 else s >= a
        t = (s[sel] - a) / max(e - a, 1e-12)
        out[sel] = corners[k] + t[:, None] * (corners[(k + 1) % 4] - corners[k])
    uv = np.empty((b, 2))
    uv[order] = out
    return loop, uv


def flatten(vertices, faces, landmarks=None):
    """Seam-free texture coordinates (n, 2) in [0, 1]² of a disc-shaped mesh, holes allowed.

    vertices (n, 3) mm, faces (m, 3) (every vertex used); landmarks (9, 3) or None orient it
    (face_axes). Every boundary loop but the outer one (the longest, in mm) is filled virtually
    for the flattening (fill_holes: a fan to a new centre vertex), so that a template with
    holes (open eyes and mouth) is flattened as the disc it is with them closed; the virtual
    parts are dropped again (their texels belong to no face). The outer boundary goes onto the
    edges of the unit square (_square_boundary), the interior by a harmonic map with cotangent
    weights; if that folds a triangle (obtuse triangles can), Tutte's uniform weights, which
    never fold onto a convex boundary. Raises InputError, saying why, when the mesh is no disc
    with its holes filled (no boundary, or a handle: it would need a cut).
    """
    import igl
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    from facecli.geometry.meshops import uniform_laplacian

    V0 = np.ascontiguousarray(vertices, np.float64)
    n0 = len(V0)
    V, F, loop = fill_holes(V0, np.ascontiguousarray(faces, np.int64))
    n = len(V)
    right, up = face_axes(V0, landmarks)
    loop, bc = _square_boundary(V, loop, right, up)
    uv = np.asarray(igl.harmonic(V, F, loop, bc, 1), np.float64)
    if _folded(uv, F).any() or not np.isfinite(uv).all():
        L = uniform_laplacian(F, n).tocsr()
        inner = np.setdiff1d(np.arange(n), loop)
        uv = np.empty((n, 2))
        uv[loop] = bc
        rhs = -(L[inner][:, loop] @ bc)
        uv[inner] = np.c_[[spsolve(sp.csc_matrix(L[inner][:, inner]), rhs[:, c])
                           for c in range(2)]].T
    return np.clip(uv[:n0], 0.0, 1.0)


def fill_holes(vertices, faces):
    """The mesh with every boundary loop but the outer one filled virtually, and that outer loop.

    vertices (n, 3), faces (m, 3) int64. The outer loop is the longest (mm); each other loop
    gets a new vertex at its centroid and a fan of triangles from it to the loop's edges,
    oriented like the faces beside them. Returns (vertices (n + h, 3), the h centres after the
    n, faces (m + fan, 3), the real ones first; outer loop (b,) int64). Raises InputError when
    the result is not a disc (one boundary loop, Euler characteristic 1): a mesh without a
    boundary, with a non-manifold boundary or with a handle, which only a cut could flatten.
    """
    import igl

    from facecli.geometry.meshops import boundary_edges

    n = len(vertices)
    be = boundary_edges(faces)
    try:
        loops = ([np.asarray(lp, np.int64) for lp in igl.boundary_loop_all(faces)]
                 if len(be) else [])
    except (RuntimeError, ValueError):
        loops = []
    if len(loops) == 0 or sum(len(lp) for lp in loops) != len(be):
        raise InputError("the pruned template has " + ("no border" if len(be) == 0 else
                         "a border that is not a set of simple loops (a vertex where two "
                         "borders meet)") + ": facecli cannot make a texture space for it "
                         "(give the template scan texture coordinates, or choose another)")
    length = [float(np.linalg.norm(vertices[lp] - vertices[np.roll(lp, -1)], axis=1).sum())
              for lp in loops]
    outer = loops[int(np.argmax(length))]
    directed = set(map(tuple, be.tolist()))
    centres, fans = [], []
    for lp in loops:
        if lp is outer:
            continue
        c = n + len(centres)
        centres.append(vertices[lp].mean(0))
        a, b = lp, np.roll(lp, -1)
        # a face's boundary edge runs a -> b: the fan's face across it runs b -> a
        if (int(a[0]), int(b[0])) not in directed:
            a, b = b, a
        fans.append(np.column_stack([b, a, np.full(len(lp), c)]))
    V = np.vstack([vertices, *([np.array(centres)] if centres else [])])
    F = np.vstack([faces, *fans])
    n_edges = (3 * len(F) + len(boundary_edges(F))) // 2
    euler = len(V) - n_edges + len(F)
    if euler != 1:
        why = ("a handle, which would need a cut" if euler < 1 else
               "several pieces, or vertices no face uses")
        raise InputError(f"the pruned template is not a disc with its holes filled (Euler "
                         f"characteristic {euler}, {len(loops)} boundary loops: {why}): facecli "
                         "cannot make a texture space for it (give the template scan texture "
                         "coordinates)")
    return V, F, outer


def _folded(uv, faces):
    """Whether each face (m,) is folded in the flattening uv (n, 2): its signed area has the
    opposite sign of the majority's (degenerate faces, e.g. three boundary points on one edge of
    the square, are not folded)."""
    a, b, c = uv[faces[:, 0]], uv[faces[:, 1]], uv[faces[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    sign = np.sign(np.sum(np.sign(area)))
    return sign * area < -1e-14
