"""The pipeline's commands: clean, annotate-import, register, prune, crop, texwarp, align, pca.

Each reads its files, calls one library function (facecli.stages, facecli.model) and writes its
outputs; heavy libraries are imported inside the commands, so start-up stays fast.
"""

import click

from facecli.cli import options as opt
from facecli.cli.files import (
    cut_by_segment,
    kept_scans,
    left_out,
    pass_left_out,
    provenance_of,
    read_landmark_json,
    read_scan,
    refuse,
    upstream,
    write_mesh,
)
from facecli.cli.runner import say, stage, warn
from facecli.errors import FaceCliError, InputError, LandmarkError
from facecli.limits import LANDMARK_RMS, SMOOTH_REACH_MM, SMOOTH_STEPS, TEXTURE_SIZE


@click.command()
@click.argument("scan", type=opt.PathArg)
@opt.output("Cleaned PLY; its texture is written beside it under the same name.")
@click.option("--smooth-steps", default=SMOOTH_STEPS, show_default=True,
              type=click.IntRange(0, 1000),
              help="Taubin smoothing iterations (λ 0.5, μ −0.53); 0 turns smoothing off.")
@click.option("--smooth-reach", default=SMOOTH_REACH_MM, show_default=True,
              type=opt.Finite(0, lo_open=True),
              help="On a coarse mesh, fewer steps: as many as keep (median edge) × √steps "
                   "within this (mm), so that the smoothing takes out noise, not features.")
@click.option("--min-component", default=0.05, show_default=True, type=click.FloatRange(0, 1),
              help="Drop connected pieces with fewer faces than this fraction of the largest.")
@click.option("--max-edge", default=8.0, show_default=True, type=opt.Finite(1),
              help="Drop faces with an edge longer than this many median edge lengths (junk).")
@click.option("--no-texture", is_flag=True, help="Clean the shape only, ignoring any texture.")
@opt.allow_outside()
@opt.max_vertices()
@opt.max_texels()
@opt.units("mm", "The scan's length unit; it is converted to mm. annotate-import reads this "
                 "from the cleaned PLY and converts the landmarks alike. A glTF scan is "
                 "read in mm already (converted from the format's metres): leave it at mm.")
@stage
def clean(scan, output, smooth_steps, smooth_reach, min_component, max_edge, no_texture,
          allow_outside, max_vertices, max_texels, units):
    """Clean a raw scan (PLY, OBJ+MTL, VRML .wrl, glTF .glb/.gltf or STL) into OUTPUT.ply
    (+ its texture beside it). glTF is in metres and is converted to mm; the others are mm.

    Merges duplicate vertices, removes degenerate faces and small pieces (scanner junk), relaxes
    the rough surface with volume-preserving Taubin smoothing, and fills missing texture
    coordinates by linear interpolation from the neighbours over the mesh.
    """
    from facecli.formats.atomic import write_bytes
    from facecli.formats.images import check_image
    from facecli.provenance import record
    from facecli.stages.annotate import UNITS
    from facecli.stages.clean import clean_scan

    mesh = read_scan(scan, no_texture=no_texture, allow_outside=allow_outside,
                     max_vertices=max_vertices)
    for note in mesh.notes:  # what the reader did (glTF: metres to mm), one line each
        say(f"facecli clean: {scan}: {note}")
    mesh.vertices = mesh.vertices * UNITS[units]
    if hint := _units_hint(mesh.vertices):
        warn(f"facecli clean: warning: {scan}: {hint}")
    if mesh.texture is not None:
        check_image(mesh.texture, max_texels)  # unreadable or too large: refuse now
    try:
        cleaned, report = clean_scan(mesh, smooth_steps=smooth_steps, smooth_reach=smooth_reach,
                                     min_component=min_component, max_edge=max_edge)
    except InputError as e:
        raise InputError(f"{scan}: {e}") from None
    if mesh.texture is None and mesh.colors is None and not no_texture:
        warn(f"facecli clean: warning: {scan} references no texture and has no vertex colours; "
             "cleaning the shape only")
    if hint := _black_colours_hint(mesh):
        warn(f"facecli clean: warning: {scan}: {hint}")
    options = {"smooth_steps": smooth_steps, "smooth_reach": smooth_reach,
               "min_component": min_component,
               "max_edge": max_edge, "no_texture": no_texture, "units": units}
    prov = record("clean", options, [scan, mesh.texture])
    texture_name = None
    if cleaned.uv is not None and mesh.texture is not None:
        texture_name = output.stem + mesh.texture.suffix.lower()
        write_bytes(output.with_name(texture_name), mesh.texture.read_bytes())
    write_mesh(output, cleaned, prov, texture_name)
    return (f"clean: {scan.name}: {report['vertices_out']} vertices, {report['faces_out']} faces "
            f"({report['merged_vertices']} merged, {report['removed_faces']} faces and "
            f"{report['removed_vertices']} vertices of junk removed, "
            f"{report.get('filled_uv', 0)} texture coordinates filled"
            + (f"; smoothed {report['smooth_steps']} of {smooth_steps} steps, its edges "
               f"{report['median_edge_mm']:.1f} mm" if report["smooth_steps"] < smooth_steps
               else "") + ")")


