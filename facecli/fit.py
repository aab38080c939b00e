"""Fitting the model to an unseen scan: the scan registered with the model as the prior, the
shape posterior of the points it supports, and the face's scores.

fit_scan places the model's mean face on a (cleaned) scan in any pose — the landmark-free
start of landmark-auto (stages.autolandmark.register_free: rigid pose search, face region,
affine ICP, a short non-rigid ICP), or a similarity fit through the scan's nine landmarks when
they are given — then alternates closest points on the scan with the shape model's posterior
(facecli.completion.complete, pose and shape together) so that the model's modes take up the
face, lets the regularized non-rigid ICP of register (stages.register.refine_warp) take up
what the modes leave out from the model's face, and projects it onto the scan. The points
that land inside the scanned surface are the registration (`valid`); the posterior given
them completes the rest and gives every point its sd. model_rounds is that alternation alone
(bench/groupwise_study.py runs it with the model of a build's other registrations as the prior).

scores gives the fitted face's parameters in standard deviations (shape, texture, combined),
its Mahalanobis distance and where it falls among the training faces', the residual and an
outlier flag.

Plain functions on arrays and Mesh values; lengths in mm.
"""

import numpy as np

from facecli.completion import complete
from facecli.formats.mesh import Mesh
from facecli.geometry import meshops
from facecli.geometry.closest import closest_points, surface_tree
from facecli.geometry.layout import from_paper_layout
from facecli.geometry.procrustes import rigid_fit
from facecli.limits import COMPLETE_LANDMARK_NOISE_MM, COMPLETE_NOISE_MM
from facecli.stages import autolandmark, rigid
from facecli.stages.register import refine_warp
from facecli.timing import Steps

FREE_ITERATIONS = 10     # non-rigid ICP iterations of the landmark-free start
MODEL_ITERATIONS = 4     # closest points ↔ shape posterior rounds
FINAL_ITERATIONS = 30    # non-rigid ICP iterations from the model's face (make registers with 20)
SAMPLE_MM = 3.0          # spacing of the template points the model rounds observe
MIN_VALID_SHARE = 0.5    # less of the model's face on the scan: not a face (or not fittable)
MAX_RESIDUAL_MM = 3.0    # a registration this far (RMS) from the model's face: not a face
NOT_A_FACE_P = 1e-8      # shape scores this improbable (chi-square tail): not a face
WHOLE_SCAN = 1.6         # a scan this much larger (RMS radius) than the face: segment it first
OUTLIER_P = 0.01         # the outlier flag's tail probability (chi-square of the scores)
OUTLIER_RESIDUAL = 2.0   # … or a residual this many times what the model expects


class FitError(ValueError):
    """The scan cannot be fitted (not a face, or not one this model can fit)."""


def model_face(model):
    """The model's mean face: vertices (n, 3) mm (the model's frame), faces (m, 3) int64."""
    return (np.asarray(from_paper_layout(np.asarray(model.shape.mean, np.float64)), np.float64),
            np.asarray(model.faces, np.int64))


def _project(mesh, labels, tree, X):
    """Closest points (p, 3) on `mesh` of X (p, 3), whether each lies inside its surface (not on
    a border or hole rim) (p,) bool, and the distances (p,) mm."""
    d, tri, C, bary = closest_points(mesh.vertices, mesh.faces, X, tree)
    inside = meshops.point_boundary_label(mesh.faces, labels, tri, bary) == meshops.INTERIOR
    return C, inside, d


def _model_fit(shape, out):
    """The model part s̄ + Φ b̂ of a completion `out`, in the face's frame (n, 3)."""
    fit = from_paper_layout(shape.mean + np.asarray(shape.basis) @ out["b"])
    return ((fit - out["translation"]) @ out["rotation"]) / out["scale"]


def _rms_radius(points):
    P = np.asarray(points, np.float64)
    return float(np.sqrt(((P - P.mean(0)) ** 2).sum(1).mean()))


