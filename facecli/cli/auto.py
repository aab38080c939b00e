"""Landmarks found from other scans: landmark-prior (where the annotated scans put the nine
landmarks on the template), landmark-auto (a scan without a landmark file gets its nine from
a registration without landmarks and that prior) and landmark-consensus (the template's own
landmarks where a first registration pass puts the annotated scans')."""

import click

from facecli.cli import options as opt
from facecli.cli.files import (
    cut_by_segment,
    left_out,
    pass_left_out,
    provenance_of,
    read_landmark_json,
    read_scan,
    refuse,
    write_mesh,
)
from facecli.cli.runner import say, stage, warn
from facecli.errors import FaceCliError, InputError, LandmarkError
from facecli.limits import (
    AUTO_ITERATIONS,
    AUTO_START_ITERATIONS,
    MAX_CONFIDENCE_MM,
    SEGMENT_ITERATIONS,
    SEGMENT_LANDMARK_ITERATIONS,
    SEGMENT_NEAR_MM,
    SEGMENT_SKIN_SIGMA,
)


def _template(template, template_landmarks):
    """The template mesh, its landmark JSON (with triangle and barycentric) and boundary
    labels; refuses a landmark file without surface locations."""
    tmesh = read_scan(template, no_texture=True)
    tl = read_landmark_json(template_landmarks)
    if "triangle" not in tl:
        raise LandmarkError(f"{template_landmarks}: no triangle/barycentric locations (import "
                            "it onto the template with annotate-import)")
    if (tl["triangle"] >= len(tmesh.faces)).any():
        raise LandmarkError(f"{template_landmarks}: its triangles are not {template}'s "
                            "(imported onto another mesh?)")
    labels = tmesh.props.get("boundary")
    return tmesh, tl, None if labels is None else labels.astype("int8")


@click.command("landmark-prior")
@click.argument("template", type=opt.PathArg)
@click.argument("template_landmarks", type=opt.PathArg)
@click.argument("annotated", nargs=-1, type=opt.PathArg)
@opt.output("Landmark prior JSON (docs/formats.md).")
@click.option("--iterations", default=AUTO_ITERATIONS, show_default=True,
              type=click.IntRange(1, 500), help="Non-rigid ICP iterations per registration.")
@stage
def landmark_prior(template, template_landmarks, annotated, output, iterations):
    """Locate every annotated scan's landmarks on TEMPLATE (the cleaned template scan and its
    landmark JSON), for landmark-auto.

    ANNOTATED are pairs SCAN.ply SCAN.json of the other annotated (cleaned) scans, possibly
    none. Each is registered without its landmarks, and its nine landmarks are carried back
    onto the template; an annotation more than 10 mm from the others' consensus is left out
    with a warning (swapped or misplaced landmarks). A prior whose bytes would not change is
    left as it is (same mtime: make re-runs no landmark-auto for it).
    """
    from facecli.formats.atomic import keep_identical
    from facecli.formats.landmarks import LANDMARK_NAMES
    from facecli.formats.prior import write_prior
    from facecli.provenance import record
    from facecli.stages import autolandmark as al

    if len(annotated) % 2:
        raise click.BadParameter("want pairs SCAN.ply SCAN.json", param_hint="ANNOTATED")
    tmesh, tl, labels = _template(template, template_landmarks)
    pairs = list(zip(annotated[::2], annotated[1::2]))
    scans = [(read_scan(s, no_texture=True), read_landmark_json(j)) for s, j in pairs]
    for (path, _), (m, _) in zip(pairs, scans):
        if problem := _size_problem(m.vertices, tmesh.vertices):
            raise InputError(f"{path}: {problem}")
    try:
        prior = al.landmark_prior(tmesh.vertices, tmesh.faces, tl["triangle"], tl["barycentric"],
                                  [(m, lm["points"]) for m, lm in scans], labels, iterations)
    except ValueError as e:
        raise InputError(f"{template}: an annotated scan cannot be registered without "
                         f"landmarks ({e})") from None
    names = [template.stem] + [s.stem for s, _ in pairs]
    for i, j in zip(*(~prior["use"]).nonzero()):
        warn(f"facecli landmark-prior: warning: {([template_landmarks] + [j for _, j in pairs])[i]}: "
             f"{LANDMARK_NAMES[j]} lies {prior['disagreement'][i, j]:.1f} mm from where the "
             "other annotated scans put it on the template: left out (swapped or misplaced?)")
    inputs = [template, template_landmarks] + list(annotated)
    ups = [provenance_of(tmesh), tl["provenance"]] + [provenance_of(m) for m, _ in scans]
    prov = record("landmark-prior", {"iterations": iterations}, inputs, ups)
    with keep_identical():
        write_prior(output, names, len(tmesh.faces), prior, prov)
    return (f"landmark-prior: {len(names)} annotated scans located on {template.name} "
            f"({int((~prior['use']).sum())} landmarks left out); registration fit mean "
            f"{prior['fit'][1:].mean() if len(names) > 1 else 0.0:.2f} mm")


