"""facecli stats: Procrustes ANOVA / regression on the aligned shapes (or textures) with
permutation tests (RRPP), and the terms' effects as PLY files and figures (docs/statistics.md)."""

import click

from facecli.cli import options as opt
from facecli.cli.runner import say, stage, warn
from facecli.errors import FaceCliError, InputError

MAX_ITERATIONS = 99_999  # the permutations are held: (iterations + 1) × k int32


@click.command()
@click.argument("aligned", type=opt.PathArg)
@click.option("--covariates", required=True, type=opt.PathArg,
              help="CSV with a header row and a `name` column matching ALIGNED's names; the "
                   "other columns are covariates (numeric when every value is a number, else "
                   "categorical).")
@click.option("--formula", required=True,
              help="The model in Wilkinson notation, e.g. \"~ sex + age + group\" (`a:b` "
                   "interaction, `a * b` = a + b + a:b).")
@click.option("-o", "--output", "out", required=True, type=opt.FolderArg, metavar="DIR",
              help="Folder for stats.json, effect_TERM.ply and figures/.")
@click.option("--iterations", default=999, show_default=True,
              type=click.IntRange(1, MAX_ITERATIONS), help="Random permutations (RRPP).")
@click.option("--ss", "ss_type", type=click.Choice(["I", "II", "III"]), default="I",
              show_default=True, help="Sums of squares: I sequential (RRPP's default), II, III.")
@click.option("--seed", default=0, show_default=True, type=opt.SEED,
              help="Seed of the permutations.")
@click.option("--part", type=click.Choice(["shape", "texture"]), default="shape",
              show_default=True, help="The response: the aligned shapes (mm) or textures.")
@click.option("--no-figures", is_flag=True, help="Skip the rendered figures (figures/*.png).")
@stage
def stats(aligned, covariates, formula, out, iterations, ss_type, seed, part, no_figures):
    """Test the terms of --formula on the faces of ALIGNED (aligned.npz): per term df, SS (mm²,
    summed over every coordinate), MS, R², F, Z and a permutation p-value by residual
    randomization (RRPP); writes DIR/stats.json, DIR/effect_TERM.ply (the mean shape with the
    effect per vertex, dx dy dz and magnitude, mm) and DIR/figures/, and prints the table
    (docs/statistics.md)."""
    import json

    from facecli import stats as st
    from facecli.formats.archive import load_npz
    from facecli.formats.atomic import write_text

    key = "shapes" if part == "shape" else "textures"
    data = load_npz(aligned, "aligned", ("shapes", "names", "faces"),
                    lazy=("shapes", "valid", "textures", "texture_valid"))  # read by runs
    if key not in data:
        raise InputError(f"{aligned}: has no textures (align ran without --textures): "
                         "--part texture needs them")
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in data["names"].tolist()]
    rows = _read_csv(covariates)
    try:
        columns = st.required_columns(formula)
        missing = [c for c in columns if c not in rows[0] or c == "name"]
        if missing:
            have = ", ".join(c for c in rows[0] if c != "name") or "none"
            raise FaceCliError(f"--formula names column {missing[0]!r}, which {covariates} "
                               f"does not have (it has: {have})")
        try:
            table, kinds, extra = st.covariate_table(rows[1], names, columns)
        except st.StatsError as e:
            raise InputError(f"{covariates}: {e}") from None
        design = st.design_matrix(formula, table, kinds)
        K, mean, B = st.sweep(data[key], design.X)
        result = st.procrustes_anova(K, design, ss_type, iterations, seed)
    except st.StatsError as e:
        raise FaceCliError(str(e)) from None
    if extra:
        say(f"stats: note: {extra} row(s) of {covariates} name no scan of {aligned}; ignored")
    doc = {"formula": formula, "ss_type": ss_type, "iterations": iterations, "seed": seed,
           "n": result["n"], "part": part, "terms": result["terms"],
           "residual": result["residual"], "total": result["total"]}
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "stats.json", json.dumps(doc, indent=1) + "\n")
    effects = st.effect_vectors(design, B)
    written = 1
    if part == "shape":
        written += _write_effects(out, data, mean, effects, aligned, covariates, doc)
        if not no_figures:
            written += _write_figures(out, data, mean, effects, result)
    else:
        warn("stats: --part texture: no effect PLY (a texture effect is a colour, not a "
             "displacement)" + ("" if no_figures else "; figures/effect_TERM_texture.png"))
        if not no_figures:
            written += _write_texture_figures(out, data, mean, effects, result)
    say(st.table_text(result, formula, ss_type, iterations), stdout=True)
    best = min(result["terms"], key=lambda r: r["p"])
    return (f"stats: {result['n']} faces, {len(result['terms'])} terms, {iterations} "
            f"permutations; smallest p {best['p']:.4g} ({best['term']}); wrote {written} "
            f"file(s) to {out}")


