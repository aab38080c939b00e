"""`facecli render` (headless PNG figures) and `facecli view` (the interactive viewer).

Thin commands in the style of facecli.cli: parse options, read files, call one function of
facecli.figures or facecli.viewer, write the result atomically. cli.py registers them with
`main.add_command`.
"""

from pathlib import Path

import click

from facecli.command import stage
from facecli.errors import FaceCliError

PARTS = ("combined", "shape", "texture")
LANDMARK_SUFFIXES = (".json", ".pp", ".csv", ".fcsv")
PathArg = click.Path(dir_okay=False, path_type=Path)


def _named(name):
    """Name a command function as its error messages should: 'facecli render modes: error: …'."""
    def deco(func):
        func.__name__ = name
        return func
    return deco


def _png(output):
    if output.suffix.lower() != ".png":
        raise FaceCliError(f"{output}: want a .png file name")


def _write(output, image):
    from facecli.formats.images import write_image

    write_image(output, image)
    return f"{output} ({image.shape[1]}×{image.shape[0]})"


def _load_model(path):
    from facecli.model import load_model

    return load_model(path)


def _default_part(model, part):
    from facecli.model import parts

    have = parts(model)
    return part or (have[0] if have else "shape")


def _warn_missing(command, model, part, path):
    from facecli.model import parts

    if part not in parts(model):
        click.echo(f"facecli {command}: warning: {path} has no {part} model; wrote an image "
                   "that says so", err=True)


def _size(text, option):
    try:
        w, h = (int(x) for x in text.lower().split("x"))
        if w < 16 or h < 16 or w > 8192 or h > 8192:
            raise ValueError
    except ValueError:
        raise FaceCliError(f"{option} {text!r}: want WxH in pixels, e.g. 1280x800") from None
    return w, h


def _short(path):
    """'registered/face01.ply': the file name with its folder's name."""
    return f"{path.parent.name}/{path.name}" if path.parent.name else path.name


def _read_mesh_and_texture(path, no_texture=False, allow_outside=False):
    from facecli.formats.images import read_image
    from facecli.formats.mesh import read_mesh

    mesh = read_mesh(path, no_texture=no_texture, allow_outside=allow_outside)
    texture = (read_image(mesh.texture, rgb=True)
               if mesh.texture is not None and mesh.uv is not None else None)
    return mesh, texture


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
@click.option("-o", "--output", required=True, type=PathArg, help="The mode sheet (PNG).")
@_model_option
@click.option("--modes", "n_modes", default=3, show_default=True, type=click.IntRange(1, 20),
              help="How many modes (rows), from mode 1.")
@click.option("--sd", default=3.0, show_default=True, type=click.FloatRange(0, 10, min_open=True),
              help="Standard deviations either side of the mean.")
@click.option("--panel", default="300x360", show_default=True,
              help="Size WxH in pixels of one view of one face.")
@stage
@_named("render modes")
def render_modes(model_path, output, part, n_modes, sd, panel):
    """Mode sheet of MODEL: each of the first modes at −SD, 0, +SD standard deviations, front
    and profile views, labelled with the mode's share of the variance (the paper's figures
    1–3)."""
    from facecli.figures import mode_sheet

    _png(output)
    pw, ph = _size(panel, "--panel")
    model = _load_model(model_path)
    part = _default_part(model, part)
    image = mode_sheet(model, part, n_modes, sd, (pw, ph), source=str(model_path))
    _warn_missing("render modes", model, part, model_path)
    return f"render modes: {part} model of {model_path} -> {_write(output, image)}"


@render.command("variance")
@click.argument("model_path", metavar="MODEL", type=PathArg)
@click.option("-o", "--output", required=True, type=PathArg, help="The plot (PNG).")
@_model_option
@stage
@_named("render variance")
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
              type=click.Path(file_okay=False, path_type=Path),
              help="Folder for modes_{combined,shape,texture}.png and variance_*.png.")
@click.option("--modes", "n_modes", default=3, show_default=True, type=click.IntRange(1, 20),
              help="Modes per sheet.")
@click.option("--sd", default=3.0, show_default=True, type=click.FloatRange(0, 10, min_open=True),
              help="Standard deviations either side of the mean.")
