"""`facecli complete`: the posterior face of the shape model given a partly observed face (and/or
its landmarks), with each point's predicted error (facecli.completion)."""

import click

from facecli.cli import options as opt
from facecli.cli.files import model_record, read_landmark_json, read_scan, write_mesh
from facecli.cli.runner import stage, warn
from facecli.errors import FaceCliError, InputError


@click.command()
@click.argument("model_path", metavar="MODEL", type=opt.PathArg)
@click.argument("partial", required=False, type=opt.PathArg)
@opt.output("The completed face (PLY): PARTIAL's vertices and faces in PARTIAL's frame, each "
            "vertex the posterior mean, uchar `valid` as in PARTIAL, double `sd` (mm).")
@opt.noise("Noise of the observed points (mm, s.d. per coordinate).")
@click.option("--landmarks", "landmarks_path", type=opt.PathArg,
              help="The face's nine landmarks (any landmark file facecli reads), in PARTIAL's "
                   "frame: observations too; alone (no PARTIAL), the most likely face through "
                   "them.")
@opt.landmark_noise("Placement error of the landmarks (mm, s.d. per coordinate).")
@click.option("--template-landmarks", type=opt.PathArg,
              help="The model's template landmarks (OUT/template/template.json: their triangles "
                   "and barycentric coordinates) for --landmarks; default: MODEL's own "
                   "(landmark_triangle, landmark_barycentric: `pca --template-landmarks`, as "
                   "make builds it), else template/template.json beside MODEL.")
@click.option("--texture", "with_texture", is_flag=True,
              help="Also write the texture that the completed shape predicts through the "
                   "combined model (OUTPUT.exr linear, OUTPUT.png sRGB, referenced by the PLY "
                   "with the template's texture coordinates); needs a model with texture.")
@stage
def complete(model_path, partial, output, noise, landmarks_path, landmark_noise,
             template_landmarks, with_texture):
    """Complete a partly observed face PARTIAL (the model's template topology, any rigid pose,
    per-vertex `valid` = observed; the other vertices' coordinates are never read) with MODEL's
    shape model: the posterior mean of every vertex and its `sd`, the predicted RMS of its 3-D
    error in mm (docs/using-the-model.md)."""
    import numpy as np

    from facecli.completion import complete as complete_face
    from facecli.completion import landmark_rows
    from facecli.formats.mesh import Mesh
    from facecli.model import AppearanceModel
    from facecli.provenance import record

    if partial is None and landmarks_path is None:
        raise FaceCliError("give PARTIAL, --landmarks FILE, or both")
    model = AppearanceModel.load(model_path)
    shape = model.shape
    if with_texture and model.combined is None:
        raise FaceCliError(f"{model_path}: has no texture model for --texture")
    if shape.residual_variance is None:
        raise InputError(f"{model_path}: no shape_residual_variance (a model from before "
                         "completion): rebuild it with `facecli pca`")
    n = model.n_points
    points = valid = None
    inputs = [model_path]
    if partial is not None:
        mesh = read_scan(partial, no_texture=True, unread="valid")
        if len(mesh.vertices) != n or not np.array_equal(mesh.faces, model.faces):
            raise InputError(f"{partial}: not in the model's template topology "
                             f"({len(mesh.vertices)} vertices and {len(mesh.faces)} faces, "
                             f"the model has {n} and {len(model.faces)})")
        valid = mesh.props["valid"] > 0 if "valid" in mesh.props else np.ones(n, bool)
        if "valid" not in mesh.props:
            warn(f"facecli complete: {partial}: no per-vertex `valid`: every point observed")
        points = mesh.vertices
        inputs.append(partial)
    lm = lm_map = None
    if landmarks_path is not None:
        from facecli.formats.landmarks import read_landmarks

        lm = read_landmarks(landmarks_path)
        if template_landmarks is None and model.landmark_triangle is not None:
            # the model's own (pca --template-landmarks, as make builds it)
            tpath, tri, bary = (None, np.asarray(model.landmark_triangle, np.int64),
                                model.landmark_barycentric)
        else:
            tpath = template_landmarks or model_path.parent / "template" / "template.json"
            if not tpath.is_file():
                raise InputError(f"{tpath}: no template landmarks for --landmarks (MODEL has no "
                                 "landmark_triangle and landmark_barycentric either: give "
                                 "--template-landmarks OUT/template/template.json)")
            tl = read_landmark_json(tpath)
            if tl.get("triangle") is None or tl.get("barycentric") is None:
                raise InputError(f"{tpath}: no `triangle` and `barycentric` per landmark (want "
                                 "the pruned template's landmarks, OUT/template/template.json)")
            tri, bary = np.asarray(tl["triangle"], np.int64), tl["barycentric"]
        if tri.min() < 0 or tri.max() >= len(model.faces):
            raise InputError(f"{tpath or model_path}: landmark triangles outside the model's "
                             f"{len(model.faces)} (not this model's template)")
        lm_map = landmark_rows(model.faces, tri, bary, n)
        inputs += [landmarks_path] + ([tpath] if tpath is not None else [])
    if (valid is None or not valid.any()) and lm is None:
        raise InputError(f"{partial}: no observed points (every `valid` is 0)")
    try:
        res = complete_face(shape, shape.residual_variance, points, valid, noise, lm, lm_map,
                            landmark_noise, model.scaled, shape.residual_length or 0.0)
    except ValueError as e:
        raise InputError(f"{partial or landmarks_path}: {e}") from None
    out_valid = valid if valid is not None else np.zeros(n, bool)
    prov = record("complete", {"noise": noise, "landmark_noise": landmark_noise,
                               "landmarks": landmarks_path is not None,
                               "texture": with_texture}, inputs,
                  [model_record(model)])
    texture_name = None
    if with_texture:
        from facecli.completion import conditional_texture
        from facecli.formats.images import srgb_to_linear, write_image

        img = model.texture_image(model.texture.instance(conditional_texture(model, res["b"])))[0]
        linear = img.copy()
        linear[..., :3] = srgb_to_linear(img[..., :3])
        write_image(output.with_suffix(".exr"), linear)
        write_image(output.with_suffix(".png"), img)
        texture_name = output.with_suffix(".png").name
    write_mesh(output, Mesh(res["mean"], model.faces, model.uv if with_texture else None,
                            props={"valid": out_valid.astype(np.uint8), "sd": res["sd"]}), prov,
               texture_name)
    unseen = ~out_valid
    tail = (f", unobserved sd {np.sqrt((res['sd'][unseen] ** 2).mean()):.2f} mm RMS"
            if unseen.any() else "")
    return (f"complete: {int(out_valid.sum())} observed points"
            + (" and 9 landmarks" if lm is not None else "")
            + f", observed points moved {res['moved_rms']:.2f} mm RMS" + tail
            + f"; wrote {output}" + (" and its predicted texture" if with_texture else ""))
