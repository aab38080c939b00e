"""Commands that use a model or prepare data: synth, project, check-data, simulate."""

import click

from facecli.cli import options as opt
from facecli.cli.files import model_record, read_scan, write_faces
from facecli.cli.runner import stage, warn
from facecli.errors import FaceCliError, InputError

SD = opt.Finite(-opt.MAX_SD, opt.MAX_SD)
PARAMS = opt.Numbers(limit=opt.MAX_SD)


@click.command()
@click.argument("model_path", metavar="MODEL", type=opt.PathArg)
@opt.output("Synthesized PLY (with --random N: OUTPUT_001.ply, …); its texture is written "
            "beside it as EXR (linear) and PNG (sRGB), and the PLY references the PNG.")
@opt.model_part("Which model to sample (default: combined when present, else shape).")
@click.option("--mode", type=click.IntRange(1, None), help="Mode number (from 1).")
@click.option("--sd", type=SD, help="Standard deviations along --mode (default 3).")
@click.option("--params", "values", type=PARAMS, help="Explicit parameters in standard "
              "deviations, comma-separated, mode 1 first (missing ones are 0).")
@click.option("--bs", "shape_values", type=PARAMS, help="Shape parameters in standard "
              "deviations (with --bt and/or alone: the separate models, the paper's second route).")
@click.option("--bt", "texture_values", type=PARAMS, help="Texture parameters in standard deviations.")
@click.option("--modes", "first_modes", type=click.IntRange(1, None),
              help="Write the first K modes (as many as the model has) at −SD and +SD: "
                   "OUTPUT_mode1_-3sd.ply, OUTPUT_mode1_+3sd.ply, …")
@click.option("--random", type=click.IntRange(1, None), help="Write this many random faces.")
@click.option("--seed", default=0, show_default=True, type=opt.SEED, help="Seed for --random.")
@stage
def synth(model_path, output, part, mode, sd, values, shape_values, texture_values, first_modes,
          random, seed):
    """Synthesize faces from MODEL: the mean (no selection), a mode at ±k s.d., the first K
    modes at ±k s.d., explicit parameters (c, or bs and bt), or random draws."""
    import numpy as np

    from facecli.model import AppearanceModel
    from facecli.provenance import record

    separate = shape_values is not None or texture_values is not None
    if sum(x is not None for x in (mode, values, first_modes, random)) + separate > 1:
        raise FaceCliError("choose one of --mode, --modes, --params, --bs/--bt and --random")
    if sd is not None and mode is None and first_modes is None:
        raise FaceCliError("--sd needs --mode or --modes")
    model = AppearanceModel.load(model_path, lazy=True)  # bases read by runs: bounded memory
    part = part or model.parts()[0]
    if part not in model.parts():
        raise FaceCliError(f"{model_path}: has no {part} model (has: {', '.join(model.parts())})")
    if texture_values is not None and model.texture is None:
        raise FaceCliError(f"{model_path}: has no texture model for --bt")
    outputs = [output]
    if separate:
        shapes, textures = model.synthesize("shape", _pick(model, "shape", "--bs", values=shape_values))
        if texture_values is not None:
            textures = model.synthesize("texture", _pick(model, "texture", "--bt",
                                                         values=texture_values))[1]
    else:
        if first_modes is not None:
            k = 3.0 if sd is None else sd
            picks = [(m, x) for m in range(1, min(first_modes, model.part(part).n_modes) + 1)
                     for x in (-k, k)]
            b = np.concatenate([_pick(model, part, "--mode", mode=m, sd=x) for m, x in picks])
            outputs = [output.with_name(f"{output.stem}_mode{m}_{x:+g}sd{output.suffix}")
                       for m, x in picks]
        elif random is not None:
            b = model.part(part).sample(random, seed)
            outputs = [output.with_name(f"{output.stem}_{i + 1:03d}{output.suffix}")
                       for i in range(random)]
        else:
            b = _pick(model, part, "--params" if values is not None else "--mode", mode=mode,
                      sd=sd, values=values)
        shapes, textures = model.synthesize(part, b)
    options = {"model": part, "mode": mode, "sd": sd, "params": _text(values),
               "bs": _text(shape_values), "bt": _text(texture_values), "modes": first_modes,
               "random": random, "seed": seed}
    prov = record("synth", options, [model_path], [model_record(model)])
    write_faces(model, outputs, shapes, textures, prov)
    return f"synth: wrote {len(outputs)} face(s) from the {part} model, e.g. {outputs[0]}"


