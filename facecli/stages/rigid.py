"""A rigid start that needs no landmarks, and the face region of a scan.

pose_search places the template on a scan in any pose: candidate rotations (the 24 proper
rotations that map the template's principal axes onto the scan's, for the whole scan and for
template-sized pieces of it, and the template's most protruding point, about its nose tip,
onto each of the scan's most protruding points, turned about their axis in steps), each refined
by a short trimmed ICP on a sparse sample, the best few refined further; the best by a robust
residual wins. face_region cuts the scan to what the
placed template covers plus a margin, so that neck, shoulders, hair or a chair back pull
neither the fit nor the registration.

Plain functions on arrays; lengths in mm; rotations act as R @ x (column vectors).
"""

import itertools

import numpy as np

from facecli.geometry import meshops
from facecli.geometry.closest import NearVertexSearch
from facecli.geometry.procrustes import rigid_fit

# robust residual: distances are capped here, and template points without a partner (beyond the
# scan's border, or a normal more than 60° off) count as capped
CAP_MM = 5.0
NORMAL_COS = 0.5
SAMPLE_MM = 15.0           # spacing of the template sample of the coarse search
FINE_SAMPLE_MM = 4.0       # and of the final refinement
TARGET_MM = 3.0            # spacing of the scan sample of the coarse search
FINE_TARGET_MM = 1.5       # and of the final refinement
COARSE_ITERATIONS = 5
SEEDS = 64                 # most template-sized pieces of a scan tried (a bust has many)
FINE_ITERATIONS = 30
KEEP = 6                   # candidates refined after the coarse search
POINT_WEIGHT = 0.3         # affine_icp: weight of the point-to-point term beside point-to-plane
ANISOTROPY = 1.5           # affine_icp: the most a face's proportions differ from the template's
MARGIN_MM = 15.0           # face_region: kept beyond the template's extent
ANCHOR_MM = 30.0           # anchor_poses: the neighbourhood whose plane a point stands out of
ANCHORS = 6                # ... the most protruding points of a scan tried as the template's
ANCHOR_STEP = 20.0         # ... each with the template turned about its normal in these steps


