"""`facecli render`: headless PNG figures (mode sheets, variance plots, meshes, registration
checks). Each command reads, calls one function of facecli.figures and writes the PNG."""

import click

from facecli.cli.options import PARTS, FolderArg, OutputArg, PathArg, Size
from facecli.cli.runner import say, stage
from facecli.errors import FaceCliError
from facecli.limits import DISTANCE_SCALE_MM


def _png(output):
    if output.suffix.lower() != ".png":
        raise FaceCliError(f"{output}: want a .png file name")


def _write(output, image):
    from facecli.formats.images import write_image

    write_image(output, image, figure=True)
    return f"{output} ({image.shape[1]}×{image.shape[0]})"


def _load_model(path):
    from facecli.model import AppearanceModel

    return AppearanceModel.load(path)


def _default_part(model, part):
    return part or model.parts()[0]


def _warn_missing(command, model, part, path):
    if part not in model.parts():
        say(f"facecli {command}: warning: {path} has no {part} model; wrote an image that says so")


def _short(path):
    """'registered/face01.ply': the file name with its folder's name."""
    return f"{path.parent.name}/{path.name}" if path.parent.name else path.name


def read_mesh_and_texture(path, no_texture=False, allow_outside=False):
    """A mesh and its texture image (h, w, 3) (None when it has none or no_texture)."""
    from facecli.formats.images import read_image
    from facecli.formats.mesh import read_mesh

    mesh = read_mesh(path, no_texture=no_texture, allow_outside=allow_outside)
    mesh = mesh.unwelded()[0]  # an atlas's seams cut open: every corner keeps its uv
    texture = (read_image(mesh.texture, rgb=True)
               if mesh.texture is not None and mesh.uv is not None else None)
    return mesh, texture


def template_landmarks(path, faces, what):
    """(triangle (9,), barycentric (9, 3)) of the template's landmark JSON `path` (as prune
    writes OUT/template/template.json) on a mesh or model with triangles faces (m, 3); `what`
    names that mesh in the errors (LandmarkError naming the file)."""
    from facecli.cli.files import read_landmark_json
    from facecli.errors import LandmarkError

    lm = read_landmark_json(path)
    stages = (lm.get("provenance") or {}).get("stages") or {}
    if "triangle" not in lm or (stages and "prune" not in stages):
        raise LandmarkError(f"{path}: not the pruned template's landmarks (want "
                            "OUT/template/template.json, as prune writes it, with each "
                            "landmark's triangle and barycentric coordinates)")
    if lm["triangle"].max() >= len(faces):
        raise LandmarkError(f"{path}: not landmarks of {what}'s template (triangle "
                            f"{int(lm['triangle'].max())}; it has {len(faces)} triangles)")
    return lm["triangle"], lm["barycentric"]


_landmarks_option = click.option(
    "--landmarks", "landmarks_path", type=PathArg,
    help="The template's landmarks (OUT/template/template.json): the views are framed by them "
         "on the mean face (default: by the mean face's shape).")


# --------------------------------------------------------------------------------- render

@click.group("render")
def render():
    """Headless PNG figures: mode sheets, variance plots, meshes and registration checks.

    Drawn offscreen with OpenGL through EGL (Mesa's software renderer where there is no GPU),
    on a white background; no display is needed.
    """


_model_option = click.option(
    "--model", "part", type=click.Choice(PARTS),
    help="Which model (default: combined when the file has one, else shape). A model the file "
         "does not hold gives an image saying so, and a warning.")


@render.command("modes")
@click.argument("model_path", metavar="MODEL", type=PathArg)
@click.option("-o", "--output", required=True, type=OutputArg, help="The mode sheet (PNG).")
@_model_option
@click.option("--modes", "n_modes", default=3, show_default=True, type=click.IntRange(1, 20),
              help="How many modes (rows), from mode 1.")
@click.option("--sd", default=3.0, show_default=True, type=click.FloatRange(0, 10, min_open=True),
              help="Standard deviations either side of the mean.")
@click.option("--panel", default="300x360", show_default=True, type=Size(16, 8192),
              help="Size WxH in pixels of one view of one face.")
