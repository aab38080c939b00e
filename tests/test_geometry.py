"""The numerical building blocks, against closed-form answers and brute force."""

import numpy as np
import pytest

from facecli.geometry import meshops
from facecli.geometry.closest import NearVertexSearch, closest_on_triangles, closest_points
from facecli.geometry.layout import from_paper_layout
from facecli.geometry.procrustes import rigid_fit
from facecli.geometry.tps import tps_apply, tps_fit, tps_fit_within
from facecli.stages.align import align_shapes


def grid_mesh(nx=30, ny=20, hole=None):
    """A flat (nx × ny) grid in the z = 0 plane, 1 mm spacing; optionally with the faces within
    `hole` = (cx, cy, r) removed."""
    x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    i = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    if hole is not None:
        cx, cy, r = hole
        centre = V[F].mean(1)
        F = F[np.hypot(centre[:, 0] - cx, centre[:, 1] - cy) > r]
    return V, F


def random_rotation(rng):
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_tps_interpolates_landmarks_and_keeps_affine_maps():
    rng = np.random.default_rng(1)
    src = rng.uniform(-50, 50, (9, 3))
    dst = src + rng.normal(0, 5, (9, 3))
    tps = tps_fit(src, dst)
    assert np.allclose(tps_apply(tps, src), dst, atol=1e-8)
    A, t = random_rotation(rng) * 1.1, np.array([3.0, -2.0, 7.0])
    affine = tps_fit(src, src @ A.T + t)
    pts = rng.uniform(-60, 60, (100, 3))
    assert np.allclose(tps_apply(affine, pts), pts @ A.T + t, atol=1e-8)


def test_tps_in_2d_interpolates_the_landmarks():
    rng = np.random.default_rng(2)
    src = rng.uniform(0, 1, (9, 2))
    dst = src + rng.normal(0, 0.02, (9, 2))
    assert np.allclose(tps_apply(tps_fit(src, dst), src), dst, atol=1e-9)


def test_tps_refuses_degenerate_landmarks():
    rng = np.random.default_rng(8)
    coincident = np.zeros((9, 3))
    coplanar = np.c_[rng.uniform(-50, 50, (9, 2)), np.zeros(9)]  # all on z = 0: no 3-D warp
    collinear = np.outer(np.linspace(-50, 50, 9), [1.0, 2.0, 0.5])
    for src in (coincident, coplanar, collinear):
        with pytest.raises(ValueError, match="degenerate"):
            tps_fit(src, src + 1.0)


def test_tps_of_landmarks_far_from_the_origin_is_the_same_warp():
    """A scanner's world frame 20 m away: the same warp as at the origin, shifted."""
    rng = np.random.default_rng(9)
    src = rng.uniform(-50, 50, (9, 3))
    dst = src + rng.normal(0, 5, (9, 3))
    pts = rng.uniform(-60, 60, (200, 3))
    far = np.array([20000.0, -15000.0, 8000.0])
    near = tps_apply(tps_fit(src, dst), pts)
    assert np.abs(tps_apply(tps_fit(src + far, dst + far), pts + far) - far - near).max() < 1e-6


def _noisy_pairs(seed=1):
    rng = np.random.default_rng(seed)
    S = rng.normal(size=(9, 3)) * 40
    return S, S @ (np.eye(3) * 1.05) + 3.0 + rng.normal(size=(9, 3)) * 2