def _black_colours_hint(mesh):
    """A warning when a scan's colour is on its vertices and every vertex is black, or nearly
    (brighter than 2/255 nowhere): a face's colour never is, so the file's colours are most
    likely in a scale facecli does not recognise; else ''."""
    import numpy as np

    if mesh.colors is None or mesh.texture is not None or not len(mesh.colors):
        return ""
    top = float(np.nanmax(mesh.colors, initial=0.0))
    if top > 2 / 255:
        return ""
    return (f"its vertex colours are all black (the brightest {top:.3g} of 1): the model's "
            "texture will be black; check the scan's colours (docs/formats.md says how they "
            "are read)")


def _units_hint(vertices):
    """A warning when a scan's extent (mm) is not a face scan's (5 cm to 3 m), naming the unit
    it may be in; else ''."""
    import numpy as np

    from facecli.hints import option_hint

    extent = float(np.ptp(vertices, axis=0).max()) if len(vertices) else 0.0
    if extent <= 0 or 50.0 <= extent <= 3000.0:
        return ""
    for unit, f in (("cm", 10.0), ("m", 1000.0)):
        if 50.0 <= extent * f <= 3000.0:
            return (f"the scan is only {extent:.3g} mm across; if it is in "
                    f"{'centimetres' if unit == 'cm' else 'metres'}, clean it with "
                    f"{option_hint(f'--units {unit}', 'CLEAN_OPTS')}")
    return f"the scan is {extent:.3g} mm across, which is not a face scan's size"


@click.command("annotate-import")
@click.argument("landmarks", type=opt.PathArg)
@click.option("--mesh", "mesh_path", required=True, type=opt.PathArg,
              help="The cleaned mesh the landmarks were placed on.")
@opt.output("Canonical landmark JSON.")
@opt.max_distance()
@opt.units(None, "The landmark file's length unit; it is converted to mm. Default: what "
                 "`facecli clean --units` recorded in MESH, else mm.")
@click.option("--left-right", "left_right", type=click.Choice(["check", "swap", "ignore"]),
              default="check", show_default=True,
              help="check: refuse landmarks whose left and right (the observer's) are swapped; "
                   "swap: relabel them left for right first (a file annotated from the "
                   "subject's point of view); ignore: skip the label checks (the face's "
                   "shape is still checked).")