@_landmarks_option
@stage
def render_modes(model_path, output, part, n_modes, sd, panel, landmarks_path):
    """Mode sheet of MODEL: each of the first modes at −SD, 0, +SD standard deviations, front
    and profile views, labelled with the mode's share of the variance (the paper's figures
    1–3)."""
    from facecli.figures import mode_sheet

    _png(output)
    pw, ph = panel
    model = _load_model(model_path)
    part = _default_part(model, part)
    lm = (template_landmarks(landmarks_path, model.faces, model_path)
          if landmarks_path is not None else None)
    image = mode_sheet(model, part, n_modes, sd, (pw, ph), source=str(model_path), landmarks=lm)
    _warn_missing("render modes", model, part, model_path)
    return f"render modes: {part} model of {model_path} -> {_write(output, image)}"


@render.command("variance")
@click.argument("model_path", metavar="MODEL", type=PathArg)
@click.option("-o", "--output", required=True, type=OutputArg, help="The plot (PNG).")
@_model_option
@stage
def render_variance(model_path, output, part):
    """Variance explained by each mode of MODEL and cumulatively, in % of the total."""
    from facecli.figures import variance_plot

    _png(output)
    model = _load_model(model_path)
    part = _default_part(model, part)
    image = variance_plot(model, part, source=str(model_path))
    _warn_missing("render variance", model, part, model_path)
    return f"render variance: {part} model of {model_path} -> {_write(output, image)}"


@render.command("figures")
@click.argument("model_path", metavar="MODEL", type=PathArg)
@click.option("-o", "--output", "folder", required=True,
              type=FolderArg,
              help="Folder for modes_{combined,shape,texture}.png and variance_*.png.")
@click.option("--modes", "n_modes", default=3, show_default=True, type=click.IntRange(1, 20),
              help="Modes per sheet.")
@click.option("--sd", default=3.0, show_default=True, type=click.FloatRange(0, 10, min_open=True),
              help="Standard deviations either side of the mean.")
@_landmarks_option
@stage
def render_figures(model_path, folder, n_modes, sd, landmarks_path):
    """All the model's figures in one go: a mode sheet and a variance plot for each of the
    combined, shape and texture models (an image saying so for a model the file lacks)."""
    from facecli.figures import mode_sheet, variance_plot
    from facecli.formats.images import write_image
    model = _load_model(model_path)
    lm = (template_landmarks(landmarks_path, model.faces, model_path)
          if landmarks_path is not None else None)
    for part in PARTS:
        sheet = mode_sheet(model, part, n_modes, sd, source=str(model_path), landmarks=lm)
        write_image(folder / f"modes_{part}.png", sheet, figure=True)
        write_image(folder / f"variance_{part}.png",
                    variance_plot(model, part, source=str(model_path)), figure=True)
    missing = [p for p in PARTS if p not in model.parts()]
    if missing:
        say(f"facecli render figures: warning: {model_path} has no {' or '.join(missing)} model; "
            "those figures say so")
    return f"render figures: {model_path} -> {folder}/modes_*.png, variance_*.png (6 images)"


@render.command("mesh")
@click.argument("mesh_path", metavar="MESH", type=PathArg)
@click.option("-o", "--output", required=True, type=OutputArg, help="The image (PNG).")
@click.option("--landmarks", type=PathArg,
              help="Landmarks to draw (.json, .pp, .csv or .fcsv), numbered in facecli's order.")
@click.option("--no-texture", is_flag=True, help="Draw the shape only, in a neutral colour.")
@click.option("--labels", is_flag=True,
              help="Draw a segment's per-vertex labels (facecli segment): face pink, hair brown, "
                   "other skin green, clothing and the rest blue.")
@click.option("--allow-outside", is_flag=True,
              help="Allow texture paths that leave the mesh's folder.")
