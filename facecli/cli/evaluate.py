"""`facecli evaluate`: model and registration measures of a build (see facecli.evaluate).

Registered on the facecli group in facecli/cli.py with `main.add_command(evaluate)`. Thin, like
the other commands: read the build's files, call facecli.evaluate, write the JSON (layout in
facecli.evaluate.LAYOUT), the PNG figures and a short table on stdout.
"""

import json
from pathlib import Path

import click

from facecli.command import _say, stage
from facecli.errors import InputError

FIGURES = ("compactness", "generalization", "specificity")


@click.command()
@click.argument("out_dir", metavar="OUT_DIR",
                type=click.Path(file_okay=False, path_type=Path))
@click.option("--data", type=click.Path(file_okay=False, path_type=Path),
              help="The dataset the build was made from; its gt/ sidecars, when present, give "
                   "the true correspondence error.")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="Evaluation JSON [default: OUT_DIR/evaluation.json].")
@click.option("--figures", "figures_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Folder of the PNG plots [default: figures/ beside the JSON].")
@click.option("--samples", default=1000, show_default=True, type=click.IntRange(2, 1_000_000),
              help="Random model instances per number of modes for specificity.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of those samples.")
@click.option("--max-points", default=30_000, show_default=True, type=click.IntRange(100, None),
              help="Specificity distances of parts with more points (texels) use a fixed "
                   "random subset of this many.")