def _read_csv(path):
    """(header list, rows as dicts) of a covariates CSV; InputError for what is not one."""
    import csv

    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text file") from None
    reader = csv.reader(text.splitlines())
    try:
        lines = [r for r in reader if any(c.strip() for c in r)]
    except csv.Error as e:
        raise InputError(f"{path}: malformed CSV ({e})") from None
    if not lines:
        raise InputError(f"{path}: empty (want a header row with a 'name' column)")
    header = [h.strip() for h in lines[0]]
    if "name" not in header:
        raise InputError(f"{path}: no 'name' column in the header row")
    dup = [h for h in header if header.count(h) > 1]
    if dup:
        raise InputError(f"{path}: column {dup[0]!r} appears twice in the header row")
    rows = []
    for i, r in enumerate(lines[1:], start=2):
        if len(r) != len(header):
            raise InputError(f"{path}: row {i} has {len(r)} fields, the header {len(header)}")
        rows.append(dict(zip(header, r)))
    return header, rows


def _write_effects(out, data, mean, effects, aligned, covariates, doc):
    """DIR/effect_LABEL.ply per effect: the mean shape, the template's faces, dx dy dz and
    magnitude (float, mm). Returns the number written."""
    import numpy as np

    from facecli.cli.files import upstream
    from facecli.formats.mesh import Mesh, write_ply
    from facecli.geometry.layout import from_paper_layout
    from facecli.provenance import record, to_ply_comments

    prov = record("stats", {k: doc[k] for k in ("formula", "ss_type", "iterations", "seed",
                                                "part")}, [aligned, covariates], [upstream(data)])
    V = from_paper_layout(mean)
    for label, _term, _column, e in effects:
        d = from_paper_layout(e)
        props = {"dx": d[:, 0], "dy": d[:, 1], "dz": d[:, 2],
                 "magnitude": np.linalg.norm(d, axis=1)}
        write_ply(out / f"effect_{label}.ply", Mesh(V, data["faces"], props=props),
                  comments=to_ply_comments(prov), float_props=True)
    return len(effects)


def _write_figures(out, data, mean, effects, result):
    """DIR/figures/effect_LABEL.png per effect (figures.effect_figure). Returns the number."""
    from facecli.figures import effect_figure
    from facecli.formats.images import write_image
    from facecli.geometry.layout import from_paper_layout

    p = {r["term"]: r for r in result["terms"]}
    V = from_paper_layout(mean)
    for label, term, column, e in effects:
        img = effect_figure(V, data["faces"], from_paper_layout(e), title=f"effect of {column}",
                            subtitle=f"{term}: F {p[term]['F']:.3g}, p {p[term]['p']:.3g}")
        write_image(out / "figures" / f"effect_{label}.png", img, figure=True)
    return len(effects)


def _write_texture_figures(out, data, mean, effects, result):
    """DIR/figures/effect_LABEL_texture.png per effect (figures.texture_effect_figure)."""
    from facecli.figures import texture_effect_figure
    from facecli.formats.images import write_image
    from facecli.geometry.layout import from_paper_layout

    if "texture_mask" not in data:
        raise InputError("aligned archive has textures but no 'texture_mask'")
    p = {r["term"]: r for r in result["terms"]}
    mask = data["texture_mask"]
    M = from_paper_layout(mean)
    for label, term, column, e in effects:
        img = texture_effect_figure(M, from_paper_layout(e), mask,
                                    title=f"texture effect of {column}",
                                    subtitle=f"{term}: F {p[term]['F']:.3g}, p {p[term]['p']:.3g}")
        write_image(out / "figures" / f"effect_{label}_texture.png", img, figure=True)
    return len(effects)