@stage
@_named("render figures")
def render_figures(model_path, folder, n_modes, sd):
    """All the model's figures in one go: a mode sheet and a variance plot for each of the
    combined, shape and texture models (an image saying so for a model the file lacks)."""
    from facecli.figures import mode_sheet, variance_plot
    from facecli.formats.images import write_image
    from facecli.model import parts

    model = _load_model(model_path)
    for part in PARTS:
        write_image(folder / f"modes_{part}.png",
                    mode_sheet(model, part, n_modes, sd, source=str(model_path)))
        write_image(folder / f"variance_{part}.png",
                    variance_plot(model, part, source=str(model_path)))
    missing = [p for p in PARTS if p not in parts(model)]
    if missing:
        click.echo(f"facecli render figures: warning: {model_path} has no {' or '.join(missing)} "
                   "model; those figures say so", err=True)
    return f"render figures: {model_path} -> {folder}/modes_*.png, variance_*.png (6 images)"


@render.command("mesh")
@click.argument("mesh_path", metavar="MESH", type=PathArg)
@click.option("-o", "--output", required=True, type=PathArg, help="The image (PNG).")
@click.option("--landmarks", type=PathArg,
              help="Landmarks to draw (.json, .pp, .csv or .fcsv), numbered in facecli's order.")
@click.option("--no-texture", is_flag=True, help="Draw the shape only, in a neutral colour.")
@click.option("--allow-outside", is_flag=True,
              help="Allow texture paths that leave the mesh's folder.")
@stage
@_named("render mesh")
def render_mesh(mesh_path, output, landmarks, no_texture, allow_outside):
    """Front and profile views of MESH (a scan, registration or synthesized face) with its
    texture, optionally with its landmarks."""
    from facecli.figures import mesh_figure
    from facecli.formats.landmarks import read_landmarks

    _png(output)
    mesh, texture = _read_mesh_and_texture(mesh_path, no_texture, allow_outside)
    points = read_landmarks(landmarks) if landmarks is not None else None
    image = mesh_figure(mesh.vertices, mesh.faces, mesh.uv, texture, points, title=mesh_path.name)
    return f"render mesh: {mesh_path} -> {_write(output, image)}"


@render.command("registration")
@click.argument("registered", type=PathArg)
@click.argument("scan", type=PathArg)
@click.option("-o", "--output", required=True, type=PathArg, help="The image (PNG).")
@click.option("--max-distance", type=click.FloatRange(0, None, min_open=True),
              help="Top of the colour scale in mm (default: the 99th percentile, at least 0.5).")
@click.option("--allow-outside", is_flag=True,
              help="Allow texture paths that leave the scan's folder.")
@stage
@_named("render registration")
def render_registration(registered, scan, output, max_distance, allow_outside):
    """Registration check: REGISTERED (a registration, in SCAN's frame) over SCAN, coloured by
    the point-to-surface distance between them; points flagged not valid in blue."""
    from facecli.figures import registration_figure
    from facecli.formats.mesh import read_mesh

    _png(output)
    reg = read_mesh(registered, no_texture=True)
    mesh, texture = _read_mesh_and_texture(scan, allow_outside=allow_outside)
    valid = reg.props["valid"] > 0 if "valid" in reg.props else None
    image, st = registration_figure(reg.vertices, reg.faces, mesh.vertices, mesh.faces, mesh.uv,
                                    texture, valid, max_distance,
                                    title=f"registration check: {_short(registered)} on "
                                          f"{_short(scan)}")
    return (f"render registration: {_short(registered)} on {_short(scan)}: distance mean "
            f"{st['mean']:.2f} mm, p95 {st['p95']:.2f} mm, max {st['max']:.2f} mm, "
            f"{st['invalid']} not valid -> {_write(output, image)}")


# ----------------------------------------------------------------------------------- view

def _parse_settings(settings, default_part):
    out = []
    for s in settings:
        try:
            left, sd = s.split("=")
            part, _, mode = left.rpartition(":")
            out.append((part or default_part, int(mode), float(sd)))
        except ValueError:
            raise FaceCliError(f"--set {s!r}: want [PART:]MODE=SD, e.g. shape:1=2.5") from None
        if out[-1][0] not in PARTS:
            raise FaceCliError(f"--set {s!r}: unknown model {out[-1][0]!r} (want one of "
                               f"{', '.join(PARTS)})")
    return out