def _register_free(TV, TF, tlabels, scan, iterations):
    """autolandmark.register_free's landmark-free registration of the face (TV (n, 3), TF
    (m, 3), boundary labels tlabels) onto `scan`, a scan cropped to the face (its RMS radius
    within WHOLE_SCAN of the face's; a larger one is segmented first): the pose search tries
    the whole scan's candidate poses only, not every template-sized piece of it (2 s less, the
    same poses on face scans)."""
    labels = scan.props.get("boundary")
    pose = rigid.pose_search(TV, TF, scan.vertices, scan.faces,
                             None if labels is None else labels.astype(np.int8), scale=True,
                             pieces=False)
    best = pose["poses"][0]
    tried = [best] + [p for p in pose["poses"][1:]
                      if rigid.rotation_angle(p[1], best[1]) > 30.0
                      and p[0] < autolandmark.AMBIGUOUS * best[0]][:1]
    regs = [autolandmark._register_from(TV, TF, tlabels, scan, s * R, t, iterations,
                                        rigid.MARGIN_MM) for _, R, s, t in tried]
    return min(regs, key=lambda r: r["fit"])


def _segment(model, TV, TF, scan, landmarks, size):
    """A raw scan's segmentation (stages.segment.segment, the model's mean face TV (n, 3), TF
    (m, 3) as the template, its template landmarks, the scan's `landmarks` (9, 3) or None)
    and its face with the skin beside it (stages.cut.cut_to_face); FitError when the
    model has no template landmarks or the face is found nowhere."""
    from facecli.completion import landmark_rows
    from facecli.errors import InputError
    from facecli.stages import segment
    from facecli.stages.cut import cut_to_face

    if model.landmark_triangle is None:
        raise FitError(f"the scan is {size:.1f} times the face's size (a raw head-and-shoulders "
                       "scan?), and finding the face on it needs the model's template landmarks "
                       "(landmark_triangle, landmark_barycentric): rebuild the model with "
                       "`facecli pca --template-landmarks OUT/template/template.json` (as make "
                       "does)")
    lm_t = landmark_rows(TF, model.landmark_triangle, model.landmark_barycentric, len(TV)) @ TV
    try:
        out = segment.segment(Mesh(TV, TF), lm_t, scan, landmarks=landmarks)
        cut, _ = cut_to_face(scan, out["label"])
    except (InputError, ValueError) as e:
        raise FitError(f"the scan is {size:.1f} times the face's size (segmented first, with "
                       f"the model's mean face as the template): {e}") from None
    return out, cut


def model_rounds(shape, X, face, labels, tree, sample, iterations=MODEL_ITERATIONS,
                 noise=COMPLETE_NOISE_MM, scaled=False, **landmarks):
    """Statistical ICP: `iterations` rounds of closest points on the scan ↔ the shape posterior.

    shape: a shape PCAModel with its residual (residual_variance, residual_length); X (n, 3)
    the model's template points placed on the scan (its frame, mm); face a Mesh of the scan
    with boundary labels (N,) int8 and its surface_tree `tree`; sample (p,) the template points
    that observe (their closest points inside the scanned surface, not more than three times
    the median distance or 3 mm off); noise σ (mm); scaled: the model's shapes had their size
    removed; landmarks: completion.complete's landmarks, landmark_map, landmark_noise, or none.
    Each round replaces X by the model part s̄ + Φ b̂ of the posterior given the closest points
    (pose and shape together). Returns X (n, 3), the last model face, in the scan's frame.
    Raises FitError when fewer than three sample points land inside the scan.
    """
    n = len(X)
    rho = np.asarray(shape.residual_variance, np.float64)
    length = shape.residual_length or 0.0
    for _ in range(iterations):
        C, inside, d = _project(face, labels, tree, X[sample])
        if inside.sum() < 3:
            raise FitError("the placed model face does not lie on the scan")
        ok = inside & (d <= max(3.0 * np.median(d[inside]), 3.0))
        observed = np.zeros(n, bool)
        observed[sample[ok]] = True
        points = np.zeros((n, 3))
        points[sample] = C
        out = complete(shape, rho, points, observed, noise, scaled=scaled, length=length,
                       sd=False, **landmarks)
        X = _model_fit(shape, out)
    return X


