"""`facecli fit`: an unseen scan registered with the model as the prior, its shape posterior,
texture and scores (facecli.fit)."""

import click

from facecli.cli import options as opt
from facecli.cli.files import model_record, read_scan, write_mesh
from facecli.cli.runner import stage, warn
from facecli.errors import FaceCliError, InputError, LandmarkError


@click.command()
@click.argument("model_path", metavar="MODEL", type=opt.PathArg)
@click.argument("scan", type=opt.PathArg)
@click.option("-o", "--output", "out_dir", required=True, type=opt.FolderArg, metavar="DIR",
              help="The folder to write registered.ply, scores.json, texture.exr (when SCAN "
                   "has colour and MODEL a texture part) and fit.png into (created if needed).")
@click.option("--landmarks", "landmarks_path", type=opt.PathArg,
              help="SCAN's nine landmarks (any landmark file facecli reads, in SCAN's frame): "
                   "the rigid start and observations of the posterior, instead of the "
                   "landmark-free pose search; needs a model with its template's landmarks.")
@opt.noise("Noise of a registered point in the posterior (mm, s.d. per coordinate).")
@opt.landmark_noise("Placement error of --landmarks (mm, s.d. per coordinate).")
@opt.allow_outside()
@opt.max_vertices()
@opt.max_texels()
@stage
def fit(model_path, scan, out_dir, landmarks_path, noise, landmark_noise, allow_outside,
        max_vertices, max_texels):
    """Fit MODEL to an unseen SCAN (cropped to the face, or a raw head-and-shoulders scan;
    any pose; PLY, OBJ, VRML, glTF or STL, in mm; no landmark file needed): the scan is cleaned
    as `clean` does, a raw one segmented as `segment` does (the model's mean face as the
    template) and cut to its face and the skin beside it, the model's
    mean face placed on it without landmarks (or through --landmarks), registered with the
    model's modes as the prior and a non-rigid ICP for what they leave out, and completed by
    the shape posterior (docs/using-the-model.md).

    Writes DIR/registered.ply (the model's template vertices and faces in SCAN's frame, uchar
    `valid`, double `sd` mm), DIR/scores.json (per-mode scores in s.d., the Mahalanobis
    distance and its place among the training faces', the residual, an outlier flag),
    DIR/texture.exr (SCAN's colour in the model's texture space, linear RGB, alpha = mask)
    when SCAN has colour, and DIR/fit.png (scan and fit side by side, the distance as a heat
    map). A scan that is not a face, or that the model cannot be fitted to, is refused.
    """
    import json

    import numpy as np

    from facecli import fit as fitting
    from facecli.completion import landmark_rows
    from facecli.formats.atomic import write_text
    from facecli.formats.images import check_image, read_image, write_image
    from facecli.formats.mesh import Mesh
    from facecli.model import AppearanceModel
    from facecli.provenance import EXR_PROVENANCE, record, to_json
    from facecli.stages.clean import clean_scan

    model = AppearanceModel.load(model_path)
    shape = model.shape
    if shape.residual_variance is None:
        raise InputError(f"{model_path}: no shape_residual_variance (a model from before "
                         "completion): rebuild it with `facecli pca`")
    if landmarks_path is not None and model.landmark_triangle is None:
        raise InputError(f"{model_path}: no template landmarks (landmark_triangle, "
                         "landmark_barycentric) for --landmarks: rebuild it with `facecli pca "
                         "--template-landmarks OUT/template/template.json` (as make does)")
    textured = model.texture is not None
    if textured and (model.texture_mask is None or model.uv is None
                     or not np.isfinite(model.uv).all()):
        raise InputError(f"{model_path}: a texture part without its texture space "
                         "(texture_mask, uv)")
    if out_dir.exists() and not out_dir.is_dir():
        raise FaceCliError(f"{out_dir}: exists and is not a folder")
    lm = None
    if landmarks_path is not None:
        from facecli.formats.landmarks import read_landmarks

        lm = read_landmarks(landmarks_path)
    mesh = read_scan(scan, allow_outside=allow_outside, max_vertices=max_vertices)
    if mesh.texture is not None:
        check_image(mesh.texture, max_texels)
    try:
        cleaned, _ = clean_scan(mesh)
    except InputError as e:
        raise InputError(f"{scan}: {e}") from None
    n = model.n_points
    lm_map = None
    if lm is not None:
        lm_map = landmark_rows(model.faces, model.landmark_triangle, model.landmark_barycentric, n)
    try:
        res = fitting.fit_scan(model, cleaned, lm, lm_map, noise, landmark_noise)
    except fitting.FitError as e:
        extent = float(np.ptp(cleaned.vertices, axis=0).max())
        units = ("" if 50.0 <= extent <= 3000.0 else
                 f" (the scan is {extent:.3g} mm across, not a face scan's size: fit reads "
                 "millimetres)")
        raise InputError(f"{scan}: cannot be fitted: {e}{units}") from None
    except ValueError as e:
        if lm is not None:
            raise LandmarkError(f"{landmarks_path}: {e}") from None
        raise InputError(f"{scan}: cannot be fitted: {e}") from None
    faces = np.asarray(model.faces, np.int64)
    # a raw scan's colour and figure come from the part that was fitted (its face and the skin
    # beside it): not the hair over the forehead, nor a bust the figure cannot frame
    seen = cleaned if res["scan_face"] is None else res["scan_face"]
    registered = Mesh(res["vertices"], faces, None,
                      props={"valid": res["valid"].astype(np.uint8), "sd": res["sd"]})
    image = None  # the scan's texture image, linear RGB
    has_colour = (seen.texture is not None and seen.uv is not None) or seen.colors is not None
    texture = texture_valid = None
    wrote = ["registered.ply", "scores.json"]
    inputs = [model_path, scan] + ([landmarks_path] if landmarks_path else [])
    prov = record("fit", {"noise": noise, "landmark_noise": landmark_noise,
                          "landmarks": landmarks_path is not None}, inputs, [model_record(model)])
    out_dir.mkdir(parents=True, exist_ok=True)
    if has_colour and textured:
        from facecli.stages.texwarp import warp_texture

        if seen.texture is not None and seen.uv is not None:
            image = read_image(seen.texture, max_texels, linear=True, rgb=True)
        H, W = model.texture_mask.shape
        TV, _ = fitting.model_face(model)
        try:
            rgba, _ = warp_texture(Mesh(TV, faces, np.asarray(model.uv, np.float64)), seen,
                                   image, (W, H), "dense", registered)
        except InputError as e:
            raise InputError(f"{scan}: {e}") from None
        texture, texture_valid = fitting.texture_vector(model, rgba)
        write_image(out_dir / "texture.exr", rgba, metadata={EXR_PROVENANCE: to_json(prov)})
        wrote.append("texture.exr")
    elif has_colour:
        warn(f"facecli fit: {model_path} has no texture part: no texture.exr, no texture "
             "scores")
    result = fitting.scores(model, res["b"], texture, texture_valid, res["residual_mm"],
                            res["expected_residual_mm"])
    result = {"scan": str(scan), "model": str(model_path), "units": "sd", **result,
              "registration": {"valid_share": res["valid_share"],
                               "region_share": res["region_share"], "start": res["pose"],
                               "segment": _segment_record(res["segment"]),
                               "scale": float(res["scale"]),
                               "rotation": np.asarray(res["rotation"]).tolist(),
                               "translation": np.asarray(res["translation"]).tolist(),
                               "sd_rms_mm": float(np.sqrt((res["sd"] ** 2).mean()))},
              "provenance": prov}
    write_mesh(out_dir / "registered.ply", registered, prov)
    write_text(out_dir / "scores.json", json.dumps(result, indent=1) + "\n")
    _figure(out_dir / "fit.png", model, registered, seen, lm, scan)
    wrote.append("fit.png")
    part = result["mahalanobis_part"]
    cut = ""
    if res["segment"] is not None:
        from facecli.stages.cut import summary

        cut = f"; segmented first: {summary(res['segment']['label'])[1]}"
    return (f"fit: {scan.name}: {int(res['valid'].sum())} of {n} points on the scan "
            f"({100 * res['valid_share']:.0f} %, start: {res['pose']}{cut}), residual "
            f"{res['residual_mm']:.2f} mm RMS; {part} Mahalanobis distance "
            f"{result['mahalanobis']:.2f} (p {result['p']:.2g}"
            + (f", above {result['training_below']} of {result['training_faces']} training faces"
               if result["training_faces"] else "")
            + f"){'; OUTLIER' if result['outlier'] else ''}; wrote {', '.join(wrote)} in "
            f"{out_dir}")


