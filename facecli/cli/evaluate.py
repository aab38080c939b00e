"""`facecli evaluate`: model and registration measures of a build (facecli.evaluate).

Reads the build through facecli.formats.build.Build, calls facecli.evaluate.evaluate_build,
writes the JSON (docs/evaluation.md) and the plots of facecli.figures.evaluation_figures.
"""


import click

from facecli.blas import one_blas_thread
from facecli.cli import options as opt
from facecli.cli.runner import say, stage
from facecli.errors import InputError
from facecli.limits import DENSE_MODES, MAX_FOLDS, MAX_POINTS


@click.command()
@click.argument("out_dir", metavar="OUT_DIR", type=opt.FolderArg)
@click.option("--data", type=opt.FolderArg,
              help="The dataset the build was made from; its gt/ sidecars, when present, give "
                   "the true correspondence error.")
@click.option("-o", "--output", type=opt.OutputArg,
              help="Evaluation JSON [default: OUT_DIR/evaluation.json].")
@click.option("--figures", "figures_dir", type=opt.FolderArg,
              help="Folder of the PNG plots [default: figures/ beside the JSON].")
@click.option("--samples", default=1000, show_default=True, type=click.IntRange(2, 1_000_000),
              help="Random model instances per number of modes for specificity.")
@click.option("--seed", default=0, show_default=True, type=opt.SEED, help="Seed of those samples.")
@click.option("--max-points", default=MAX_POINTS, show_default=True,
              type=click.IntRange(100, None),
              help="Specificity distances of parts with more points (texels) use a fixed "
                   "random subset of this many.")
@click.option("--folds", default=MAX_FOLDS, show_default=True, type=click.IntRange(0, None),
              help="Generalization leaves out at most this many faces (a seeded subset of "
                   "larger studies; every face at M = k − 2); 0: every face.")
@click.option("--dense-modes", default=DENSE_MODES, show_default=True,
              type=click.IntRange(0, None),
              help="Generalization and specificity at every M up to this, above it on a "
                   "geometric grid (and at M90 and the model's modes); 0: every M.")
@stage
def evaluate(out_dir, data, output, figures_dir, samples, seed, max_points, folds, dense_modes):
    """Evaluate the model and the registrations of build OUT_DIR.

    Compactness, generalization (leave-one-out) and specificity of the shape, texture and
    combined models against the number of modes M; the closest-point step's displacements,
    the share of template points on scan borders and in holes, the evenness of the registered
    point distribution (edge lengths, flipped triangles) and, when DATA has ground truth, the
    true correspondence error; the outlier scans (registration residual or distance from the
    model of the others far from the rest's). Writes one JSON, a PNG per curve and prints a
    table.
    """
    from facecli.evaluate import evaluate_build, table, to_json
    from facecli.evaluate.report import MisfitError
    from facecli.figures import evaluation_figures
    from facecli.formats.archive import load_npz
    from facecli.formats.atomic import atomic_path, write_text
    from facecli.formats.build import Build
    from facecli.model import AppearanceModel
    from facecli.provenance import note_inputs

    build = Build(out_dir)
    if not out_dir.is_dir():
        raise InputError(f"{out_dir}: no such build folder")
    if data is not None and not data.is_dir():
        raise InputError(f"{data}: no such dataset folder")
    output = output or build.evaluation
    figures_dir = figures_dir or output.parent / "figures"
    aligned = load_npz(build.aligned, "aligned", ("names", "shapes", "valid"),
                       lazy=("shapes", "valid", "textures", "texture_valid"))  # read by runs
    model = AppearanceModel.load(build.model, lazy=True)  # bases read by runs
    names = [str(n) for n in aligned["names"]]
    if names != [str(n) for n in model.names]:
        raise InputError(f"{build.model}: built from other scans than {build.aligned}")
    registrations, note = _registrations(build, names, data)
    # the files it reads (its outputs are dated no earlier: provenance.note_inputs)
    note_inputs([p for p in (build.model, build.aligned, build.template,
                             *[build.registered(n) for n in names], *[build.full(n) for n in names],
                             *([data / "gt" / f"{n}_gt.npz" for n in names] if data else []),
                             *[build.segment(n) for n in build.names("segments")])
                 if p.is_file()])
    try:
        with one_blas_thread():
            report = evaluate_build(aligned, model, registrations, note, build=out_dir,
                                    samples=samples, seed=seed, max_points=max_points,
                                    folds=folds, dense_modes=dense_modes,
                                    progress=lambda step: say(f"evaluate: {step} ..."))
    except MisfitError as e:
        raise InputError(f"{build.aligned}: {e}") from None
    report["left_out"] = _left_out(build, names)
    report["segmentation"] = _segmentation(build, data)
    figures = evaluation_figures(report)
    for name, fig in figures.items():
        with atomic_path(figures_dir / f"evaluation_{name}.png") as tmp:
            fig.savefig(tmp, dpi=110)
    write_text(output, to_json(report))
    say(table(report) + _segmentation_line(report["segmentation"])
        + "".join(f"\nleft out: {g['name']} (by {g['stage']}: {g['reason']})"
                  for g in report["left_out"]), stdout=True)
    parts = [p for p in ("shape", "texture", "combined") if report[p]["available"]]
    return (f"evaluate: {', '.join(parts)} model(s) of {len(names)} faces and "
            f"{len(report['registration']['scans'])} registrations: wrote {output} "
            f"and {len(figures)} figures in {figures_dir}")