def fit_scan(model, scan, landmarks=None, landmark_map=None, noise=COMPLETE_NOISE_MM,
             landmark_noise=COMPLETE_LANDMARK_NOISE_MM, free_iterations=FREE_ITERATIONS,
             model_iterations=MODEL_ITERATIONS, final_iterations=FINAL_ITERATIONS):
    """Register the model's face onto `scan` (a cleaned Mesh, any pose) with the model as prior.

    model: an AppearanceModel whose shape part has its residual (shape.residual_variance);
    landmarks (9, 3) the scan's landmarks in its frame with landmark_map (9, n) (completion.
    landmark_rows of the model's template landmarks), or None; noise, landmark_noise σ (mm) of
    the posterior's observations.

    Returns a dict: vertices (n, 3) in the scan's frame (valid points on the scan, the others
    the posterior mean), valid (n,) bool (on the scanned surface, not over a hole or beyond
    its border), sd (n,) mm (completion's: the predicted RMS of each point's 3-D error given
    the valid points), b (m,) the shape parameters (posterior mean, model units), cov_b,
    rotation, scale, translation (model frame = scale R scan + t), model_face (n, 3) s̄ + Φ b̂
    in the scan's frame, residual_mm (RMS distance of the valid points from model_face),
    expected_residual_mm (what the model's residual variance predicts for them),
    valid_share, region_share (of the scan's triangles kept as its face region), pose
    (the rigid start: "landmarks" or "search"), segment (None, or for a scan more than
    WHOLE_SCAN times the face's RMS radius — a raw head-and-shoulders scan — stages.segment.
    segment's dict: label (scan vertices,) uint8, fit mm, coloured), scan_face (None, or the
    part of such a scan that was fitted: its face and the other skin within cut.MARGIN_MM,
    stages.cut.cut_to_face, with the scan's colours or texture), timings {step: CPU s}.

    A raw scan is segmented first (stages.segment.segment with the model's mean face as the
    template and its template landmarks, which the model must have): its face found in any
    pose, hair, clothing and the rest of the head cut away, and the model fitted to the face
    and the skin beside it, starting from segment's own registration of the mean face.

    Raises FitError when the scan is not a face the model can be fitted to: less than
    MIN_VALID_SHARE of the model's face lies on it, the registration stays more than
    MAX_RESIDUAL_MM (RMS) from every face the model can make, or the nearest such face is
    beyond any face's reach (its shape scores' chi-square tail probability below
    NOT_A_FACE_P: a sphere, a cylinder, a box).
    """
    step = Steps()
    shape = model.shape
    rho = np.asarray(shape.residual_variance, np.float64)
    length = shape.residual_length or 0.0
    TV, TF = model_face(model)
    with step("template labels"):
        tlabels = meshops.boundary_labels(TV, TF)
    segmented = scan_face = None
    size = _rms_radius(scan.vertices[np.unique(scan.faces)]) / _rms_radius(TV)
    if size > WHOLE_SCAN:
        # a raw head-and-shoulders scan (or any scan much larger than the face): find the face
        # first, as segment does, and fit on it and the skin beside it
        with step("segmentation"):
            segmented, scan_face = _segment(model, TV, TF, scan, landmarks, size)
    with step("rigid start and landmark-free registration"):
        if segmented is not None:
            # segment's registration of the model's face onto the scan is the same as the
            # landmark-free one below (pose search, face region, affine and non-rigid ICP)
            reg = {"vertices": segmented["registered"],
                   "region": np.ones(len(scan_face.faces), bool)}
            pose = "landmarks" if landmarks is not None else "search"
        elif landmarks is not None:
            R, s, t = rigid_fit(landmark_map @ TV, landmarks, scale=True)
            reg = autolandmark._register_from(TV, TF, tlabels, scan, s * R, t, free_iterations,
                                              rigid.MARGIN_MM)
            pose = "landmarks"
        else:
            reg = _register_free(TV, TF, tlabels, scan, free_iterations)
            pose = "search"
    region = reg["region"]
    if not region.any():
        raise FitError("no part of the scan lies near the placed model face")
    work = scan if scan_face is None else scan_face
    with step("face region"):
        used, faces = rigid.submesh(work.vertices, work.faces, region)
        face = Mesh(work.vertices[used], faces)
        labels = meshops.boundary_labels(face.vertices, faces)
        tree = surface_tree(face.vertices, faces)
    X = reg["vertices"]
    sample = rigid.subsample(TV, SAMPLE_MM)
    lm_args = {"landmarks": landmarks, "landmark_map": landmark_map,
               "landmark_noise": landmark_noise} if landmarks is not None else {}
    with step("model rounds"):
        X = model_rounds(shape, X, face, labels, tree, sample, model_iterations, noise,
                         model.scaled, **lm_args)
    with step("non-rigid ICP from the model's face"):
        X = refine_warp(X, TF, tlabels, face, labels, tree, final_iterations)
    with step("closest points"):
        C, valid, _ = _project(face, labels, tree, X)
    valid_share = float(valid.mean())
    if valid_share < MIN_VALID_SHARE:
        raise FitError(f"only {100 * valid_share:.0f} % of the model's face lies on the scan "
                       f"(a face scan cropped to the face holds at least "
                       f"{100 * MIN_VALID_SHARE:.0f} %)")
    with step("posterior"):
        post = complete(shape, rho, C, valid, noise, scaled=model.scaled, length=length,
                        **lm_args)
    fit = _model_fit(shape, post)
    residual = float(np.sqrt(((C - fit)[valid] ** 2).sum(1).mean()))
    expected = float(np.sqrt(3.0 * rho[valid].mean() + 3.0 * noise ** 2))
    if not residual <= MAX_RESIDUAL_MM:
        raise FitError(f"the registration stays {residual:.1f} mm RMS from every face the model "
                       f"can make (a face stays within about {expected:.1f} mm; refused above "
                       f"{MAX_RESIDUAL_MM:g} mm)")
    dist = shape.mahalanobis(post["b"])
    p = chi_square_tail(dist ** 2, shape.n_modes)
    if p < NOT_A_FACE_P:
        raise FitError(f"the nearest face the model can make is {dist:.1f} s.d. from its mean "
                       f"over {shape.n_modes} modes (chi-square p {p:.1g}; refused below "
                       f"{NOT_A_FACE_P:g})")
    vertices = np.where(valid[:, None], C, post["mean"])
    return {"vertices": vertices, "valid": valid, "sd": post["sd"], "b": post["b"],
            "cov_b": post["cov_b"], "rotation": post["rotation"], "scale": post["scale"],
            "translation": post["translation"], "model_face": fit, "residual_mm": residual,
            "expected_residual_mm": expected, "valid_share": valid_share,
            "region_share": float(len(face.faces) / len(scan.faces)), "pose": pose,
            "segment": segmented, "scan_face": scan_face, "timings": step.seconds}


