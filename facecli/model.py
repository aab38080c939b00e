"""The statistical face model: build from an aligned stack, synthesize, project, load.

Shape vectors use the paper's layout s = (x0…xn, y0…yn, z0…zn), mm, in the Procrustes frame;
texture vectors t = (r0…rq, g0…gq, b0…bq), sRGB-encoded values in [0, 1], over the q texels of
the texture mask (row-major order of the template's texture image). See docs/formats.md.
"""

import numpy as np

from facecli.errors import FaceCliError
from facecli.formats.archive import load_npz
from facecli.stages.pca import fit_observed, pca

MODEL_KEYS = ("shape_mean", "shape_basis", "shape_variance", "faces", "uv", "names")
PARTS = ("combined", "shape", "texture")


def build_shape_model(shapes, missing_points, variance_fraction=0.98):
    """Shape PCA of aligned shapes (k, 3n) with missing points (k, n) bool.

    Returns dict of model arrays: shape_mean (3n,), shape_basis (3n, m), shape_variance (m,),
    shape_params (k, m) and shape_total_variance (mm²).
    """
    missing = np.tile(missing_points, (1, 3))  # paper layout: x block, y block, z block
    return _prefixed("shape", pca(shapes, variance_fraction, missing))


def build_texture_model(textures, missing_texels, variance_fraction=0.98):
    """Texture PCA of aligned textures (k, 3q) with missing texels (k, q) bool; keys texture_*
    as for build_shape_model (units: sRGB values in [0, 1])."""
    missing = np.tile(missing_texels, (1, 3))
    # start the imputation from each texel's mean over the scans that have it: with as many
    # modes as examples minus one the fit leaves missing texels free, so the start is the answer
    X = np.array(textures, np.float64)
    count = np.maximum((~missing).sum(0), 1)
    column_mean = np.where(missing, 0.0, X).sum(0) / count
    X[missing] = np.broadcast_to(column_mean, X.shape)[missing]
    return _prefixed("texture", pca(X, variance_fraction, missing))


def build_combined_model(shape_params, texture_params, shape_weight=None, variance_fraction=0.98):
    """Combined PCA of b = [Ws·bs; bt] with Ws = r·I.

    shape_params (k, ms) mm, texture_params (k, mt); shape_weight r defaults to
    sqrt(Σλt / Σλs) over the kept modes, which gives shape and texture equal total variance.
    Returns combined_basis (ms + mt, mc), combined_variance (mc,), combined_params (k, mc),
    combined_total_variance and shape_weight. The parameters have zero mean already.
    """
    if shape_weight is None:
        vs, vt = shape_params.var(0, ddof=1).sum(), texture_params.var(0, ddof=1).sum()
        shape_weight = float(np.sqrt(vt / vs)) if vs > 0 else 1.0
    b = np.hstack([shape_weight * shape_params, texture_params])
    p = pca(b, variance_fraction)
    out = _prefixed("combined", p)
    del out["combined_mean"]  # zero by construction
    out["shape_weight"] = np.array(shape_weight)
    return out


def _prefixed(part, p):
    return {f"{part}_mean": p["mean"], f"{part}_basis": p["basis"], f"{part}_variance": p["variance"],
            f"{part}_params": p["params"], f"{part}_total_variance": np.array(p["total_variance"])}


def load_model(path):
    """Read model.npz (see docs/formats.md); raises InputError when it is not one."""
    return load_npz(path, "model", MODEL_KEYS)


def parts(model):
    """The models a model file holds, combined first: a sublist of PARTS."""
    return [p for p in PARTS if f"{p}_variance" in model]


def parameters(model, part, *, mode=None, sd=None, values=None, random=None, seed=0):
    """Model parameter vectors for `part` ('combined', 'shape' or 'texture').

    mode/sd: mode `mode` (1-based) at `sd` standard deviations; values: explicit parameters in
    standard deviations (a sequence, shorter ones padded with zeros); random: that many draws from
    the model's Gaussian (seeded). Nothing: the mean (zeros). Returns (p, m) parameters in model
    units, one row per face.
    """
    var = model[f"{part}_variance"]
    sdev = np.sqrt(var)
    m = len(var)
    if random is not None:
        rng = np.random.default_rng(seed)
        return rng.standard_normal((random, m)) * sdev
    b = np.zeros((1, m))
    if mode is not None:
        if not 1 <= mode <= m:
            raise FaceCliError(f"--mode {mode}: the {part} model has modes 1..{m}")
        b[0, mode - 1] = (3.0 if sd is None else sd) * sdev[mode - 1]
    elif values is not None:
        values = np.asarray(values, np.float64)
        if len(values) > m:
            raise FaceCliError(f"{len(values)} parameters given, the {part} model has {m} modes")
        b[0, :len(values)] = values * sdev[:len(values)]
    return b


def split_combined(model, c):
    """Shape and texture parameters (bs (p, ms), bt (p, mt)) of combined parameters c (p, mc):
    b = Φc c, bs = Ws⁻¹ b[:ms], bt = b[ms:]."""
    b = np.atleast_2d(c) @ model["combined_basis"].T
    ms = model["shape_basis"].shape[1]
    return b[:, :ms] / float(model["shape_weight"]), b[:, ms:]


