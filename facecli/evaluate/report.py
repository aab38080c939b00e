"""The evaluation report of a build (evaluation.json) from its arrays: one block per model
part (shape, texture, combined) and one for the registrations; its JSON text and the short
table `facecli evaluate` prints. The layout is documented in docs/evaluation.md.

Plain functions on arrays and dicts: no printing, no files (the caller reads the build and
writes the report).
"""

import json

import numpy as np

from facecli.evaluate.measures import (
    GREY_LEVELS,
    MAX_POINTS,
    combined_generalization,
    combined_modes,
    combined_specificity,
    compactness,
    fold_subset,
    generalization,
    mode_grid,
    modes_for_share,
    part_modes,
    specificity,
)
from facecli.evaluate.outliers import (
    MAHALANOBIS_ALPHA,
    find_outliers,
    loo_mahalanobis,
    mahalanobis_threshold,
)
from facecli.evaluate.registration import empty_registration, evaluate_registrations
from facecli.evaluate.search import evaluation_points
from facecli.evaluate.stream import MisfitError, PartData
from facecli.limits import DENSE_MODES, MAX_FOLDS

PARTS = ("shape", "texture", "combined")


def evaluate_build(aligned, model, registrations=None, registration_note=None, *, build="",
                   samples=1000, seed=0, max_points=MAX_POINTS, folds=MAX_FOLDS,
                   dense_modes=DENSE_MODES, progress=None):
    """Every measure of a build: the evaluation report, a JSON-ready dict (to_json).

    aligned: the arrays of aligned.npz (names (k,), shapes (k, 3n) mm, valid (k, n) bool;
    textures (k, 3q), texture_valid (k, q), texture_mask (H, W) when the build is textured),
    the large ones as arrays or as archive members read by runs (load_npz(lazy=…)); model: the
    facecli.model.AppearanceModel built from them (its bases may be lazy too); registrations:
    the keyword arguments of evaluate_registrations (template_vertices, faces, scans, truth,
    truth_note), or None and registration_note says why there are none; build: the build's
    name in the report; samples, seed, max_points: of specificity; folds, dense_modes: the
    left-out faces of generalization and the M evaluated (fold_subset, mode_grid; 0: all);
    progress: called with a short phrase before each part (e.g. "texture model"), or None.
    Raises MisfitError when the aligned vectors do not fit the model.
    """
    def step(message):
        if progress is not None:
            progress(message)

    names = [str(n) for n in aligned["names"]]
    k = len(names)
    if k < 3:
        raise MisfitError(f"{k} examples; evaluation needs at least 3")
    opts = {"samples": samples, "seed": seed, "max_points": max_points, "folds": folds,
            "dense_modes": dense_modes}

    step(f"shape model of {k} faces")
    shapes = _training(aligned["shapes"], aligned["valid"], model, "shape")
    textured = model.texture is not None and "textures" in aligned
    textures = _training(aligned["textures"], aligned.get("texture_valid"), model, "texture") \
        if textured else None
    # the evaluation points of every specificity (combined: shape's, then texture's draw)
    def points(part, rng):
        return evaluation_points(part.p, max_points, rng)

    combined_rng = np.random.default_rng([seed, 1])
    shapes.scan([points(shapes, combined_rng)])
    if textures is not None:
        textures.scan([points(textures, np.random.default_rng([seed, 1])),
                       points(textures, combined_rng)])
    mean_points = shapes.scan()["mean"].reshape(3, -1).T
    report = {"format": "facecli-evaluation", "version": 1, "build": str(build),
              "examples": k, "names": names}
    report["shape"] = part_report(shapes, model_modes=model.shape.n_modes,
                                  positions=mean_points, **opts)
    _note_mismatch(report["shape"], shapes, model, "shape")

    texels = None
    if model.texture is None:
        report["texture"] = empty_part("model.npz has no texture model")
    elif textures is None:
        report["texture"] = empty_part("aligned.npz has no textures")
    else:
        step("texture model")
        texels = _texel_positions(aligned, model, textures.p)
        report["texture"] = part_report(textures, scale=GREY_LEVELS,
                                        units=("grey levels", "(sRGB value)²"),
                                        model_modes=model.texture.n_modes,
                                        positions=texels, **opts)
        _note_mismatch(report["texture"], textures, model, "texture")

    if model.combined is None:
        report["combined"] = empty_part("model.npz has no combined model")
    elif textures is None:
        report["combined"] = empty_part("no texture data for the combined model")
    else:
        step("combined model")
        report["combined"] = combined_report(
            shapes, textures, model.shape_weight, model.shape.n_modes,
            model.texture.n_modes, model_modes=model.combined.n_modes,
            shape_positions=mean_points, texture_positions=texels, **opts)

    step("registrations")
    report["registration"] = (empty_registration(registration_note) if registrations is None
                              else evaluate_registrations(**registrations))
    step("outliers")
    report["outliers"] = outlier_report(names, report, shapes, textures)
    return report


