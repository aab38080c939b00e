"""Dense correspondence: warp the template onto a scan and project it onto the scan's surface."""

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from facecli.errors import LandmarkError
from facecli.geometry import meshops
from facecli.geometry.closest import NearVertexSearch, closest_points, surface_tree
from facecli.geometry.tps import tps_apply, tps_fit, tps_fit_within
from facecli.limits import LANDMARK_RMS
from facecli.stages.annotate import check_landmarks, face_size
from facecli.timing import Steps

ON_SURFACE_MM = 1e-4
MAX_FOLDED = 0.01  # share of the template's triangles a landmark warp may turn over
# the median distance from the scan's surface a landmark warp may leave the template at, as a
# share of the face's size (annotate.face_size of the scan's landmarks): see warp_gap
MAX_WARP_GAP = 0.025
ANDERSON = 5  # refine_warp: the depth of the Anderson acceleration (0: plain iterations)
STIFFNESS = (3000.0, 30.0)  # refine_warp: α of the first and the last level (graph-edge²)
LEVELS = 4  # refine_warp: stiffness levels


def folded_share(template_vertices, warped, faces):
    """The share of triangles (m, 3) that turn over from the template (n, 3) to its warp
    (n, 3), after a rigid fit of the warp onto the template: 0 for a smooth warp."""
    from facecli.geometry.procrustes import rigid_fit

    R, _, _ = rigid_fit(warped, template_vertices)
    turned = (meshops.face_normals(warped @ R.T, faces)
              * meshops.face_normals(np.asarray(template_vertices, np.float64), faces)).sum(1) < 0
    return float(turned.mean()) if len(turned) else 0.0


def warp_gap(warped, target, labels, tree=None, closest=None):
    """The median distance (mm) from the warped template's points (n, 3) to the surface of
    `target` (a Mesh with boundary labels (N,) int8, and its surface_tree), over the points
    whose closest point lies inside the scanned surface (not on a border or hole rim: there the
    template reaches beyond the scan); inf when none does.

    Through a face's own landmarks the thin-plate spline leaves the template within about 1 %
    of the face's size of the scan (the shape nine landmarks do not fix: cheeks, forehead,
    nose); through misplaced landmarks it leaves it floating off the face. The closest-point
    step after refine_warp cannot tell: the refinement pulls any warp onto the surface.
    closest: closest_points(target's vertices and faces, warped) when the caller has it.
    """
    d, tri, _, bary = (closest if closest is not None
                       else closest_points(target.vertices, target.faces, warped, tree))
    inside = meshops.point_boundary_label(target.faces, labels, tri, bary) == meshops.INTERIOR
    return float(np.median(d[inside])) if inside.any() else float("inf")