@stage
def annotate_import(landmarks, mesh_path, output, max_distance, units, left_right):
    """Import a landmark file (.pp, .csv, .json, .mrk.json, .fcsv) onto MESH as canonical JSON.

    The nine landmarks are put in the paper's order, checked (units: the face must measure
    35–200 mm; a face's configuration; left/right: the observer's), snapped onto the surface,
    and each gets its triangle, barycentric coordinates and texture coordinate.
    """
    from facecli.formats.landmarks import load_landmarks, write_landmarks_json
    from facecli.provenance import record
    from facecli.stages.annotate import UNITS, import_landmarks

    found = load_landmarks(landmarks)
    for note in found.notes:
        warn(f"facecli annotate-import: warning: {landmarks}: {note}")
    mesh = read_scan(mesh_path, no_texture=True)
    mesh_prov = provenance_of(mesh)
    if units is None:
        units = ((mesh_prov or {}).get("stages", {}).get("clean", {}) or {}).get("units", "mm")
        units = units if units in UNITS else "mm"
    try:
        snapped = import_landmarks(found.points, mesh, units, left_right, max_distance,
                                   frame_fix=found.frame_fix)
    except LandmarkError as e:
        raise LandmarkError(f"{landmarks}: {e}") from None
    prov = record("annotate-import", {"max_distance": max_distance, "units": units,
                                      "left_right": left_right}, [landmarks, mesh_path],
                  [mesh_prov])
    write_landmarks_json(output, snapped["points"], triangle=snapped["triangle"],
                         barycentric=snapped["barycentric"], uv=snapped["uv"], provenance=prov,
                         source="manual")
    d = snapped["distance"]
    return (f"annotate-import: {landmarks.name}: 9 landmarks, snapped by mean {d.mean():.2f} mm, "
            f"max {d.max():.2f} mm")


@click.command()
@click.argument("template", type=opt.PathArg)
@click.argument("template_landmarks", type=opt.PathArg)
@click.argument("scan", type=opt.PathArg)
@click.argument("scan_landmarks", type=opt.PathArg)
@opt.output("Registered PLY in template topology, in SCAN's frame.")
@click.option("--refine", default=0, show_default=True, type=click.IntRange(0, 500),
              help="Iterations of a regularized non-rigid ICP between the TPS warp and the "
                   "closest-point step (0: the paper's method), Anderson-accelerated; the "
                   "coarse levels run 3x and 2x more, cheaper iterations (20: 15, 10, 5, 5). 20 "
                   "(make all's) cut the error by almost a third on simulated scans, in ~3 s.")
@click.option("--landmark-rms", default=LANDMARK_RMS, show_default=True, type=click.FloatRange(0, 20),
              metavar="MM",
              help="With --refine: the refinement starts from the smoothest TPS warp that keeps "
                   "the landmark pairs within this root-mean-square distance, as hand-placed "
                   "landmarks are about a millimetre off (0: the exact interpolant, as the "
                   "paper's method always uses).")
@click.option("--segment", "segment_path", type=opt.PathArg,
              help="SCAN's segment (facecli segment): register onto its face and the other skin "
                   "within 30 mm of it, not hair or clothing (nothing is cut from a face-cropped "
                   "scan).")