def test_smoothing_tps_reaches_the_asked_residual_and_no_closer():
    """Catches: a bisection that returns the wrong end (residual above rms, or the exact
    interpolant), a residual measured in the conditioned frame, and a spline that does not
    smooth (the same as tps_fit)."""
    S, D = _noisy_pairs()
    affine_rms = np.sqrt(((np.c_[np.ones(9), S] @ np.linalg.lstsq(np.c_[np.ones(9), S], D,
                                                                   rcond=None)[0] - D) ** 2
                          ).sum(1).mean())
    for rms in (0.5, 1.0, 0.8 * affine_rms):
        tps = tps_fit_within(S, D, rms)
        reached = np.sqrt(((tps_apply(tps, S) - D) ** 2).sum(1).mean())
        assert reached == pytest.approx(tps["rms"]) and rms * 0.995 <= reached <= rms
        assert 0 < tps["regularization"] < np.inf
    # stiffer for a larger residual: less bending away from the landmarks
    far = np.random.default_rng(2).normal(size=(200, 3)) * 40
    bend = [np.abs(tps_apply(tps_fit_within(S, D, r), far)
                   - tps_apply(tps_fit_within(S, D, 10 * affine_rms), far)).mean()
            for r in (0.0, 0.5, 1.0)]
    assert bend[0] > bend[1] > bend[2] > 0
    # rms 0: the exact interpolant; beyond the affine fit's residual: the affine fit
    assert np.allclose(tps_apply(tps_fit_within(S, D, 0.0), S), D, atol=1e-9)
    wide = tps_fit_within(S, D, 2 * affine_rms)
    assert wide["regularization"] == np.inf and wide["rms"] == pytest.approx(affine_rms, abs=1e-4)


def test_smoothing_tps_is_the_same_warp_in_any_frame():
    """Catches a regularization that is not carried through the conditioning: the landmarks
    metres away from the origin (a scanner's frame) must give the same spline."""
    S, D = _noisy_pairs(3)
    shift = np.array([1500.0, -800.0, 2500.0])
    a, b = tps_fit_within(S, D, 1.0), tps_fit_within(S + shift, D + shift, 1.0)
    P = np.random.default_rng(4).normal(size=(50, 3)) * 40
    assert np.allclose(tps_apply(a, P) + shift, tps_apply(b, P + shift), atol=1e-6)


def test_rigid_fit_recovers_pose_and_never_reflects():
    rng = np.random.default_rng(3)
    X = rng.normal(0, 30, (200, 3))
    R, t = random_rotation(rng), rng.normal(0, 10, 3)
    R2, s, t2 = rigid_fit(X, X @ R.T + t)
    assert np.allclose(R2, R, atol=1e-9) and s == 1.0 and np.allclose(t2, t, atol=1e-8)
    mirrored = X * [-1, 1, 1]
    R3, _, _ = rigid_fit(X, mirrored)
    assert np.linalg.det(R3) > 0


def test_rigid_fit_with_scale_recovers_the_scale():
    rng = np.random.default_rng(4)
    X = rng.normal(0, 30, (100, 3))
    R, s, t = rigid_fit(X, 1.3 * X @ random_rotation(rng).T, scale=True)
    assert s == pytest.approx(1.3)


def _gpa(shapes, valid=None, scale=False):
    """align's generalized Procrustes: (aligned (k, n, 3), mean (n, 3), scales (k,))."""
    valid = np.ones(shapes.shape[:2], bool) if valid is None else valid
    out = align_shapes(shapes, valid, scale=scale)
    return from_paper_layout(out["aligned"].array()), out["mean"], out["scales"]


def test_generalized_procrustes_removes_pose_keeps_size():
    rng = np.random.default_rng(5)
    base = rng.normal(0, 30, (300, 3))
    shapes = np.stack([(base * (1 + 0.05 * i)) @ random_rotation(rng).T + rng.normal(0, 20, 3)
                       for i in range(5)])
    aligned, mean, _ = _gpa(shapes)
    sizes = [np.sqrt(((a - a.mean(0)) ** 2).sum()) for a in aligned]
    inputs = [np.sqrt(((s - s.mean(0)) ** 2).sum()) for s in shapes]
    assert np.allclose(sizes, inputs)
    # after alignment, shapes differ only by their scale about a common centre and orientation
    for i in range(1, 5):
        R, s, _ = rigid_fit(aligned[0], aligned[i], scale=True)
        assert np.allclose(R, np.eye(3), atol=1e-6)
    _, _, scales = _gpa(shapes, scale=True)
    assert not np.allclose(scales, 1.0)


def test_generalized_procrustes_ignores_missing_points():
    rng = np.random.default_rng(6)
    base = rng.normal(0, 30, (200, 3))
    shapes = np.stack([base @ random_rotation(rng).T for _ in range(4)])
    valid = np.ones((4, 200), bool)
    shapes[2, :20] += 500.0  # garbage where flagged missing
    valid[2, :20] = False
    aligned, _, _ = _gpa(shapes, valid)
    assert np.abs(aligned[2, 20:] - aligned[0, 20:]).max() < 1e-6