@stage
def evaluate(out_dir, data, output, figures_dir, samples, seed, max_points):
    """Evaluate the model and the registrations of build OUT_DIR.

    Compactness, generalization (leave-one-out) and specificity of the shape, texture and
    combined models against the number of modes M; the closest-point step's displacements,
    the share of template points on scan borders and in holes, the evenness of the registered
    point distribution (edge lengths, flipped triangles) and, when DATA has ground truth, the
    true correspondence error. Writes one JSON, a PNG per curve and a table on stdout.
    """
    _single_threaded_blas()

    from facecli import evaluate as ev
    from facecli.formats.archive import load_npz
    from facecli.formats.atomic import write_text
    from facecli.model import load_model

    quiet = click.get_current_context().params.get("quiet", False)
    if not out_dir.is_dir():
        raise InputError(f"{out_dir}: no such build folder")
    if data is not None and not data.is_dir():
        raise InputError(f"{data}: no such dataset folder")
    output = output or out_dir / "evaluation.json"
    figures_dir = figures_dir or output.parent / "figures"
    aligned = load_npz(out_dir / "aligned.npz", "aligned", ("names", "shapes", "valid"))
    model = load_model(out_dir / "model.npz")
    names = [str(n) for n in aligned["names"]]
    if names != [str(n) for n in model["names"]]:
        raise InputError(f"{out_dir / 'model.npz'}: built from other scans than "
                         f"{out_dir / 'aligned.npz'}")
    k = len(names)
    if k < 3:
        raise InputError(f"{out_dir / 'aligned.npz'}: {k} examples; evaluation needs at least 3")
    opts = {"samples": samples, "seed": seed, "max_points": max_points}

    _say(quiet, f"evaluate: shape model of {k} faces ...")
    shapes = _training(ev, aligned["shapes"], aligned["valid"], model, "shape",
                       out_dir / "aligned.npz")
    mean_points = shapes.mean(0).reshape(3, -1).T
    report = {"format": "facecli-evaluation", "version": 1, "build": str(out_dir),
              "examples": k, "names": names}
    report["shape"] = ev.part_report(shapes, aligned["valid"],
                                     model_modes=len(model["shape_variance"]),
                                     positions=mean_points, **opts)
    _note_mismatch(report["shape"], shapes, model, "shape")

    textures = tvalid = None
    if "texture_variance" not in model:
        report["texture"] = ev.empty_part("model.npz has no texture model")
    elif "textures" not in aligned:
        report["texture"] = ev.empty_part("aligned.npz has no textures")
    else:
        _say(quiet, "evaluate: texture model ...")
        tvalid = aligned.get("texture_valid")
        textures = _training(ev, aligned["textures"], tvalid, model, "texture",
                             out_dir / "aligned.npz")
        texels = _texel_positions(aligned, model, textures.shape[1] // 3)
        report["texture"] = ev.part_report(textures, tvalid, scale=ev.GREY_LEVELS,
                                           units=("grey levels", "(sRGB value)²"),
                                           model_modes=len(model["texture_variance"]),
                                           positions=texels, **opts)
        _note_mismatch(report["texture"], textures, model, "texture")

    if "combined_variance" not in model:
        report["combined"] = ev.empty_part("model.npz has no combined model")
    elif textures is None:
        report["combined"] = ev.empty_part("no texture data for the combined model")
    else:
        _say(quiet, "evaluate: combined model ...")
        report["combined"] = ev.combined_report(
            shapes, textures, float(model["shape_weight"]), model["shape_basis"].shape[1],
            model["texture_basis"].shape[1], aligned["valid"], tvalid,
            model_modes=len(model["combined_variance"]), shape_positions=mean_points,
            texture_positions=texels, **opts)

    _say(quiet, "evaluate: registrations ...")
    report["registration"] = _registration(ev, out_dir, data, names)

    figures = _figures(report)
    from facecli.formats.atomic import atomic_path

    written = []
    for name, fig in figures.items():
        path = figures_dir / f"evaluation_{name}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110)
        written.append(path)
    write_text(output, json.dumps(_jsonable(report), indent=1, allow_nan=False) + "\n")
    if not quiet:
        click.echo(table(report))
    parts = [p for p in ("shape", "texture", "combined") if report[p]["available"]]
    return (f"evaluate: {', '.join(parts)} model(s) of {k} faces and "
            f"{len(report['registration'].get('scans', []))} registrations: wrote {output} "
            f"and {len(written)} figures in {figures_dir}")


# ------------------------------------------------------------------------------- reading


def _single_threaded_blas():
    """Ask OpenBLAS for one thread, unless the user chose or numpy is already loaded: the
    evaluation makes thousands of small matrix products, which threads slow down (3× on a
    shared 2-core machine)."""
    import os
    import sys

    if "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _training(ev, data, valid, model, part, path):
    import numpy as np

    data = np.asarray(data, np.float64)
    shape_ok = data.ndim == 2 and data.shape[1] % 3 == 0
    if not shape_ok or (valid is not None and valid.shape != (len(data), data.shape[1] // 3)):
        raise InputError(f"{path}: {part} vectors {data.shape} and valid mask "
                         f"{None if valid is None else valid.shape} do not fit")
    if not np.isfinite(data).all():
        raise InputError(f"{path}: {part} vectors hold non-finite values")
    if model[f"{part}_mean"].shape != (data.shape[1],):
        raise InputError(f"{path}: {part} vectors of length {data.shape[1]}, the model's have "
                         f"{model[f'{part}_mean'].shape[0]}")
    if model[f"{part}_params"].shape[0] != len(data):
        raise InputError(f"{path}: {len(data)} {part} vectors, the model has "
                         f"{model[f'{part}_params'].shape[0]} training faces")
    return ev.training_data(data, valid, model[f"{part}_mean"], model[f"{part}_basis"],
                            model[f"{part}_params"])


def _texel_positions(aligned, model, q):
    """(q, 2) column/row of every texel of the texture vectors (the mask's row-major order),
    or None when no mask of q texels is known."""
    import numpy as np

    for source in (aligned, model):
        mask = source.get("texture_mask")
        if mask is not None and mask.ndim == 2 and int(np.count_nonzero(mask)) == q:
            rows, cols = np.nonzero(mask)
            return np.c_[cols, rows].astype(np.float64)
    return None


def _note_mismatch(block, data, model, part):
    """Note when model.npz's mean is not the mean of the training data (a stale model)."""
    import numpy as np

    diff = float(np.abs(data.mean(0) - model[f"{part}_mean"]).max())
    spread = float(np.sqrt(max(block["total_variance"], 0.0) / data.shape[1]))
    if diff > 1e-2 * max(spread, 1e-12):
        block["note"] = (f"model.npz's {part} mean differs from the training data's by up to "
                         f"{diff:.3g}: the measures describe the model rebuilt from aligned.npz")


def _registration(ev, out, data, names):
    """The registration block: reads OUT/template, registered, full, clean and landmarks."""
    import numpy as np

    from facecli.formats.landmarks import read_landmarks_json
    from facecli.formats.mesh import read_mesh

    tpath = out / "template" / "template.ply"
    if not tpath.is_file() or not (out / "registered").is_dir():
        return ev.empty_registration(f"{out} has no template/template.ply or registered/")
    template = read_mesh(tpath, no_texture=True)
    n = len(template.vertices)
    regs = {}
    for name in names:
        p = out / "registered" / f"{name}.ply"
        if not p.is_file():
            return ev.empty_registration(f"{p}: missing")
        reg = read_mesh(p, no_texture=True)
        if len(reg.vertices) != n or "valid" not in reg.props:
            raise InputError(f"{p}: not a registration in the topology of {tpath}")
        regs[name] = reg
    tname = min(names, key=lambda m: np.abs(regs[m].vertices - template.vertices).max())
    full_index = template.props.get("full_index")
    notes = []
    scans = {}
    sources = set()
    for name in names:
        reg = regs[name]
        s = {"vertices": reg.vertices, "valid": reg.props["valid"] > 0}
        fpath = out / "full" / f"{name}.ply"
        full = read_mesh(fpath, no_texture=True) if fpath.is_file() else None
        if full is not None and {"valid", "border"} <= set(full.props):
            s["full_valid"], s["full_border"] = full.props["valid"] > 0, full.props["border"] > 0
        if "moved" in reg.props:
            s["moved"], src = reg.props["moved"], "stored"
        elif full is not None and "moved" in full.props and full_index is not None:
            s["moved"], src = full.props["moved"][full_index.astype(np.int64)], "stored"
        else:
            paths = [out / "landmarks" / f"{tname}.json", out / "clean" / f"{name}.ply",
                     out / "landmarks" / f"{name}.json"]
            if all(p.is_file() for p in paths):
                scan = read_mesh(paths[1], no_texture=True)
                try:
                    s["moved"] = ev.recompute_closest_point_step(
                        template.vertices, read_landmarks_json(paths[0])["points"], scan.vertices,
                        scan.faces, read_landmarks_json(paths[2])["points"])
                except ValueError as e:
                    raise InputError(f"{paths[2]}: {e}") from None
                src = "recomputed"
            else:
                src = None
        sources.add(src)
        scans[name] = s
    gt_note = None
    if data is None:
        gt_note = "no --data given: no true correspondence error"
    elif not (data / "gt").is_dir():
        gt_note = f"{data} has no gt/ ground truth"
    else:
        from facecli.groundtruth import evaluate_registrations

        try:
            for name, (err, counted) in evaluate_registrations(data, out).items():
                scans[name]["gt_error"], scans[name]["gt_counted"] = err, counted
        except (OSError, KeyError, ValueError) as e:
            gt_note = f"{data / 'gt'}: unusable ground truth ({e})"
    rep = ev.registration_report(template.vertices, template.faces, scans, tname)
    if None in sources:
        notes.append("closest-point step unknown for some scans (no stored `moved`, no clean/ "
                     "and landmarks/ to recompute it)")
    if gt_note:
        notes.append(gt_note)
    if "full_valid" not in scans[names[0]]:
        notes.append("no full/ registrations: border and hole shares unknown")
    rep["closest_point_step_source"] = sorted(s for s in sources if s) or None
    rep["note"] = "; ".join(notes) or None
    return rep


# ------------------------------------------------------------------------------- output


def _jsonable(x):
    import numpy as np

    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def _at(values, m):
    """values[m − 1] or None."""
    return values[m - 1] if values and 1 <= m <= len(values) else None


def _fmt(v, se=None, unit=""):
    if v is None:
        return "–"
    return f"{v:.3g} ± {se:.2g}{unit}" if se is not None else f"{v:.3g}{unit}"


def table(report):
    """The short stdout table: every part's measures at the 90 %-variance mode count, and the
    registration summary."""
    rows = [f"{'model':<9} {'modes':>5} {'M90':>4} {'share':>7}  {'generalization G(M90)':<28} "
            f"specificity S(M90)"]
    for part in ("shape", "texture", "combined"):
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
        modes = sum(v is not None for v in b["variance"])
        rows.append(f"{part:<9} {modes:>5} {m:>4} {100 * (share or 0):>6.1f}%  {gtxt:<28} {stxt}")
    r = report["registration"]
    if not r["available"]:
        rows.append(f"registration: ({r['note']})")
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
    gt = r.get("ground_truth")
    if gt and gt["mean"] is not None:
        bits.append(f"true error {gt['mean']:.2f} mm (p95 {gt['p95']:.2f})")
    rows.append(f"registration ({r['pooled_scans']} scans, template {r['template']}): "
                + "; ".join(bits))
    return "\n".join(rows)


def _figures(report):
    """{name: matplotlib Figure} for compactness, generalization and specificity vs M."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    parts = [p for p in ("shape", "texture", "combined") if report[p]["available"]]
    figs = {}
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for p in parts:
        b = report[p]
        share = np.array([np.nan if v is None else 100 * v for v in b["compactness_share"]])
        ax.plot(b["modes"], share, "o-", ms=3, label=p)
    ax.axhline(90, color="0.7", lw=0.8, ls="--")
    ax.set(xlabel="modes M", ylabel="compactness C(M) (% of total variance)",
           title="Compactness")
    ax.legend() if parts else ax.text(0.5, 0.5, "no model", ha="center", transform=ax.transAxes)
    figs["compactness"] = fig
    for measure in ("generalization", "specificity"):
        fig, axes = plt.subplots(1, max(1, len(parts)), figsize=(4.2 * max(1, len(parts)), 3.8),
                                 squeeze=False)
        for ax, p in zip(axes[0], parts):
            b = report[p]
            M = np.array(b["modes"])
            mean, se = b[measure]["mean"], b[measure]["se"]
            if p == "combined":
                def cols(values):
                    return np.array([[np.nan] * 2 if v is None else
                                     [np.nan if x is None else x for x in v] for v in values], float)
                arr, err = cols(mean), cols(se)
                ax.errorbar(M, arr[:, 0], err[:, 0], fmt="o-", ms=3, capsize=2, color="C0")
                ax.set_ylabel("shape part (mm)", color="C0")
                ax2 = ax.twinx()
                ax2.errorbar(M, arr[:, 1], err[:, 1], fmt="s-", ms=3, capsize=2, color="C3")
                ax2.set_ylabel("texture part (grey levels)", color="C3")
            else:
                arr = np.array([np.nan if v is None else v for v in mean], float)
                err = np.array([np.nan if v is None else v for v in se], float)
                ax.errorbar(M, arr, err, fmt="o-", ms=3, capsize=2)
                ax.set_ylabel(f"mean distance ({b['units']['distance']})")
            ax.set(xlabel="modes M", title=f"{measure.capitalize()}: {p}")
        if not parts:
            axes[0][0].text(0.5, 0.5, "no model", ha="center", transform=axes[0][0].transAxes)
        fig.tight_layout()
        figs[measure] = fig
    return figs
