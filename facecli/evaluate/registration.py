"""Registration measures of a build: how far the closest-point step moved the warped template,
how far the warp through the landmarks alone leaves it off the scan (landmark_warp_gap), the
shares of template points on scan borders and over holes, how evenly each registration
distributes the template's points and, with ground truth, the true correspondence error.

With a per-point confidence in the registrations (register's), its distribution and, with ground
truth, how well it ranks the true error (confidence_ranking). Plain functions on arrays (no
printing, no files); lengths in mm. The JSON layout of the
registration block is in docs/evaluation.md.
"""

import numpy as np

from facecli.geometry.meshops import edge_lengths, face_areas, face_normals
from facecli.geometry.procrustes import rigid_fit
from facecli.synthetic.groundtruth import correspondence_error


def distribution(values):
    """{mean, median, p95, max, count} of a 1-D sample (None for an empty one)."""
    v = np.asarray(values, np.float64).ravel()
    if v.size == 0:
        return {"mean": None, "median": None, "p95": None, "max": None, "count": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)),
            "p95": float(np.percentile(v, 95)), "max": float(v.max()), "count": int(v.size)}


# a registered triangle is degenerate when it keeps less than this share of its template
# triangle's area (the registration's overall size removed): collapsed onto a line or a point
DEGENERATE_AREA = 0.1


def mesh_uniformity(template_vertices, vertices, faces, valid=None):
    """How evenly a registration distributes the template's points, relative to the template.

    template_vertices, vertices (n, 3) in any frames; faces (m, 3); valid (n,) bool: only faces
    with three valid corners count. Returns dict: edge_cv (coefficient of variation of edge
    lengths), template_edge_cv, edge_cv_ratio (1 = as even as the template), stretch_log_sd
    (s.d. of log(edge length / template edge length), global size removed), stretch_p5 and
    stretch_p95 (those ratios over their median), flipped (faces whose normal opposes the
    template's after a rigid fit of the registration onto the template), flipped_share,
    degenerate (faces left with less than DEGENERATE_AREA of their template area, relative to
    the median area ratio: collapsed), degenerate_share, faces.
    """
    T = np.asarray(template_vertices, np.float64)
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    ok = np.ones(len(V), bool) if valid is None else np.asarray(valid, bool)
    F = F[ok[F].all(1)]
    if len(F) == 0:
        return {"faces": 0, "edge_cv": None, "template_edge_cv": None, "edge_cv_ratio": None,
                "stretch_log_sd": None, "stretch_p5": None, "stretch_p95": None, "flipped": 0,
                "flipped_share": None, "degenerate": 0, "degenerate_share": None}
    lt, lr = edge_lengths(T, F).ravel(), edge_lengths(V, F).ravel()
    cv_t, cv_r = float(lt.std() / lt.mean()), float(lr.std() / lr.mean())
    good = (lt > 0) & (lr > 0)
    logs = np.log(lr[good] / lt[good])
    logs -= np.median(logs)
    R, s, t = rigid_fit(V[ok], T[ok])
    nr = face_normals(V @ R.T, F)
    nt = face_normals(T, F)
    flipped = int(((nr * nt).sum(1) < 0).sum())
    area_t, area_r = face_areas(T, F), face_areas(V, F)
    counted = area_t > 0
    ratio = area_r[counted] / area_t[counted]
    degenerate = int((ratio < DEGENERATE_AREA * np.median(ratio)).sum()) if ratio.size else 0
    return {"faces": int(len(F)), "edge_cv": cv_r, "template_edge_cv": cv_t,
            "edge_cv_ratio": cv_r / cv_t if cv_t > 0 else None,
            "stretch_log_sd": float(logs.std()),
            "stretch_p5": float(np.exp(np.percentile(logs, 5))),
            "stretch_p95": float(np.exp(np.percentile(logs, 95))),
            "flipped": flipped, "flipped_share": flipped / len(F),
            "degenerate": degenerate, "degenerate_share": degenerate / len(F)}


def _ranks(x):
    """Ranks (n,) float64 of x (n,), from 0, ties given their mean rank."""
    x = np.asarray(x, np.float64)
    r = np.empty(len(x))
    r[np.argsort(x, kind="stable")] = np.arange(len(x))
    _, inv = np.unique(x, return_inverse=True)
    return (np.bincount(inv, r) / np.bincount(inv))[inv]


def confidence_ranking(confidence, error):
    """How well a per-point confidence (p,) ranks the true error (p,) mm of the same points.

    Returns {spearman: Spearman's rank correlation of the error with −confidence (1: the
    least confident points are the worst, 0: no relation; None when either is constant),
    top_decile_precision: the share of the least confident tenth (confidence at or below its
    10th percentile) that is among the worst tenth (error at or above its 90th percentile):
    about 0.1 for a constant or random confidence, 1 for a perfect one; count}."""
    c, e = np.asarray(confidence, np.float64), np.asarray(error, np.float64)
    if len(c) < 10:
        return {"spearman": None, "top_decile_precision": None, "count": int(len(c))}
    rc, re = _ranks(-c), _ranks(e)
    rc, re = rc - rc.mean(), re - re.mean()
    denom = np.sqrt((rc ** 2).sum() * (re ** 2).sum())
    low = c <= np.percentile(c, 10)
    worst = e >= np.percentile(e, 90)
    return {"spearman": float((rc * re).sum() / denom) if denom > 0 else None,
            "top_decile_precision": float((low & worst).sum() / low.sum()), "count": int(len(c))}