def test_closest_points_are_on_the_surface_not_at_vertices():
    V, F = grid_mesh()
    rng = np.random.default_rng(7)
    P = np.c_[rng.uniform(2, 27, 500), rng.uniform(2, 17, 500), rng.uniform(-3, 3, 500)]
    d, tri, C, bary = closest_points(V, F, P)
    assert np.allclose(C, np.c_[P[:, :2], np.zeros(500)], atol=1e-9)
    assert np.allclose(d, np.abs(P[:, 2]))
    assert np.allclose(np.einsum("pk,pkd->pd", bary, V[F[tri]]), C, atol=1e-9)


def test_closest_on_triangles_is_the_closest_point_in_every_region():
    # points around one triangle, in all seven regions (three corners, three edges, the
    # inside), and off its plane; the exact closest point is libigl's on the one triangle
    rng = np.random.default_rng(3)
    for corners in (np.array([[0.0, 0, 0], [4, 0, 0], [1, 3, 0]]),       # acute
                    np.array([[0.0, 0, 0], [9, 0, 0], [8, 0.5, 0.2]]),    # obtuse, thin
                    np.array([[0.0, 0, 0], [2, 2, 2], [4, 4, 4]])):       # degenerate (a line)
        P = rng.uniform(-4, 12, (4000, 3))
        bary = closest_on_triangles(P.T, *(np.repeat(c[:, None], len(P), 1) for c in corners)).T
        C = bary @ corners
        d, _, C_true, _ = closest_points(corners, np.array([[0, 1, 2]]), P)
        assert np.allclose(np.linalg.norm(P - C, axis=1), d, atol=1e-9)
        if np.linalg.norm(np.cross(corners[1] - corners[0], corners[2] - corners[0])) > 1e-9:
            assert np.allclose(C, C_true, atol=1e-9)
        assert (bary >= -1e-12).all() and np.allclose(bary.sum(1), 1)


def test_the_near_vertex_search_finds_the_surface_s_closest_points():
    # a curved, irregular mesh and points up to a few edges off it (a harder case than a scan
    # near its template, where 99.8 % are exact): the search around the nearest vertex gives
    # libigl's closest point almost everywhere (95 % here), and never a point off the surface,
    # closer than the closest or farther than that vertex
    V, F = grid_mesh(40, 30)
    rng = np.random.default_rng(5)
    V[:, :2] += rng.uniform(-0.3, 0.3, (len(V), 2))
    V[:, 2] = 0.05 * (V[:, 0] - 20) ** 2 + 2 * np.sin(V[:, 1] / 4)
    P = V[rng.integers(0, len(V), 3000)] + rng.normal(0, 0.8, (3000, 3))
    search = NearVertexSearch(F, len(V))
    d, tri, C, bary = search(V, P)
    d0, _, _, _ = closest_points(V, F, P)
    assert (d >= d0 - 1e-9).all()
    assert np.mean(d - d0 < 1e-9) > 0.93
    assert (d <= np.linalg.norm(P[:, None] - V[None], axis=2).min(1) + 1e-9).all()
    assert np.allclose(np.einsum("pk,pkd->pd", bary, V[F[tri]]), C, atol=1e-9)
    assert np.allclose(np.linalg.norm(P - C, axis=1), d)
    # the same search follows the vertices when they move (fixed topology)
    moved = V + np.array([1.0, -2.0, 0.5])
    d2, tri2, _, _ = search(moved, P + np.array([1.0, -2.0, 0.5]))
    assert np.allclose(d2, d) and (tri2 == tri).mean() > 0.99