def proper_axis_rotations():
    """The 24 proper rotations (24, 3, 3) that map the coordinate axes onto signed axes (the
    rotation group of the cube): every signed permutation matrix with determinant +1."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[np.arange(3), perm] = signs
            if np.linalg.det(M) > 0:
                out.append(M)
    return np.stack(out)


def subsample(vertices, spacing):
    """Indices (k,) of one vertex per cubic cell of side `spacing` mm (the first by index):
    a roughly even, deterministic sample of a surface."""
    cells = np.floor(np.asarray(vertices, np.float64) / spacing).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return np.sort(first)


def principal_frame(points):
    """Centroid (3,) and principal axes (3, 3) (columns, by decreasing variance, right-handed)
    of points (p, 3)."""
    c = points.mean(0)
    _, _, Vt = np.linalg.svd(points - c, full_matrices=False)
    A = Vt.T
    if np.linalg.det(A) < 0:
        A[:, 2] = -A[:, 2]
    return c, A


def candidate_poses(source, target, radius, pieces=True):
    """Candidate rigid poses (R (c, 3, 3), t (c, 3)) placing `source` (p, 3) on `target`
    (q, 3): for the whole target and (with `pieces`) for every target piece within `radius` mm
    of a seed (up to SEEDS farthest-point seeds, spaced about `radius` / 2), the 24 rotations
    mapping the source's principal axes onto the piece's (every sign and order:
    mirror-symmetric faces have look-alike poses), centroid onto centroid."""
    cs, As = principal_frame(source)
    pieces, seeds = [target], (_farthest_points(target, radius / 2, SEEDS) if pieces else [])
    for seed in seeds:
        piece = target[np.linalg.norm(target - seed, axis=1) < radius]
        if len(piece) >= max(10, 0.2 * len(source)):
            pieces.append(piece)
    Rs, ts = [], []
    S = proper_axis_rotations()
    for piece in pieces:
        cp, Ap = principal_frame(piece)
        R = Ap @ S @ As.T
        Rs.append(R)
        ts.append(cp - R @ cs)
    return np.concatenate(Rs), np.concatenate(ts)


def protrusion(points, queries, radius=ANCHOR_MM):
    """How far each query point (k, 3) stands out of the plane of the `points` (p, 3) within
    `radius` mm of it: h (k,) mm, the distance from the query to the plane through its
    neighbours' centroid across their least-variance axis, and that axis (k, 3) unit, pointing
    from the plane to the query (h 0 and the axis as it comes for a query without
    neighbours). A nose tip stands out most on a face (10-15 mm at 30 mm); the rim of a crop
    or a hole does not (its offset from the centroid lies in the plane); no orientation of
    the surface is needed."""
    from facecli._imports import kdtree_class

    P = np.asarray(points, np.float64)
    Q = np.asarray(queries, np.float64)
    tree = kdtree_class()
    pairs = tree(Q).sparse_distance_matrix(tree(P), radius, output_type="coo_matrix")
    i, j = pairs.row, pairs.col
    k = len(Q)
    count = np.maximum(np.bincount(i, minlength=k), 1).astype(np.float64)
    mu = np.stack([np.bincount(i, P[j, a], k) for a in range(3)], 1) / count[:, None]
    D = P[j] - mu[i]
    C = np.stack([np.bincount(i, D[:, a] * D[:, b], k) for a in range(3) for b in range(3)], 1)
    _, vecs = np.linalg.eigh(C.reshape(k, 3, 3) / count[:, None, None])
    axis = vecs[:, :, 0]
    h = ((Q - mu) * axis).sum(1)
    return np.abs(h), axis * np.where(h < 0, -1.0, 1.0)[:, None]


def _peaks(points, h, separation, limit):
    """Indices of up to `limit` points (k, 3), by decreasing h (k,), each farther than
    `separation` mm from every earlier one (non-maximum suppression)."""
    order = np.argsort(-h, kind="stable")
    chosen = []
    for i in order:
        if all(np.linalg.norm(points[i] - points[c]) > separation for c in chosen):
            chosen.append(i)
            if len(chosen) == limit:
                break
    return np.asarray(chosen, np.int64)


def anchor_poses(source, target, limit=ANCHORS, step=ANCHOR_STEP, radius=ANCHOR_MM):
    """Candidate rigid poses (R (c, 3, 3), t (c, 3)) placing `source` (p, 3) on `target`
    (q, 3), both even samples of their surfaces (`subsample`, a few mm): the source's most
    protruding point (`protrusion`: on a face, about its nose tip) onto each of the target's
    `limit` most protruding ones (at least radius / 2 apart), its protrusion axis onto theirs,
    turned about that axis in `step` degree steps. On a bust the nose tip is one of the few
    points that stand out (with the chin, the ears, a shoulder), so one of these candidates
    starts within the trimmed ICP's reach of the face (about 10° and 10 mm), however the
    template-sized pieces around seeds (candidate_poses) fall on it."""
    S = np.asarray(source, np.float64)
    T = np.asarray(target, np.float64)
    hs, axs = protrusion(S, S, radius)
    m = int(np.argmax(hs))
    queries = T[subsample(T, 2.0 * TARGET_MM)] if len(T) > len(S) else T
    ht, axt = protrusion(T, queries, radius)
    peaks = _peaks(queries, ht, radius / 2.0, limit)
    turns = np.radians(np.arange(0.0, 360.0, step))
    Rs, ts = [], []
    for p in peaks:
        R0 = _turn_onto(axs[m], axt[p])
        for a in turns:
            R = _about(axt[p], a) @ R0
            Rs.append(R)
            ts.append(queries[p] - R @ S[m])
    if not Rs:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    return np.stack(Rs), np.stack(ts)


def _about(axis, angle):
    """The rotation (3, 3) by `angle` (radians) about the unit `axis` (3,) (Rodrigues)."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K


