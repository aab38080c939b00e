"""Mesh operations on (vertices (n, 3), faces (m, 3)) arrays: topology, boundaries, Laplacians.

scipy.sparse is imported by the functions that build sparse matrices only, so that a stage
that needs none of them (crop) does not pay for it.
"""

import numpy as np

INTERIOR, OUTER_BORDER, HOLE_BORDER = 0, 1, 2


def adjacency(faces, n):
    """Symmetric (n, n) sparse 0/1 vertex adjacency matrix of a triangle mesh."""
    import scipy.sparse as sp

    i = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
    A = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    A.data[:] = 1.0
    return A


def uniform_laplacian(faces, n):
    """(n, n) sparse uniform graph Laplacian L = D − A (positive semi-definite)."""
    import scipy.sparse as sp

    A = adjacency(faces, n)
    return sp.diags(np.asarray(A.sum(1)).ravel()) - A


def components(faces, n):
    """Connected-component label (n,) int of every vertex (through shared faces), numbered in
    the order of each component's lowest vertex index (as libigl's vertex_components numbers
    them); vertices no face uses get labels of their own, after those.

    In numpy, without libigl (whose import costs clean 0.1-0.2 s): every root of an edge whose
    ends have different roots is hooked onto the smaller one and the pointers are followed to
    their roots, until every edge's ends share one; a few rounds on a mesh (3-5 on a scan)."""
    labels = np.arange(n, dtype=np.int64)
    F = np.asarray(faces, np.int64)
    if not len(F):
        return labels
    u, v = np.concatenate([F[:, 0], F[:, 1]]), np.concatenate([F[:, 1], F[:, 2]])
    root = np.arange(n, dtype=np.int64)
    while True:
        ru, rv = root[u], root[v]
        differ = ru != rv
        if not differ.any():
            break
        np.minimum.at(root, np.maximum(ru[differ], rv[differ]), np.minimum(ru[differ], rv[differ]))
        while True:
            up = root[root]
            if np.array_equal(up, root):
                break
            root = up
    m = int(F.max()) + 1
    labels[:m] = np.unique(root[:m], return_inverse=True)[1].ravel()
    used = np.zeros(n, bool)
    used[F.ravel()] = True
    labels[~used] = labels[:m].max() + 1 + np.arange((~used).sum())
    return labels


def remove_unreferenced(vertices, faces):
    """Drop vertices no face uses. Returns (kept vertex indices (n',), faces reindexed (m, 3))."""
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return used, remap[faces]