def _pick(model, part, option, **kw):
    """PCAModel.parameters of `part`, its errors named by the option that asked."""
    try:
        return model.part(part).parameters(**kw)
    except ValueError as e:
        if kw.get("mode") is not None:
            raise FaceCliError(f"{option} {kw['mode']}: the {part} model {e}") from None
        raise FaceCliError(f"{len(kw['values'])} parameters given, the {part} model {e}") from None


def _text(values):
    """How a parameter list is recorded in provenance: as the user typed it, e.g. '1,-2'."""
    return None if values is None else ",".join(f"{v:g}" for v in values)


@click.command()
@click.argument("model_path", metavar="MODEL", type=opt.PathArg)
@click.argument("registered", type=opt.PathArg)
@click.argument("texture", required=False, type=opt.PathArg)
@click.option("-o", "--output", type=opt.OutputArg,
              help="Also write the reconstruction (PLY + texture) here.")
@click.option("--json", "json_path", type=opt.OutputArg,
              help="Write the parameters and distances as JSON here (default: stdout).")
@stage
def project(model_path, registered, texture, output, json_path):
    """Project a registered face (template topology, any pose) and its warped TEXTURE (EXR from
    texwarp) into MODEL: its parameters bs, bt, c in standard deviations (what `synth --bs`,
    `--bt` and `--params` take) and its Mahalanobis distance."""
    import json

    import numpy as np

    from facecli.formats.atomic import write_text
    from facecli.formats.images import linear_to_srgb, read_image
    from facecli.model import AppearanceModel
    from facecli.provenance import record

    model = AppearanceModel.load(model_path)
    reg = read_scan(registered, no_texture=True)
    n = model.n_points
    if len(reg.vertices) != n:
        raise InputError(f"{registered}: {len(reg.vertices)} vertices, the model has {n}")
    valid = reg.props.get("valid", np.ones(n)) > 0
    tex = tvalid = None
    if texture is not None:
        if model.texture is None:
            raise FaceCliError(f"{model_path}: has no texture model")
        if texture.suffix.lower() != ".exr":
            raise InputError(f"{texture}: want texwarp's linear EXR (NAME.exr), not its "
                             f"{texture.suffix or 'extension-less'} preview")
        img = read_image(texture)
        mask = model.texture_mask
        if img.shape[:2] != mask.shape or img.shape[2] != 4:
            raise InputError(f"{texture}: want an RGBA image of {mask.shape[1]}x{mask.shape[0]}")
        tex = linear_to_srgb(img[mask][:, :3])
        tvalid = img[mask][:, 3] > 0.5
    res = model.project(reg.vertices, valid, tex, tvalid)
    doc = {"units": "sd", "mahalanobis": res["mahalanobis"],
           "rms_shape_mm": res["rms_shape_mm"]}
    for key, part in (("bs", "shape"), ("bt", "texture"), ("c", "combined")):
        # in standard deviations, as synth --bs/--bt/--params take them; a mode of variance 0
        # (the training faces do not vary along it) has no s.d. to count in: null
        if res[key] is not None:
            sd = model.part(part).sd
            doc[key] = [None if s == 0 else float(v / s) for v, s in zip(res[key], sd)]
        else:
            doc[key] = None
    doc.update({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in res.items()
                if k in ("rotation", "scale", "translation", "texture_gain", "texture_offset")})
    try:
        text = json.dumps(doc, indent=1, allow_nan=False) + "\n"
    except ValueError:  # inf or NaN: JSON has neither
        raise InputError(f"{model_path}: the projection of {registered} is not finite (an "
                         "edited or broken model; rebuild it with facecli pca)") from None
    if json_path:
        write_text(json_path, text)
    else:
        click.echo(text, nl=False)
    if output is not None:
        prov = record("project", {}, [model_path, registered] + ([texture] if texture else []),
                      [model_record(model)])
        textures = res["texture"][None] if res["texture"] is not None else None
        write_faces(model, [output], res["shape"][None], textures, prov)
    return f"project: {registered.name}: Mahalanobis distance {res['mahalanobis']:.2f}"


def _warn_future(scans):
    """Warn about scans dated in the future; the colour file is dated like the newest."""
    import time

    from facecli.provenance import note_inputs

    now = time.time()
    future = sorted(p for p in scans if p.stat().st_mtime > now + 1)
    if future:
        warn(f"check-data: warning: {future[0]}{f' and {len(future) - 1} more' if len(future) > 1 else ''}"
             f" dated in the future: their outputs are dated alike (make compares times)")
    note_inputs(scans)


