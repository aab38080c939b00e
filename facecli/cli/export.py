"""facecli export: the model in the files other tools read (statismo, Basel/BFM, PLY and OBJ)."""

from datetime import UTC, datetime

import click

from facecli.cli import options as opt
from facecli.cli.runner import stage, warn
from facecli.errors import FaceCliError, InputError

SUFFIX = {"statismo": ".h5", "bfm": ".h5", "ply": ".ply"}


@click.command()
@click.argument("model_path", metavar="MODEL", type=opt.PathArg)
@opt.output("FILE.h5 for statismo and bfm; FILE.ply for ply (the mean face, with the mode "
            "faces FILE_mode1_-3sd.ply … and the OBJ, MTL and PNG of each beside it).")
@click.option("--format", "fmt", type=click.Choice(list(SUFFIX)), default="statismo",
              show_default=True,
              help="statismo: the shape model in the statismo 0.9 layout (statismo, scalismo, "
                   "scalismo-ui); bfm: the Basel multi-model layout (shape + per-vertex colour "
                   "model); ply: textured mode faces for Blender and MeshLab.")
@opt.model_part("ply: which model's modes (default: combined when present, else shape).")
@click.option("--modes", type=click.IntRange(0, None),
              help="ply: the first K modes (default 3; 0: the mean face only).")
@click.option("--sd", type=opt.Finite(0, opt.MAX_SD, lo_open=True),
              help="ply: each mode at ±X standard deviations (default 3).")
@click.option("--units", type=click.Choice(["mm", "m"]),
              help="ply: the faces' coordinates in millimetres (the default, as facecli works) "
                   "or metres (Blender's unit: a face 0.2 m tall, not 200 m).")
@click.option("--landmarks", "landmarks_path", type=opt.PathArg,
              help="bfm: also store these landmarks of the template (OUT/template/"
                   "template.json), placed on the mean shape, as the file's landmarks.")
@stage
def export(model_path, output, fmt, part, modes, sd, units, landmarks_path):
    """Export MODEL (model.npz) for other tools: statismo and Basel (BFM) HDF5 files, or the
    mean and ±k s.d. faces as textured PLY and OBJ (see docs/formats.md, "Exports")."""
    from facecli import export as ex
    from facecli.model import AppearanceModel

    if output.suffix != SUFFIX[fmt]:  # exactly: scalismo opens only names ending in .h5
        raise FaceCliError(f"-o {output}: --format {fmt} writes a {SUFFIX[fmt]} file")
    if fmt != "ply":
        for name, value in (("--model", part), ("--modes", modes), ("--sd", sd),
                            ("--units", units)):
            if value is not None:
                raise FaceCliError(f"{name} applies to --format ply only")
    if landmarks_path is not None and fmt != "bfm":
        raise FaceCliError("--landmarks applies to --format bfm only")
    model = AppearanceModel.load(model_path)
    if fmt == "ply":
        return _faces(model, model_path, output, part, 3 if modes is None else modes,
                      3.0 if sd is None else sd, units or "mm")

    from facecli.formats.statismo import write_bfm, write_statismo

    mtime = datetime.fromtimestamp(model_path.stat().st_mtime, UTC)
    info = ex.build_info(model, mtime.strftime("%Y-%m-%dT%H:%M:%SZ"))
    if model.provenance and not info.parameters:
        warn(f"facecli export: warning: {model_path}: its provenance record is not one facecli "
             "reads (not JSON, nested too deep or too long): the file says nothing of how the "
             "model was built")
    if fmt == "bfm" and "texture" not in model.parts():
        raise FaceCliError(f"{model_path}: has no texture model: --format bfm needs one "
                           "(--format statismo exports the shape model alone)")
    try:  # numbers the file cannot hold (inf or NaN scores of an edited model): one line
        shape = ex.shape_point_model(model)
        n, k = len(shape.points), len(shape.variance)
        if fmt == "statismo":
            write_statismo(output, shape, info)
            return f"export: {output}: statismo 0.9 shape model, {n} points, {k} modes"
        colour = ex.colour_point_model(model)
        landmarks = None if landmarks_path is None else _landmarks(model, landmarks_path)
        write_bfm(output, shape, colour, info, landmarks)
    except ValueError as e:
        raise InputError(f"{model_path}: cannot be exported: {e}") from None
    return (f"export: {output}: Basel multi-model, {n} points, {k} shape and "
            f"{len(colour.variance)} colour modes" + (", 9 landmarks" if landmarks else ""))


def _landmarks(model, path):
    """{name: (3,)} of a canonical landmark JSON of the template, on the model's mean shape."""
    from facecli import export as ex
    from facecli.cli.files import read_landmark_json
    from facecli.errors import LandmarkError
    from facecli.formats.landmarks import LANDMARK_NAMES

    lm = read_landmark_json(path)
    stages = (lm.get("provenance") or {}).get("stages", {})
    if "triangle" not in lm or "prune" not in stages:  # a scan's landmarks have other triangles
        raise LandmarkError(f"{path}: not the pruned template's landmarks (want "
                            "OUT/template/template.json, as prune writes it)")
    try:
        points = ex.landmarks_on_mean(model, lm["triangle"], lm["barycentric"])
    except ValueError as e:
        raise LandmarkError(f"{path}: not landmarks of this model's template ({e})") from None
    return dict(zip(LANDMARK_NAMES, points))


def _faces(model, model_path, output, part, modes, sd, units):
    """--format ply: the mode faces as PLY + OBJ (+ MTL and PNG with a texture model), their
    coordinates in `units` ("mm" or "m")."""
    import numpy as np

    from facecli import export as ex
    from facecli.cli.files import model_record, write_mesh
    from facecli.formats.images import write_image
    from facecli.formats.mesh import UNITS_COMMENT, Mesh
    from facecli.formats.obj import write_obj
    from facecli.provenance import record
    from facecli.render import fill_outside_mask

    part = part or ex.default_part(model)
    if part not in model.parts():
        raise FaceCliError(f"{model_path}: has no {part} model (has: {', '.join(model.parts())})")
    labels, vertices, images = ex.mode_faces(model, part, modes, sd)
    if not np.isfinite(vertices).all() or (images is not None and not np.isfinite(images).all()):
        raise InputError(f"{model_path}: cannot be exported: its {part} mode faces are not "
                         "finite (an edited or broken model; rebuild it with facecli pca)")
    faces, uv = ex.topology(model)
    prov = record("export", {"format": "ply", "model": part, "modes": modes, "sd": sd,
                             "units": units}, [model_path], [model_record(model)])
    scale = 0.001 if units == "m" else 1.0
    for i, label in enumerate(labels):
        ply = output.with_name(ex.face_file_stem(output.stem, label) + ".ply")
        texture = None
        if images is not None:
            png = ply.with_suffix(".png")
            # texels outside the mask take the nearest inside colour: no black seams when
            # Blender or MeshLab filter the texture (the colour model samples it the same way)
            write_image(png, fill_outside_mask(images[i]))
            texture = png.name
        write_mesh(ply, Mesh(vertices[i] * scale, faces, uv if texture else None), prov, texture,
                   units)
        write_obj(ply.with_suffix(".obj"), vertices[i] * scale, faces, uv if texture else None,
                  texture_name=texture, comments=["facecli export", f"model {part}",
                                                  UNITS_COMMENT[units]])
    what = "mean" if len(labels) == 1 else f"mean and {len(labels) - 1} mode faces"
    return (f"export: {output.parent / output.name}: {what} of the {part} model (PLY, OBJ, "
            f"{'metres' if units == 'm' else 'mm'})")