def boundary_edges(faces):
    """Edges used by exactly one face: (b, 2) vertex pairs, oriented as in their face."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    key = e.min(1) * (int(e.max(initial=0)) + 1) + e.max(1)
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    return e[cnt[inv] == 1]


def boundary_labels(vertices, faces):
    """Per-vertex boundary label (n,): INTERIOR, OUTER_BORDER (the longest boundary loop of each
    connected piece) or HOLE_BORDER (every other loop)."""
    n = len(vertices)
    labels = np.zeros(n, np.int8)
    be = boundary_edges(faces)
    if len(be) == 0:
        return labels
    # the loops are the components of the boundary edges, each edge a degenerate triangle
    # (libigl: no scipy.sparse.csgraph to import)
    loop = components(be[:, [0, 1, 1]], n)
    length = np.linalg.norm(vertices[be[:, 0]] - vertices[be[:, 1]], axis=1)
    loop_len = np.bincount(loop[be[:, 0]], weights=length, minlength=n)
    piece = components(faces, n)
    bv = np.unique(be)
    labels[bv] = HOLE_BORDER
    # the longest loop in each connected piece is its outer border
    order = np.lexsort((-loop_len[loop[bv]], piece[bv]))
    first = np.ones(len(order), bool)
    first[1:] = piece[bv][order][1:] != piece[bv][order][:-1]
    outer_loops = np.unique(loop[bv][order][first])
    labels[bv[np.isin(loop[bv], outer_loops)]] = OUTER_BORDER
    return labels


def point_boundary_label(faces, labels, triangle, bary, eps=1e-6):
    """Whether surface points (triangle (p,), bary (p, 3)) lie on a mesh boundary.

    A point on an edge whose two ends are boundary vertices of the same kind, or at a boundary
    vertex, takes that label; others are INTERIOR. labels: per-vertex from boundary_labels.
    Returns (p,) int8.
    """
    corner = labels[faces[triangle]]
    on = bary > eps  # corners that carry weight
    n_on = on.sum(1)
    out = np.zeros(len(triangle), np.int8)
    # at a vertex
    at_v = n_on == 1
    out[at_v] = corner[at_v][on[at_v]]
    # on an edge: both carrying corners on the same boundary kind
    at_e = n_on == 2
    ce = corner[at_e][on[at_e]].reshape(-1, 2)
    same = (ce[:, 0] == ce[:, 1]) & (ce[:, 0] > 0)
    out[np.flatnonzero(at_e)[same]] = ce[same, 0]
    return out


def unique_edges(faces, n):
    """Each edge of the faces (m, 3) over n vertices once: (k, 2) int64 vertex pairs i < j, in
    lexicographic order (np.unique(…, axis=0) of the sorted pairs, from one sort of int keys:
    ten times faster)."""
    F = np.asarray(faces, np.int64)
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    key = np.sort(e[:, 0] * n + e[:, 1])
    key = key[np.r_[True, key[1:] != key[:-1]]] if len(key) else key
    return np.column_stack([key // n, key % n])


def harmonic_fill(faces, values, known):
    """Fill unknown per-vertex values by harmonic (Laplace) interpolation over the mesh.

    values: (n, c) float, known: (n,) bool. Unknown vertices in a component without any known
    vertex get the mean of all known values. Returns (n, c) float64. The uniform graph Laplacian
    (uniform_laplacian's) is applied from the mesh's edges in numpy, without building a
    sparse matrix: clean, which fills a scan's missing texture coordinates, imports no scipy.
    """
    values = np.asarray(values, np.float64).copy()
    n = len(values)
    if known.all() or not known.any():
        return values
    comp = components(faces, n)
    orphan = ~known & ~(np.bincount(comp[known], minlength=int(comp.max()) + 1) > 0)[comp]
    values[orphan] = values[known].mean(0)
    solve = ~known & ~orphan
    if solve.any():
        i, j = unique_edges(faces, n).T                       # each edge once, i < j
        degree = np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
        u = int(solve.sum())
        local = np.full(n, -1, np.int64)
        local[solve] = np.arange(u)
        a, b = local[i], local[j]
        inner = (a >= 0) & (b >= 0)                           # both ends solved for
        ai, bi = a[inner], b[inner]
        diagonal = degree[solve].astype(np.float64)

        def neighbour_sum(x, to, frm):  # Σ over the edges frm -> to of x[frm], per column
            return np.column_stack([np.bincount(to, x[frm, c], u) for c in range(x.shape[1])])

        def laplacian(p):  # L_uu p: degree × p − the sum over the solved neighbours
            return diagonal[:, None] * p - neighbour_sum(p, ai, bi) - neighbour_sum(p, bi, ai)

        # the known neighbours' values, on the right-hand side: −L_uk x_k = Σ x_k
        to_a, to_b = (a >= 0) & (b < 0), (b >= 0) & (a < 0)
        rhs = neighbour_sum(values, a[to_a], j[to_a]) + neighbour_sum(values, b[to_b], i[to_b])
        values[solve] = _conjugate_gradient(laplacian, diagonal, rhs,
                                            x0=np.full_like(rhs, 0) + values[known].mean(0))
    return values


def _conjugate_gradient(A, diagonal, b, x0, tol=1e-10, max_iter=5000):
    """Solve A x = b for a symmetric positive-definite operator A (a function (u, c) -> (u, c))
    with this diagonal (u,) (Jacobi-preconditioned CG). b: (u, c), solved column by column in
    one sweep."""
    inv_d = 1.0 / diagonal[:, None]
    x = x0.copy()
    r = b - A(x)
    z = r * inv_d
    p = z.copy()
    rz = (r * z).sum(0)
    scale = np.maximum(np.abs(b).max(0), 1e-30)
    for _ in range(max_iter):
        if (np.abs(r).max(0) <= tol * scale).all():
            break
        Ap = A(p)
        alpha = rz / np.where((p * Ap).sum(0) == 0, 1.0, (p * Ap).sum(0))
        x += alpha * p
        r -= alpha * Ap
        z = r * inv_d
        rz_new = (r * z).sum(0)
        p = z + (rz_new / np.where(rz == 0, 1.0, rz)) * p
        rz = rz_new
    return x


def edge_lengths(vertices, faces):
    """(m, 3) lengths of each triangle's edges (v1−v0, v2−v1, v0−v2), mm."""
    T = vertices[faces]
    return np.linalg.norm(T[:, [1, 2, 0]] - T, axis=2)


def face_normals(vertices, faces):
    """(m, 3) unit face normals (zero for degenerate faces)."""
    return _unit(_area_vectors(vertices, faces))


def vertex_normals(vertices, faces):
    """(n, 3) area-weighted unit vertex normals."""
    return _unit(_corner_sums(_area_vectors(vertices, faces), faces, len(vertices)))


def normals_on(faces, n, rows=None):
    """For a mesh of fixed topology (faces (m, 3) over n vertices): a function vertices (n, 3)
    -> (vertex normals (n, 3), face normals (m, 3)), unit, area-weighted, as vertex_normals and
    face_normals give them (to rounding: the vertex sums go through a sparse incidence matrix
    built once, and the cross product is written out, about 2.5× faster for repeated calls).
    With rows (r,) vertex indices: vertex normals at those rows only (r, 3), from the faces
    around them, and None for the face normals (bit for bit the full function's rows)."""
    import scipy.sparse as sp

    F = np.asarray(faces, np.int64)
    incidence = sp.csr_matrix((np.ones(3 * len(F)), (F.T.ravel(), np.tile(np.arange(len(F)), 3))),
                              shape=(n, len(F)))
    if rows is not None:
        incidence = incidence[np.asarray(rows)]
        around = np.flatnonzero(np.bincount(incidence.indices, minlength=len(F)))
        incidence, F = incidence[:, around], F[around]
    a, b, c = (np.ascontiguousarray(F[:, k]) for k in range(3))

    def normals(vertices):
        p = vertices[a]
        u, v = vertices[b] - p, vertices[c] - p
        N = np.empty_like(u)
        N[:, 0] = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
        N[:, 1] = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
        N[:, 2] = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
        return _unit(incidence @ N), (_unit(N) if rows is None else None)

    return normals


def face_areas(vertices, faces):
    """(m,) each triangle's area, in the vertices' units squared."""
    return 0.5 * np.linalg.norm(_area_vectors(np.asarray(vertices, np.float64), faces), axis=1)


def _area_vectors(vertices, faces):
    """(m, 3) twice each triangle's area times its unit normal."""
    T = vertices[faces]
    return np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])