@opt.leave_out()
@stage
def register(template, template_landmarks, scan, scan_landmarks, output, refine, landmark_rms,
             segment_path, leave_out):
    """Register TEMPLATE onto SCAN: TPS warp through the landmarks, then closest surface points.

    The output has the template's vertices and faces, placed on the scan, with per-vertex
    properties `valid` (0 where the point fell on a border or hole rim), `border` (1 on the
    scan's outer border), `moved` (mm, the closest-point step's displacement) and `confidence`
    (0-1: 1 / (1 + the point's predicted correspondence error in mm), 0 where not valid).
    """
    import numpy as np

    from facecli.formats.mesh import Mesh
    from facecli.provenance import record
    from facecli.stages.register import register as register_scan

    if (gone := left_out(scan_landmarks, segment_path)) is not None:
        return pass_left_out(gone, [output], "register")
    tmesh = read_scan(template, no_texture=True)
    target = read_scan(scan, no_texture=True)
    kept = None
    if segment_path:
        target, kept = cut_by_segment(scan, target, segment_path)
    tl, sl = read_landmark_json(template_landmarks), read_landmark_json(scan_landmarks)
    labels = tmesh.props.get("boundary")
    try:
        reg = register_scan(tmesh.vertices, tmesh.faces, tl["points"], target, sl["points"],
                            refine=refine, landmark_rms=landmark_rms,
                            template_labels=None if labels is None else labels.astype("int8"),
                            with_confidence=True)
    except ValueError as e:
        if str(e).startswith("the template's"):
            raise FaceCliError(f"{template_landmarks}: {e}") from None
        # the scan cannot be registered: an error, or with --leave-out the scan left out (never
        # the template itself: the model's template)
        return refuse(FaceCliError(f"{scan_landmarks}: {e}"),
                      leave_out and scan.resolve() != template.resolve(), [output], scan.stem,
                      "register")
    prov = record("register", {"refine": refine, "landmark_rms": landmark_rms if refine else 0.0},
                  # the segment is an input where it cut (a cropped scan's record is as before)
                  [template, template_landmarks, scan, scan_landmarks,
                   *([segment_path] if kept is not None else [])],
                  [provenance_of(tmesh), provenance_of(target), tl["provenance"],
                   sl["provenance"]])
    props = {"valid": reg["valid"].astype(np.uint8), "border": reg["border"].astype(np.uint8),
             "moved": reg["moved"], "confidence": reg["confidence"]}
    write_mesh(output, Mesh(reg["vertices"], tmesh.faces, None, None, props), prov)
    moved = reg["moved"][reg["valid"]]
    return (f"register: {scan.name}: {len(moved)} of {len(reg['valid'])} points valid, "
            + (f"refined in {refine} iterations from a warp {reg['warp_rms']:.2f} mm RMS off the "
               "landmarks, " if refine else "") +
            f"{int(reg['border'].sum())} on the border; the closest-point step moved them "
            f"mean {moved.mean():.2f} mm, p95 {np.percentile(moved, 95):.2f} mm")


@click.command()
@click.argument("registrations", nargs=-1, required=True, type=opt.PathArg)
@click.option("--template", required=True, type=opt.PathArg,
              help="The full (cleaned) template mesh the registrations were made with.")
@click.option("--template-landmarks", required=True, type=opt.PathArg,
              help="Its canonical landmark JSON.")
@click.option("--texture-size", type=opt.Size(), default="{}x{}".format(*TEXTURE_SIZE),
              show_default=True,
              help="WxH of the texture space facecli makes when the template's own texture "
                   "coordinates cannot be it (colour on its vertices, an atlas with seams), "
                   "and of the image of its colour beside the pruned template when it has no "
                   "texture image of its own.")