def _turn_onto(u, v):
    """The smallest rotation (3, 3) taking the unit vector u (3,) onto the unit vector v."""
    w = np.cross(u, v)
    c = float(np.clip(u @ v, -1.0, 1.0))
    n = np.linalg.norm(w)
    if n < 1e-9:
        if c > 0:
            return np.eye(3)
        e = np.eye(3)[int(np.argmin(np.abs(u)))]  # half a turn about any axis normal to u
        w = np.cross(u, e)
        return _about(w / np.linalg.norm(w), np.pi)
    return _about(w / n, float(np.arctan2(n, c)))


def _farthest_points(points, spacing, limit=12):
    """Up to `limit` points of `points` (q, 3), each farther than `spacing` from the earlier
    ones, by farthest-point sampling from the one nearest the centroid."""
    i = int(np.argmin(np.linalg.norm(points - points.mean(0), axis=1)))
    chosen = [i]
    d = np.linalg.norm(points - points[i], axis=1)
    while len(chosen) < limit:
        i = int(np.argmax(d))
        if d[i] < spacing:
            break
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return points[chosen]


class Target:
    """Points of a scan (p, 3) with their unit normals (p, 3) and whether each is inside the
    surface, not on its border (p,) bool, prepared for repeated nearest-point queries."""

    def __init__(self, points, normals, inside):
        from facecli._imports import kdtree_class

        self.V, self.normals, self.inside = points, normals, inside
        self.tree = kdtree_class()(points)

    @classmethod
    def of_mesh(cls, vertices, faces, labels=None, spacing=None):
        """The vertices of a mesh (vertices (q, 3), faces (r, 3), labels (q,) its boundary
        labels or None), all or a `spacing` mm subsample of them."""
        V = np.ascontiguousarray(vertices, np.float64)
        F = np.ascontiguousarray(faces, np.int64)
        labels = (meshops.boundary_labels(V, F) if labels is None else np.asarray(labels, np.int8))
        used = np.zeros(len(V), bool)
        used[F.ravel()] = True
        idx = np.flatnonzero(used)
        if spacing:
            idx = idx[subsample(V[idx], spacing)]
        return cls(V[idx], meshops.vertex_normals(V, F)[idx], labels[idx] == meshops.INTERIOR)

    def match(self, points, normals, bound):
        """Partners of points (p, 3) with unit normals (p, 3): distance (p,) to the nearest
        point (`bound` when none is within `bound` mm), that point (p, 3), the distance (p,)
        to its tangent plane, and which pairs count (p,) bool: a partner within `bound` that
        is inside the surface (not on its border), normals within 60° (either orientation:
        windings need not agree)."""
        d, i = self.tree.query(points, distance_upper_bound=bound)
        found = i < len(self.V)
        i = np.where(found, i, 0)
        N = self.normals[i]
        ok = found & self.inside[i] & (np.abs((N * normals).sum(1)) > NORMAL_COS)
        plane = np.abs(((points - self.V[i]) * N).sum(1))
        return np.where(found, d, bound), self.V[i], plane, ok


def robust_residual(d, ok, cap=CAP_MM):
    """sqrt(mean(min(d, cap)²)) of point-to-plane distances d (p,) mm, pairs that do not count
    (ok (p,) False) at the cap: small only when most of the template lies on the scan."""
    e = np.where(ok, np.minimum(d, cap), cap)
    return float(np.sqrt((e ** 2).mean()))


def rigid_icp(points, normals, target, R, t, iterations, scale=False, bound=40.0, tol=1e-4):
    """Trimmed rigid ICP of points (p, 3) with normals (p, 3) onto a Target from the pose
    (R, t); pairs farther than 3 × their median distance (at least CAP_MM) or than `bound` mm
    are left out.
    Returns (R, s, t, residual) with the posed points s R x + t."""
    s = 1.0
    prev = np.inf
    for _ in range(iterations):
        X = s * points @ R.T + t
        d, C, plane, ok = target.match(X, normals @ R.T, bound)
        if ok.sum() < 10:
            break
        keep = ok & (d <= max(3.0 * np.median(d[ok]), CAP_MM))
        dR, ds, dt = rigid_fit(X[keep], C[keep], scale=scale)
        R, s, t = dR @ R, ds * s, ds * dR @ t + dt
        res = robust_residual(plane, ok)
        if abs(prev - res) < tol:
            break
        prev = res
    X = s * points @ R.T + t
    _, _, plane, ok = target.match(X, normals @ R.T, bound)
    return R, s, t, robust_residual(plane, ok)