def test_closest_points_of_a_few_points_without_a_tree_are_libigl_s():
    # up to FEW_POINTS queries try every triangle instead of building libigl's tree (snapping
    # nine landmarks): the same distances and closest points as the tree gives, on a curved,
    # irregular mesh, for points on, near and far from it
    from facecli.geometry.closest import FEW_POINTS, surface_tree

    V, F = grid_mesh(40, 30)
    rng = np.random.default_rng(8)
    V[:, :2] += rng.uniform(-0.3, 0.3, (len(V), 2))
    V[:, 2] = 0.05 * (V[:, 0] - 20) ** 2 + 2 * np.sin(V[:, 1] / 4)
    P = np.r_[V[rng.integers(0, len(V), FEW_POINTS - 2)] + rng.normal(0, 2.0, (FEW_POINTS - 2, 3)),
              [[-30.0, 50, 9], V[7]]]
    d, tri, C, bary = closest_points(V, F, P)
    d0, _, C0, _ = closest_points(V, F, P, surface_tree(V, F))
    assert np.allclose(d, d0, atol=1e-9) and np.allclose(C, C0, atol=1e-9)
    assert np.allclose(np.einsum("pk,pkd->pd", bary, V[F[tri]]), C, atol=1e-9)
    assert (bary >= 0).all() and np.allclose(bary.sum(1), 1)


def test_boundary_labels_tell_outer_border_from_hole():
    V, F = grid_mesh(hole=(15, 10, 3))
    labels = meshops.boundary_labels(V, F)
    outer = (V[:, 0] == 0) | (V[:, 0] == 29) | (V[:, 1] == 0) | (V[:, 1] == 19)
    assert (labels[outer] == meshops.OUTER_BORDER).all()
    near_hole = np.hypot(V[:, 0] - 15, V[:, 1] - 10) < 4
    assert ((labels == meshops.HOLE_BORDER) <= near_hole).all()
    assert (labels == meshops.HOLE_BORDER).sum() > 8


def test_boundary_labels_find_each_pieces_outer_border_and_every_hole():
    V, F = grid_mesh(hole=(15, 10, 3))
    W, G = grid_mesh(12, 12, hole=(6, 6, 2))  # a second, smaller piece beside the first
    labels = meshops.boundary_labels(np.r_[V, W + [40, 0, 0]], np.r_[F, G + len(V)])
    for (P, c, r), lab in (((V, (15, 10), 4), labels[:len(V)]),
                           ((W, (6, 6), 3), labels[len(V):])):
        n = int(P[:, 0].max()), int(P[:, 1].max())
        outer = (P[:, 0] == 0) | (P[:, 0] == n[0]) | (P[:, 1] == 0) | (P[:, 1] == n[1])
        assert (lab[outer] == meshops.OUTER_BORDER).all()
        assert (lab[~outer] != meshops.OUTER_BORDER).all()
        hole = lab == meshops.HOLE_BORDER
        assert hole.sum() > 8 and (hole <= (np.hypot(P[:, 0] - c[0], P[:, 1] - c[1]) < r)).all()


def test_vertex_normals_sum_face_normals_in_face_order_then_normalize():
    """The same floating-point sums as adding each face's area vector to its corners, corner
    0 of every face first, then corner 1, then 2 (what the registration was measured with)."""
    rng = np.random.default_rng(3)
    V, F = grid_mesh(9, 7)
    V = V + rng.normal(0, 0.3, V.shape)
    F = F[rng.permutation(len(F))]
    N = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    want = np.zeros_like(V)
    for k in range(3):
        for f in range(len(F)):
            want[F[f, k]] += N[f]
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    assert np.array_equal(meshops.vertex_normals(V, F), want)
    # the refinement's repeated normals of one topology: the same two arrays to rounding
    both = meshops.normals_on(F, len(V))(V)
    assert np.abs(both[0] - want).max() < 1e-12
    assert np.abs(both[1] - N / np.linalg.norm(N, axis=1, keepdims=True)).max() < 1e-12
    assert np.abs(both[1] - meshops.face_normals(V, F)).max() < 1e-12
    assert np.abs(meshops.normals_on(F, len(V))(V * 2.0)[0] - want).max() < 1e-12
    # at some rows only (the refinement's coarse levels): those rows, bit for bit
    rows = np.sort(rng.choice(len(V), 17, replace=False))
    at, no_faces = meshops.normals_on(F, len(V), rows=rows)(V)
    assert no_faces is None and np.array_equal(at, both[0][rows])


