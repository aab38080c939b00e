"""From facecli's appearance model to what other tools read (docs/formats.md, "Exports").

- shape_point_model: the shape model as statismo stores it — vectors interleaved per point
  (x0 y0 z0 x1 …), absolute, with the mean shape as the reference mesh.
- colour_point_model: a per-vertex colour model on the same points (the Basel layout's
  `/color`): the texture model sampled at each vertex's texture coordinate, its modes made
  orthonormal again. Sampling is linear, so this is exactly the distribution of the vertex
  colours of the texture model's faces (r0 g0 b0 r1 …, sRGB-encoded values in [0, 1]).
- mode_faces: the mean and the ±k s.d. faces of the first modes (for the PLY/OBJ export).

Plain arrays in and out; no files. The functions below the accessors never look inside the
model object: only the accessors do.
"""

import json

import numpy as np

from facecli.formats.statismo import BuildInfo, PointModel
from facecli.geometry.layout import from_paper_layout
from facecli.geometry.raster import uv_to_pixel

# ------------------------------------------------------------------------------ accessors
# The only functions that know the model's type (facecli.model.AppearanceModel).


def _shape(model):
    """Shape model: mean (3n,) paper layout mm, basis (3n, k) paper layout, variance (k,) mm²,
    params (K, k) mm or None."""
    s = model.shape
    return s.mean, s.basis, s.variance, s.params


def _texture(model):
    """Texture model (mean (3q,), basis (3q, k), variance (k,), params (K, k) or None) in the
    paper layout (r block, g block, b block; sRGB in [0, 1]), or None without one."""
    t = model.texture
    return None if t is None else (t.mean, t.basis, t.variance, t.params)


def _topology(model):
    """faces (m, 3), uv (n, 2), texture_mask (H, W) bool or None, names (K,) str."""
    return model.faces, model.uv, model.texture_mask, [str(x) for x in model.names]


def _provenance(model):
    """The model's provenance record (dict), or None (also when it is damaged: not JSON, a
    JSON bomb; provenance.parse_record)."""
    from facecli.provenance import parse_record

    return parse_record(model.provenance) if model.provenance else None


def _parts(model):
    """The model parts, combined first (what `synth --model` offers)."""
    return model.parts()


def _faces_of(model, part, params):
    """facecli.model's synthesis: (shapes (p, 3n) paper layout, textures (p, 3q) or None)."""
    return model.synthesize(part, params)


def _mode_parameters(model, part, mode, sd):
    """Parameters (1, m) of mode `mode` (from 1) at `sd` s.d. (None: the mean), as synth."""
    return model.part(part).parameters(mode=mode, sd=sd)


def _n_modes(model, part):
    return model.part(part).n_modes


def _texture_images(model, textures):
    """RGBA (p, H, W, 4) sRGB images of texture vectors (p, 3q), alpha = the mask."""
    return model.texture_image(textures)


# ------------------------------------------------------------------------------- layouts

def interleaved_rows(n):
    """Row order (3n,) that takes paper-layout vectors (x0…xn, y0…yn, z0…zn) to interleaved
    ones (x0 y0 z0 x1 …): interleaved = paper[interleaved_rows(n)]."""
    return (np.arange(3)[None, :] * n + np.arange(n)[:, None]).ravel()


def shape_point_model(model):
    """The shape model as a statismo PointModel: reference = mean shape (n, 3) mm, mean (3n,)
    and basis (3n, k) interleaved, variance (k,) mm², scores (k, K) in s.d."""
    mean, basis, variance, params = _shape(model)
    faces = _topology(model)[0]
    n = len(mean) // 3
    points = from_paper_layout(mean)
    return PointModel(points=points, cells=faces, mean=points.ravel(),
                      basis=basis[interleaved_rows(n)], variance=variance,
                      scores=_scores(params, variance))


def _scores(params, variance, part="shape"):
    """statismo's scores (k, K): every training example's coefficients in s.d."""
    if params is None:
        return np.zeros((0, 0))
    return in_sd(params, variance, part).T