@click.command("landmark-consensus")
@click.argument("template", type=opt.PathArg)
@click.argument("template_landmarks", type=opt.PathArg)
@click.argument("registered", nargs=-1, type=opt.PathArg)
@opt.output("Landmark JSON of the template (\"source\": \"consensus\"), for register.")
@stage
def landmark_consensus(template, template_landmarks, registered, output):
    """The template's landmarks where the annotated scans' own lie on it (docs/method.md).

    TEMPLATE is the cleaned template scan and TEMPLATE_LANDMARKS its manual landmark JSON;
    REGISTERED are pairs REGISTRATION.ply SCAN.json: the template registered onto an annotated
    scan (register's output, full template topology) and that scan's landmark JSON. Each
    scan's landmarks are carried back onto the template through its registration; their mean
    with the template's own (leaving out any more than 10 mm from the others, with a warning)
    is written. With no pairs the template's landmarks are written unchanged. A file whose
    bytes would not change is left as it is (make re-registers nothing for it).
    """
    import numpy as np

    from facecli.formats.atomic import keep_identical
    from facecli.formats.landmarks import LANDMARK_NAMES, write_landmarks_json
    from facecli.geometry.closest import interpolate
    from facecli.provenance import record
    from facecli.stages.consensus import consensus_landmarks

    if len(registered) % 2:
        raise click.BadParameter("want pairs REGISTRATION.ply SCAN.json", param_hint="REGISTERED")
    tmesh = read_scan(template, no_texture=True)
    tl = read_landmark_json(template_landmarks)
    pairs = list(zip(registered[::2], registered[1::2]))
    regs = []
    for reg_path, lm_path in pairs:
        reg = read_scan(reg_path, no_texture=True)
        if len(reg.vertices) != len(tmesh.vertices) or reg.faces.shape != tmesh.faces.shape \
                or (reg.faces != tmesh.faces).any():
            raise InputError(f"{reg_path}: not a registration in the topology of {template} "
                             f"({len(reg.vertices)} vertices, the template has "
                             f"{len(tmesh.vertices)})")
        regs.append((reg, read_landmark_json(lm_path)))
    out = consensus_landmarks(tmesh.vertices, tmesh.faces, tl["points"],
                              [(r.vertices, lm["points"]) for r, lm in regs])
    sources = [template_landmarks] + [j for _, j in pairs]
    for i, j in zip(*(~out["use"]).nonzero()):
        warn(f"facecli landmark-consensus: warning: {sources[i]}: {LANDMARK_NAMES[j]} lies "
             f"more than 10 mm from where the other scans put it on the template: left out "
             "(swapped or misplaced?)")
    uv = (interpolate(tmesh.uv, tmesh.faces, out["triangle"], out["barycentric"])
          if tmesh.uv is not None else np.full((9, 2), np.nan))
    prov = record("landmark-consensus", {}, [template, template_landmarks, *registered],
                  [provenance_of(tmesh), tl["provenance"]]
                  + [u for r, lm in regs for u in (provenance_of(r), lm["provenance"])])
    with keep_identical():
        write_landmarks_json(output, out["points"], triangle=out["triangle"],
                             barycentric=out["barycentric"], uv=uv, provenance=prov,
                             source="consensus", confidence=out["spread"])
    worst = int(out["shift"].argmax())
    return (f"landmark-consensus: {template.name}'s landmarks from {len(pairs) + 1} annotated "
            f"scans: moved {out['shift'].mean():.2f} mm on average from the manual ones "
            f"(most: {LANDMARK_NAMES[worst]} {out['shift'][worst]:.2f} mm), spread "
            f"{out['spread'].mean():.2f} mm")