def texture_vector(model, rgba):
    """A warped texture (H, W, 4) linear RGB + alpha (texwarp's, in the model's texture space)
    as the model's texture vector: sRGB over the mask's texels (3q,) in the paper layout
    (r…, g…, b…), and which texels the scan supplies (q,) bool."""
    from facecli.formats.images import linear_to_srgb

    mask = np.asarray(model.texture_mask, bool)
    texels = np.asarray(rgba)[mask]                               # (q, 4), row-major order
    return linear_to_srgb(texels[:, :3]).astype(np.float64).T.ravel(), texels[:, 3] > 0


def _distance_rank(params, variance, distance):
    """(Mahalanobis distances (k,) of the training faces' parameters (k, m), how many of them
    lie below `distance`)."""
    if params is None:
        return None, None
    D = np.sqrt((np.asarray(params) ** 2 / np.asarray(variance)).sum(1))
    return D, int((D < distance).sum())


def chi_square_tail(x, dof):
    """P(χ² > x) with `dof` degrees of freedom."""
    from scipy.special import gammaincc

    return float(gammaincc(dof / 2, x / 2))


def _part_scores(part, b):
    """{scores (sd), mahalanobis, training_below, training_faces, p} of parameters b."""
    b = np.asarray(b, np.float64)
    z = b / part.sd
    dist = float(np.sqrt((z ** 2).sum()))
    D, below = _distance_rank(part.params, part.variance, dist)
    return {"scores_sd": [float(v) for v in z], "modes": len(z), "mahalanobis": dist,
            "training_below": below, "training_faces": None if D is None else len(D),
            "training_max": None if D is None else float(D.max()),
            "p": chi_square_tail(dist ** 2, len(z))}