def register(template_vertices, template_faces, template_landmarks, target, target_landmarks,
             refine=0, template_labels=None, anderson=ANDERSON, landmark_rms=LANDMARK_RMS,
             with_confidence=False):
    """Register the template onto `target` (a Mesh) by the paper's method.

    The target's per-vertex `boundary` property (from clean) is used when present.
    A 3-D thin-plate spline through the nine landmark pairs warps the template
    (vertices (n, 3), faces (m, 3), landmarks (9, 3)) onto the target (landmarks (9, 3)); every
    warped point is then replaced by its closest point on the target surface. With `refine` > 0,
    that many iterations of a regularized non-rigid ICP (see refine_warp) move the warped
    template onto the target surface before the closest-point step, Anderson-accelerated to
    depth `anderson` (0: plain iterations), from the smoothest TPS that keeps the landmark
    pairs within `landmark_rms` mm (root mean square; 0: the exact interpolant, as without
    refinement); template_labels (n,) are the template's boundary labels (computed when None).

    Returns a dict:
      vertices (n, 3)   registered points in the target's frame, all finite;
      valid (n,) bool   False where the closest point fell on a border or hole rim: the point
                        keeps a finite estimate (the warp plus the neighbours' harmonic-filled
                        projection offset) and is missing data for align and pca;
      border (n,) bool  the closest point lies on the target's outer border (pruning uses it);
      moved (n,) mm     how far the closest-point step moved each warped point;
      warp_rms          mm, the RMS landmark residual of the warp the refinement started from
                        (0: the exact interpolant);
      confidence (n,)   with `with_confidence`: each point's correspondence confidence in
                        [0, 1] (see confidence; 0 where not valid);
      timings           {step: CPU s} of each step (the landmark checks, the TPS warp, the fold
                        check, the scan's tree and labels, each refine level and, within them,
                        "refine: …" parts, the closest points, the valid/border flags, the hole
                        fill): a light hook for `make bench`, not part of the registration.

    Raises ValueError when either landmark set cannot be a face's (annotate.check_landmarks,
    the checks that do not depend on the labels), the warp is degenerate, it folds the
    template (more than MAX_FOLDED of its triangles turn over: folded_share), or it leaves the
    template off the scan (warp_gap above MAX_WARP_GAP of the face's size); these checks are
    of the landmarks, so they look at the exact interpolant either way. The result does not
    depend on the meshes' triangle winding (refine_warp orients the normals it compares).
    """
    step = Steps()
    with step("landmark checks"):
        for which, points in (("the template's", template_landmarks), ("the scan's", target_landmarks)):
            try:
                check_landmarks(points, "ignore")
            except LandmarkError as e:
                raise ValueError(f"{which} landmarks: {e}") from None
    with step("TPS warp"):
        tps = tps_fit(template_landmarks, target_landmarks)
        warped = tps_apply(tps, template_vertices)
    with step("fold check"):
        folded = folded_share(template_vertices, warped, template_faces)
    if folded > MAX_FOLDED:
        raise ValueError(f"the warp through the landmarks folds the template: {100 * folded:.1f} % "
                         "of its triangles turn over (a face's landmarks give none: swapped or "
                         "misplaced landmarks?)")
    with step("scan tree and labels"):
        tree = surface_tree(target.vertices, target.faces)
        labels = target.props.get("boundary")
        labels = (meshops.boundary_labels(target.vertices, target.faces) if labels is None
                  else labels.astype(np.int8))
    with step("warp gap check"):
        # the warp's closest points, computed once: the gap check's, then the first refine
        # iteration's (or, without refine, the closest-point step's)
        first = closest_points(target.vertices, target.faces, warped, tree)
        gap, size = warp_gap(warped, target, labels, closest=first), face_size(target_landmarks)[0]
    exact = first  # the warp through the landmarks alone, on the surface: a first pass
    if not gap <= MAX_WARP_GAP * size:
        raise ValueError(f"the warp through the landmarks leaves the template {gap:.1f} mm off the "
                         f"scan's surface (median; {100 * gap / size:.1f} % of the face's "
                         f"{size:.0f} mm size, a face's landmarks keep it within "
                         f"{100 * MAX_WARP_GAP:g} %): misplaced landmarks, or another scan's?")
    warp_rms = 0.0
    if refine > 0:
        if template_labels is None:
            with step("template labels"):
                template_labels = meshops.boundary_labels(template_vertices, template_faces)
        if landmark_rms > 0:
            with step("smoothing TPS warp"):
                smooth = tps_fit_within(template_landmarks, target_landmarks, landmark_rms)
                warped, first, warp_rms = tps_apply(smooth, template_vertices), None, smooth["rms"]
        warped = refine_warp(warped, template_faces, template_labels, target, labels, tree, refine,
                             steps=step, first=first, anderson=anderson)
    with step("closest points"):
        moved, tri, closest, bary = (first if refine == 0 else
                                     closest_points(target.vertices, target.faces, warped, tree))
    with step("valid/border flags"):
        # a point already on the surface (e.g. the template registered onto itself) stays valid
        # even at the border; one pulled onto a border or a hole rim lies beyond the scanned
        # surface
        where = meshops.point_boundary_label(target.faces, labels, tri, bary)
        where[moved < ON_SURFACE_MM] = meshops.INTERIOR
        valid = where == meshops.INTERIOR
        border = where == meshops.OUTER_BORDER
    with step("hole fill"):
        # points over a hole: the warp plus the projection offset of their neighbours, filled in
        # harmonically (border points keep their closest point; pruning removes them anyway)
        offset = meshops.harmonic_fill(template_faces, closest - warped, valid | border)
        vertices = np.where(valid[:, None], closest, warped + offset)
    out = {"vertices": vertices, "valid": valid, "border": border, "moved": moved,
           "warp_rms": warp_rms, "timings": step.seconds}
    if with_confidence:
        with step("confidence"):
            out["confidence"] = confidence(template_vertices, template_faces, template_landmarks,
                                           vertices, valid, exact[2], target)
    return out