def landmark_warp_gap(template_vertices, template_landmarks, scan, scan_landmarks):
    """How far the thin-plate spline through the landmarks alone leaves the (full, cleaned)
    template off a scan, as a share of the face's size: register's warp gap
    (facecli.stages.register.warp_gap: the median distance of the warped template points that
    lie over the scanned surface) over annotate.face_size of the scan's landmarks. About 0.01
    for a face's own landmarks, more for misplaced ones, which the closest-point step after
    register's refinement does not show.

    template_vertices (N, 3), template_landmarks and scan_landmarks (9, 3) mm; scan a Mesh
    (its `boundary` property, from clean, used when present).
    """
    from facecli.geometry import meshops
    from facecli.geometry.tps import tps_apply, tps_fit
    from facecli.stages.annotate import face_size
    from facecli.stages.register import warp_gap

    labels = scan.props.get("boundary")
    labels = (meshops.boundary_labels(scan.vertices, scan.faces) if labels is None
              else np.asarray(labels).astype(np.int8))
    warped = tps_apply(tps_fit(template_landmarks, scan_landmarks), template_vertices)
    return warp_gap(warped, scan, labels) / face_size(scan_landmarks)[0]


def registration_report(template_vertices, faces, scans, template_name=None):
    """Registration measures of a build, as a JSON-ready dict.

    template_vertices (n, 3), faces (m, 3): the pruned template. scans: {NAME: dict} with
    vertices (n, 3) the registration (pruned), valid (n,) bool, and optionally moved (n,) mm the
    closest-point step of the pruned template's points, confidence (n,) register's
    per-point confidence, full_valid / full_border (N,) bool
    the flags of the registration against the full template, warp_gap (landmark_warp_gap),
    gt_error (n,) mm and gt_counted (n,) bool the true correspondence error. template_name:
    the scan the template was cut
    from (excluded from pooled figures: its registration is the template itself).
    Layout: docs/evaluation.md.
    """
    names = list(scans)
    pooled = [n for n in names if n != template_name]
    per_scan = {}
    for n in names:
        s = scans[n]
        valid = np.asarray(s["valid"], bool)
        e = {"missing_share": float((~valid).mean())}
        if s.get("moved") is not None:
            e["closest_point_step"] = distribution(np.asarray(s["moved"])[valid])
        if s.get("warp_gap") is not None:
            e["landmark_warp_gap"] = float(s["warp_gap"])
        if s.get("full_valid") is not None:
            fv, fb = np.asarray(s["full_valid"], bool), np.asarray(s["full_border"], bool)
            e["border_share"] = float(fb.mean())
            e["hole_share"] = float((~fv & ~fb).mean())
        e["uniformity"] = mesh_uniformity(template_vertices, s["vertices"], faces, valid)
        if s.get("gt_error") is not None:
            err = np.asarray(s["gt_error"])[np.asarray(s["gt_counted"], bool)]
            e["ground_truth"] = distribution(err) | {
                "rms": float(np.sqrt((err ** 2).mean())) if err.size else None,
                "counted_share": float(np.mean(s["gt_counted"]))}
        if s.get("confidence") is not None:
            conf = np.asarray(s["confidence"], np.float64)
            e["confidence"] = distribution(conf[valid])
            if s.get("gt_error") is not None:
                ranked = valid & np.asarray(s["gt_counted"], bool)
                e["confidence"]["ranking"] = confidence_ranking(conf[ranked],
                                                                np.asarray(s["gt_error"])[ranked])
        per_scan[n] = e

    def pooled_values(key, sub=None):
        vals = [per_scan[n][key] if sub is None else per_scan[n][key][sub]
                for n in pooled if key in per_scan[n]]
        return [v for v in vals if v is not None]

    def spread(vals):
        return None if not vals else {"mean": float(np.mean(vals)), "max": float(np.max(vals)),
                                      "min": float(np.min(vals))}

    out = {"available": True, "note": None, "template": template_name, "scans": names,
           "pooled_scans": len(pooled)}
    moved = [np.asarray(scans[n]["moved"])[np.asarray(scans[n]["valid"], bool)]
             for n in pooled if scans[n].get("moved") is not None]
    out["closest_point_step"] = distribution(np.concatenate(moved)) if moved else None
    out["landmark_warp_gap"] = spread(pooled_values("landmark_warp_gap"))
    out["missing_share"] = spread(pooled_values("missing_share"))
    out["border_share"] = spread(pooled_values("border_share"))
    out["hole_share"] = spread(pooled_values("hole_share"))
    out["uniformity"] = {key: spread(pooled_values("uniformity", key)) for key in
                         ("edge_cv_ratio", "stretch_log_sd", "flipped_share", "degenerate_share")}
    out["uniformity"]["template_edge_cv"] = (
        per_scan[names[0]]["uniformity"]["template_edge_cv"] if names else None)
    out["uniformity"]["flipped"] = int(sum(pooled_values("uniformity", "flipped")))
    out["uniformity"]["degenerate"] = int(sum(pooled_values("uniformity", "degenerate")))
    gt = [(np.asarray(scans[n]["gt_error"]), np.asarray(scans[n]["gt_counted"], bool))
          for n in pooled if scans[n].get("gt_error") is not None]
    if gt:
        err = np.concatenate([e[c] for e, c in gt])
        out["ground_truth"] = distribution(err) | {
            "rms": float(np.sqrt((err ** 2).mean())) if err.size else None,
            "counted_share": float(np.mean(np.concatenate([c for _, c in gt]))),
            "worst_scan_mean": max((per_scan[n]["ground_truth"]["mean"] or 0.0)
                                   for n in pooled if "ground_truth" in per_scan[n])}
    else:
        out["ground_truth"] = None
    out["confidence"] = _pooled_confidence(scans, pooled, per_scan)
    out["per_scan"] = per_scan
    return out