MAX_SIZE_RATIO = 8.0  # a bust is about 3 times a face template's extent; units differ by 10+


def _size_problem(scan_vertices, template_vertices, cleaned_units=None):
    """Why a scan cannot be registered onto the template without landmarks for its size (its
    extent more than MAX_SIZE_RATIO times the template's, or less than 1/MAX_SIZE_RATIO: not
    in the template's units), with the units hint; else ''. cleaned_units: the --units the
    scan was cleaned with (its provenance), when known."""
    import numpy as np

    extent = float(np.ptp(scan_vertices, axis=0).max()) if len(scan_vertices) else 0.0
    reference = float(np.ptp(template_vertices, axis=0).max()) if len(template_vertices) else 0.0
    if reference <= 0 or (reference / MAX_SIZE_RATIO <= extent <= reference * MAX_SIZE_RATIO):
        return ""
    ratio = extent / reference
    if ratio >= 1:
        said = f"{ratio:.0f} times" if ratio >= 100 else f"{ratio:.3g} times"
    else:
        said = f"1/{1 / ratio:.0f} of" if ratio > 0 else "none of"
    from facecli.hints import option_hint

    hint = "convert it to millimetres (clean's --units reads mm, cm and m)"
    if cleaned_units in ("cm", "m") and ratio > 1:
        hint = (f"it was cleaned with --units {cleaned_units}: if it is in millimetres "
                f"already, clean it with {option_hint('--units mm', 'CLEAN_OPTS')}")
    for unit, name, f in (("cm", "centimetres", 10.0), ("m", "metres", 1000.0)):
        if reference / MAX_SIZE_RATIO <= extent * f <= reference * MAX_SIZE_RATIO:
            hint = f"if it is in {name}, clean it with {option_hint('--units ' + unit, 'CLEAN_OPTS')}"
    size = f"{extent:.0f}" if extent >= 1000 else f"{extent:.3g}"
    return (f"{size} mm across, {said} the template's {reference:.3g} mm: not in millimetres, "
            f"the template's unit; {hint}")


def _texture(mesh):
    """A mesh's texture image (H, W, 3) as stored (sRGB-encoded), or None without one."""
    if mesh.texture is None:
        return None
    from facecli.formats.images import read_image

    return read_image(mesh.texture, rgb=True)


@click.command("landmark-auto")
@click.argument("scan", type=opt.PathArg)
@click.option("--template", required=True, type=opt.PathArg,
              help="The cleaned template scan the prior was made on.")
@click.option("--prior", "prior_path", required=True, type=opt.PathArg,
              help="The landmark prior (landmark-prior).")
@opt.output("Canonical landmark JSON, \"source\": \"auto\", with a confidence per landmark.")
@click.option("--max-confidence", default=MAX_CONFIDENCE_MM, show_default=True,
              type=opt.Finite(0, lo_open=True),
              help="Refuse the scan when a landmark's confidence (its expected error, mm) is "
                   "worse than this.")
@click.option("--iterations", type=click.IntRange(1, 500),
              help=f"Non-rigid ICP iterations of the landmark-free registration (default: "
                   f"{AUTO_START_ITERATIONS} with colour, whose second round registers again "
                   f"through the first round's landmarks; {AUTO_ITERATIONS} shape only).")
@click.option("--segment", "segment_path", type=opt.PathArg,
              help="SCAN's segment (facecli segment): work on its face and the other skin "
                   "within 30 mm of it (nothing is cut from a face-cropped scan).")