# confidence: log of the predicted correspondence error (mm) = CONFIDENCE_MODEL["offset"] + the
# sum of each weight times its feature (see confidence), fitted (least squares on log error)
# to the true error of the valid points of 14 registrations of three simulated populations
# (6 default-population scans of 12 000 points, 6 sfm scans, 4 of simpop_dev; docs/accuracy.md)
CONFIDENCE_MODEL = {"offset": -1.37, "border": 0.55, "border_scale_mm": 10.0,
                    "landmarks_per_mm": 0.028, "passes_per_mm": 0.18, "stretch": 1.13}


def confidence(template_vertices, template_faces, template_landmarks, vertices, valid,
               first_pass, target):
    """Per-point correspondence confidence (n,) float64 in [0, 1] of a registration: 1 / (1 +
    ê), ê (mm) its predicted error, and 0 where the point is not valid.

    log ê = offset + border · exp(−d_b / border_scale) + landmarks · d_l + passes · d_p +
    stretch · s (CONFIDENCE_MODEL), where, for each template point:
      d_b  mm, the distance from its registered point to the scan's nearest border or hole
           rim (the surface ends there: closest points slide);
      d_l  mm, its mean distance on the template to the three nearest template landmarks (the
           warp is pinned at the landmarks and free between them);
      d_p  mm, how far its registered point lies from the first pass's (the warp through the
           landmarks alone, projected onto the scan): where the two passes disagree, the
           correspondence is uncertain;
      s    the local stretch of the registration: the mean |log(registered edge length /
           template edge length)| over its edges, the median over all edges removed (the
           registration's overall size).
    template_vertices (n, 3), template_faces (m, 3), template_landmarks (9, 3), vertices (n, 3)
    the registration, valid (n,) bool, first_pass (n, 3) the first pass's points, target the
    scan Mesh. Ranks points by their true error (Spearman 0.5-0.8 on the default population,
    0.0-0.5 on sfm: docs/accuracy.md); a measure to look at, not used by the pipeline.
    """
    from facecli.geometry.closest import closest_points, surface_tree

    m = CONFIDENCE_MODEL
    T = np.asarray(template_vertices, np.float64)
    X = np.asarray(vertices, np.float64)
    F = np.asarray(template_faces, np.int64)
    n = len(T)
    be = meshops.boundary_edges(np.asarray(target.faces, np.int64))
    if len(be):
        segs = np.ascontiguousarray(be[:, [0, 1, 1]])  # each rim edge as a degenerate triangle
        d_b = closest_points(target.vertices, segs, X, surface_tree(target.vertices, segs))[0]
    else:
        d_b = np.full(n, np.inf)
    L = np.asarray(template_landmarks, np.float64)
    d2 = ((T[:, None, :] - L[None]) ** 2).sum(2)
    d_l = np.sqrt(np.partition(d2, 2, axis=1)[:, :3]).mean(1)
    d_p = np.linalg.norm(X - np.asarray(first_pass, np.float64), axis=1)
    e = meshops.unique_edges(F, n)
    lt = np.linalg.norm(T[e[:, 0]] - T[e[:, 1]], axis=1)
    lr = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
    ok = (lt > 0) & (lr > 0)
    logs = np.zeros(len(e))
    logs[ok] = np.log(lr[ok] / lt[ok])
    logs = np.abs(logs - np.median(logs[ok])) if ok.any() else logs
    ends = e.ravel()
    count = np.bincount(ends, minlength=n)
    s = np.bincount(ends, np.repeat(logs, 2), n) / np.maximum(count, 1)
    log_e = (m["offset"] + m["border"] * np.exp(-d_b / m["border_scale_mm"])
             + m["landmarks_per_mm"] * d_l + m["passes_per_mm"] * d_p + m["stretch"] * s)
    return np.where(np.asarray(valid, bool), 1.0 / (1.0 + np.exp(log_e)), 0.0)


