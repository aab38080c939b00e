"""Closest points on a triangle surface (libigl AABB tree), with barycentric coordinates."""

import numpy as np


def surface_tree(vertices, faces):
    """An AABB tree over the triangles (m, 3) of `vertices` (n, 3), for closest_points."""
    import igl

    tree = igl.AABB()
    tree.init(np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64))
    return tree


def closest_points(vertices, faces, points, tree=None):
    """The closest point on the surface (not the nearest vertex) to each query point.

    vertices: (n, 3), faces: (m, 3), points: (p, 3) mm; tree: optional surface_tree of the mesh.
    Returns (distance (p,) mm, triangle (p,) int64, closest (p, 3), barycentric (p, 3)).
    """

    V = np.ascontiguousarray(vertices, np.float64)
    F = np.ascontiguousarray(faces, np.int64)
    P = np.ascontiguousarray(points, np.float64)
    if tree is None and len(P) <= FEW_POINTS and len(F):
        return _closest_by_search(V, F, P)
    tree = tree if tree is not None else surface_tree(V, F)
    sqd, tri, C = tree.squared_distance(V, F, P)
    bary = barycentric(C, V[F[tri]])
    return np.sqrt(sqd), tri, C, bary


# closest_points without a tree for this many query points or fewer: every triangle is tried
# (about 3 ms a point on 60 000 triangles), where building the tree, and importing libigl,
# costs a process that snaps nine landmarks about 0.3 s
FEW_POINTS = 16


def _closest_by_search(V, F, P):
    """closest_points of a few points (p, 3) on every triangle F (m, 3) of V (n, 3): the
    nearest triangle's closest point (closest_on_triangles; the first of equals)."""
    Vt = np.ascontiguousarray(V.T)
    a, b, c = (np.take(Vt, F[:, k], axis=1) for k in range(3))
    dist, tri, C = np.empty(len(P)), np.empty(len(P), np.int64), np.empty((len(P), 3))
    for i, p in enumerate(P):
        bary = closest_on_triangles(p[:, None], a, b, c)
        points = bary[0] * a + bary[1] * b + bary[2] * c
        d2 = ((points - p[:, None]) ** 2).sum(0)
        tri[i] = np.argmin(d2)
        dist[i], C[i] = np.sqrt(d2[tri[i]]), points[:, tri[i]]
    return dist, tri, C, barycentric(C, V[F[tri]])