def pose_search(template_vertices, template_faces, target_vertices, target_faces,
                target_labels=None, scale=True, pieces=True):
    """Place the template on a scan in any pose, without landmarks.

    template_vertices (n, 3), template_faces (m, 3); target_vertices (q, 3), target_faces
    (r, 3), target_labels (q,) boundary labels (computed when None). Every candidate_poses
    and anchor_poses candidate gets COARSE_ITERATIONS of trimmed ICP (a SAMPLE_MM sample of
    the template onto a TARGET_MM sample of the scan); the KEEP best distinct ones (more than
    10° apart) get FINE_ITERATIONS (FINE_SAMPLE_MM onto FINE_TARGET_MM; with `scale`, the
    default, a similarity fit: faces differ in size). pieces=False: the whole scan's
    candidate_poses only, with the anchor_poses (a scan cropped to about the template's
    extent: its pieces add nothing but time).

    Returns a dict: R (3, 3), s, t (3,) with the posed template s R x + t, the winner;
    residual (robust_residual, mm) of the winner; poses, every refined pose as (residual, R,
    s, t), best first; runner_up the best residual of a pose more than 30° from the winner
    (None if none: how distinct the winner is); candidates, how many were tried.
    """
    TV = np.asarray(template_vertices, np.float64)
    TF = np.asarray(template_faces, np.int64)
    coarse_target = Target.of_mesh(target_vertices, target_faces, target_labels, TARGET_MM)
    target = Target.of_mesh(target_vertices, target_faces, target_labels, FINE_TARGET_MM)
    tn = meshops.vertex_normals(TV, TF)
    coarse = subsample(TV, SAMPLE_MM)
    fine = subsample(TV, FINE_SAMPLE_MM)
    radius = float(np.sqrt(((TV - TV.mean(0)) ** 2).sum(1).mean())) * 1.5
    Rs, ts = candidate_poses(TV[coarse], coarse_target.V, radius, pieces)
    aR, at = anchor_poses(TV[subsample(TV, TARGET_MM)], coarse_target.V)
    Rs, ts = np.concatenate([Rs, aR]), np.concatenate([ts, at])
    results = []
    for R, t in zip(Rs, ts):
        R, _, t, res = rigid_icp(TV[coarse], tn[coarse], coarse_target, R, t, COARSE_ITERATIONS)
        results.append((res, R, t))
    results.sort(key=lambda r: r[0])
    best = []
    for res, R, t in results:  # the KEEP best distinct poses
        if all(rotation_angle(R, b[1]) > 10.0 for b in best):
            best.append((res, R, t))
        if len(best) == KEEP:
            break
    poses = []
    for _, R, t in best:
        R, s, t, res = rigid_icp(TV[fine], tn[fine], target, R, t, FINE_ITERATIONS, scale)
        poses.append((res, R, s, t))
    poses.sort(key=lambda r: r[0])
    res, R, s, t = poses[0]
    others = [p[0] for p in poses[1:] if rotation_angle(p[1], R) > 30.0]
    return {"R": R, "s": s, "t": t, "residual": res, "poses": poses,
            "runner_up": others[0] if others else None, "candidates": len(Rs)}