@stage
def render_mesh(mesh_path, output, landmarks, no_texture, labels, allow_outside):
    """Front and profile views of MESH (a scan, registration or synthesized face) with its
    texture, optionally with its landmarks (which then frame the views)."""
    import numpy as np

    from facecli.errors import InputError
    from facecli.figures import mesh_figure
    from facecli.formats.landmarks import read_landmarks

    _png(output)
    mesh, texture = read_mesh_and_texture(mesh_path, no_texture or labels, allow_outside)
    colors = None if no_texture else mesh.colors
    if labels:
        if "label" not in mesh.props:
            raise InputError(f"{mesh_path}: no per-vertex label (not a segment: facecli segment)")
        palette = np.array([[0.93, 0.62, 0.55], [0.35, 0.22, 0.12], [0.45, 0.75, 0.45],
                            [0.25, 0.35, 0.85]])
        colors = palette[np.clip(mesh.props["label"].astype(np.int64), 0, 3)]
    points = read_landmarks(landmarks) if landmarks is not None else None
    image = mesh_figure(mesh.vertices, mesh.faces, None if labels else mesh.uv, texture, points,
                        title=mesh_path.name, colors=colors)
    return f"render mesh: {mesh_path} -> {_write(output, image)}"


@render.command("registration")
@click.argument("registered", type=PathArg)
@click.argument("scan", type=PathArg)
@click.option("-o", "--output", required=True, type=OutputArg, help="The image (PNG).")
@click.option("--max-distance", default=DISTANCE_SCALE_MM, show_default=True,
              type=click.FloatRange(0, None, min_open=True),
              help="Top of the colour scale in mm: one fixed scale, so that the same distance "
                   "has the same colour on every scan's figure.")
@click.option("--landmarks", "landmarks_path", type=PathArg,
              help="SCAN's own landmarks (OUT/landmarks/NAME.json, or any landmark file): they "
                   "frame the views and are drawn.")
@click.option("--template-landmarks", "template_path", type=PathArg,
              help="The template's landmarks (OUT/template/template.json); with --landmarks, "
                   "the figure shows each landmark's residual: its distance from where the "
                   "registration puts the template's.")
@click.option("--allow-outside", is_flag=True,
              help="Allow texture paths that leave the scan's folder.")
@stage
def render_registration(registered, scan, output, max_distance, landmarks_path, template_path,
                        allow_outside):
    """Registration check: REGISTERED (a registration, in SCAN's frame) over SCAN, coloured by
    the point-to-surface distance between them; points flagged not valid in blue; with
    --landmarks and --template-landmarks, the nine landmark residuals."""
    import numpy as np

    from facecli.cli.files import left_out, pass_left_out
    from facecli.figures import landmarks_on, registration_figure
    from facecli.formats.landmarks import LANDMARK_NAMES, read_landmarks
    from facecli.formats.mesh import read_mesh

    _png(output)
    if template_path is not None and landmarks_path is None:
        raise click.UsageError("--template-landmarks needs --landmarks (the scan's own)")
    if (gone := left_out(registered, landmarks_path)) is not None:  # no figure of no registration
        return pass_left_out(gone, [output], "render registration")
    reg = read_mesh(registered, no_texture=True)
    mesh, texture = read_mesh_and_texture(scan, allow_outside=allow_outside)
    valid = reg.props["valid"] > 0 if "valid" in reg.props else None
    scan_lm = read_landmarks(landmarks_path) if landmarks_path is not None else None
    reg_lm = None
    if template_path is not None:
        reg_lm = landmarks_on(reg.vertices, reg.faces,
                              *template_landmarks(template_path, reg.faces, registered))
    image, st = registration_figure(reg.vertices, reg.faces, mesh.vertices, mesh.faces, mesh.uv,
                                    texture, valid, max_distance,
                                    title=f"registration check: {_short(registered)} on "
                                          f"{_short(scan)}",
                                    scan_landmarks=scan_lm, reg_landmarks=reg_lm,
                                    scan_colors=mesh.colors)
    lms = ""
    if "residuals" in st:
        worst = int(np.argmax(st["residuals"]))
        lms = (f"; landmark residuals mean {st['residual_mean']:.2f} mm, max "
               f"{st['residual_max']:.2f} mm ({LANDMARK_NAMES[worst]})")
    return (f"render registration: {_short(registered)} on {_short(scan)}: distance mean "
            f"{st['mean']:.2f} mm, p95 {st['p95']:.2f} mm, max {st['max']:.2f} mm, "
            f"{st['invalid']} not valid ({st['above']} beyond the colour scale's "
            f"{st['scale']:g} mm){lms} -> {_write(output, image)}")