@opt.max_texels()
@opt.output("Pruned template PLY; its landmarks go beside it as .json.")
@stage
def prune(registrations, template, template_landmarks, texture_size, max_texels, output):
    """Prune the template to the extent present in every scan.

    Template points that any registration put on its scan's outer border go; points over a
    hole stay (flagged per scan). The template scan's own holes are closed; holes the scans
    share (open eyes and mouth: the registrations put their rims over holes of their own)
    stay holes. The pruned template keeps the template's texture
    coordinates when it has them on every kept vertex, one per vertex (the model's texture
    space; its texture image is copied beside it and fixes the texture size). A template whose
    colour is on its vertices, or in an atlas with seams, gets a texture space facecli makes
    (a seam-free harmonic flattening onto [0, 1]², --texture-size), its colour drawn into an
    image beside it; a template without colour, none (a shape-only model). Each vertex's
    index in the full template is recorded as the property `full_index`. With a texture
    image, texwarp's texture space at its size goes beside the PLY as .texels.npz (computed
    once here instead of in every texwarp). An output whose bytes would not change is left as
    it is (same mtime: make rebuilds nothing after it).
    """

    from facecli.cli.files import read_borders
    from facecli.formats.atomic import keep_identical, write_bytes
    from facecli.formats.images import image_size, read_image, write_image
    from facecli.formats.landmarks import write_landmarks_json
    from facecli.provenance import record
    from facecli.stages.prune import has_colour, texture_in_space
    from facecli.stages.prune import prune as prune_template
    from facecli.stages.texwarp import template_texels, texels_bytes, texels_key, texels_path

    registrations, gone = kept_scans(registrations)
    if not registrations:
        raise InputError("every registration is a left-out marker: no scan left to prune by")
    tmesh = read_scan(template)
    borders, over_hole, ups = read_borders(registrations, template, len(tmesh.vertices))
    tl = read_landmark_json(template_landmarks)
    try:
        pruned, snapped, space = prune_template(tmesh, borders, tl["points"], over_hole)
    except InputError as e:
        raise InputError(f"{template}: {e}") from None
    except LandmarkError as e:
        raise LandmarkError(f"{template_landmarks}: pruning cut off a landmark: {e}") from None
    own_image = space == "template" and tmesh.texture is not None
    options = {} if own_image or space is None else {"texture_size": list(texture_size)}
    prov = record("prune", options, [template, template_landmarks, *registrations],
                  [provenance_of(tmesh), *ups])
    with keep_identical():  # same bytes, same file: make rebuilds nothing after it
        write_landmarks_json(output.with_suffix(".json"), snapped["points"],
                             triangle=snapped["triangle"], barycentric=snapped["barycentric"],
                             uv=snapped["uv"], provenance=prov)
        texture_name, note = None, "no colour: no texture space (a shape-only model)"
        if own_image:  # the template's texture defines the model's texture size
            texture_name = output.stem + tmesh.texture.suffix
            write_bytes(output.with_name(texture_name), tmesh.texture.read_bytes())
            note = "its own texture space"
        elif space is not None and has_colour(tmesh):
            image = (read_image(tmesh.texture, max_texels, linear=True, rgb=True)
                     if tmesh.texture is not None else None)
            texture_name = output.stem + ".png"
            write_image(output.with_name(texture_name),
                        texture_in_space(pruned, tmesh, image, texture_size))
            note = (f"{'a texture space made for it' if space == 'made' else 'its own texture space'}"
                    f" ({texture_size[0]}x{texture_size[1]}, colour from its "
                    f"{'texture' if tmesh.texture is not None else 'vertices'})")
        elif space is not None:
            note = "its own texture coordinates, no colour"
        write_mesh(output, pruned, prov, texture_name)
        written = read_scan(output)  # texwarp's texture space, as texwarp reads the template
        if written.uv is not None and written.texture is not None:
            size = image_size(written.texture)  # texwarp's default size
            write_bytes(texels_path(output), texels_bytes(
                texels_key(output.read_bytes(), size),
                *template_texels(written.vertices, written.faces, written.uv, *size)))
    return (f"prune: kept {len(pruned.vertices)} of {len(tmesh.vertices)} template points "
            f"({len(pruned.faces)} faces) present in all {len(registrations)} scans; {note}{gone}")


@click.command()
@click.argument("registration", type=opt.PathArg)
@click.option("--template", required=True, type=opt.PathArg,
              help="The pruned template (from `facecli prune`).")
@opt.output("The registration cropped to the pruned template.")
@stage
def crop(registration, template, output):
    """Crop a registration against the full template to the pruned template's vertices."""
    from facecli.provenance import record
    from facecli.stages.prune import crop as crop_registration

    if (gone := left_out(registration)) is not None:
        return pass_left_out(gone, [output], "crop")
    pruned = read_scan(template, no_texture=True)
    reg = read_scan(registration, no_texture=True)
    try:
        cropped = crop_registration(reg, pruned)
    except InputError as e:
        raise InputError(f"{template if 'full_index' not in pruned.props else registration}: "
                         f"{e}") from None
    prov = record("crop", {}, [registration, template],
                  [provenance_of(reg), provenance_of(pruned)])
    write_mesh(output, cropped, prov)
    return (f"crop: {registration.name}: {len(cropped.vertices)} points, "
            f"{int((cropped.props['valid'] == 0).sum())} not valid")