def rotation_angle(A, B):
    """The angle (degrees) of the rotation A Bᵀ."""
    c = (np.trace(A @ B.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def face_region(target_vertices, target_faces, placed_vertices, placed_faces, margin=MARGIN_MM):
    """The part of a scan that the placed template covers, plus `margin` mm.

    target_vertices (q, 3), target_faces (r, 3): the scan; placed_vertices (n, 3),
    placed_faces (m, 3): the template posed on it. A scan face is kept when all its corners lie
    within `margin` of the placed template's surface, and only the largest connected piece of
    those. Returns keep (r,) bool over the scan's faces.
    """
    V = np.asarray(target_vertices, np.float64)
    F = np.asarray(target_faces, np.int64)
    d = NearVertexSearch(placed_faces, len(placed_vertices))(placed_vertices, V)[0]
    keep = (d <= margin)[F].all(1)
    if not keep.any():
        return keep
    piece = meshops.components(F[keep], len(V))
    corner = piece[F[keep][:, 0]]
    largest = np.bincount(corner).argmax()
    out = np.zeros(len(F), bool)
    out[np.flatnonzero(keep)[corner == largest]] = True
    return out


def submesh(vertices, faces, keep):
    """The mesh of the faces `keep` (r,) bool selects: (vertex indices (q',) into the original,
    faces (r', 3) reindexed)."""
    used, F = meshops.remove_unreferenced(vertices, np.asarray(faces)[keep])
    return used, F


def _plane_fit(P1, C, N, point_weight=POINT_WEIGHT):
    """The affine map M (4, 3), X = P1 M, minimising Σ ((X − C)·N)² + w² |X − C|² over pairs:
    P1 (k, 4) homogeneous points, C (k, 3) partners, N (k, 3) their unit normals. The
    point-to-plane term lets the template slide along the surface (no pull towards the
    target's interior at its border); the small point-to-point term w keeps it determined."""
    # the normal equations (12 x 12) of the stacked least-squares problem, the points centred
    # (their mean mu) to keep them well conditioned: X = (P - mu) A' + b', M = [A'; b' - mu A']
    mu = P1[:, :3].mean(0)
    Q = np.c_[P1[:, :3] - mu, np.ones(len(P1))]
    plane = (Q[:, :, None] * N[:, None, :]).reshape(len(Q), 12)
    w2 = point_weight ** 2
    lhs = plane.T @ plane + w2 * np.kron(Q.T @ Q, np.eye(3))
    rhs = plane.T @ (N * C).sum(1) + w2 * (Q.T @ C).ravel()
    M = np.linalg.solve(lhs, rhs).reshape(4, 3)
    M[3] -= mu @ M[:3]
    return M


def _bounded(A):
    """A (3, 3) with its singular values clamped to [1/ANISOTROPY, ANISOTROPY] times their
    geometric mean, and a rotation part without reflection."""
    U, S, Vt = np.linalg.svd(A)
    if np.linalg.det(U @ Vt) < 0:
        U[:, -1] = -U[:, -1]
    g = float(np.exp(np.log(np.maximum(S, 1e-12)).mean()))
    return U @ np.diag(np.clip(S, g / ANISOTROPY, g * ANISOTROPY)) @ Vt


def affine_icp(points, normals, target, A, b, iterations, bound=20.0, tol=1e-4):
    """Trimmed affine ICP of points (p, 3) with normals (p, 3) onto a Target from the map
    x -> A x + b (A (3, 3), b (3,)): a face's height, width and depth differ from the
    template's by different factors, which a similarity cannot take up. Pairs as in rigid_icp;
    A's stretches stay within ANISOTROPY of their geometric mean and it never mirrors, so the
    template cannot be flattened onto a wall or a chest. Returns (A, b, residual)."""
    P1 = np.hstack([points, np.ones((len(points), 1))])
    prev = np.inf
    for _ in range(iterations):
        X = points @ A.T + b
        Ninv = np.linalg.inv(A).T
        n = normals @ Ninv.T
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        d, C, plane, ok = target.match(X, n, bound)
        if ok.sum() < 12:
            break
        keep = ok & (d <= max(3.0 * np.median(d[ok]), CAP_MM))
        M = _plane_fit(P1[keep], C[keep], target.normals[target.tree.query(C[keep])[1]])
        A = _bounded(M[:3].T)
        b = M[3]
        res = robust_residual(plane, ok)
        if abs(prev - res) < tol:
            break
        prev = res
    X = points @ A.T + b
    n = normals @ np.linalg.inv(A)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    _, _, plane, ok = target.match(X, n, bound)
    return A, b, robust_residual(plane, ok)