def barycentric(points, corners):
    """Barycentric coordinates (p, 3) of `points` (p, 3) in triangles `corners` (p, 3, 3).

    Degenerate triangles give (1, 0, 0)-like weights rather than NaN.
    """
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    v0, v1, v2 = b - a, c - a, points - a
    d00 = (v0 * v0).sum(1)
    d01 = (v0 * v1).sum(1)
    d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1)
    d21 = (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    ok = den > 1e-18
    den = np.where(ok, den, 1.0)
    v = np.where(ok, (d11 * d20 - d01 * d21) / den, 0.0)
    w = np.where(ok, (d00 * d21 - d01 * d20) / den, 0.0)
    bary = np.stack([1.0 - v - w, v, w], axis=1)
    return np.clip(bary, 0.0, 1.0) / np.clip(bary, 0.0, 1.0).sum(1, keepdims=True)


def interpolate(values, faces, triangle, bary):
    """Interpolate per-vertex `values` (n, ...) at points given by triangle (p,) and bary (p, 3)."""
    corners = values[faces[triangle]]
    return np.einsum("pk,pk...->p...", bary, corners)


def closest_on_triangles(points, a, b, c):
    """The closest point of each triangle (corners a, b, c) to its point, as barycentric
    coordinates (3, p): all four given as (3, p) coordinate rows (x, y, z). Ericson's region
    tests (Real-Time Collision Detection 5.1.5): exact zeros on the corners and edges; a
    degenerate triangle gives one of its corner or edge points."""
    ab, ac = b - a, c - a
    ap, bp, cp = points - a, points - b, points - c

    def dot(u, v):
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    d1, d2, d3, d4, d5, d6 = dot(ab, ap), dot(ac, ap), dot(ab, bp), dot(ac, bp), dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        s = va + vb + vc
        v, w = vb / s, vc / s                                         # the inside
        # the regions in the reverse of Ericson's order, so that his first test wins:
        # edge bc, edge ac, corner c, edge ab, corner b, corner a
        e = (va <= 0) & (d4 >= d3) & (d5 >= d6)
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        v, w = np.where(e, 1 - t, v), np.where(e, t, w)
        e = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        v, w = np.where(e, 0.0, v), np.where(e, d2 / (d2 - d6), w)
        e = (d6 >= 0) & (d5 <= d6)
        v, w = np.where(e, 0.0, v), np.where(e, 1.0, w)
        e = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        v, w = np.where(e, d1 / (d1 - d3), v), np.where(e, 0.0, w)
        e = (d3 >= 0) & (d4 <= d3)
        v, w = np.where(e, 1.0, v), np.where(e, 0.0, w)
        e = ((d1 <= 0) & (d2 <= 0)) | ~(np.isfinite(v) & np.isfinite(w))
        v, w = np.where(e, 0.0, v), np.where(e, 0.0, w)
    return np.stack([1.0 - v - w, v, w])


class NearVertexSearch:
    """Closest points on a moving mesh of fixed topology, found around the nearest vertex.

    For a mesh whose vertices move between queries (the template during refine_warp), an AABB
    tree must be rebuilt for every query; this finds each point's nearest vertex (a k-d tree
    over the vertices, cheap to rebuild) and its closest point on the triangles around that
    vertex (its one ring). That is the surface's closest point whenever the closest triangle
    touches the nearest vertex, as it does almost everywhere for points near a regular mesh
    (99.8 % of a scan's vertices on its registered template, the others at most 0.11 mm
    farther; docs/accuracy.md); elsewhere it is a point of the surface no farther than the
    nearest vertex. About 2.5x faster than building an AABB tree and querying it.
    faces (m, 3) over n vertices; the rings are built once.
    """

    def __init__(self, faces, n):
        F = np.asarray(faces, np.int64)
        corner_vertex = F.ravel()
        order = np.argsort(corner_vertex, kind="stable")
        self.faces = F
        self.ring_faces = order // 3                     # faces around each vertex, by vertex
        self.ring_start = np.searchsorted(corner_vertex[order], np.arange(n + 1))
        self.used = np.flatnonzero(np.diff(self.ring_start) > 0)   # vertices with a face

    def __call__(self, vertices, points):
        """(distance (p,) mm, triangle (p,) int64, closest (p, 3), barycentric (p, 3)) of each
        point (p, 3) on the mesh with these vertices (n, 3), as closest_points gives them."""
        from facecli._imports import kdtree_class

        V = np.asarray(vertices, np.float64)
        P = np.asarray(points, np.float64)
        _, nearest = kdtree_class()(V[self.used]).query(P)
        nearest = self.used[nearest]
        start, count = self.ring_start[nearest], np.diff(self.ring_start)[nearest]
        first = np.cumsum(count) - count                      # each point's first pair
        query = np.repeat(np.arange(len(P)), count)           # (q,) one pair per ring face
        tri = self.ring_faces[np.repeat(start - first, count) + np.arange(len(query))]
        Vt, T = np.ascontiguousarray(V.T), np.take(self.faces, tri, axis=0)
        a, b, c = (np.take(Vt, T[:, k], axis=1) for k in range(3))
        Pq = np.take(np.ascontiguousarray(P.T), query, axis=1)
        bary = closest_on_triangles(Pq, a, b, c)
        C = bary[0] * a + bary[1] * b + bary[2] * c
        d2 = ((Pq - C) ** 2).sum(0)
        # the ring face with the smallest distance, per point (the first of equals)
        best = np.minimum.reduceat(d2, first)
        pick = np.flatnonzero(d2 == np.repeat(best, count))
        pick = pick[np.r_[True, query[pick][1:] != query[pick][:-1]]]
        return np.sqrt(d2[pick]), tri[pick], C[:, pick].T, bary[:, pick].T