def _segment_record(segmented):
    """scores.json's registration.segment: null for a scan fitted as it came, else the counts
    of segment's labels over the scan's vertices and its template fit (mm)."""
    if segmented is None:
        return None
    from facecli.stages.cut import LABEL_NAMES, summary

    counts, _ = summary(segmented["label"])
    return {**{name: int(c) for name, c in zip(LABEL_NAMES, counts)},
            "fit_mm": float(segmented["fit"]), "coloured": bool(segmented["coloured"])}


def _figure(path, model, registered, scan_mesh, scan_landmarks, scan):
    """fit.png: the scan and the fit over it, coloured by their distance (figures'
    registration figure); a picture that says why when offscreen OpenGL is missing."""
    from facecli.figures import landmarks_on, placeholder, registration_figure
    from facecli.formats.images import read_image, write_image
    from facecli.render import RenderError

    mesh = scan_mesh.unwelded()[0]
    texture = (read_image(mesh.texture, rgb=True)
               if mesh.texture is not None and mesh.uv is not None else None)
    reg_lm = None
    if model.landmark_triangle is not None:
        reg_lm = landmarks_on(registered.vertices, registered.faces, model.landmark_triangle,
                              model.landmark_barycentric)
    try:
        image, _ = registration_figure(registered.vertices, registered.faces, mesh.vertices,
                                       mesh.faces, mesh.uv, texture,
                                       registered.props["valid"] > 0,
                                       title=f"fit: {scan.name}", scan_landmarks=scan_landmarks,
                                       reg_landmarks=reg_lm if scan_landmarks is not None
                                       else None, scan_colors=mesh.colors)
    except RenderError as e:
        warn(f"facecli fit: warning: no fit.png rendering ({e}); wrote a picture that says so")
        image = placeholder(f"fit: {scan.name}", f"not rendered: {e}")
    write_image(path, image, figure=True)