def refine_schedule(iterations, stiffness=STIFFNESS, levels=LEVELS):
    """refine_warp's levels, coarse to fine: (α (levels,), k (levels,) int: every k-th template
    point is pulled, iterations (levels,) int). `iterations` are spread evenly over the levels;
    the j-th coarse level (k > 2) from the last one gets (j + 1) times its share."""
    alphas = np.geomspace(*stiffness, levels)
    strides = np.maximum(np.rint(np.sqrt(alphas / stiffness[1])), 1).astype(int)
    coarse = strides > 2
    counts = np.diff(np.linspace(0, iterations, levels + 1).round().astype(int))
    return alphas, strides, counts * (1 + np.where(coarse, np.cumsum(coarse[::-1])[::-1], 0))


def refine_warp(X, faces, labels, target, target_labels, tree, iterations,
                stiffness=STIFFNESS, levels=LEVELS, max_angle_cos=0.5, steps=None, first=None,
                anderson=ANDERSON):
    """Regularized non-rigid ICP: move the warped template X (n, 3) mm, with faces (m, 3) and
    boundary labels (n,) int8, onto the surface of `target` (a Mesh with boundary labels
    target_labels (N,) int8 and its surface_tree `tree`). Returns the moved vertices (n, 3) mm.

    Each iteration pulls template points towards their closest points on the target (forward)
    and, at the fine levels, the template surface towards target vertices (backward, so the
    target's features — nose, lips, chin — attract the template): _correspondences. Pairs that
    land on a border or whose normals are more than arccos(max_angle_cos) apart do not pull
    (_inlier_weights; the target's normals are oriented like the template's by the first pairs,
    so neither mesh's winding matters). The pull field is smoothed over the template by
    (I + α L)⁻¹ (L the graph Laplacian: _smooth_update) and added.
    α falls geometrically from stiffness[0] to stiffness[1] (graph-edge², a smoothing radius of
    about √α template edges) over `levels` levels, coarse to fine; a level pulls every k-th
    template point, k = round(√(α / stiffness[1])) (a fixed random subset, so no vertex order
    matters), and from every 2k-th interior target vertex backward where k ≤ 2 (none where
    k > 2). `iterations` are shared out by refine_schedule.
    Within a level the iterations are a fixed-point iteration X ← X + f(X), Anderson-accelerated
    to depth `anderson` (0: plain iterations; _anderson_step). Safeguard: when an accelerated
    step leaves the mean squared pull of the accepted pairs larger than before it, it is undone:
    the plain step is taken from the point before it and the history is cleared.
    steps: an optional facecli.timing.Steps that gets the CPU s of each level ("refine level k
    (α …)") and of its parts ("refine: …"); first: closest_points(target's vertices and faces,
    X) when the caller has it.
    """
    step = steps if steps is not None else Steps()
    n = len(X)
    with step("refine set-up"):
        template = _Template(faces, labels, meshops.normals_on(faces, n), NearVertexSearch(faces, n))
        scan = _Scan(target, target_labels, tree)
        # fixed random orders: a level's subset is a prefix (nested, independent of vertex order)
        rng = np.random.default_rng(0)
        order, scan_order = rng.permutation(n), rng.permutation(scan.interior)
    alphas, strides, per_level = refine_schedule(iterations, stiffness, levels)
    for number, (alpha, k, count) in enumerate(zip(alphas, strides, per_level), 1):
        if count == 0:
            continue
        with step(f"refine level {number} (α {alpha:.0f}, every {k}, {count} iterations)"):
            with step("refine: smoothing factor"):
                smooth = smoothing_factor(faces, n, alpha)
            level = _level(template, k, order, scan_order)
            history, fallback, energy_before = ([], []), None, None
            for _ in range(count):
                pull, weight, energy = _pulls(X, level, template, scan, max_angle_cos, step, first)
                first = None
                if fallback is not None and energy > energy_before:
                    # the accelerated step made things worse: take the plain one instead
                    X, history = fallback, ([], [])
                    pull, weight, energy = _pulls(X, level, template, scan, max_angle_cos, step)
                with step("refine: smoothing solves"):
                    f = _smooth_update(smooth, pull, weight)
                with step("refine: acceleration"):
                    plain, energy_before = X + f, energy
                    accelerated, history = _anderson_step(history, f, plain, anderson)
                    X, fallback = (plain, None) if accelerated is None else (accelerated, plain)
    return X