@click.command()
@click.argument("scan", type=opt.PathArg)
@click.argument("scan_landmarks", type=opt.PathArg)
@click.option("--template", required=True, type=opt.PathArg,
              help="The pruned template (its texture coordinates define the texture space).")
@click.option("--template-landmarks", type=opt.PathArg,
              help="Its landmarks (default: the .json beside it); used by --method tps.")
@click.option("--registered", type=opt.PathArg,
              help="SCAN's registration (template topology); needed by --method dense.")
@click.option("--method", type=click.Choice(["dense", "tps"]), default="dense", show_default=True,
              help="dense: through the registration's dense correspondence; tps: the paper's "
                   "2-D thin-plate spline through the landmarks' texture coordinates.")
@click.option("--size", type=opt.Size(),
              help="Texture size WxH (default: the template's texture image size).")
@opt.max_texels()
@opt.output("Warped texture: EXR (float, linear RGB, alpha = mask); a PNG preview beside it.")
@stage
def texwarp(scan, scan_landmarks, template, template_landmarks, registered, method, size,
            max_texels, output):
    """Warp the texture of (cleaned) SCAN into the template's texture space.

    The scan's colour comes from its texture image (through every face corner's texture
    coordinate: an atlas's seams stay sharp) or, without one, from its vertex colours
    (interpolated over its triangles; --method dense). Texels the scan cannot supply (holes,
    missing texture coordinates, surface hidden in the scan's own texture image, samples that
    would blend in the image's background) get alpha 0. The template's texture space is read
    from the .texels.npz prune writes beside it when that is this template's at this size
    (its key: the template's bytes), else computed.
    """
    from facecli.formats.images import image_size, linear_to_srgb, read_image, write_image
    from facecli.provenance import EXR_PROVENANCE, record, to_json
    from facecli.stages.texwarp import read_texels, texels_key, texels_path, warp_texture

    if (gone := left_out(scan_landmarks, registered)) is not None:
        return pass_left_out(gone, [output], "texwarp")
    tmesh, smesh = read_scan(template), read_scan(scan)
    if (smesh.texture is None or smesh.uv is None) and smesh.colors is None:
        raise InputError(f"{scan}: has no colour to warp (no texture image, no vertex colours)")
    if tmesh.uv is None:
        raise InputError(f"{template}: the template has no texture coordinates (a shape-only "
                         "template: its scan has no colour)")
    if size is None and tmesh.texture is None:
        raise FaceCliError("the template has no texture image: give --size WxH")
    size = size or image_size(tmesh.texture)
    if max(size) > max_texels:
        raise FaceCliError(f"--size {size[0]}x{size[1]}: each side must be 1..{max_texels}")
    image = None  # the colour on the scan's vertices
    if smesh.texture is not None and smesh.uv is not None:
        image = read_image(smesh.texture, max_texels, linear=True, rgb=True)
    elif method == "tps":
        raise InputError(f"{scan}: its colour is on its vertices: --method tps needs a texture "
                         "map (use --method dense)")
    inputs, reg, tuv, suv = [scan, scan_landmarks, template], None, None, None
    if method == "dense":
        if registered is None:
            raise FaceCliError("--method dense needs --registered (the scan's registration)")
        reg = read_scan(registered, no_texture=True)
        inputs.append(registered)
    else:
        tuv = read_landmark_json(template_landmarks or template.with_suffix(".json"))["uv"]
        suv = read_landmark_json(scan_landmarks)["uv"]
    # the texture space prune kept beside the template, if it is this template's at this size
    texels = read_texels(texels_path(template), texels_key(template.read_bytes(), size), size,
                         len(tmesh.faces))
    try:
        out, mask = warp_texture(tmesh, smesh, image, size, method, reg, tuv, suv, texels)
    except InputError as e:
        raise InputError(f"{registered if method == 'dense' else scan_landmarks}: {e}") from None
    if not mask.any():
        from facecli.hints import option_hint

        raise InputError(f"{template}: its texture space of {size[0]}x{size[1]} texels has no "
                         "texel its texture coordinates cover: too small (give a larger "
                         f"{option_hint('--size WxH', 'TEXWARP_OPTS')}, or the template a larger "
                         "texture)")
    if not (out[:, :, 3] > 0).any():
        raise InputError(f"{scan}: warps to no valid texel (0 of the {int(mask.sum())} of the "
                         f"template's {size[0]}x{size[1]} texture space): its colour shows none "
                         "of the surface the registration reaches (check its texture "
                         "coordinates and image)")
    prov = record("texwarp", {"method": method, "size": list(size)}, inputs,
                  [provenance_of(smesh), provenance_of(tmesh)])
    preview = out.copy()  # sRGB-encoded in the mask (outside it all is 0, which stays 0)
    preview[mask, :3] = linear_to_srgb(out[mask, :3])
    write_image(output.with_suffix(".png"), preview, figure=True)  # a picture to look at
    write_image(output, out, metadata={EXR_PROVENANCE: to_json(prov)})
    return (f"texwarp: {scan.name}: {int((out[:, :, 3] > 0).sum())} of {int(mask.sum())} texels "
            f"valid ({method}, {size[0]}x{size[1]}; texture space "
            f"{'computed' if texels is None else 'from ' + texels_path(template).name})")


