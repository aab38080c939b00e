"""The facecli command line: one thin command per pipeline stage.

Each command parses its options, reads its files, calls one library function and writes its
outputs atomically. Heavy libraries are imported inside the commands, so start-up stays fast;
facecli.command (imported first) holds the shared -q / error / signal machinery.
"""

from facecli.command import stage  # noqa: I001  (first: it sets up the signal handlers)

import json
from pathlib import Path

import click

from facecli import __version__
from facecli.errors import FaceCliError, InputError


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="facecli")
def main():
    """Build a statistical 3-D appearance model of the face from textured scans.

    Stages: clean → annotate-import → register → prune → crop → texwarp → align → pca → synth;
    `check-data` validates a dataset folder. The Makefile wires them into a pipeline; see
    README.md and docs/ (docs/errors.md: every error and the exit codes).
    """


# ------------------------------------------------------------------------------------- helpers

def _read_scan(path, **kw):
    from facecli.formats.mesh import read_mesh

    return read_mesh(path, **kw)


def _provenance_of_mesh(mesh):
    from facecli.provenance import from_ply_comments

    return from_ply_comments(mesh.comments)


def _write_mesh(path, mesh, prov, texture_name=None):
    from facecli.formats.mesh import write_ply
    from facecli.provenance import PLY_TAG, to_json

    write_ply(path, mesh, texture_name=texture_name, comments=[PLY_TAG + to_json(prov)])


def _read_landmark_json(path):
    from facecli.formats.landmarks import read_landmarks_json

    lm = read_landmarks_json(path)
    try:
        lm["provenance"] = json.loads(Path(path).read_text()).get("provenance")
    except (ValueError, AttributeError):
        lm["provenance"] = None
    return lm


def _labels(mesh):
    """The per-vertex boundary labels clean stored (int8), or None."""
    b = mesh.props.get("boundary")
    return None if b is None else b.astype("int8")


def _mesh_with(mesh, vertices, faces=None, props=None):
    from facecli.formats.mesh import Mesh

    return Mesh(vertices, mesh.faces if faces is None else faces, mesh.uv, None, props or {})


# --------------------------------------------------------------------------------------- clean