class _Template(NamedTuple):
    """refine_warp's template: faces (m, 3) over n vertices, boundary labels (n,) int8, its
    normals (meshops.normals_on: vertices (n, 3) -> vertex (n, 3) and face (m, 3) normals) and
    the search for closest points on it as it moves (closest.NearVertexSearch)."""

    faces: np.ndarray
    labels: np.ndarray
    normals: Callable
    near: NearVertexSearch


class _Level(NamedTuple):
    """The pairs of one refine level: the template points pulled forward (p,) and the target's
    interior vertices that pull backward (s,) (empty: none), indices; normals_at: vertices
    (n, 3) -> (the template's vertex normals at the points (p, 3), its face normals (m, 3) or,
    without backward pulls, None)."""

    points: np.ndarray
    sample: np.ndarray
    normals_at: Callable


class _Pairs(NamedTuple):
    """Closest-point pairs of p query points onto a mesh: the triangle (p,) int, the closest
    point (p, 3) mm and its barycentric coordinates (p, 3) in that triangle."""

    tri: np.ndarray
    point: np.ndarray
    bary: np.ndarray


class _Scan:
    """refine_warp's target: its vertices (N, 3) mm, faces (M, 3), boundary labels (N,) int8,
    surface_tree, interior vertices (indices), and unit vertex (N, 3) and face (M, 3) normals,
    flipped by `orient` when the target is wound opposite to the template."""

    def __init__(self, target, labels, tree):
        self.vertices, self.faces, self.labels, self.tree = target.vertices, target.faces, labels, tree
        self.normals = meshops.vertex_normals(target.vertices, target.faces)
        self.face_normals = meshops.face_normals(target.vertices, target.faces)
        self.interior = np.flatnonzero(labels == meshops.INTERIOR)
        self.oriented = False

    def orient(self, template_normals, forward):
        """At the first call only: flip the normals when the template's normals (p, 3) at the
        forward pairs' query points disagree with the target's at their closest points
        (_winding_agreement < 0); the first closest points tell how the meshes are wound."""
        if not self.oriented:
            self.oriented = True
            if _winding_agreement(template_normals, self.face_normals[forward.tri]) < 0:
                self.normals, self.face_normals = -self.normals, -self.face_normals


