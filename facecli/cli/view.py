"""`facecli view`: the interactive viewer of a model or of meshes (facecli.viewer)."""

import click

from facecli.cli.options import PARTS, FolderArg, PathArg, Size
from facecli.cli.render import _load_model, _png, read_mesh_and_texture
from facecli.cli.runner import stage
from facecli.errors import FaceCliError
from facecli.formats.dataset import LANDMARK_SUFFIXES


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
@click.option("--size", default="1280x800", show_default=True, type=Size(16, 8192),
              help="Window size WxH in pixels.")
@click.option("--screenshot", type=PathArg,
              help="Draw one frame into this PNG and exit, without a window (works with no "
                   "display).")
@click.option("--save-dir", default=".", show_default=True,
              type=FolderArg,
              help="Where the Save PLY and Screenshot buttons write (face_001.ply, "
                   "screenshot_001.png, …).")
@click.option("--apart", is_flag=True,
              help="Meshes side by side instead of where they are (a scan and its registration "
                   "coincide).")
@click.option("--allow-outside", is_flag=True,
              help="Allow texture paths that leave a mesh's folder.")
@stage(atomic=False)  # the viewer saves files on request while it runs: those stay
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
    w, h = size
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
            mesh, tex = read_mesh_and_texture(p, allow_outside=allow_outside)
            name = str(p)
            items.append((name, mesh, tex, None))
    return items