def in_sd(params, variance, part):
    """Coefficients (K, k) in model units as standard deviations (÷ √variance). A mode of
    variance 0 (the training faces do not vary along it) has coefficients 0: those are 0 in
    s.d. too. Raises ValueError when a coefficient cannot be put in s.d. (a mode of variance 0
    whose faces have coefficients, or a variance so small that they overflow: an edited or
    broken model, whose file would hold inf or NaN)."""
    params = np.asarray(params, np.float64)
    sd = np.sqrt(np.asarray(variance, np.float64))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        out = np.where(sd > 0, params / np.where(sd > 0, sd, 1.0), 0.0)
    bad = ~np.isfinite(out) | (np.abs(out) > F32_MAX) | ((sd == 0) & (params != 0))
    if bad.any():
        mode = int(np.flatnonzero(bad.any(axis=0))[0])
        raise ValueError(f"the training faces' coefficients of {part} mode {mode + 1} cannot be "
                         f"given in standard deviations (its variance is {variance[mode]:.3g}, "
                         f"a coefficient {params[bad[:, mode].argmax(), mode]:.3g}): an edited or "
                         "broken model; rebuild it with facecli pca")
    return out


F32_MAX = float(np.finfo(np.float32).max)  # the exports' numbers are float32


def vertex_sampling(uv, mask):
    """The linear map from masked texels to vertex colours, as a sparse (n, q) matrix.

    uv (n, 2) texture coordinates; mask (H, W) bool, the q texels of the texture vectors (in
    row-major order). Each vertex takes the bilinear interpolation of its four nearest texels
    (clamped at the image edge); a tap outside the mask takes the nearest texel inside it, as
    facecli.render.fill_outside_mask fills textures for rendering. Rows sum to 1.
    """
    import scipy.sparse
    from scipy.ndimage import distance_transform_edt

    mask = np.asarray(mask, bool)
    h, w = mask.shape
    q = int(mask.sum())
    if q == 0:
        raise ValueError("the texture mask is empty")
    column = np.full(h * w, -1, np.int64)
    column[mask.ravel()] = np.arange(q)
    _, (ii, jj) = distance_transform_edt(~mask, return_indices=True)
    nearest = column[(ii * w + jj).ravel()]  # every texel -> the column of its nearest inside
    xy = uv_to_pixel(uv, w, h) - 0.5
    x0, y0 = np.floor(xy[:, 0]), np.floor(xy[:, 1])
    fx, fy = xy[:, 0] - x0, xy[:, 1] - y0
    xs = np.clip(np.stack([x0, x0 + 1]), 0, w - 1).astype(np.int64)
    ys = np.clip(np.stack([y0, y0 + 1]), 0, h - 1).astype(np.int64)
    taps = np.stack([ys[0] * w + xs[0], ys[0] * w + xs[1], ys[1] * w + xs[0], ys[1] * w + xs[1]], 1)
    weights = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    rows = np.repeat(np.arange(len(uv)), 4)
    S = scipy.sparse.coo_matrix((weights.ravel(), (rows, nearest[taps].ravel())),
                                shape=(len(uv), q))
    return S.tocsr()  # duplicate columns (taps mapped to one texel) are summed


def _per_vertex(S, vectors):
    """Texture vectors (3q, …) paper layout -> vertex colours (3n, …) interleaved r0 g0 b0 …"""
    v = np.asarray(vectors)
    q = S.shape[1]
    blocks = v.reshape((3, q) + v.shape[1:])
    sampled = np.stack([S @ blocks[c] for c in range(3)], axis=1)  # (n, 3, …)
    return sampled.reshape((-1,) + v.shape[1:])