def outlier_report(names, report, shapes, textures=None):
    """The `outliers` block (facecli.evaluate.outliers.find_outliers) of a report's registration
    and shape/texture blocks: each scan's mean closest-point step, landmark warp gap and true
    error (not the template's: its registration is the template), its leave-one-out reconstruction error by
    all k − 2 modes of the model of the others (what no combination of the other faces
    explains) and its Mahalanobis distance from that model over the part's modes_90 modes (at
    most (k − 1) // 2: the F test of few others over many modes has too heavy a tail to see
    anything; how extreme it is along the model's main modes). shapes, textures: the
    completed training vectors (k, 3p) or stream.PartData, or None."""
    k = len(names)
    measures = {}
    reg = report["registration"]
    if reg["available"]:
        per = reg["per_scan"]
        for key, what in (("closest_point_step", "mean closest-point step of the registration"),
                          ("ground_truth", "mean true correspondence error")):
            if any(key in per.get(n, {}) for n in names):
                vals = [per[n][key]["mean"] if n != reg["template"] and key in per.get(n, {})
                        else None for n in names]
                measures[key] = {"values": [np.nan if v is None else v for v in vals],
                                 "unit": "mm", "what": what}
        if any("landmark_warp_gap" in per.get(n, {}) for n in names):
            measures["landmark_warp_gap"] = {
                "values": [100 * per[n]["landmark_warp_gap"]
                           if n != reg["template"] and "landmark_warp_gap" in per.get(n, {})
                           else np.nan for n in names],
                "unit": "% of the face's size",
                "what": "median gap between the scan and the template warped through the "
                        "landmarks"}
    for part, data in (("shape", shapes), ("texture", textures)):
        b = report[part]
        m = min(b.get("modes_90") or 0, (k - 1) // 2) if b["available"] else 0
        if data is None or m < 1:
            continue
        rows = b["generalization"]["per_example"]
        gram = data.scan()["gram"] if isinstance(data, PartData) else None
        measures[f"{part}_reconstruction"] = {
            "values": [np.nan if r[k - 3] is None else r[k - 3] for r in rows],
            "unit": b["units"]["distance"],
            "what": f"{part} reconstruction error by the model of the others ({k - 2} modes)"}
        measures[f"{part}_mahalanobis"] = {
            "values": loo_mahalanobis(None if gram is not None else data, m, gram=gram),
            "unit": "s.d.",
            "what": f"{part} Mahalanobis distance from the model of the others ({m} modes)",
            "threshold": mahalanobis_threshold(k, m),
            "rule": f"F({m}, {k - 1 - m}) quantile 1 − {MAHALANOBIS_ALPHA:g}/{k}: a normal "
                    f"population of {k} gives one this far with probability "
                    f"{MAHALANOBIS_ALPHA:g}"}
    return find_outliers(names, measures)


def _training(data, valid, model, part):
    """The training vectors of one part as a stream.PartData (completed as the model fills
    missing data), after checking that the aligned vectors fit the model. data, valid: arrays
    or archive members."""
    shape = tuple(data.shape)
    if len(shape) != 2 or shape[1] % 3 or \
            (valid is not None and tuple(valid.shape) != (shape[0], shape[1] // 3)):
        raise MisfitError(f"{part} vectors {shape} and valid mask "
                         f"{None if valid is None else tuple(valid.shape)} do not fit")
    pm = model.part(part)
    if pm.mean.shape != (shape[1],):
        raise MisfitError(f"{part} vectors of length {shape[1]}, the model's have "
                         f"{pm.mean.shape[0]}")
    if pm.params is None or pm.params.shape[0] != shape[0]:
        raise MisfitError(f"{shape[0]} {part} vectors, the model has "
                         f"{'no' if pm.params is None else pm.params.shape[0]} training faces")
    return PartData(data, valid, (pm.mean, pm.basis, pm.params), part)


def _texel_positions(aligned, model, q):
    """(q, 2) column/row of every texel of the texture vectors (the mask's row-major order),
    or None when no mask of q texels is known."""
    for mask in (aligned.get("texture_mask"), model.texture_mask):
        if mask is not None and mask.ndim == 2 and int(np.count_nonzero(mask)) == q:
            rows, cols = np.nonzero(mask)
            return np.c_[cols, rows].astype(np.float64)
    return None


def _note_mismatch(block, data, model, part):
    """Note when model.npz's mean is not the mean of the training data (a stale model)."""
    diff = float(np.abs(data.scan()["mean"] - model.part(part).mean).max())
    spread = float(np.sqrt(max(block["total_variance"], 0.0) / data.d))
    if diff > 1e-2 * max(spread, 1e-12):
        block["note"] = (f"model.npz's {part} mean differs from the training data's by up to "
                         f"{diff:.3g}: the measures describe the model rebuilt from aligned.npz")


# ---------------------------------------------------------------------------- part blocks


def _list(x):
    """A JSON-ready list: floats, NaN as None (nested for 2-D)."""
    a = np.asarray(x, np.float64)
    if a.ndim > 1:
        return [_list(row) for row in a]
    return [None if not np.isfinite(v) else float(v) for v in a]


def _pad(x, n):
    a = np.full(n, np.nan)
    a[:min(n, len(x))] = np.asarray(x, np.float64)[:n]
    return a


def empty_part(note):
    """The JSON block of a model part that cannot be evaluated (lists empty, `note` says why)."""
    return {"available": False, "note": note, "modes": [], "variance": [], "compactness": [],
            "compactness_share": [], "generalization": {"mean": [], "se": []},
            "specificity": {"mean": [], "se": []}}


def _evaluated(block, measure):
    """The keys of a measure's block that say where it was evaluated."""
    out = {"modes_evaluated": [int(M) for M in measure["modes"]]}
    if "folds" in measure:
        out["folds"] = int(len(measure["folds"]))
    return block | out


def part_report(data, valid=None, *, scale=1.0, units=("mm", "mm²"), model_modes=None,
                samples=1000, seed=0, max_points=MAX_POINTS, positions=None,
                folds=MAX_FOLDS, dense_modes=DENSE_MODES):
    """Every model measure of one part (shape or texture) as a JSON-ready dict.

    data: (k, 3p) completed training vectors (training_data) or a stream.PartData; valid
    (k, p); scale and units: the distance factor and (distance, variance) unit names;
    model_modes: the modes the pipeline's model keeps (reported); folds, dense_modes: see
    evaluate_build. Lists are indexed by M = 1…k−1 (docs/evaluation.md).
    """
    pd = data if isinstance(data, PartData) else PartData(np.asarray(data, np.float64), valid)
    k = pd.k
    modes = part_modes(pd)
    c, share = compactness(modes["variance"], modes["total_variance"])
    n = k - 1
    m90 = modes_for_share(share, 0.9)
    grid = mode_grid(n, dense_modes, (m90, model_modes, k - 2))
    gen = generalization(pd, scale=scale, folds=fold_subset(k, folds, seed), grid=grid,
                         all_folds=(k - 2,))
    spe = specificity(pd, samples=samples, seed=seed, scale=scale, max_points=max_points,
                      positions=positions, modes=modes, grid=grid)
    return {
        "available": True, "note": None,
        "units": {"distance": units[0], "variance": units[1]},
        "examples": k, "points": pd.p,
        "model_modes": None if model_modes is None else int(model_modes),
        "modes": list(range(1, n + 1)),
        "variance": _list(_pad(modes["variance"], n)),
        "total_variance": modes["total_variance"],
        "compactness": _list(_pad(c, n)),
        "compactness_share": _list(_pad(share, n)),
        "modes_90": m90,
        "generalization": _evaluated({"mean": _list(gen["mean"]), "se": _list(gen["se"]),
                                      "per_example": _list(gen["errors"])}, gen),
        "specificity": _evaluated({"mean": _list(spe["mean"]), "se": _list(spe["se"]),
                                   "samples": samples, "seed": seed, "points": spe["points"]},
                                  spe),
    }


def combined_report(shape_data, texture_data, shape_weight, shape_modes, texture_modes,
                    shape_valid=None, texture_valid=None, *, model_modes=None, samples=1000,
                    seed=0, max_points=MAX_POINTS, shape_positions=None, texture_positions=None,
                    folds=MAX_FOLDS, dense_modes=DENSE_MODES):
    """Every measure of the combined model as a JSON-ready dict; generalization and
    specificity entries are [shape (mm), texture (grey levels)] pairs. shape_data,
    texture_data: completed training vectors or stream.PartData."""
    ps = shape_data if isinstance(shape_data, PartData) else \
        PartData(np.asarray(shape_data, np.float64), shape_valid)
    pt = texture_data if isinstance(texture_data, PartData) else \
        PartData(np.asarray(texture_data, np.float64), texture_valid)
    k = ps.k
    n = k - 1
    principal = (part_modes(ps), part_modes(pt))
    comb = combined_modes(*principal, shape_weight, shape_modes, texture_modes)
    c, share = compactness(comb["variance"], comb["total_variance"])
    m90 = modes_for_share(share, 0.9)
    grid = mode_grid(n, dense_modes, (m90, model_modes))
    gen = combined_generalization(ps, pt, shape_weight, shape_modes, texture_modes,
                                  folds=fold_subset(k, folds, seed), grid=grid)
    spe = combined_specificity(ps, pt, shape_weight, shape_modes, texture_modes,
                               samples=samples, seed=seed, max_points=max_points,
                               shape_positions=shape_positions,
                               texture_positions=texture_positions, principal=principal,
                               grid=grid)

    def pairs(block, key):  # [shape, texture] per M; null where the M-mode model is undefined
        rows = _list(np.stack([block["shape"][key], block["texture"][key]], 1))
        return [None if row == [None, None] else row for row in rows]

    return {
        "available": True, "note": None,
        "units": {"distance": ["mm", "grey levels"], "variance": "(sRGB value)² of b = [r·bs; bt]"},
        "columns": ["shape", "texture"],
        "examples": k, "shape_weight": float(shape_weight),
        "shape_modes": comb["ms"], "texture_modes": comb["mt"],
        "model_modes": None if model_modes is None else int(model_modes),
        "modes": list(range(1, n + 1)),
        "variance": _list(_pad(comb["variance"], n)),
        "total_variance": comb["total_variance"],
        "compactness": _list(_pad(c, n)),
        "compactness_share": _list(_pad(share, n)),
        "modes_90": m90,
        "generalization": _evaluated({"mean": pairs(gen, "mean"), "se": pairs(gen, "se")}, gen),
        "specificity": _evaluated({"mean": pairs(spe, "mean"), "se": pairs(spe, "se"),
                                   "samples": samples, "seed": seed, "points": spe["points"]},
                                  spe),
    }


# ------------------------------------------------------------------------------- output


def jsonable(x):
    """x with numpy arrays and scalars as JSON types, non-finite floats as None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def to_json(report):
    """The text of evaluation.json (indent 1, a final newline, no NaN)."""
    return json.dumps(jsonable(report), indent=1, allow_nan=False) + "\n"


def _at(values, m):
    """values[m − 1] or None."""
    return values[m - 1] if values and 1 <= m <= len(values) else None


def _fmt(v, se=None, unit=""):
    if v is None:
        return "–"
    return f"{v:.3g} ± {se:.2g}{unit}" if se is not None else f"{v:.3g}{unit}"


def table(report):
    """The short text table of a report: every part's modes kept by its model, its measures
    at the 90 %-variance mode count, and the registration summary (lines joined by newlines)."""
    rows = [f"{'model':<9} {'modes':>5} {'M90':>4} {'share':>7}  {'generalization G(M90)':<28} "
            f"specificity S(M90)"]
    for part in PARTS:
        b = report[part]
        if not b["available"]:
            rows.append(f"{part:<9} {'–':>5} {'–':>4} {'–':>7}  ({b['note']})")
            continue
        m = b["modes_90"]
        share = _at(b["compactness_share"], m)
        g, gs = _at(b["generalization"]["mean"], m), _at(b["generalization"]["se"], m)
        s, ss = _at(b["specificity"]["mean"], m), _at(b["specificity"]["se"], m)
        if part == "combined":
            def pair(v, e):
                return " / ".join(_fmt(a, b, x) for a, b, x in
                                  zip(v or [None] * 2, e or [None] * 2, (" mm", " gl")))
            gtxt, stxt = pair(g, gs), pair(s, ss)
        else:
            u = " mm" if part == "shape" else " gl"
            gtxt, stxt = _fmt(g, gs, u), _fmt(s, ss, u)
        # the modes the model keeps (pca --variance); a report without: those measured
        modes = b.get("model_modes") or sum(v is not None for v in b["variance"])
        rows.append(f"{part:<9} {modes:>5} {m:>4} {100 * (share or 0):>6.1f}%  {gtxt:<28} {stxt}")
    r = report["registration"]
    if not r["available"]:
        rows.append(f"registration: ({r['note']})")
        rows.append(outlier_line(report.get("outliers")))
        return "\n".join(rows)
    bits = []
    c = r.get("closest_point_step")
    if c and c["mean"] is not None:
        bits.append(f"closest-point step {c['mean']:.2f} mm (p95 {c['p95']:.2f})")
    for key, label in (("border_share", "border"), ("hole_share", "holes"),
                       ("missing_share", "missing")):
        if r.get(key):
            bits.append(f"{label} {100 * r[key]['mean']:.2f} %")
    u = r.get("uniformity") or {}
    if u.get("edge_cv_ratio"):
        bits.append(f"edge CV ×{u['edge_cv_ratio']['mean']:.2f}")
    if u.get("flipped_share"):
        bits.append(f"flipped {100 * u['flipped_share']['mean']:.3f} %")
    if u.get("degenerate_share"):
        bits.append(f"degenerate {100 * u['degenerate_share']['mean']:.3f} %")
    gt = r.get("ground_truth")
    if gt and gt["mean"] is not None:
        bits.append(f"true error {gt['mean']:.2f} mm (p95 {gt['p95']:.2f})")
    rank = (r.get("confidence") or {}).get("ranking")
    if rank and rank["spearman"] is not None:
        bits.append(f"confidence ranks it: Spearman {rank['spearman']:.2f}, least confident "
                    f"tenth {100 * rank['top_decile_precision']:.0f} % among the worst tenth")
    rows.append(f"registration ({r['pooled_scans']} scans, template {r['template']}): "
                + "; ".join(bits))
    rows.append(outlier_line(report.get("outliers")))
    return "\n".join(rows)


def outlier_line(block):
    """'outliers: none …' or 'outliers: NAME (why); …' of an outliers block."""
    if not block:
        return "outliers: (not tested)"
    if block["note"]:
        return f"outliers: ({block['note']})"
    if not block["scans"]:
        return f"outliers: none (by {', '.join(block['measures']).replace('_', ' ')})"
    return "outliers: " + "; ".join(f"{e['name']} ({e['why']})" for e in block["scans"])
