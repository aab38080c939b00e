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
    tree = tree if tree is not None else surface_tree(V, F)
    sqd, tri, C = tree.squared_distance(V, F, P)
    bary = barycentric(C, V[F[tri]])
    return np.sqrt(sqd), tri, C, bary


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