def colour_point_model(model, rtol=1e-9):
    """The per-vertex colour model (Basel `/color`) sampled from the texture model.

    With S the vertex_sampling map, the vertex colours c = S t of the texture model's faces
    t = t̄ + Φt bt, bt ~ N(0, Λ), are Gaussian with mean S t̄ and covariance B Bᵀ, B = S Φt Λ^½.
    The model stores B = U Σ Vᵀ (thin SVD): basis U (3n, r) orthonormal, variance Σ² (r,); modes
    with Σ below rtol·Σ₁ are dropped; each mode's sign makes it agree with the texture mode of
    the same number (V_jj ≥ 0). A texture face bt has colour coefficients α = Vᵀ Λ^-½ bt (in
    s.d.), so the scores (r, K) are those of the training faces. Colours: sRGB in [0, 1].
    Raises ValueError when the model has no texture model.
    """
    tex = _texture(model)
    if tex is None:
        raise ValueError("has no texture model")
    mean, basis, variance, params = tex
    _, uv, mask, _ = _topology(model)
    S = vertex_sampling(uv, mask)
    sd = np.sqrt(variance)
    coefficients = None if params is None else in_sd(params, variance, "texture")
    B = _per_vertex(S, basis) * sd
    U, sigma, Vt = np.linalg.svd(B, full_matrices=False)
    keep = sigma > rtol * (sigma[0] if len(sigma) else 0.0)
    U, sigma, Vt = U[:, keep], sigma[keep], Vt[keep]
    sign = np.where(np.diag(Vt[:, :len(sigma)]) < 0, -1.0, 1.0) if len(sigma) else np.ones(0)
    U, Vt = U * sign, Vt * sign[:, None]
    shape = shape_point_model(model)
    scores = np.zeros((0, 0)) if coefficients is None else Vt @ coefficients.T
    return PointModel(points=shape.points, cells=shape.cells, mean=_per_vertex(S, mean),
                      basis=U, variance=sigma ** 2, scores=scores)


def landmarks_on_mean(model, triangle, barycentric):
    """Landmarks (9, 3) mm on the mean shape, from their triangles (9,) of the template and
    barycentric coordinates (9, 3) there (what OUT/template/template.json holds). Raises
    ValueError when a triangle is not one of the model's."""
    faces = topology(model)[0]
    triangle = np.asarray(triangle, np.int64)
    if triangle.min() < 0 or triangle.max() >= len(faces):
        raise ValueError(f"triangle {int(triangle.max())} is not one of the model's {len(faces)}")
    points = shape_point_model(model).points
    return (points[faces[triangle]] * np.asarray(barycentric)[:, :, None]).sum(1)


# ------------------------------------------------------------------------------ model info

def build_info(model, build_time):
    """statismo's /modelinfo of the model: build_time (text, e.g. ISO 8601), the training faces'
    names (dataInfo URI_0 …) and how the model was built (parameters: the facecli version, each
    stage's options as JSON, and the whole provenance record)."""
    names = _topology(model)[3]
    prov = _provenance(model)
    parameters = {}
    if prov is not None:
        parameters["facecli-version"] = str(prov.get("facecli", ""))
        for stage, options in sorted(prov.get("stages", {}).items()):
            parameters[f"{stage}-options"] = json.dumps(options, sort_keys=True)
        parameters["provenance"] = json.dumps(prov, sort_keys=True, separators=(",", ":"))
    return BuildInfo(build_time=build_time, builder_name="facecli pca",
                     data_info={f"URI_{i}": name for i, name in enumerate(names)},
                     parameters=parameters)


# ------------------------------------------------------------------------------ mode faces

def topology(model):
    """The template's faces (m, 3) and texture coordinates (n, 2)."""
    faces, uv, _, _ = _topology(model)
    return faces, uv


def default_part(model):
    """The part synth uses by default: combined when present, else shape."""
    return _parts(model)[0]


def mode_faces(model, part, modes=3, sd=3.0):
    """The mean face and the faces of the first `modes` modes of `part` at ∓sd s.d.

    Returns (labels [None, (1, -sd), (1, +sd), …], vertices (p, n, 3) mm, RGBA textures
    (p, H, W, 4) sRGB in [0, 1] or None without a texture model), synthesized as `facecli
    synth` does (the same parameters, facecli.model's synthesis).
    """
    labels = [None] + [(m, x) for m in range(1, min(modes, _n_modes(model, part)) + 1)
                       for x in (-sd, sd)]
    b = np.concatenate([_mode_parameters(model, part, *(lab or (None, None))) for lab in labels])
    shapes, textures = _faces_of(model, part, b)
    images = None if textures is None else _texture_images(model, textures)
    return labels, from_paper_layout(shapes), images


def face_file_stem(stem, label):
    """The file stem of a mode face: STEM for the mean, STEM_mode1_+3sd as `synth --modes`."""
    return stem if label is None else f"{stem}_mode{label[0]}_{label[1]:+g}sd"