def scores(model, b_shape, texture=None, texture_valid=None, residual_mm=None,
           expected_residual_mm=None):
    """The fitted face's scores, as a JSON-ready dict (docs/using-the-model.md).

    b_shape (ms,) shape parameters (model units); texture (3q,) the model's texture vector of
    the scan (texture_vector) with texture_valid (q,) bool, or None. The texture's gain and
    offset are fitted to the model's reference texture first (as align does), then its
    parameters by least squares over the valid texels; combined c = Φcᵀ [Ws bs; bt].
    The Mahalanobis distance is the combined model's when there is a texture, else the shape
    model's; `training_below` counts the training faces whose own distance is smaller; p is
    the chi-square tail probability of its square with as many degrees of freedom as modes.
    Outlier: p < OUTLIER_P, or a residual above OUTLIER_RESIDUAL times the expected one.
    """
    from facecli.geometry.pca import gain_offset

    out = {"shape": _part_scores(model.shape, b_shape), "texture": None, "combined": None}
    main = out["shape"]
    if texture is not None and model.texture is not None:
        q = len(texture_valid)
        ref = (model.texture.mean if model.texture_reference is None
               else model.texture_reference)
        T = np.asarray(texture, np.float64).reshape(3, q).T
        gain, offset = gain_offset(T[texture_valid], np.asarray(ref).reshape(3, q).T[texture_valid])
        normalized = (T * gain + offset).T.ravel()
        bt = model.texture.coefficients(normalized, ~np.tile(texture_valid, 3))
        out["texture"] = _part_scores(model.texture, bt) | {
            "valid_share": float(np.mean(texture_valid)),
            "gain": np.asarray(gain).tolist(), "offset": np.asarray(offset).tolist()}
        c = np.asarray(model.combined.basis).T @ np.r_[model.shape_weight * np.asarray(b_shape), bt]
        out["combined"] = _part_scores(model.combined, c)
        main = out["combined"]
    reasons = []
    if main["p"] < OUTLIER_P:
        reasons.append(f"Mahalanobis distance {main['mahalanobis']:.2f}: p = {main['p']:.2g} "
                       f"< {OUTLIER_P:g}")
    if residual_mm is not None and expected_residual_mm \
            and residual_mm > OUTLIER_RESIDUAL * expected_residual_mm:
        reasons.append(f"residual {residual_mm:.2f} mm > {OUTLIER_RESIDUAL:g} × the expected "
                       f"{expected_residual_mm:.2f} mm")
    out.update({"mahalanobis": main["mahalanobis"],
                "mahalanobis_part": "combined" if out["combined"] is not None else "shape",
                "training_below": main["training_below"],
                "training_faces": main["training_faces"], "p": main["p"],
                "residual": {"rms_mm": residual_mm, "expected_rms_mm": expected_residual_mm},
                "outlier": bool(reasons), "outlier_reasons": reasons})
    return out