def _level(template, k, order, scan_order):
    """The _Level of stride k: the first ⌈n / k⌉ template points of `order` (a permutation of
    the n points) and, where k ≤ 2, the first ⌈s / 2k⌉ of `scan_order` (the target's s
    interior vertices, permuted), each sorted."""
    n = len(order)
    points = np.arange(n) if k == 1 else np.sort(order[:-(-n // k)])
    if k > 2:   # no backward pull: only the vertex normals at the points
        return _Level(points, scan_order[:0], meshops.normals_on(template.faces, n, rows=points))

    def normals_at(X):
        vertex, face = template.normals(X)
        return vertex[points], face

    return _Level(points, np.sort(scan_order[:-(-len(scan_order) // (2 * k))]), normals_at)


def _correspondences(X, level, template, scan, step, closest=None):
    """One iteration's closest-point pairs at the template's vertices X (n, 3) mm: (forward,
    the _Pairs of X's level.points on the target; backward, the _Pairs of the target's
    level.sample vertices on the template, or None without backward pulls). closest:
    closest_points(target's vertices and faces, X) when the caller has it."""
    with step("refine: forward closest points"):
        if closest is not None:
            _, tri, point, bary = (a[level.points] for a in closest)
        else:
            _, tri, point, bary = closest_points(scan.vertices, scan.faces, X[level.points],
                                                 scan.tree)
    if len(level.sample) == 0:
        return _Pairs(tri, point, bary), None
    with step("refine: backward closest points"):
        backward = _Pairs(*template.near(X, scan.vertices[level.sample])[1:])
    return _Pairs(tri, point, bary), backward


def _inlier_weights(pairs, normals, face_normals, faces, labels, max_angle_cos):
    """Which pairs (p) pull, (p,) bool: those whose closest point lies inside the surface it is
    on (faces (m, 3), boundary labels (vertices,) int8: not on a border or hole rim) and whose
    query point's normal (normals (p, 3)) is within arccos(max_angle_cos) of the closest
    triangle's (face_normals (m, 3)), all unit."""
    return ((meshops.point_boundary_label(faces, labels, pairs.tri, pairs.bary) == meshops.INTERIOR)
            & ((normals * face_normals[pairs.tri]).sum(1) > max_angle_cos))


def _pulls(X, level, template, scan, max_angle_cos, step, closest=None):
    """The pull field at the template's vertices X (n, 3) mm: (pull (n, 3) mm, weight (n,),
    energy mm²). An accepted forward pair pulls its point towards its closest point on the
    target with weight 1; an accepted backward pair pulls the corners of its closest point's
    template triangle towards its target vertex, weighted by the barycentric coordinates;
    rejected pairs weigh 0 (_inlier_weights). energy: the mean squared length of the accepted
    pairs' pulls. closest: as _correspondences."""
    forward, backward = _correspondences(X, level, template, scan, step, closest)
    n, points = len(X), level.points
    with step("refine: forward weights"):
        normals, face_normals = level.normals_at(X)
        scan.orient(normals, forward)
        ok = _inlier_weights(forward, normals, scan.face_normals, scan.faces, scan.labels,
                             max_angle_cos)
        weight, pull = np.zeros(n), np.zeros((n, 3))
        weight[points] = ok
        pull[points] = (forward.point - X[points]) * ok[:, None]
    if backward is None:
        return pull, weight, (pull ** 2).sum() / max(float(weight.sum()), 1.0)
    with step("refine: backward weights"):
        ok = _inlier_weights(backward, scan.normals[level.sample], face_normals, template.faces,
                             template.labels, max_angle_cos)
        push = (scan.vertices[level.sample] - backward.point) * ok[:, None]
        energy = (((pull ** 2).sum() + (push ** 2).sum())
                  / max(float(weight.sum() + ok.sum()), 1.0))
        for corner in range(3):
            idx, wk = template.faces[backward.tri, corner], backward.bary[:, corner] * ok
            weight = weight + np.bincount(idx, wk, n)
            for c in range(3):
                pull[:, c] += np.bincount(idx, wk * push[:, c], n)
    return pull, weight, energy


def _smooth_update(smooth, pull, weight):
    """The step f (n, 3) mm: the pull field (n, 3) mm and its weights (n,), both smoothed by
    (I + α L)⁻¹ (`smooth`, smoothing_factor's factorization, in its single precision), the one
    divided by the other (a weighted average of the pulls around each point)."""
    smoothed = smooth.solve(np.column_stack([pull, weight]).astype(np.float32)).astype(np.float64)
    return smoothed[:, :3] / np.maximum(smoothed[:, 3], 1e-6)[:, None]


def _anderson_step(history, f, plain, depth):
    """Anderson acceleration (Walker & Ni 2011) of the fixed-point iteration X ← X + f(X), for
    the plain step f (n, 3) mm to the point `plain` (n, 3) mm: (the extrapolated point (n, 3),
    or None, history). history: (the last steps f, their plain points), each a list of up to
    depth + 1 raveled (3n,) arrays, oldest first, as returned by the previous call (([], [])
    to start). The extrapolation is the combination of the last points whose steps' combination
    would vanish, by least squares over the step differences; None for depth 0, at a first
    step, when the steps no longer change, or when the fit is not finite."""
    steps, points = history
    if depth > 0:
        steps, points = (steps + [f.ravel()])[-depth - 1:], (points + [plain.ravel()])[-depth - 1:]
    if len(steps) < 2:
        return None, (steps, points)
    dF = np.diff(steps, axis=0)          # (h, 3n) step differences
    M = dF @ dF.T
    scale = np.trace(M)
    if not scale > 1e-24 * len(plain):   # the steps no longer change: nothing to extrapolate
        return None, (steps, points)
    gamma = np.linalg.solve(M + 1e-10 * scale * np.eye(len(M)), dF @ f.ravel())
    if not np.isfinite(gamma).all():
        return None, (steps, points)
    return (plain.ravel() - gamma @ np.diff(points, axis=0)).reshape(-1, 3), (steps, points)


# smoothing_factor's factorizations of the last template, {(faces' digest, n, α): SuperLU}, and
# its Laplacian, {(faces' digest, n): L}
_FACTORS = {}
_LAPLACIAN = {}


def smoothing_factor(faces, n, alpha):
    """The sparse LU factorization of (I + α L) (n × n; L the uniform graph Laplacian of the
    template's faces (m, 3)), as refine_warp smooths with it: it depends on the template alone,
    so a process that registers many scans onto one template (a `facecli build` worker) factors
    each level once (0.5 s of every registration after the first). The last template's levels
    are kept (about 15 MB each for 30 000 points); another template replaces them.
    In single precision: the smoothed pulls to about 1e-4 of their size (a thousandth of a
    millimetre), 30 % less factoring and 20 % less solving than double precision, and the
    registration error the same to ±0.001 mm (sample_data 1.312 -> 1.311, simpop_dev 1.297 ->
    1.298 mm)."""
    import hashlib

    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    F = np.ascontiguousarray(faces, np.int64)
    template = (hashlib.blake2b(F.tobytes(), digest_size=16).digest(), int(n))
    key = template + (float(alpha),)
    if key not in _FACTORS:
        if any(k[:2] != template for k in _FACTORS):
            _FACTORS.clear()
        if template not in _LAPLACIAN:
            _LAPLACIAN.clear()
            _LAPLACIAN[template] = meshops.uniform_laplacian(F, n).tocsc()
        L = _LAPLACIAN[template]
        # symmetric positive definite: a symmetric ordering, no pivoting (SuperLU's symmetric
        # mode): 1.6x less fill than the default, and faster to solve with; panel size 4 and
        # no relaxed supernodes factor it 1.5x faster here
        _FACTORS[key] = splu((sp.identity(n, format="csc") + alpha * L).tocsc().astype(np.float32),
                             permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                             options={"SymmetricMode": True}, relax=1, panel_size=4)
    return _FACTORS[key]


def _winding_agreement(template_normals, target_normals):
    """The sum of n_template · n_target over closest-point pairs ((p, 3) each): negative when
    the template and the target are wound opposite ways. Flipping either mesh's winding flips
    its sign, so orienting the target's normals by it makes the refinement winding-free."""
    return float((template_normals * target_normals).sum())