@click.command("view")
@click.argument("paths", nargs=-1, required=True, type=PathArg)
@click.option("--model", "part", type=click.Choice(PARTS),
              help="The model to show first (default: combined when present, else shape).")
@click.option("--set", "settings", multiple=True, metavar="[PART:]MODE=SD",
              help="Start with mode MODE of PART (default: the shown model) at SD s.d.; "
                   "repeatable.")
@click.option("--size", default="1280x800", show_default=True, help="Window size WxH in pixels.")
@click.option("--screenshot", type=PathArg,
              help="Draw one frame into this PNG and exit, without a window (works with no "
                   "display).")
@click.option("--save-dir", default=".", show_default=True,
              type=click.Path(file_okay=False, path_type=Path),
              help="Where the Save PLY and Screenshot buttons write (face_001.ply, "
                   "screenshot_001.png, …).")
@click.option("--apart", is_flag=True,
              help="Meshes side by side instead of where they are (a scan and its registration "
                   "coincide).")
@click.option("--allow-outside", is_flag=True,
              help="Allow texture paths that leave a mesh's folder.")
@stage
def view(paths, part, settings, size, screenshot, save_dir, apart, allow_outside):
    """Interactive 3-D viewer of a MODEL.npz, or of meshes: `facecli view MESH [LANDMARKS] …`.

    A model: rotate (left drag), zoom (scroll), pan (right drag); a slider per mode of the
    combined, shape and texture models; Reset, Random face, Save PLY, Screenshot. Meshes (PLY or
    OBJ, with their textures) are shown together; a landmark file (.json, .pp, .csv, .fcsv)
    after a mesh is drawn on it. Needs a display (or xvfb-run) unless --screenshot is given.
    """
    import os

    from facecli.viewer import MeshViewer, ModelState, ModelViewer, ViewerError

    if screenshot is not None:
        _png(screenshot)
    elif not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ViewerError("no display to open the viewer on (set DISPLAY, or run under "
                          "xvfb-run; --screenshot works without one)")
    w, h = _size(size, "--size")
    models = [p for p in paths if p.suffix.lower() == ".npz"]
    if models and apart:
        raise FaceCliError("--apart is for meshes")
    if models:
        if len(paths) > 1:
            raise FaceCliError(f"{models[0]}: show a model on its own (got {len(paths)} files)")
        try:
            state = ModelState(_load_model(models[0]), part)
            for p, mode, sd in _parse_settings(settings, state.part):
                state.set_mode_value(p, mode, sd)
            if part is not None:
                state.set_part(part)
        except FaceCliError as e:
            if str(models[0]) in str(e):
                raise
            raise type(e)(f"{models[0]}: {e}") from None
        viewer = ModelViewer(None, size=(w, h), save_dir=save_dir, name=models[0].name,
                             state=state)
        what = f"{models[0]}: {state.describe()}"
    else:
        if settings or part:
            raise FaceCliError("--set and --model are for a model file (.npz)")
        items = _read_meshes(paths, allow_outside)
        viewer = MeshViewer(items, size=(w, h), apart=apart)
        what = f"{len(items)} mesh(es)"
    if screenshot is not None:
        img = viewer.screenshot(screenshot)
        return f"view: {what} -> {screenshot} ({img.shape[1]}×{img.shape[0]})"
    viewer.show()
    return f"view: {what}"


def _read_meshes(paths, allow_outside):
    from facecli.formats.landmarks import read_landmarks

    items = []
    for p in paths:
        if p.suffix.lower() in LANDMARK_SUFFIXES:
            if not items:
                raise FaceCliError(f"{p}: a landmark file goes after the mesh it belongs to")
            name, mesh, tex, lm = items[-1]
            if lm is not None:
                raise FaceCliError(f"{p}: {name} has landmarks already")
            items[-1] = (name, mesh, tex, read_landmarks(p))
        else:
            mesh, tex = _read_mesh_and_texture(p, allow_outside=allow_outside)
            name = str(p)
            items.append((name, mesh, tex, None))
    return items