@click.command()
@click.argument("registered", nargs=-1, required=True, type=opt.PathArg)
@opt.output("Aligned stack (NPZ).")
@click.option("--scale/--no-scale", default=False, show_default=True,
              help="Also remove size (full Procrustes). By default size is kept.")
@click.option("--textures", "texture_dir", type=opt.FolderArg,
              help="Folder of warped textures NAME.exr (from texwarp), one per registered NAME.")
@click.option("--template", type=opt.PathArg,
              help="The pruned template (from `facecli prune`): its texture coordinates are the "
                   "model's texture space (needed with --textures).")
@click.option("--min-coverage", default=0.5, show_default=True, type=opt.Finite(0, 1),
              help="Keep texels valid in at least this fraction of the scans; the others leave "
                   "the model's texture mask.")
@stage
def align(registered, output, scale, texture_dir, template, min_coverage):
    """Align registered shapes by generalized partial Procrustes (rotation + translation) and,
    with --textures, their textures by a 1-D Procrustes (intensity and colour balance removed).

    Points and texels flagged not valid are missing data: they carry no weight in the fits.
    The model's faces and texture coordinates come from --template (else from the first
    registration).
    """
    import numpy as np

    from facecli.cli.files import read_registrations, read_textures
    from facecli.formats.archive import save_npz
    from facecli.provenance import record, to_json
    from facecli.stages.align import align as align_stack

    registered, gone = kept_scans(registered)
    if len(registered) < 2:
        raise FaceCliError("align needs at least two registered shapes"
                           + (f" ({gone[2:]})" if gone else ""))
    first, shapes, valid, ups = read_registrations(registered)
    n, k = len(first.vertices), len(registered)
    inputs, uv = list(registered), first.uv
    if template is not None:
        space = read_scan(template, no_texture=True)
        if len(space.vertices) != n or not np.array_equal(space.faces, first.faces):
            raise InputError(f"{template}: not the template of {registered[0]} "
                             f"({len(space.vertices)} vertices, want {n})")
        inputs, uv = [*registered, template], space.uv
    if uv is None and texture_dir is not None:
        raise InputError(f"{template or registered[0]}: no texture coordinates, so no texture "
                         "space for --textures (give --template, the pruned template.ply)")
    uv = uv if uv is not None else np.zeros((n, 2))
    images, paths, records = None, [], []
    if texture_dir is not None:
        paths = [texture_dir / f"{p.stem}.exr" for p in registered]
        images, records = read_textures(paths)
    arrays, report = align_stack(shapes, valid, first.faces, uv,
                                 np.array([p.stem for p in registered]),
                                 scale=scale, images=images, min_coverage=min_coverage)
    prov = record("align", {"scale": scale, "textures": texture_dir is not None,
                            "min_coverage": min_coverage}, [*inputs, *paths],
                  [ups[i] for i in range(k)] + records)
    save_npz(output, "aligned", {**arrays, "provenance": np.array(to_json(prov))})
    note = ""
    if images is not None:
        note = (f"; {report['texels']} texels (valid in ≥ {min_coverage:.0%} of the scans), "
                f"{report['missing_texels']} missing")
    return (f"align: {len(registered)} shapes of {n} points; RMS distance to the mean "
            f"{report['rms_mm']:.2f} mm; {report['missing_points']} missing points" + note
            + gone)