@opt.leave_out()
@stage
def landmark_auto(scan, template, prior_path, output, max_confidence, iterations, segment_path,
                  leave_out):
    """Find SCAN's nine landmarks without a landmark file.

    The template is placed on the scan in any pose (no landmarks), the scan cut to the face
    region the template covers, the template registered onto it (affine, then non-rigid ICP),
    and a patch of the template around each of its landmarks slid over the scan to where it
    fits best in shape and colour (two rounds, the second from a registration through the
    first's landmarks); each annotated scan's landmarks in the prior are carried through that
    registration and moved alike; their mean, snapped onto the scan, is written with a
    confidence per landmark (mm: how well the patch pinned it down, the fit, and how far the
    annotated scans disagree).
    """
    import numpy as np

    from facecli.formats.landmarks import LANDMARK_NAMES, write_landmarks_json
    from facecli.formats.prior import read_prior
    from facecli.geometry.closest import interpolate
    from facecli.provenance import record
    from facecli.stages import autolandmark as al
    from facecli.stages.annotate import check_landmarks

    if (gone := left_out(segment_path)) is not None:
        return pass_left_out(gone, [output], "landmark-auto")
    tmesh = read_scan(template)
    labels = tmesh.props.get("boundary")
    prior = read_prior(prior_path, len(tmesh.faces))
    target = read_scan(scan)
    clean = (provenance_of(target) or {}).get("stages", {}).get("clean")
    units = clean.get("units") if isinstance(clean, dict) else None

    def refused(error):  # the scan cannot be landmarked: an error, or with --leave-out left out
        return refuse(error, leave_out, [output], scan.stem, "landmark-auto")

    if problem := _size_problem(target.vertices, tmesh.vertices, units):
        return refused(InputError(f"{scan}: {problem}"))
    kept = None
    if segment_path:
        target, kept = cut_by_segment(scan, target, segment_path)
    template_colour = al.vertex_colours(tmesh, _texture(tmesh))
    target_colour = al.colour_at(target, _texture(target))
    colour = template_colour is not None and target_colour is not None
    say(f"landmark-auto: {scan.name}: registering the template without landmarks, then "
        f"matching its patches around the landmarks "
        f"({'shape and colour, ' + str(al.PASSES) + ' rounds' if colour else 'shape only'}) ...")
    try:
        out = al.find_landmarks(tmesh.vertices, tmesh.faces, prior["triangle"],
                                prior["barycentric"], target,
                                template_colour if colour else None,
                                target_colour if colour else None,
                                None if labels is None else labels.astype("int8"), prior["use"],
                                iterations)
    except ValueError as e:
        return refused(InputError(f"{scan}: cannot be registered without landmarks ({e})"))
    reg = out["registration"]
    conf = out["confidence"]
    bad = np.flatnonzero(~(conf <= max_confidence))
    if len(bad):
        which = ", ".join(f"{LANDMARK_NAMES[i]} {conf[i]:.1f} mm" for i in bad)
        return refused(FaceCliError(f"{scan}: cannot be landmarked reliably: confidence worse "
                                    f"than {max_confidence:g} mm for {which} (annotate it by "
                                    "hand, or raise --max-confidence)"))
    try:
        check_landmarks(out["points"], "check")
    except LandmarkError as e:
        return refused(FaceCliError(f"{scan}: cannot be landmarked reliably: the automatic "
                                    f"landmarks are not a face's ({e}); annotate it by hand"))
    uv = (interpolate(target.uv, target.faces, out["triangle"], out["barycentric"])
          if target.uv is not None else np.full((9, 2), np.nan))
    triangle = out["triangle"] if kept is None else kept[out["triangle"]]  # the scan's faces
    prov = record("landmark-auto", {"max_confidence": max_confidence,
                                    "iterations": out["iterations"],
                                    "passes": out["passes"], "colour": colour},
                  [scan, template, prior_path, *([segment_path] if kept is not None else [])],
                  [provenance_of(target), provenance_of(tmesh), prior["provenance"]])
    write_landmarks_json(output, out["points"], triangle=triangle,
                         barycentric=out["barycentric"], uv=uv, provenance=prov, source="auto",
                         confidence=conf)
    region = reg["region"]
    cut = int((~region).sum())
    worst = int(np.argmax(conf))
    return (f"landmark-auto: {scan.name}: pose from {reg['pose']['candidates']} candidates "
            f"(residual {reg['pose']['residual']:.2f} mm); face region: cut {cut} of "
            f"{len(region)} faces ({100.0 * cut / len(region):.1f} %) beyond the template's "
            f"extent + {al.rigid.MARGIN_MM:g} mm; 9 landmarks from {len(prior['scans'])} "
            f"annotated scans, moved {out['offset'].mean():.2f} mm on average by "
            f"{out['passes']} round{'s' if out['passes'] > 1 else ''} of patch matching "
            f"({'shape and colour' if colour else 'shape only'}); confidence mean "
            f"{conf.mean():.2f} mm, worst {LANDMARK_NAMES[worst]} {conf[worst]:.2f} mm")