def test_point_boundary_label_on_edges_and_vertices():
    V, F = grid_mesh()
    labels = meshops.boundary_labels(V, F)
    P = np.array([[5.5, -2.0, 0.0], [10.0, 10.0, 3.0], [-1.0, -1.0, 0.0]])
    _, tri, _, bary = closest_points(V, F, P)
    assert meshops.point_boundary_label(F, labels, tri, bary).tolist() == [1, 0, 1]


def test_harmonic_fill_reproduces_linear_functions():
    V, F = grid_mesh()
    f = np.c_[2 * V[:, 0] - V[:, 1] + 1, V[:, 1]]
    known = ~((np.abs(V[:, 0] - 12) < 4) & (np.abs(V[:, 1] - 9) < 4))
    filled = meshops.harmonic_fill(F, np.where(known[:, None], f, 0.0), known)
    assert np.abs(filled - f).max() < 1e-6


def test_components_count_separate_pieces_and_isolated_vertices():
    V, F = grid_mesh(10, 10)
    F2 = np.r_[F, F + len(V)]
    c = meshops.components(F2, 2 * len(V) + 1)
    assert len(np.unique(c)) == 3


def test_components_are_libigl_s_vertex_components_in_any_vertex_order():
    # a mesh shattered into hundreds of pieces, its vertices renumbered at random, some used by
    # no face: the same labels, numbered the same way, as libigl's vertex_components
    import igl

    V, F = grid_mesh(60, 40)
    rng = np.random.default_rng(4)
    F = rng.permutation(len(V) + 9)[F[rng.random(len(F)) > 0.7]]
    n = len(V) + 9
    c = np.asarray(igl.vertex_components(F), np.int64)
    used = np.zeros(n, bool)
    used[F.ravel()] = True
    expected = np.arange(n)
    expected[:len(c)] = c
    expected[~used] = c.max() + 1 + np.arange((~used).sum())
    labels = meshops.components(F, n)
    assert len(np.unique(labels[used])) > 50
    assert np.array_equal(labels, expected)


def test_unique_edges_are_numpys_unique_rows_of_the_sorted_pairs():
    # catches: an edge lost or doubled by the key (i * n + j), another order than np.unique's
    V, F = grid_mesh(23, 17)
    F = np.random.default_rng(2).permutation(len(V))[F]
    pairs = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    np.testing.assert_array_equal(meshops.unique_edges(F, len(V)), np.unique(pairs, axis=0))


def test_close_holes_fills_inner_loops_consistently():
    V, F = grid_mesh(hole=(15, 10, 3))
    new = meshops.close_holes(F, V)
    assert len(new) > 0 and new.max() < len(V)
    closed = np.r_[F, new]
    labels = meshops.boundary_labels(V, closed)
    assert not (labels == meshops.HOLE_BORDER).any()
    # every interior edge is used once in each direction: the orientation is consistent
    e = np.concatenate([closed[:, [0, 1]], closed[:, [1, 2]], closed[:, [2, 0]]])
    assert len(np.unique(e, axis=0)) == len(e)
    assert (meshops.face_normals(V, new)[:, 2] > 0).all() == (meshops.face_normals(V, F)[:, 2] > 0).all()
    assert len(meshops.close_holes(grid_mesh()[1], V)) == 0


def test_close_holes_leaves_the_outer_border_and_large_holes_open():
    V, F = grid_mesh(hole=(15, 10, 8))  # a hole more than half as long as the outer border
    outer = meshops.boundary_labels(V, F) == meshops.OUTER_BORDER
    assert len(meshops.close_holes(F, V)) == 0
    small = meshops.close_holes(F, V, max_share=1.0)  # allowed: the hole closes, the border not
    labels = meshops.boundary_labels(V, np.r_[F, small])
    assert len(small) > 0 and (labels[outer] == meshops.OUTER_BORDER).all()
    assert not (labels == meshops.HOLE_BORDER).any()