@click.command("pca")
@click.argument("aligned", type=opt.PathArg)
@opt.output("Model (NPZ).")
@click.option("--variance", default=0.98, show_default=True,
              type=opt.Finite(0, 1, lo_open=True),
              help="Keep the fewest modes explaining this fraction of the variance (each model).")
@click.option("--shape-weight", type=opt.Finite(0, lo_open=True),
              help="Ws = r·I of the combined model (default r = sqrt(Σλt / Σλs)).")
@click.option("--params-csv", type=opt.PathArg,
              help="Also write every training face's parameters (bs, bt, c) as CSV "
                   "(default: OUTPUT with .csv).")
@click.option("--template-landmarks", type=opt.PathArg,
              help="The pruned template's landmarks (OUT/template/template.json, as prune "
                   "writes them): their triangles and barycentric coordinates go into the "
                   "model (landmark_triangle, landmark_barycentric), for `facecli fit`.")
@stage
def pca_command(aligned, output, variance, shape_weight, params_csv, template_landmarks):
    """Build the shape model, and with textures the texture and combined models, by PCA
    (through the k × k Gram matrix, never a dense covariance). Missing points and texels are
    imputed from the model (EM)."""
    import numpy as np

    from facecli.formats.archive import load_npz
    from facecli.formats.atomic import write_text
    from facecli.model import build_model
    from facecli.provenance import record, to_json

    data = load_npz(aligned, "aligned", ("shapes", "valid", "faces", "uv", "names"),
                    lazy=("shapes", "valid", "textures", "texture_valid"))  # read by runs
    k = len(data["names"])
    if k < 2:
        raise InputError(f"{aligned}: a model needs at least two faces")
    prov = record("pca", {"variance": variance, "shape_weight": shape_weight},
                  [aligned] + ([template_landmarks] if template_landmarks else []),
                  [upstream(data)])
    marks = None
    if template_landmarks is not None:
        marks = read_landmark_json(template_landmarks)
        tri = marks.get("triangle")
        if tri is None or marks.get("barycentric") is None:
            raise LandmarkError(f"{template_landmarks}: no `triangle` and `barycentric` per "
                                "landmark (want the pruned template's, OUT/template/template.json)")
        if (np.asarray(tri) >= len(data["faces"])).any():
            raise LandmarkError(f"{template_landmarks}: its triangles are not those of "
                                f"{aligned}'s {len(data['faces'])} (another template's?)")
    try:
        model = build_model(data, variance, shape_weight, provenance=to_json(prov))
    except ValueError as e:
        raise FaceCliError(f"{aligned}: {e}") from None
    if marks is not None:
        import dataclasses

        model = dataclasses.replace(
            model, landmark_triangle=np.asarray(marks["triangle"], np.int64),
            landmark_barycentric=np.asarray(marks["barycentric"], np.float64))
    write_text(params_csv or output.with_suffix(".csv"), model.parameters_csv())
    model.save(output)
    lines = [f"{p} {model.part(p).n_modes} modes ({100 * model.part(p).explained:.1f} %)"
             for p in model.parts()]
    return (f"pca: {k} faces: " + ", ".join(lines) + f"; shape mode 1: "
            f"{np.sqrt(model.shape.variance[0] / model.n_points):.2f} mm RMS per point at 1 s.d.")