@click.command("check-data")
@click.argument("data", type=opt.FolderArg)
@click.option("--template", default="",
              help="The template NAME (default: DATA/template.txt, else the first scan by name).")
@click.option("--colour", "colour_file", type=opt.PathArg,
              help="Also check that every scan carries colour (a texture image with texture "
                   "coordinates, or vertex colours) or none does, and write FILE for the "
                   "Makefile: `COLOUR := textured` or `COLOUR := shape`.")
@opt.allow_outside("Allow scan and landmark files (and template.txt) that resolve outside "
                   "DATA (symlinks out of it), and texture paths that leave a scan's folder.")
@stage
def check_data(data, template, colour_file, allow_outside):
    """Check dataset folder DATA before a build: one scan file per NAME (scans/NAME.ply, .obj,
    .wrl, .glb, .gltf or .stl), at most one landmark file per scan (landmarks/NAME.pp, .csv,
    .json, .fcsv or .mrk.json) and none without a scan, and the template is one of the scans. The Makefile's check-data target runs it. With --colour, a
    dataset that mixes scans with and without colour is an error naming those without."""
    from facecli.formats.dataset import check_dataset

    found = check_dataset(data, template or None, allow_outside)
    note = ""
    if colour_file is not None:
        from facecli.formats.atomic import write_text
        from facecli.formats.mesh import dataset_colour

        colour = dataset_colour(found["scans"], allow_outside)
        _warn_future(found["scans"].values())
        write_text(colour_file, f"COLOUR := {colour}\n")
        note = "; every scan carries colour" if colour == "textured" else "; no scan carries colour"
    k, marked = len(found["names"]), len(found["landmarks"])
    landmarks = ("each with a landmark file" if marked == k else
                 f"{marked} with a landmark file, {k - marked} to be landmarked automatically "
                 "(landmark-auto)")
    return f"check-data: {data}: {k} scans, {landmarks}, template {found['template']}" + note


@click.command()
@click.argument("folder", type=opt.FolderArg)
@click.option("-n", "--scans", default=15, show_default=True, type=click.IntRange(2, 1000),
              help="Number of scans.")
@click.option("--seed", default=2003, show_default=True, type=opt.SEED, help="Random seed.")
@click.option("--population", type=click.Choice(["default", "sfm"]), default="default",
              show_default=True,
              help="default: sample_data's kind (the simulator's parametric faces, a cylindrical "
                   "scanner, elliptical crops, .pp landmarks); sfm: Surrey Face Model faces seen "
                   "by a frontal range camera, cropped by a ball, with a frontal photograph and "
                   ".csv landmarks (docs/accuracy.md).")
@click.option("--vertices", default=None, type=click.IntRange(1000, None),
              help="Approximate vertices per scan.  [default: 30000; sfm: 22000]")
@click.option("--texture-size", default=None, type=opt.Size(16),
              help="Texture map size WxH.  [default: 800x400; sfm: 600x600]")
@click.option("--raw", is_flag=True,
              help="Every scan but the template a raw head-and-shoulders scan (hair, ears, neck, "
                   "shoulders, clothing, any pose; vertex colours, no landmark file), with each "
                   "vertex's true label and position in its gt sidecar.")
@click.option("--openings", is_flag=True,
              help="Every scan, the template's too, with holes at the eyes and the mouth (open "
                   "eye fissures and mouth slit, as some face models' meshes have them).")
@stage
def simulate(folder, scans, seed, population, vertices, texture_size, raw, openings):
    """Write a dataset FOLDER of simulated textured face scans with ground truth."""
    if raw and openings:
        raise InputError("--openings makes cropped scans, not --raw busts")
    if population == "sfm":
        if raw:
            raise InputError("--raw makes the default population's busts only, not "
                             "--population sfm's")
        from facecli.synthetic.sfm import simulate_dataset as simulate_sfm

        names = simulate_sfm(folder, n_scans=scans, seed=seed, n_vertices=vertices or 22000,
                             tex_size=texture_size or (600, 600), openings=openings)
        return f"simulate: wrote {len(names)} Surrey Face Model scans to {folder}"
    from facecli.synthetic.scans import simulate_dataset

    names = simulate_dataset(folder, n_scans=scans, seed=seed, n_vertices=vertices or 30000,
                             tex_size=texture_size or (800, 400), raw=raw, openings=openings)
    kind = f" ({len(names) - 1} raw)" if raw else ""
    return f"simulate: wrote {len(names)} scans{kind} to {folder}"