def test_scan_coverage_erodes_by_one_texel_like_a_3x3_binary_erosion():
    """texwarp's erosion (no scipy.ndimage to import) is scipy's, image edges included: beyond
    the edge counts as covered (bilinear taps are clamped there; issue 25 §4.13)."""
    from scipy.ndimage import binary_erosion

    from facecli.stages.texwarp import _erode

    rng = np.random.default_rng(5)
    for shape in [(40, 70), (3, 3), (2, 9), (1, 1), (9, 1)]:
        for p in (0.6, 0.97, 1.0):
            mask = rng.random(shape) < p
            want = binary_erosion(mask, np.ones((3, 3), bool), border_value=1)
            assert np.array_equal(_erode(mask), want)


def _robust_problems():
    """(residual function, start) pairs: a circle through points with outliers (angles as in
    the cylinder fit), from near and from far, and an exponential decay with outliers."""
    rng = np.random.default_rng(7)
    t = np.linspace(0, 3, 400)
    a = rng.uniform(-1.2, 1.2, 300)
    P = np.c_[5 + 40 * np.cos(a), -3 + 40 * np.sin(a)] + rng.normal(0, 0.05, (300, 2))
    P[:15] += rng.normal(0, 4, (15, 2))
    u = a / 2.4

    def circle(p):
        d = P - p[:2]
        theta = np.arctan2(d[:, 1], d[:, 0])
        return (np.angle(np.exp(1j * (theta - p[3]))) + p[3] - p[3]) / p[2] - u

    y = 3 * np.exp(-1.3 * t) + 0.5 + rng.normal(0, 0.01, t.size)
    y[::37] += 2.0

    def decay(p):
        return p[0] * np.exp(-p[1] * t) + p[2] - y

    y2 = 0.2 * np.exp(-1.3 * t) + 0.5 + rng.normal(0, 0.01, t.size)
    y2[::37] += 2.0

    def root_decay(p):  # NaN where p[0] < 0: steps there are refused, the region shrinks
        with np.errstate(invalid="ignore"):
            return np.sqrt(p[0]) * np.exp(-p[1] * t) + p[2] - y2

    return [(circle, np.array([0.0, 0.0, 2.0, 0.1])), (circle, np.array([30.0, 20.0, 1.0, 1.0])),
            (decay, np.array([1.0, 0.1, 0.0])), (decay, np.array([10.0, 5.0, -3.0])),
            (root_decay, np.array([0.3, 3.0, 2.0]))]


@pytest.mark.parametrize("problem", range(5))
def test_soft_l1_least_squares_is_scipys_least_squares_step_for_step(problem):
    """With scipy's SVD the same x to the bit (the same steps, trust regions and stops); with
    numpy's (the default: no scipy.linalg import) the same to the solver's tolerance."""
    import scipy.linalg
    from scipy.optimize import least_squares

    from facecli.geometry.lsq import soft_l1_least_squares

    fun, x0 = _robust_problems()[problem]
    for f_scale, max_nfev in ((0.01, 100), (0.5, 100), (0.01, 3)):
        want = least_squares(fun, x0, loss="soft_l1", f_scale=f_scale, max_nfev=max_nfev)
        got = soft_l1_least_squares(fun, x0, f_scale, max_nfev, svd=scipy.linalg.svd)
        assert np.array_equal(got, want.x), (f_scale, max_nfev, got - want.x)
        near = soft_l1_least_squares(fun, x0, f_scale, max_nfev)
        assert np.allclose(near, want.x, rtol=1e-5, atol=1e-5), (near - want.x)


def test_fit_cylinder_fits_a_cylindrical_texture_map():
    """curved_patch (noisy): u grows linearly with the angle about an axis along y. (Seen from
    any point of the arc's circle the angle grows linearly too, by the inscribed angle theorem:
    the axis point is not pinned down; its direction and the fit are.)"""
    from facecli.geometry.projection import fit_cylinder

    from conftest import curved_patch

    V, _, uv = curved_patch(rng=np.random.default_rng(3))
    cyl = fit_cylinder(V, uv)
    assert abs(abs(cyl["axis"][1]) - 1) < 1e-4
    assert cyl["rms_v"] < 2e-3
    assert cyl["rms_u"] < 7e-4  # 6.6e-4; the grid search's start alone leaves 7.3e-4