def _left_out(build, names):
    """[{"name", "stage", "reason"}] of the scans of the build (OUT/registered) that a stage
    left out (LEAVE_OUT=1: their registrations are left-out markers, formats.leftout), not
    among the model's `names`."""
    from facecli.cli.files import left_out

    records = (left_out(build.registered(n)) for n in build.names("registered") if n not in names)
    return [r for r in records if r is not None]


def _segmentation(build, data):
    """The segments' accuracy against ground truth (facecli.evaluate.segmentation.summary), or
    None: no OUT/segments, or DATA has no sidecar with true labels (raw scans). Only segments
    with something to measure count: a scan whose sidecar has no `raw_label` (a cropped scan,
    all face by construction) and a left-out marker are skipped."""
    from facecli.cli.files import left_out
    from facecli.evaluate.segmentation import scan_segmentation, summary
    from facecli.formats.mesh import read_mesh
    from facecli.synthetic.groundtruth import load_gt, sidecar_path

    keys = ("raw_label", "raw_true_posed", "landmarks_gt_posed")
    per_scan = {}
    for name in build.names("segments") if data is not None else ():
        path, gt_path = build.segment(name), sidecar_path(data, name)
        if not gt_path.is_file() or left_out(path) is not None:
            continue
        try:
            gt = load_gt(gt_path, required=keys)
        except (OSError, ValueError):
            continue  # the registration block's note says what is wrong with the sidecars
        seg = read_mesh(path, no_texture=True)
        if "label" not in seg.props or len(gt["raw_label"]) != len(gt["raw_true_posed"]):
            raise InputError(f"{path}: not a segment of the scan its sidecar describes")
        per_scan[name] = scan_segmentation(seg.vertices, seg.props["label"],
                                           gt["raw_true_posed"], gt["raw_label"],
                                           gt["landmarks_gt_posed"])
    return summary(per_scan) if per_scan else None


def _segmentation_line(block):
    """The table's line of the segmentation block ('' without one)."""
    if block is None:
        return ""
    iou, near = block["face_iou"], block["near_landmarks_not_face"]
    text = f"\nsegmentation ({len(block['scans'])} raw scans): face IoU {iou['mean']:.3f} " \
           f"(min {iou['min']:.3f})"
    if near["mean"] is not None:
        text += (f"; true face within 15 mm of a landmark labelled otherwise "
                 f"{100 * near['mean']:.2f} % (max {100 * near['max']:.2f} %)")
    return text


def _registrations(build, names, data):
    """(the arrays of evaluate_registrations, None), or (None, why there are none): the pruned
    template, every registration (+ the flags of its full registration), ground truth."""
    from facecli.formats.mesh import read_mesh
    from facecli.synthetic.groundtruth import load_gt, sidecar_path

    if not build.template.is_file() or not build.names("registered"):
        return None, f"{build.out} has no template/template.ply or registered/"
    template = read_mesh(build.template, no_texture=True)
    scans = {}
    for name in names:
        path = build.registered(name)
        if not path.is_file():
            return None, f"{path}: missing"
        reg = read_mesh(path, no_texture=True)
        if len(reg.vertices) != len(template.vertices) or "valid" not in reg.props:
            raise InputError(f"{path}: not a registration in the topology of {build.template}")
        scans[name] = {"vertices": reg.vertices, "valid": reg.props["valid"] > 0,
                       "moved": reg.props.get("moved"), "confidence": reg.props.get("confidence")}
        full = read_mesh(build.full(name), no_texture=True) if build.full(name).is_file() else None
        if full is not None and {"valid", "border"} <= set(full.props):
            scans[name]["full_valid"] = full.props["valid"] > 0
            scans[name]["full_border"] = full.props["border"] > 0
    _warp_gaps(build, template.vertices, scans)
    truth, truth_note = None, None
    if data is None:
        truth_note = "no --data given: no true correspondence error"
    elif not (data / "gt").is_dir():
        truth_note = f"{data} has no gt/ ground truth"
    else:
        try:
            truth = {name: load_gt(sidecar_path(data, name)) for name in names}
            sizes = {len(t["src_triangles"]) for t in truth.values()}
            if len(sizes) > 1:  # true correspondence maps between the scans' one source mesh
                raise ValueError(f"the sidecars' source meshes differ ({min(sizes)} to "
                                 f"{max(sizes)} triangles in 'src_triangles')")
        except (OSError, ValueError) as e:
            truth, truth_note = None, f"{data / 'gt'}: unusable ground truth ({e})"
    return {"template_vertices": template.vertices, "faces": template.faces, "scans": scans,
            "truth": truth, "truth_note": truth_note}, None


def _warp_gaps(build, pruned_vertices, scans):
    """scans[NAME]["warp_gap"] (facecli.evaluate.registration.landmark_warp_gap) of every scan
    but the template, from the cleaned scans and their landmark JSON; scans whose files are
    gone are left without."""
    from facecli.cli.files import read_landmark_json
    from facecli.evaluate.registration import landmark_warp_gap, template_scan
    from facecli.formats.mesh import read_mesh

    tname = template_scan(pruned_vertices, {n: s["vertices"] for n, s in scans.items()})
    paths = {n: (build.clean(n), build.landmarks(n)) for n in scans}
    if not all(p.is_file() for p in paths[tname]):
        return
    template = read_mesh(paths[tname][0], no_texture=True)
    tl = read_landmark_json(paths[tname][1])["points"]
    for name, (mesh, lm) in paths.items():
        if name != tname and mesh.is_file() and lm.is_file():
            scans[name]["warp_gap"] = landmark_warp_gap(
                template.vertices, tl, read_mesh(mesh, no_texture=True),
                read_landmark_json(lm)["points"])