def _corner_sums(N, faces, n):
    """(n, 3) the sum of N (m, 3) over each vertex's faces: bincount adds in the order np.add.at
    over corners k = 0, 1, 2 would (the same sums), faster."""
    idx = np.asarray(faces, np.int64).T.ravel()
    return np.stack([np.bincount(idx, np.tile(N[:, c], 3), n) for c in range(3)], 1)


def _unit(N):
    """Rows of N (k, 3) scaled to unit length (zero rows stay zero)."""
    L = np.linalg.norm(N, axis=1, keepdims=True)
    return np.divide(N, L, out=np.zeros_like(N), where=L > 0)


def close_holes(faces, vertices, max_share=0.5, over_hole=None, open_share=0.1):
    """Triangles (h, 3) that close the holes of a manifold mesh without new vertices.

    Every boundary loop but the longest (the outer border) whose vertex count is below
    `max_share` of the longest is triangulated by ear clipping in its best-fit plane, oriented
    like the faces around it; but for a loop that the scans share: when over_hole (n,) is given
    (per vertex the share of the scans in which a registration put it over a hole) and its
    loop's mean reaches `open_share` (an opening like the eyes or the mouth: the hole is not one
    scan's gap that the others cover). Returns an empty (0, 3) array when the mesh has no such
    hole or its boundary is not manifold.
    """
    import igl

    try:
        loops = [np.asarray(lp, np.int64)
                 for lp in igl.boundary_loop_all(np.ascontiguousarray(faces, np.int64))]
    except (RuntimeError, ValueError):
        return np.zeros((0, 3), np.int64)
    if len(loops) < 2:
        return np.zeros((0, 3), np.int64)
    longest = max(len(lp) for lp in loops)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    directed = set(map(tuple, e.tolist()))
    new = []
    for lp in loops:
        if len(lp) == longest or len(lp) < 3 or len(lp) >= max_share * longest:
            continue
        if over_hole is not None and over_hole[lp].mean() >= open_share:
            continue
        tris = lp[_ear_clip(vertices[lp])]
        # a hole's edge a→b already belongs to a face: the closing faces must run b→a
        if (int(lp[0]), int(lp[1])) in directed:
            tris = tris[:, [0, 2, 1]]
        new.append(tris)
    return np.concatenate(new) if new else np.zeros((0, 3), np.int64)


def _ear_clip(points):
    """Triangles (p − 2, 3) of local indices, in the polygon's own order, of a closed polygon
    (p, 3) triangulated by ear clipping in its best-fit plane."""
    c = points - points.mean(0)
    _, _, Vt = np.linalg.svd(c, full_matrices=False)
    xy = c @ Vt[:2].T
    area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
    sign = 1.0 if area >= 0 else -1.0  # clip in the polygon's own orientation
    idx = list(range(len(points)))
    tris = []
    while len(idx) > 3:
        for k in range(len(idx)):
            a, b, d = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            u, v = xy[b] - xy[a], xy[d] - xy[b]
            if sign * (u[0] * v[1] - u[1] * v[0]) <= 1e-12:
                continue  # reflex or flat corner
            others = [j for j in idx if j not in (a, b, d)]
            if others and _inside(xy[others], xy[a], xy[b], xy[d], sign).any():
                continue
            tris.append((a, b, d))
            idx.pop(k)
            break
        else:  # no ear (degenerate polygon): finish with a fan
            tris += [(idx[0], idx[j], idx[j + 1]) for j in range(1, len(idx) - 1)]
            idx = []
            break
    if len(idx) == 3:
        tris.append(tuple(idx))
    return np.array(tris, np.int64).reshape(-1, 3)


def _inside(p, a, b, c, sign):
    """Which points p (q, 2) lie inside or on triangle (a, b, c) of orientation `sign`."""
    def side(q, s, t):
        return sign * ((t[0] - s[0]) * (q[:, 1] - s[1]) - (t[1] - s[1]) * (q[:, 0] - s[0]))
    return (side(p, a, b) >= 0) & (side(p, b, c) >= 0) & (side(p, c, a) >= 0)