def _pooled_confidence(scans, pooled, per_scan):
    """The pooled `confidence` block: its distribution over the valid points of the pooled
    scans and, with ground truth, confidence_ranking over all their counted points together
    plus the per-scan Spearman's range; None when no registration carries a confidence."""
    have = [n for n in pooled if scans[n].get("confidence") is not None]
    if not have:
        return None
    conf = [np.asarray(scans[n]["confidence"], np.float64) for n in have]
    valid = [np.asarray(scans[n]["valid"], bool) for n in have]
    out = distribution(np.concatenate([c[v] for c, v in zip(conf, valid)]))
    ranked = [n for n in have if scans[n].get("gt_error") is not None]
    if ranked:
        sel = [valid[have.index(n)] & np.asarray(scans[n]["gt_counted"], bool) for n in ranked]
        out["ranking"] = confidence_ranking(
            np.concatenate([conf[have.index(n)][m] for n, m in zip(ranked, sel)]),
            np.concatenate([np.asarray(scans[n]["gt_error"])[m] for n, m in zip(ranked, sel)]))
        rhos = [per_scan[n]["confidence"]["ranking"]["spearman"] for n in ranked]
        rhos = [r for r in rhos if r is not None]
        out["ranking"]["spearman_per_scan"] = ({"min": float(min(rhos)), "max": float(max(rhos)),
                                                "mean": float(np.mean(rhos))} if rhos else None)
    return out


def empty_registration(note):
    """The registration block when the build holds no registrations (`note` says why)."""
    return {"available": False, "note": note, "template": None, "scans": [], "per_scan": {},
            "closest_point_step": None, "ground_truth": None}


def template_scan(template_vertices, registrations):
    """The NAME of the scan the template was cut from: the one whose registration is the
    template itself (its closest-point step is zero, so its registration equals the pruned
    template to rounding).

    template_vertices (n, 3); registrations: {NAME: vertices (n, 3)}, in each scan's frame.
    """
    T = np.asarray(template_vertices)
    return min(registrations, key=lambda n: np.abs(np.asarray(registrations[n]) - T).max())


def evaluate_registrations(template_vertices, faces, scans, truth=None, truth_note=None):
    """The registration block of evaluation.json (JSON-ready dict).

    template_vertices (n, 3), faces (m, 3): the pruned template. scans: {NAME: dict} with
    vertices (n, 3) the registration, valid (n,) bool, moved (n,) mm or None (register's
    closest-point step, stored in the registration), and, when OUT/full/NAME.ply has them,
    full_valid / full_border (N,) bool. truth: None, or {NAME: ground-truth sidecar} for every
    scan (facecli.synthetic.groundtruth.load_gt): then the true correspondence error of every
    registration but the template's; truth_note: why there is no ground truth (reported).
    """
    scans = {n: dict(s) for n, s in scans.items()}
    names = list(scans)
    tname = template_scan(template_vertices, {n: s["vertices"] for n, s in scans.items()})
    if truth is not None:
        try:
            errors = {n: correspondence_error(template_vertices, scans[n]["vertices"],
                                              truth[tname], truth[n])
                      for n in names if n != tname}
        except (ValueError, IndexError) as e:  # sidecars gt_problem passes that still do not fit
            truth_note = f"unusable ground truth ({e})"
        else:
            for n, (error, counted) in errors.items():
                scans[n]["gt_error"], scans[n]["gt_counted"] = error, counted
    rep = registration_report(template_vertices, faces, scans, tname)
    stored = [s.get("moved") is not None for s in scans.values()]
    notes = []
    if not all(stored):
        notes.append("closest-point step unknown for some scans (registrations without `moved`)")
    if truth_note:
        notes.append(truth_note)
    if "full_valid" not in scans[names[0]]:
        notes.append("no full/ registrations: border and hole shares unknown")
    rep["closest_point_step_source"] = ["stored"] if any(stored) else None
    rep["note"] = "; ".join(notes) or None
    return rep