@click.command("segment")
@click.argument("scan", type=opt.PathArg)
@click.option("--template", required=True, type=opt.PathArg, help="The cleaned template scan.")
@click.option("--template-landmarks", required=True, type=opt.PathArg,
              help="The template's landmarks (annotate-import's JSON).")
@click.option("--landmarks", "landmarks_path", type=opt.PathArg,
              help="The scan's own landmarks (JSON), when it has them: the template is placed "
                   "by them instead of by a search over orientations.")
@opt.output("The cleaned scan with a per-vertex uchar `label`: 0 face, 1 hair, 2 other skin, "
            "3 clothing and everything else.")
@click.option("--near", default=SEGMENT_NEAR_MM, show_default=True, type=opt.Finite(0, lo_open=True),
              help="A vertex this near (mm) the registered template may be face.")
@click.option("--skin-sigma", default=SEGMENT_SKIN_SIGMA, show_default=True, type=opt.Finite(0, lo_open=True),
              help="A colour this many standard deviations from the face's skin is not skin.")
@click.option("--iterations", type=click.IntRange(0, 500),
              help=f"Non-rigid ICP iterations of the registration (default: {SEGMENT_ITERATIONS}; "
                   f"{SEGMENT_LANDMARK_ITERATIONS} with --landmarks, whose placement and affine "
                   "fit find the face well enough for register, which moves the template on).")
@opt.leave_out()
@stage
def segment(scan, template, template_landmarks, landmarks_path, output, near, skin_sigma,
            iterations, leave_out):
    """Label every vertex of SCAN (a cleaned scan, any pose) face, hair, other skin or
    clothing, from the template alone.

    The template is placed on the scan without landmarks (a search over orientations), then
    registered onto the region it covers (affine, non-rigid ICP); vertices near it are face,
    unless their colour is unlike the face's skin and joins the hair beyond it. Beyond the face,
    unlike-skin colour above the chin is hair, below it clothing; skin colour other skin.
    """
    import numpy as np

    from facecli.formats.mesh import Mesh
    from facecli.provenance import record
    from facecli.stages import segment as seg
    from facecli.stages.cut import FACE, summary

    tmesh, tl, _ = _template(template, template_landmarks)
    target = read_scan(scan)
    lm = read_landmark_json(landmarks_path) if landmarks_path else None
    if iterations is None:
        iterations = SEGMENT_ITERATIONS if lm is None else SEGMENT_LANDMARK_ITERATIONS
    try:
        out = seg.segment(tmesh, tl["points"], target, near=near, skin_sigma=skin_sigma,
                          iterations=iterations, landmarks=None if lm is None else lm["points"])
    except (InputError, ValueError) as e:
        if lm is None:  # no face found: an error, or with --leave-out the scan left out
            return refuse(InputError(f"{scan}: {e}"), leave_out, [output], scan.stem, "segment")
        # an annotated scan goes on as it came (nothing cut) rather than stop the build
        warn(f"facecli segment: warning: {scan}: {e}; every vertex labelled face")
        out = {"label": np.zeros(len(target.vertices), np.uint8), "fit": float("nan"),
               "coloured": target.colors is not None or target.texture is not None}
    label = out["label"].astype(np.uint8)
    # no texture coordinates: the texture stays beside clean/NAME.ply (a PLY naming a texture
    # in another folder would not open in MeshLab, nor pass facecli's own texture rule)
    mesh = Mesh(target.vertices, target.faces, colors=target.colors, props={"label": label})
    prov = record("segment", {"near": near, "skin_sigma": skin_sigma, "iterations": iterations},
                  [scan, template, template_landmarks, *([landmarks_path] if lm else [])],
                  [provenance_of(target), provenance_of(tmesh), tl["provenance"],
                   *([lm["provenance"]] if lm else [])])
    write_mesh(output, mesh, prov)
    _, line = summary(label)
    cut = int((label != FACE).sum())
    how = "shape and colour" if out["coloured"] else "shape only (no colour)"
    how += ", placed by its landmarks" if lm else ", placed by a search over orientations"
    return (f"segment: {scan.name}: cut {cut} of {len(label)} vertices "
            f"({100.0 * cut / max(len(label), 1):.1f} %) off the face: {line}; template fit "
            f"{out['fit']:.2f} mm, by {how}")