@main.command()
@click.argument("scan", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Cleaned PLY; its texture is written beside it under the same name.")
@click.option("--smooth-steps", default=10, show_default=True, type=click.IntRange(0, 1000),
              help="Taubin smoothing iterations (λ 0.5, μ −0.53); 0 turns smoothing off.")
@click.option("--min-component", default=0.05, show_default=True, type=click.FloatRange(0, 1),
              help="Drop connected pieces with fewer faces than this fraction of the largest.")
@click.option("--max-edge", default=8.0, show_default=True, type=click.FloatRange(1, None),
              help="Drop faces with an edge longer than this many median edge lengths (junk).")
@click.option("--no-texture", is_flag=True, help="Clean the shape only, ignoring any texture.")
@click.option("--allow-outside", is_flag=True,
              help="Allow texture paths that leave the scan's folder.")
@click.option("--max-vertices", default=5_000_000, show_default=True, type=click.IntRange(1, None),
              help="Refuse scans with more vertices.")
@click.option("--max-texels", default=16384, show_default=True, type=click.IntRange(1, None),
              help="Refuse texture images with a longer side.")
@click.option("--units", type=click.Choice(["mm", "cm", "m"]), default="mm", show_default=True,
              help="The scan's length unit; it is converted to mm. annotate-import reads this "
                   "from the cleaned PLY and converts the landmarks alike.")
@stage
def clean(scan, output, smooth_steps, min_component, max_edge, no_texture, allow_outside,
          max_vertices, max_texels, units):
    """Clean a raw scan (PLY or OBJ+MTL) into OUTPUT.ply (+ its texture beside it).

    Merges duplicate vertices, removes degenerate faces and small pieces (scanner junk), relaxes
    the rough surface with volume-preserving Taubin smoothing, and fills missing texture
    coordinates by linear interpolation from the neighbours over the mesh.
    """
    from facecli.formats.atomic import write_bytes
    from facecli.formats.images import read_image
    from facecli.provenance import record
    from facecli.stages.annotate import UNITS
    from facecli.stages.clean import clean_scan

    mesh = _read_scan(scan, no_texture=no_texture, allow_outside=allow_outside,
                      max_vertices=max_vertices)
    mesh.vertices = mesh.vertices * UNITS[units]
    hint = _units_hint(mesh.vertices)
    if hint:
        click.echo(f"facecli clean: warning: {scan}: {hint}", err=True)
    texture_name = None
    if mesh.texture is not None:
        read_image(mesh.texture, max_texels)  # unreadable or too large: refuse now
    try:
        cleaned, report = clean_scan(mesh, smooth_steps=smooth_steps, min_component=min_component,
                                     max_edge=max_edge)
    except InputError as e:
        raise InputError(f"{scan}: {e}") from None
    if mesh.texture is None and not no_texture:
        click.echo(f"facecli clean: warning: {scan} references no texture; cleaning the shape only",
                   err=True)
    if cleaned.uv is None:
        cleaned.texture = None
    options = {"smooth_steps": smooth_steps, "min_component": min_component,
               "max_edge": max_edge, "no_texture": no_texture, "units": units}
    prov = record("clean", options, [scan, mesh.texture])
    if cleaned.texture is not None:
        texture_name = output.stem + mesh.texture.suffix.lower()
        write_bytes(output.with_name(texture_name), mesh.texture.read_bytes())
    _write_mesh(output, cleaned, prov, texture_name)
    return (f"clean: {scan.name}: {report['vertices_out']} vertices, {report['faces_out']} faces "
            f"({report['merged_vertices']} merged, {report['removed_faces']} faces and "
            f"{report['removed_vertices']} vertices of junk removed, "
            f"{report.get('filled_uv', 0)} texture coordinates filled)")


def _units_hint(vertices):
    """A warning when a scan's extent (mm) is not a face scan's (5 cm to 3 m), naming the unit
    it may be in; else ''."""
    import numpy as np

    extent = float(np.ptp(vertices, axis=0).max()) if len(vertices) else 0.0
    if extent <= 0 or 50.0 <= extent <= 3000.0:
        return ""
    for unit, f in (("cm", 10.0), ("m", 1000.0)):
        if 50.0 <= extent * f <= 3000.0:
            return (f"the scan is only {extent:.3g} mm across; if it is in "
                    f"{'centimetres' if unit == 'cm' else 'metres'}, clean it with --units {unit}")
    return f"the scan is {extent:.3g} mm across, which is not a face scan's size"


# ----------------------------------------------------------------------------- annotate-import

@main.command("annotate-import")
@click.argument("landmarks", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--mesh", "mesh_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The cleaned mesh the landmarks were placed on.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Canonical landmark JSON.")
@click.option("--max-distance", default=10.0, show_default=True, type=click.FloatRange(0, None),
              help="Refuse landmarks farther than this from the mesh surface (mm).")
@click.option("--units", type=click.Choice(["mm", "cm", "m"]),
              help="The landmark file's length unit; it is converted to mm. Default: what "
                   "`facecli clean --units` recorded in MESH, else mm.")
@click.option("--left-right", "left_right", type=click.Choice(["check", "swap", "ignore"]),
              default="check", show_default=True,
              help="check: refuse landmarks whose left and right (the observer's) are swapped; "
                   "swap: relabel them left for right first (a file annotated from the "
                   "subject's point of view); ignore: no check.")
@stage
def annotate_import(landmarks, mesh_path, output, max_distance, units, left_right):
    """Import a landmark file (.pp, .csv, .json, .fcsv) onto MESH as canonical JSON.

    The nine landmarks are put in the paper's order, checked (units: the face must measure
    35–200 mm; left/right: the observer's), snapped onto the surface, and each gets its
    triangle, barycentric coordinates and texture coordinate.
    """
    from facecli.errors import LandmarkError
    from facecli.formats.landmarks import read_landmarks, write_landmarks_json
    from facecli.provenance import record
    from facecli.stages import annotate as an

    points = read_landmarks(landmarks)
    mesh = _read_scan(mesh_path, no_texture=True)
    mesh_prov = _provenance_of_mesh(mesh)
    if units is None:
        units = ((mesh_prov or {}).get("stages", {}).get("clean", {}) or {}).get("units", "mm")
        units = units if units in an.UNITS else "mm"
    points = points * an.UNITS[units]
    try:
        an.check_units(points, units)
        if left_right == "swap":
            points = an.swap_left_right(points)
        if left_right != "ignore":
            an.check_left_right(points, mesh.vertices)
        snapped = an.snap_landmarks(points, mesh, max_distance)
    except LandmarkError as e:
        raise LandmarkError(f"{landmarks}: {e}") from None
    prov = record("annotate-import", {"max_distance": max_distance, "units": units,
                                      "left_right": left_right}, [landmarks, mesh_path],
                  [mesh_prov])
    write_landmarks_json(output, snapped["points"], triangle=snapped["triangle"],
                         barycentric=snapped["barycentric"], uv=snapped["uv"], provenance=prov)
    d = snapped["distance"]
    return f"annotate-import: {landmarks.name}: 9 landmarks, snapped by mean {d.mean():.2f} mm, max {d.max():.2f} mm"


# ------------------------------------------------------------------------------------ register

@main.command()
@click.argument("template", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("template_landmarks", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("scan", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("scan_landmarks", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Registered PLY in template topology, in SCAN's frame.")
@click.option("--refine", default=0, show_default=True, type=click.IntRange(0, 500),
              help="Iterations of a regularized non-rigid ICP between the TPS warp and the "
                   "closest-point step (0: the paper's method). About 20 reduce the error by "
                   "~15-20 % on simulated scans, at ~0.1 s each.")
@stage
def register(template, template_landmarks, scan, scan_landmarks, output, refine):
    """Register TEMPLATE onto SCAN: TPS warp through the landmarks, then closest surface points.

    The output has the template's vertices and faces, placed on the scan, with per-vertex
    properties `valid` (0 where the point fell on a border or hole rim) and `border` (1 on the
    scan's outer border).
    """
    from facecli.provenance import record
    from facecli.stages.register import register as register_scan

    tmesh = _read_scan(template, no_texture=True)
    target = _read_scan(scan, no_texture=True)
    tl, sl = _read_landmark_json(template_landmarks), _read_landmark_json(scan_landmarks)
    try:
        reg = register_scan(tmesh.vertices, tmesh.faces, tl["points"], target, sl["points"],
                            refine=refine, template_labels=_labels(tmesh))
    except ValueError as e:
        raise FaceCliError(f"{scan_landmarks}: {e}") from None
    import numpy as np

    prov = record("register", {"refine": refine}, [template, template_landmarks, scan, scan_landmarks],
                  [_provenance_of_mesh(tmesh), _provenance_of_mesh(target), tl["provenance"],
                   sl["provenance"]])
    props = {"valid": reg["valid"].astype(np.uint8), "border": reg["border"].astype(np.uint8),
             "moved": reg["moved"]}
    _write_mesh(output, _mesh_with(tmesh, reg["vertices"], props=props), prov)
    moved = reg["moved"][reg["valid"]]
    return (f"register: {scan.name}: {len(moved)} of {len(reg['valid'])} points valid, "
            + (f"refined in {refine} iterations, " if refine else "") +
            f"{int(reg['border'].sum())} on the border; the closest-point step moved them "
            f"mean {moved.mean():.2f} mm, p95 {np.percentile(moved, 95):.2f} mm")


# --------------------------------------------------------------------------------- prune, crop

@main.command()
@click.argument("registrations", nargs=-1, required=True,
                type=click.Path(dir_okay=False, path_type=Path))
@click.option("--template", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The full (cleaned) template mesh the registrations were made with.")
@click.option("--template-landmarks", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Its canonical landmark JSON.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Pruned template PLY; its landmarks go beside it as .json.")
@stage
def prune(registrations, template, template_landmarks, output):
    """Prune the template to the extent present in every scan.

    Template points that any registration put on its scan's outer border go; points over a
    hole stay (flagged per scan). The pruned template keeps the template's texture
    coordinates (the model's texture space; its texture image is copied beside it and fixes
    the texture size) and records each vertex's index in the full template as the property
    `full_index`.
    """
    import numpy as np

    from facecli.errors import LandmarkError
    from facecli.formats.landmarks import write_landmarks_json
    from facecli.formats.mesh import Mesh
    from facecli.provenance import record
    from facecli.stages.annotate import snap_landmarks
    from facecli.stages.prune import prune_template

    tmesh = _read_scan(template)
    borders, ups = [], [_provenance_of_mesh(tmesh)]
    for p in registrations:
        reg = _read_scan(p, no_texture=True)
        if len(reg.vertices) != len(tmesh.vertices) or "border" not in reg.props:
            why = ("no per-vertex 'border' property: not an output of `facecli register`"
                   if "border" not in reg.props else
                   f"{len(reg.vertices)} vertices, the template has {len(tmesh.vertices)}")
            raise InputError(f"{p}: not a registration of {template} ({why})")
        borders.append(reg.props["border"] > 0)
        ups.append(_provenance_of_mesh(reg))
    kept, faces = prune_template(tmesh.vertices, tmesh.faces, np.stack(borders))
    if tmesh.uv is None or not np.isfinite(tmesh.uv[kept]).all():
        raise InputError(f"{template}: the template needs texture coordinates on every vertex")
    pruned = Mesh(tmesh.vertices[kept], faces, tmesh.uv[kept], None,
                  {"full_index": kept.astype(np.float64)})
    tl = _read_landmark_json(template_landmarks)
    try:
        snapped = snap_landmarks(tl["points"], pruned)
    except LandmarkError as e:
        raise LandmarkError(f"{template_landmarks}: pruning cut off a landmark: {e}") from None
    prov = record("prune", {}, [template, template_landmarks, *registrations], ups)
    write_landmarks_json(output.with_suffix(".json"), snapped["points"],
                         triangle=snapped["triangle"], barycentric=snapped["barycentric"],
                         uv=snapped["uv"], provenance=prov)
    texture_name = None
    if tmesh.texture is not None:  # the template's texture defines the model's texture size
        from facecli.formats.atomic import write_bytes

        texture_name = output.stem + tmesh.texture.suffix
        write_bytes(output.with_name(texture_name), tmesh.texture.read_bytes())
    _write_mesh(output, pruned, prov, texture_name)
    return (f"prune: kept {len(kept)} of {len(tmesh.vertices)} template points "
            f"({len(faces)} faces) present in all {len(registrations)} scans")


@main.command()
@click.argument("registration", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--template", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The pruned template (from `facecli prune`).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The registration cropped to the pruned template.")
@stage
def crop(registration, template, output):
    """Crop a registration against the full template to the pruned template's vertices."""
    import numpy as np

    from facecli.provenance import record

    pruned = _read_scan(template, no_texture=True)
    reg = _read_scan(registration, no_texture=True)
    if "full_index" not in pruned.props:
        raise InputError(f"{template}: not a pruned template (no full_index property)")
    idx = pruned.props["full_index"].astype(np.int64)
    if idx.max() >= len(reg.vertices) or "valid" not in reg.props:
        raise InputError(f"{registration}: not a registration against this template's full version")
    prov = record("crop", {}, [registration, template],
                  [_provenance_of_mesh(reg), _provenance_of_mesh(pruned)])
    props = {k: reg.props[k][idx] for k in ("valid", "moved") if k in reg.props}
    out = _mesh_with(pruned, reg.vertices[idx], props=props)
    _write_mesh(output, out, prov)
    return f"crop: {registration.name}: {len(idx)} points, {int((reg.props['valid'][idx] == 0).sum())} not valid"


# ------------------------------------------------------------------------------------- texwarp

@main.command()
@click.argument("scan", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("scan_landmarks", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--template", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The pruned template (its texture coordinates define the texture space).")
@click.option("--template-landmarks", type=click.Path(dir_okay=False, path_type=Path),
              help="Its landmarks (default: the .json beside it); used by --method tps.")
@click.option("--registered", type=click.Path(dir_okay=False, path_type=Path),
              help="SCAN's registration (template topology); needed by --method dense.")
@click.option("--method", type=click.Choice(["dense", "tps"]), default="dense", show_default=True,
              help="dense: through the registration's dense correspondence; tps: the paper's "
                   "2-D thin-plate spline through the landmarks' texture coordinates.")
@click.option("--size", help="Texture size WxH (default: the template's texture image size).")
@click.option("--max-texels", default=16384, show_default=True, type=click.IntRange(1, None),
              help="Refuse texture images with a longer side.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Warped texture: EXR (float, linear RGB, alpha = mask); a PNG preview beside it.")
@stage
def texwarp(scan, scan_landmarks, template, template_landmarks, registered, method, size,
            max_texels, output):
    """Warp the texture of (cleaned) SCAN into the template's texture space.

    Texels the scan cannot supply (holes, missing texture coordinates, surface hidden in the
    scan's own texture image, samples that would blend in the image's background) get alpha 0.
    """
    import numpy as np

    from facecli.formats.images import linear_to_srgb, read_image, write_image
    from facecli.provenance import EXR_PROVENANCE, record, to_json
    from facecli.stages import texwarp as tw

    tmesh = _read_scan(template)
    smesh = _read_scan(scan)
    if smesh.texture is None or smesh.uv is None:
        raise InputError(f"{scan}: has no texture to warp")
    if tmesh.uv is None:
        raise InputError(f"{template}: the template has no texture coordinates")
    width, height = _texture_size(size, tmesh, max_texels)
    image = read_image(smesh.texture, max_texels, linear=True, rgb=True)
    mask, ttri, tbary = tw.template_texels(tmesh.vertices, tmesh.faces, tmesh.uv, width, height)
    coverage = tw.scan_coverage(smesh, image.shape)
    inputs = [scan, scan_landmarks, template]
    if method == "dense":
        if registered is None:
            raise FaceCliError("--method dense needs --registered (the scan's registration)")
        reg = _read_scan(registered, no_texture=True)
        if len(reg.vertices) != len(tmesh.vertices):
            raise InputError(f"{registered}: {len(reg.vertices)} vertices, the template has "
                             f"{len(tmesh.vertices)}")
        valid = reg.props.get("valid", np.ones(len(reg.vertices))) > 0
        rgb, ok, _ = tw.warp_dense(tmesh.faces, ttri, tbary, reg.vertices, valid, smesh, image,
                                   coverage)
        inputs.append(registered)
    else:
        tl = _read_landmark_json(template_landmarks or template.with_suffix(".json"))
        sl = _read_landmark_json(scan_landmarks)
        if not (np.isfinite(tl["uv"]).all() and np.isfinite(sl["uv"]).all()):
            raise InputError(f"{scan_landmarks}: a landmark has no texture coordinate")
        rgb, ok = tw.warp_tps(tw.texel_coordinates(mask), tl["uv"], sl["uv"], image, coverage)
    out = np.zeros((height, width, 4), np.float32)
    out[mask, :3] = np.where(ok[:, None], rgb, 0.0)
    out[mask, 3] = ok
    prov = record("texwarp", {"method": method, "size": [width, height]}, inputs,
                  [_provenance_of_mesh(smesh), _provenance_of_mesh(tmesh)])
    preview = np.dstack([linear_to_srgb(out[:, :, :3]), out[:, :, 3]])
    write_image(output.with_suffix(".png"), preview)
    write_image(output, out, metadata={EXR_PROVENANCE: to_json(prov)})
    return (f"texwarp: {scan.name}: {int(ok.sum())} of {int(mask.sum())} texels valid "
            f"({method}, {width}x{height})")


def _texture_size(size, template_mesh, max_texels):
    """(width, height) from a WxH option or the template's texture image."""
    if size:
        try:
            w, h = (int(x) for x in size.lower().split("x"))
        except ValueError:
            raise FaceCliError(f"--size {size!r}: want WxH, e.g. 800x400") from None
        if not (0 < w <= max_texels and 0 < h <= max_texels):
            raise FaceCliError(f"--size {size}: each side must be 1..{max_texels}")
        return w, h
    if template_mesh.texture is None:
        raise FaceCliError("the template has no texture image: give --size WxH")
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(template_mesh.texture))
    if inp is None:
        raise InputError(f"{template_mesh.texture}: unreadable image")
    spec = inp.spec()
    inp.close()
    return spec.width, spec.height


# --------------------------------------------------------------------------------------- align

@main.command()
@click.argument("registered", nargs=-1, required=True,
                type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Aligned stack (NPZ).")
@click.option("--scale/--no-scale", default=False, show_default=True,
              help="Also remove size (full Procrustes). By default size is kept.")
@click.option("--textures", "texture_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Folder of warped textures NAME.exr (from texwarp), one per registered NAME.")
@click.option("--min-coverage", default=0.5, show_default=True, type=click.FloatRange(0, 1),
              help="Keep texels valid in at least this fraction of the scans; the others leave "
                   "the model's texture mask.")
@stage
def align(registered, output, scale, texture_dir, min_coverage):
    """Align registered shapes by generalized partial Procrustes (rotation + translation) and,
    with --textures, their textures by a 1-D Procrustes (intensity and colour balance removed).

    Points and texels flagged not valid are missing data: they carry no weight in the fits.
    """
    import numpy as np

    from facecli.formats.archive import save_npz
    from facecli.formats.images import linear_to_srgb, read_image, read_metadata
    from facecli.provenance import EXR_PROVENANCE, record, to_json
    from facecli.stages.align import align_shapes, align_textures, to_paper_layout

    if len(registered) < 2:
        raise FaceCliError("align needs at least two registered shapes")
    meshes = [_read_scan(p, no_texture=True) for p in registered]
    n = len(meshes[0].vertices)
    for p, m in zip(registered, meshes):
        if len(m.vertices) != n or not np.array_equal(m.faces, meshes[0].faces):
            raise InputError(f"{p}: not in the topology of {registered[0]} "
                             f"({len(m.vertices)} vertices, want {n})")
    shapes = np.stack([m.vertices for m in meshes])
    valid = np.stack([m.props.get("valid", np.ones(n)) > 0 for m in meshes])
    res = align_shapes(shapes, valid, scale=scale)
    inputs = list(registered)
    arrays = {
        "names": np.array([p.stem for p in registered]),
        "shapes": to_paper_layout(res["aligned"]), "valid": valid,
        "mean_shape": to_paper_layout(res["mean"][None])[0],
        "rotations": res["rotations"], "scales": res["scales"],
        "translations": res["translations"], "faces": meshes[0].faces,
        "uv": meshes[0].uv if meshes[0].uv is not None else np.zeros((n, 2)),
        "scaled": np.array(scale)}
    note, texture_records = "", []
    if texture_dir is not None:
        paths = [texture_dir / f"{p.stem}.exr" for p in registered]
        images = []
        for p in paths:
            if not p.is_file():
                raise InputError(f"{p}: no warped texture for {p.stem} (run texwarp)")
            images.append(read_image(p))
        shapes_ = {im.shape for im in images}
        if len(shapes_) > 1 or images[0].shape[2] != 4:
            raise InputError(f"{texture_dir}: the textures must all be RGBA of one size")
        stack = np.stack(images)
        texel_ok = stack[..., 3] > 0.5  # (k, H, W)
        mask = texel_ok.mean(0) >= max(min_coverage, 1e-9)
        tex = linear_to_srgb(stack[:, mask, :3])  # (k, q, 3) sRGB, as the paper's 8-bit images
        tvalid = texel_ok[:, mask]
        tres = align_textures(tex, tvalid)
        arrays.update({"textures": np.ascontiguousarray(tres["aligned"].transpose(0, 2, 1)).reshape(len(tex), -1),
                       "texture_valid": tvalid, "mean_texture": tres["mean"].T.ravel(),
                       "texture_gain": tres["gain"], "texture_offset": tres["offset"],
                       "texture_mask": mask})
        inputs += paths
        texture_records = [read_metadata(p, EXR_PROVENANCE) for p in paths]
        note = (f"; {int(mask.sum())} texels (valid in ≥ {min_coverage:.0%} of the scans), "
                f"{int((~tvalid).sum())} missing")
    prov = record("align", {"scale": scale, "textures": texture_dir is not None,
                            "min_coverage": min_coverage}, inputs,
                  [_provenance_of_mesh(m) for m in meshes]
                  + [json.loads(r) for r in texture_records if r])
    arrays["provenance"] = np.array(to_json(prov))
    save_npz(output, "aligned", arrays)
    rms = np.sqrt(((res["aligned"] - res["mean"]) ** 2).sum(2).mean())
    return (f"align: {len(registered)} shapes of {n} points; RMS distance to the mean "
            f"{rms:.2f} mm; {int((~valid).sum())} missing points" + note)


# ----------------------------------------------------------------------------------------- pca

@main.command("pca")
@click.argument("aligned", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Model (NPZ).")
@click.option("--variance", default=0.98, show_default=True, type=click.FloatRange(0, 1, min_open=True),
              help="Keep the fewest modes explaining this fraction of the variance (each model).")
@click.option("--shape-weight", type=click.FloatRange(0, None, min_open=True),
              help="Ws = r·I of the combined model (default r = sqrt(Σλt / Σλs)).")
@click.option("--params-csv", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write every training face's parameters (bs, bt, c) as CSV "
                   "(default: OUTPUT with .csv).")
@stage
def pca_command(aligned, output, variance, shape_weight, params_csv):
    """Build the shape model, and with textures the texture and combined models, by PCA
    (SVD of the data matrix, never a dense covariance). Missing points and texels are imputed
    from the model (EM)."""
    import numpy as np

    from facecli.formats.archive import load_npz, save_npz
    from facecli.formats.atomic import write_text
    from facecli import model as fm
    from facecli.provenance import record, to_json

    data = load_npz(aligned, "aligned", ("shapes", "valid", "faces", "uv", "names"))
    k = len(data["names"])
    if k < 2:
        raise InputError(f"{aligned}: a model needs at least two faces")
    try:
        model = fm.build_shape_model(data["shapes"], ~data["valid"], variance)
        if "textures" in data:
            model.update(fm.build_texture_model(data["textures"], ~data["texture_valid"], variance))
            model.update(fm.build_combined_model(model["shape_params"], model["texture_params"],
                                                 shape_weight, variance))
            model["texture_mask"] = data["texture_mask"]
            model["texture_reference"] = data["mean_texture"]
        model["shape_reference"] = data["mean_shape"]
    except ValueError as e:
        raise FaceCliError(f"{aligned}: {e}") from None
    up = json.loads(str(data["provenance"])) if "provenance" in data else None
    prov = record("pca", {"variance": variance, "shape_weight": shape_weight}, [aligned], [up])
    model.update({"names": data["names"], "faces": data["faces"], "uv": data["uv"],
                  "scaled": data.get("scaled", np.array(False)),
                  "variance_fraction": np.array(variance), "provenance": np.array(to_json(prov))})
    csv_path = params_csv or output.with_suffix(".csv")
    write_text(csv_path, fm.parameters_csv(model))
    save_npz(output, "model", model)
    lines = []
    for part in fm.parts(model):
        v = model[f"{part}_variance"]
        lines.append(f"{part} {len(v)} modes ({100 * v.sum() / float(model[f'{part}_total_variance']):.1f} %)")
    n = data["valid"].shape[1]
    return (f"pca: {k} faces: " + ", ".join(lines) +
            f"; shape mode 1: {np.sqrt(model['shape_variance'][0] / n):.2f} mm RMS per point at 1 s.d.")


# ----------------------------------------------------------------------------------------- synth

@main.command()
@click.argument("model_path", metavar="MODEL", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Synthesized PLY (with --random N: OUTPUT_001.ply, …); its texture is written "
                   "beside it as EXR (linear) and PNG (sRGB), and the PLY references the PNG.")
@click.option("--model", "part", type=click.Choice(["combined", "shape", "texture"]),
              help="Which model to sample (default: combined when present, else shape).")
@click.option("--mode", type=click.IntRange(1, None), help="Mode number (from 1).")
@click.option("--sd", type=float, help="Standard deviations along --mode (default 3).")
@click.option("--params", "values", help="Explicit parameters in standard deviations, "
              "comma-separated, mode 1 first (missing ones are 0).")
@click.option("--bs", "shape_values", help="Shape parameters in standard deviations (with --bt "
              "and/or alone: the separate models, the paper's second route).")
@click.option("--bt", "texture_values", help="Texture parameters in standard deviations.")
@click.option("--modes", "first_modes", type=click.IntRange(1, None),
              help="Write the first K modes (as many as the model has) at −SD and +SD: "
                   "OUTPUT_mode1_-3sd.ply, OUTPUT_mode1_+3sd.ply, …")
@click.option("--random", type=click.IntRange(1, None), help="Write this many random faces.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed for --random.")
@stage
def synth(model_path, output, part, mode, sd, values, shape_values, texture_values, first_modes,
          random, seed):
    """Synthesize faces from MODEL: the mean (no selection), a mode at ±k s.d., the first K
    modes at ±k s.d., explicit parameters (c, or bs and bt), or random draws."""
    import numpy as np

    from facecli import model as fm
    from facecli.provenance import record

    separate = shape_values is not None or texture_values is not None
    if sum(x is not None for x in (mode, values, first_modes, random)) + separate > 1:
        raise FaceCliError("choose one of --mode, --modes, --params, --bs/--bt and --random")
    if sd is not None and mode is None and first_modes is None:
        raise FaceCliError("--sd needs --mode or --modes")
    model = fm.load_model(model_path)
    available = fm.parts(model)
    part = part or available[0]
    if part not in available:
        raise FaceCliError(f"{model_path}: has no {part} model (has: {', '.join(available)})")
    if separate:
        bs = fm.parameters(model, "shape", values=_numbers(shape_values, "--bs"))
        shapes, textures = fm.synthesize(model, "shape", bs)
        if texture_values is not None:
            if "texture" not in available:
                raise FaceCliError(f"{model_path}: has no texture model for --bt")
            bt = fm.parameters(model, "texture", values=_numbers(texture_values, "--bt"))
            textures = fm.synthesize(model, "texture", bt)[1]
        outputs = [output]
    else:
        if first_modes is not None:
            k = 3.0 if sd is None else sd
            picks = [(m, x) for m in range(1, min(first_modes, len(model[f"{part}_variance"])) + 1)
                     for x in (-k, k)]
            b = np.concatenate([fm.parameters(model, part, mode=m, sd=x) for m, x in picks])
            outputs = [output.with_name(f"{output.stem}_mode{m}_{x:+g}sd{output.suffix}")
                       for m, x in picks]
        else:
            b = fm.parameters(model, part, mode=mode, sd=sd, values=_numbers(values, "--params"),
                              random=random, seed=seed)
            outputs = [output] if random is None else [
                output.with_name(f"{output.stem}_{i + 1:03d}{output.suffix}") for i in range(random)]
        shapes, textures = fm.synthesize(model, part, b)
    options = {"model": part, "mode": mode, "sd": sd, "params": values, "bs": shape_values,
               "bt": texture_values, "modes": first_modes, "random": random, "seed": seed}
    up = json.loads(str(model["provenance"])) if "provenance" in model else None
    prov = record("synth", options, [model_path], [up])
    _write_faces(model, outputs, shapes, textures, prov)
    return f"synth: wrote {len(outputs)} face(s) from the {part} model, e.g. {outputs[0]}"


def _numbers(text, option):
    """Comma-separated numbers of an option, or None."""
    if text is None:
        return None
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise FaceCliError(f"{option} {text!r}: want comma-separated numbers") from None


def _write_faces(model, outputs, shapes, textures, prov):
    """Write synthesized faces: PLY (template topology and texture coordinates) and, with a
    texture model, each face's texture as EXR (linear) and PNG (sRGB) beside it."""
    from facecli import model as fm
    from facecli.formats.images import srgb_to_linear, write_image
    from facecli.formats.mesh import Mesh
    from facecli.stages.align import from_paper_layout

    points = from_paper_layout(shapes)
    images = fm.texture_image(model, textures) if textures is not None else [None] * len(points)
    for path, pts, img in zip(outputs, points, images):
        name = None
        if img is not None:
            linear = img.copy()
            linear[..., :3] = srgb_to_linear(img[..., :3])
            write_image(path.with_suffix(".exr"), linear)
            write_image(path.with_suffix(".png"), img)
            name = path.with_suffix(".png").name
        _write_mesh(path, Mesh(pts, model["faces"], model["uv"]), prov, name)


# ------------------------------------------------------------------------------------- project

@main.command()
@click.argument("model_path", metavar="MODEL", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("registered", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("texture", required=False, type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write the reconstruction (PLY + texture) here.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the parameters and distances as JSON here (default: stdout).")
@stage
def project(model_path, registered, texture, output, json_path):
    """Project a registered face (template topology, any pose) and its warped TEXTURE (EXR from
    texwarp) into MODEL: its parameters bs, bt, c and Mahalanobis distance."""
    import numpy as np

    from facecli import model as fm
    from facecli.formats.atomic import write_text
    from facecli.formats.images import linear_to_srgb, read_image
    from facecli.provenance import record

    model = fm.load_model(model_path)
    reg = _read_scan(registered, no_texture=True)
    n = len(model["uv"])
    if len(reg.vertices) != n:
        raise InputError(f"{registered}: {len(reg.vertices)} vertices, the model has {n}")
    valid = reg.props.get("valid", np.ones(n)) > 0
    tex = tvalid = None
    if texture is not None:
        if "texture_mask" not in model:
            raise FaceCliError(f"{model_path}: has no texture model")
        img = read_image(texture)
        mask = model["texture_mask"].astype(bool)
        if img.shape[:2] != mask.shape or img.shape[2] != 4:
            raise InputError(f"{texture}: want an RGBA image of {mask.shape[1]}x{mask.shape[0]}")
        tex = linear_to_srgb(img[mask][:, :3])
        tvalid = img[mask][:, 3] > 0.5
    res = fm.project(model, reg.vertices, valid, tex, tvalid)
    doc = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in res.items()
           if k not in ("shape", "texture")}
    text = json.dumps(doc, indent=1) + "\n"
    if json_path:
        write_text(json_path, text)
    else:
        click.echo(text, nl=False)
    if output is not None:
        prov = record("project", {}, [model_path, registered] + ([texture] if texture else []),
                      [json.loads(str(model["provenance"])) if "provenance" in model else None])
        textures = res["texture"][None] if res["texture"] is not None else None
        _write_faces(model, [output], res["shape"][None], textures, prov)
    return f"project: {registered.name}: Mahalanobis distance {res['mahalanobis']:.2f}"


# ---------------------------------------------------------------------------------- check-data

@main.command("check-data")
@click.argument("data", type=click.Path(file_okay=False, path_type=Path))
@click.option("--template", default="",
              help="The template NAME (default: DATA/template.txt, else the first scan by name).")
@stage
def check_data(data, template):
    """Check dataset folder DATA before a build: every scan (scans/NAME.ply or .obj, not both)
    has one landmark file (landmarks/NAME.pp, .csv, .json or .fcsv) and vice versa, and the
    template is one of the scans. The Makefile's check-data target runs it."""
    from facecli.formats.dataset import check_dataset

    found = check_dataset(data, template or None)
    return (f"check-data: {data}: {len(found['names'])} scans with landmarks, "
            f"template {found['template']}")


# ------------------------------------------------------------------------------------ simulate

@main.command()
@click.argument("folder", type=click.Path(file_okay=False, path_type=Path))
@click.option("-n", "--scans", default=15, show_default=True, type=click.IntRange(2, 1000),
              help="Number of scans.")
@click.option("--seed", default=2003, show_default=True, type=int, help="Random seed.")
@click.option("--vertices", default=30000, show_default=True, type=click.IntRange(1000, None),
              help="Approximate vertices per scan.")
@click.option("--texture-size", default="800x400", show_default=True,
              help="Texture map size WxH.")
@stage
def simulate(folder, scans, seed, vertices, texture_size):
    """Write a dataset FOLDER of simulated textured face scans with ground truth."""
    from facecli.simulate import simulate_dataset

    try:
        w, h = (int(x) for x in texture_size.lower().split("x"))
    except ValueError:
        raise FaceCliError(f"--texture-size {texture_size!r}: want WxH, e.g. 800x400") from None
    names = simulate_dataset(folder, n_scans=scans, seed=seed, n_vertices=vertices, tex_size=(w, h))
    return f"simulate: wrote {len(names)} scans to {folder}"


from facecli.cli_evaluate import evaluate  # noqa: E402  (commands of their own modules)
from facecli.cli_view import render, view  # noqa: E402

main.add_command(render)
main.add_command(view)
main.add_command(evaluate)
