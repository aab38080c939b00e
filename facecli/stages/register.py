"""Dense correspondence: warp the template onto a scan and project it onto the scan's surface."""

import numpy as np

from facecli.errors import LandmarkError
from facecli.geometry import meshops
from facecli.geometry.closest import NearVertexSearch, closest_points, surface_tree
from facecli.geometry.tps import tps_apply, tps_fit, tps_fit_within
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
# register: the refinement starts from the smoothest TPS within this RMS (mm) of the landmark
# pairs (geometry.tps.tps_fit_within), not from the exact interpolant: hand-placed landmarks
# are about a millimetre off each, and a warp bent through both sets' errors slides the
# template along the surface, which the refinement does not undo (docs/accuracy.md)
LANDMARK_RMS = 1.0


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
             refine=0, template_labels=None, anderson=ANDERSON, landmark_rms=LANDMARK_RMS):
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
    return {"vertices": vertices, "valid": valid, "border": border, "moved": moved,
            "warp_rms": warp_rms, "timings": step.seconds}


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
    """Regularized non-rigid ICP: move the warped template X (n, 3) onto the target surface.

    Each iteration pulls template points towards their closest points on the target (forward)
    and, at the fine levels, pulls the template surface towards target vertices (backward, so
    the target's features — nose, lips, chin — attract the template), ignoring pairs that land
    on a border or whose normals differ by more than 60° (the target's normals are first
    oriented like the template's, so neither mesh's winding matters: _winding_agreement); the
    weighted pull field is smoothed over the template, (I + α L)⁻¹ with L the graph Laplacian
    (factored once per template and level in a process: smoothing_factor), and added. α falls
    from stiffness[0] to stiffness[1] (graph-edge² units, i.e. a smoothing radius of about √α
    template edges) in `levels` steps: coarse alignment first, finer detail later.
    Coarse to fine: a level pulls every k-th point, k = round(√(α / stiffness[1])) (a fixed
    random subset, so no vertex order matters: every 10th, 5th, 2nd, every point for the
    default four levels), as a smoothing radius of √α edges averages the pulls over thousands
    of points anyway; the backward pulls (from every 2k-th interior target vertex) join where
    k ≤ 2, as they only matter for detail (docs/accuracy.md measures both; their closest
    points on the moving template are found around its nearest vertex, closest.NearVertexSearch,
    not with an AABB tree rebuilt every iteration). A level's iterations are then cheap where
    k > 2, and those coarse levels, whose slow sliding along the surface limits the accuracy,
    get more: `iterations` are spread evenly over the levels, and the j-th coarse level from
    the last one gets (j + 1) times its share (15, 10, 5, 5 for 20 iterations and four levels:
    refine_schedule).
    Within a level the iterations are a fixed-point iteration X ← X + step(X), and Anderson
    acceleration (depth `anderson`, 0 = off; Walker & Ni 2011, as Yao et al. 2020 use it for
    non-rigid ICP) extrapolates from the last steps: the point where a combination of them
    would vanish. Plain steps converge slowly along the surface (the closest points say
    little about sliding); the extrapolation gets 20 iterations about as far as 80 plain ones
    (docs/accuracy.md). Safeguard: when an accelerated step leaves the mean squared pull
    (forward and backward pairs) larger than before it, it is undone — the plain step is
    taken from the point before it and the history is cleared.
    Returns the moved vertices (n, 3). steps: an optional facecli.timing.Steps that gets the
    CPU time of each level ("refine level k (α …)") and of its parts ("refine: …"); first: the
    result of closest_points(target's vertices and faces, X) when the caller has it.
    """
    step = steps if steps is not None else Steps()
    n = len(X)
    V, F = target.vertices, target.faces
    with step("refine set-up"):
        all_normals = meshops.normals_on(faces, n)
        on_template = NearVertexSearch(faces, n)
        target_normals = meshops.vertex_normals(V, F)
        target_face_normals = meshops.face_normals(V, F)
        interior = np.flatnonzero(target_labels == meshops.INTERIOR)
        # fixed random orders: a level's subset is a prefix (nested, independent of vertex order)
        rng = np.random.default_rng(0)
        order, target_order = rng.permutation(n), rng.permutation(interior)
    oriented = False
    alphas, strides, per_level = refine_schedule(iterations, stiffness, levels)

    def pulls(X, points, sample, template_normals, first=None):
        """The forward pull of X's `points` (indices) and the backward pull of the target's
        vertices `sample` (indices; none: no backward pull): (pull (n, 3), weight (n,),
        energy), energy the mean squared length of the counted pairs' pulls (mm²).
        template_normals: X -> (vertex normals at `points`, face normals or, without the
        backward pull, None)."""
        nonlocal oriented, target_normals, target_face_normals
        with step("refine: forward closest points"):
            if first is not None:
                _, tri, C, bary = (a[points] for a in first)
            else:
                _, tri, C, bary = closest_points(V, F, X[points], tree)
        with step("refine: forward weights"):
            normals, face_normals = template_normals(X)
            if not oriented:  # the first closest points tell how the meshes are wound
                oriented = True
                if _winding_agreement(normals, target_face_normals[tri]) < 0:
                    target_normals = -target_normals
                    target_face_normals = -target_face_normals
            ok = ((meshops.point_boundary_label(F, target_labels, tri, bary) == meshops.INTERIOR)
                  & ((normals * target_face_normals[tri]).sum(1) > max_angle_cos))
            w, pull = np.zeros(n), np.zeros((n, 3))
            w[points] = ok
            pull[points] = (C - X[points]) * ok[:, None]
        if len(sample) == 0:
            return pull, w, (pull ** 2).sum() / max(float(w.sum()), 1.0)
        with step("refine: backward closest points"):
            _, btri, B, bbary = on_template(X, V[sample])
        with step("refine: backward weights"):
            wb = ((meshops.point_boundary_label(faces, labels, btri, bbary) == meshops.INTERIOR)
                  & ((face_normals[btri] * target_normals[sample]).sum(1) > max_angle_cos))
            push = (V[sample] - B) * wb[:, None]
            energy = (((pull ** 2).sum() + (push ** 2).sum())
                      / max(float(w.sum() + wb.sum()), 1.0))
            for corner in range(3):
                idx, wk = faces[btri, corner], bbary[:, corner] * wb
                w = w + np.bincount(idx, wk, n)
                for c in range(3):
                    pull[:, c] += np.bincount(idx, wk * push[:, c], n)
        return pull, w, energy

    for level, (alpha, k, count) in enumerate(zip(alphas, strides, per_level), 1):
        if count == 0:
            continue
        points = np.arange(n) if k == 1 else np.sort(order[:-(-n // k)])
        sample = (np.sort(target_order[:-(-len(interior) // (2 * k))]) if k <= 2
                  else interior[:0])
        with step(f"refine level {level} (α {alpha:.0f}, every {k}, {count} iterations)"):
            with step("refine: smoothing factor"):
                smooth = smoothing_factor(faces, n, alpha)
            if len(sample):     # the backward pull needs every face's normal
                def normals_at(X, full=all_normals, points=points):
                    vertex, face = full(X)
                    return vertex[points], face
            else:               # the forward pull only the vertex normals at the points
                normals_at = meshops.normals_on(faces, n, rows=points)
            steps_f, points_g = [], []   # Anderson history: the steps f and the points X + f
            plain = energy_before = None
            for _ in range(count):
                pull, w, energy = pulls(X, points, sample, normals_at, first)
                first = None
                if plain is not None and energy > energy_before:
                    # the accelerated step made things worse: take the plain one instead
                    X, steps_f, points_g = plain, [], []
                    pull, w, energy = pulls(X, points, sample, normals_at)
                with step("refine: smoothing solves"):
                    # single precision, as factored (smoothing_factor)
                    smoothed = smooth.solve(np.column_stack([pull, w]).astype(np.float32))
                    smoothed = smoothed.astype(np.float64)
                    f = smoothed[:, :3] / np.maximum(smoothed[:, 3], 1e-6)[:, None]
                with step("refine: acceleration"):
                    plain, energy_before = X + f, energy
                    X = plain
                    if anderson > 0:
                        steps_f = (steps_f + [f.ravel()])[-anderson - 1:]
                        points_g = (points_g + [plain.ravel()])[-anderson - 1:]
                    gamma = None
                    if len(steps_f) > 1:
                        dF = np.diff(steps_f, axis=0)          # (h, 3n) step differences
                        M = dF @ dF.T
                        scale = np.trace(M)
                        if scale > 1e-24 * len(X):   # the steps still change: extrapolate
                            gamma = np.linalg.solve(M + 1e-10 * scale * np.eye(len(M)),
                                                    dF @ f.ravel())
                    if gamma is not None and np.isfinite(gamma).all():
                        dG = np.diff(points_g, axis=0)
                        X = (plain.ravel() - gamma @ dG).reshape(-1, 3)
                    else:
                        plain = None   # a plain step: nothing to undo
    return X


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