def synthesize(model, part, params):
    """Faces from `part` parameters (p, m).

    Returns (shapes (p, 3n) mm in the paper layout, textures (p, 3q) sRGB in [0, 1], or None
    when the model has no texture). A shape-model face has the mean texture, a texture-model
    face the mean shape; combined parameters drive both (s = s̄ + Φs Ws⁻¹ Φc,s c,
    t = t̄ + Φt Φc,t c).
    """
    params = np.atleast_2d(params)
    p = len(params)
    has_texture = "texture_mean" in model
    bs = np.zeros((p, model["shape_basis"].shape[1]))
    bt = np.zeros((p, model["texture_basis"].shape[1])) if has_texture else None
    if part == "shape":
        bs = params
    elif part == "texture":
        bt = params
    elif part == "combined":
        bs, bt = split_combined(model, params)
    else:
        raise ValueError(f"unknown model part {part!r}")
    shapes = model["shape_mean"] + bs @ model["shape_basis"].T
    textures = model["texture_mean"] + bt @ model["texture_basis"].T if has_texture else None
    return shapes, textures


def texture_image(model, textures):
    """Texture vectors (p, 3q) to RGBA images (p, H, W, 4), sRGB in [0, 1], alpha = the mask;
    texels outside the mask are black with alpha 0."""
    textures = np.atleast_2d(textures)
    mask = model["texture_mask"].astype(bool)
    h, w = mask.shape
    q = int(mask.sum())
    out = np.zeros((len(textures), h, w, 4), np.float32)
    rgb = np.clip(textures.reshape(len(textures), 3, q).transpose(0, 2, 1), 0.0, 1.0)
    out[:, mask, :3] = rgb
    out[:, mask, 3] = 1.0
    return out


def parameters_csv(model):
    """Every training face's parameters as CSV text: name, bs1…, bt1…, c1… (model units)."""
    cols = [(p, model[f"{p}_params"]) for p in ("shape", "texture", "combined") if f"{p}_params" in model]
    prefix = {"shape": "bs", "texture": "bt", "combined": "c"}
    head = ["name"] + [f"{prefix[p]}{j + 1}" for p, a in cols for j in range(a.shape[1])]
    rows = [",".join(head)]
    for i, name in enumerate(model["names"]):
        rows.append(",".join([str(name)] + [f"{v:.10g}" for _, a in cols for v in a[i]]))
    return "\n".join(rows) + "\n"


def project(model, vertices, valid=None, texture=None, texture_valid=None):
    """Model parameters of a new registered face.

    vertices (n, 3) in any pose (template topology), valid (n,) bool; texture (q, 3) sRGB over
    the model's texture mask with texture_valid (q,) bool, or None. The shape is aligned to the
    mean shape (rigid, scaled when the model's shapes were), the texture's gain and offset to
    the mean texture; missing points and texels are left out of the fits.
    Returns dict: bs, bt, c (parameters), mahalanobis (of c, or of bs without a texture model),
    shape (3n,) and texture (3q,) reconstructions in the input's own frame and colour balance,
    rms_shape_mm, and the pose/photometric transforms.
    """
    from facecli.geometry.procrustes import rigid_fit
    from facecli.stages.align import from_paper_layout, to_paper_layout

    n = len(vertices)
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    # align as align did: onto the Procrustes mean, photometrically onto align's mean texture
    mean_pts = from_paper_layout(model.get("shape_reference", model["shape_mean"])[None])[0]
    scaled = bool(model["scaled"]) if "scaled" in model else False
    R, s, t = rigid_fit(vertices, mean_pts, valid.astype(float), scale=scaled)
    aligned = to_paper_layout((s * vertices @ R.T + t)[None])[0]
    bs = fit_observed(model["shape_basis"], model["shape_mean"], aligned, ~np.tile(valid, 3))
    out = {"bs": bs, "bt": None, "c": None, "rotation": R, "scale": s, "translation": t}
    recon = from_paper_layout(synthesize(model, "shape", bs)[0])[0]
    out["shape"] = to_paper_layout((((recon - t) @ R) / s)[None])[0]
    out["rms_shape_mm"] = float(np.sqrt(((from_paper_layout(out["shape"][None])[0] - vertices)[valid] ** 2).sum(1).mean()))
    out["texture"] = None
    if texture is not None and "texture_mean" in model:
        q = len(texture)
        tv = np.ones(q, bool) if texture_valid is None else np.asarray(texture_valid, bool)
        mean_t = model.get("texture_reference", model["texture_mean"]).reshape(3, q).T
        gain, offset = np.ones(3), np.zeros(3)
        for c in range(3):
            A = np.c_[texture[tv, c], np.ones(int(tv.sum()))]
            (gain[c], offset[c]), *_ = np.linalg.lstsq(A, mean_t[tv, c], rcond=None)
        normalized = (texture * gain + offset).T.ravel()
        bt = fit_observed(model["texture_basis"], model["texture_mean"], normalized, ~np.tile(tv, 3))
        b = np.r_[float(model["shape_weight"]) * bs, bt]
        c = model["combined_basis"].T @ b
        out.update({"bt": bt, "c": c, "texture_gain": gain, "texture_offset": offset})
        shp, tex = synthesize(model, "combined", c)
        recon = from_paper_layout(shp)[0]
        out["shape"] = to_paper_layout((((recon - t) @ R) / s)[None])[0]
        out["texture"] = ((tex[0].reshape(3, q).T - offset) / gain).T.ravel()
        out["mahalanobis"] = float(np.sqrt((c ** 2 / model["combined_variance"]).sum()))
    else:
        out["mahalanobis"] = float(np.sqrt((bs ** 2 / model["shape_variance"]).sum()))
    return out
