"""The statistical face model: PCAModel (one linear Gaussian model) and AppearanceModel (shape,
texture and combined models of one template), with build, instance/synthesize, sample, project
and save/load.

Shape vectors use the paper's layout s = (x0…xn, y0…yn, z0…zn), mm, in the Procrustes frame;
texture vectors t = (r0…rq, g0…gq, b0…bq), sRGB-encoded values in [0, 1], over the q texels of
the texture mask (row-major order of the template's texture image). The NPZ keys are those of
docs/formats.md (`shape_mean`, `shape_basis`, …); only to_arrays/from_arrays spell them.
"""

from dataclasses import dataclass

import numpy as np

from facecli.geometry.layout import from_paper_layout, to_paper_layout
from facecli.geometry.pca import fit_observed, gain_offset, pca

PARTS = ("combined", "shape", "texture")
REQUIRED_KEYS = ("shape_mean", "shape_basis", "shape_variance", "faces", "uv", "names")


@dataclass(frozen=True, eq=False)
class PCAModel:
    """x = mean + basis · b with b ~ N(0, diag(variance)).

    mean (d,); basis (d, m) orthonormal columns; variance (m,) sample variances (÷ (k − 1)),
    descending; params (k, m) the training examples' parameters, or None; total_variance: the
    training data's total variance (all modes, kept or not). Units are those of the data (mm²
    for shape variances). Shape models built by build_shape_model also carry residual_variance
    (n,) and residual_length (mm): what the kept modes leave out of a face they were not built
    from, per vertex and coordinate (mm², leave-one-out), and its correlation length
    (facecli.completion.shape_residual); None in models built before them.
    """

    mean: np.ndarray
    basis: np.ndarray
    variance: np.ndarray
    params: np.ndarray | None
    total_variance: float
    residual_variance: np.ndarray | None = None
    residual_length: float | None = None

    @property
    def n_modes(self):
        return len(self.variance)

    @property
    def sd(self):
        """Standard deviation of each mode (m,)."""
        return np.sqrt(self.variance)

    @property
    def explained(self):
        """The share of the total variance the kept modes explain."""
        return float(self.variance.sum() / self.total_variance) if self.total_variance > 0 else 1.0

    def instance(self, b):
        """Examples (p, d) from parameters b (p, m) in model units. A basis read by runs of rows
        (an archive NpzMember, AppearanceModel.load(lazy=True)) is never held whole."""
        b = np.atleast_2d(b)
        if isinstance(self.basis, np.ndarray):
            return self.mean + b @ self.basis.T
        out, i = np.empty((len(b), len(self.mean))), 0
        for run in self.basis.runs():
            out[:, i:i + len(run)] = self.mean[i:i + len(run)] + b @ run.T
            i += len(run)
        return out

    def parameters(self, mode=None, sd=None, values=None):
        """One parameter vector (1, m) in model units: mode `mode` (from 1) at `sd` standard
        deviations (default 3), or `values` in standard deviations (mode 1 first, the rest 0),
        or the mean (zeros). Raises ValueError for a mode or a count the model does not have."""
        m = self.n_modes
        b = np.zeros((1, m))
        if mode is not None:
            if not 1 <= mode <= m:
                raise ValueError(f"has modes 1..{m}")
            b[0, mode - 1] = (3.0 if sd is None else sd) * self.sd[mode - 1]
        elif values is not None:
            values = np.asarray(values, np.float64)
            if len(values) > m:
                raise ValueError(f"has {m} modes")
            b[0, :len(values)] = values * self.sd[:len(values)]
        return b

    def sample(self, n, seed=0):
        """n random parameter vectors (n, m) from the model's Gaussian (seeded)."""
        return np.random.default_rng(seed).standard_normal((n, self.n_modes)) * self.sd

    def coefficients(self, x, missing=None):
        """Least-squares parameters (m,) of example x (d,) over its observed entries
        (missing (d,) bool, default none)."""
        missing = np.zeros(len(x), bool) if missing is None else missing
        return fit_observed(self.basis, self.mean, x, missing)

    def mahalanobis(self, b):
        """Mahalanobis distance of parameters b (m,) from the mean, over the modes of positive
        variance (a mode of variance 0 has no spread to measure against)."""
        keep = np.asarray(self.variance) > 0
        return float(np.sqrt((np.asarray(b)[keep] ** 2 / np.asarray(self.variance)[keep]).sum()))


def build_pca(data, missing=None, variance_fraction=0.98, fill_column_mean=False, tile=1,
              residual=False):
    """A PCAModel of the rows of data (k, d) with missing entries (k, d) bool (EM-imputed).

    data and missing may be arrays or row sources too large to hold (an archive NpzMember or
    RowStream, read by runs of rows): then the PCA runs out of core (facecli.outofcore
    ColumnStore scratch files, geometry.pca.pca_columns) and the basis is an np.memmap of a
    scratch file (written block by block; save() streams it). missing may have d / tile
    columns, repeated `tile` times (the paper layout's x, y, z or r, g, b blocks).
    fill_column_mean: start each missing entry from its column's mean over the examples that
    have it (else from the value given). residual: also the leave-one-out residual of a shape
    model (residual_variance, residual_length; facecli.completion.shape_residual), from the
    imputed data, its missing entries left out.
    """
    if isinstance(data, np.ndarray) and (missing is None or isinstance(missing, np.ndarray)):
        X = np.array(data, np.float64)
        if missing is not None:
            missing = np.tile(missing, (1, tile))
            if fill_column_mean:
                X[missing] = np.broadcast_to(_column_means(X, missing), X.shape)[missing]
        p = pca(X, variance_fraction, missing)
        res = _residual(p["data"], len(p["variance"]), p["mean"], missing) if residual else {}
        return PCAModel(p["mean"], p["basis"], p["variance"], p["params"],
                        float(p["total_variance"]), **res)
    from facecli.geometry.pca import basis_blocks, pca_columns
    from facecli.outofcore import ColumnStore, disk_array, write_rows

    k, d = data.shape
    dtype = np.float32 if np.dtype(data.dtype) == np.float32 else np.float64
    store = _column_store(data, dtype, ColumnStore)
    miss = None
    if missing is not None:
        miss = _column_store(missing, bool, ColumnStore, tile, int(store.starts[1]))
        if fill_column_mean:
            for b in range(store.n_blocks):
                X, m = store.block(b).astype(np.float64), miss.block(b)
                if m.any():
                    store.write_block(b, np.where(m, _column_means(X, m), X))
    p = pca_columns(store, miss, variance_fraction)
    basis, fd = disk_array((d, p["coef"].shape[1]))
    for cols, B in basis_blocks(store, p["mean"], p["coef"]):
        write_rows(fd, basis, cols.start, B)
    res = _residual(store, len(p["variance"]), p["mean"], miss) if residual else {}
    return PCAModel(p["mean"], basis, p["variance"], p["params"], float(p["total_variance"]),
                    **res)


def _residual(data, n_modes, mean, missing):
    from facecli.completion import shape_residual

    rho, length = shape_residual(data, n_modes, mean, missing)
    return {"residual_variance": rho, "residual_length": length}


def _column_means(X, missing):
    """Each column's mean (d,) over the rows where it is not missing (0 where all are)."""
    count = np.maximum((~missing).sum(0), 1)
    return np.where(missing, 0.0, X).sum(0) / count


def _column_store(source, dtype, ColumnStore, tile=1, block_cols=None):
    """A ColumnStore of a row source (NpzMember, RowStream or array), columns repeated `tile`
    times."""
    k = source.shape[0]
    store = ColumnStore(k, source.shape[1] * tile, dtype, block_cols)
    i = 0
    for run in (source.runs() if hasattr(source, "runs") else [np.asarray(source)]):
        store.write_rows(i, np.tile(run, (1, tile)) if tile > 1 else run)
        i += len(run)
    return store


def build_shape_model(shapes, missing_points, variance_fraction=0.98):
    """Shape PCA of aligned shapes (k, 3n) mm with missing points (k, n) bool (arrays or row
    sources, see build_pca)."""
    # paper layout: x block, y block, z block
    return build_pca(shapes, missing_points, variance_fraction, tile=3, residual=True)


def build_texture_model(textures, missing_texels, variance_fraction=0.98):
    """Texture PCA of aligned textures (k, 3q) (sRGB in [0, 1]) with missing texels (k, q)
    (arrays or row sources, see build_pca)."""
    # start the imputation from each texel's mean over the scans that have it: with as many
    # modes as examples minus one the fit leaves missing texels free, so the start is the answer
    return build_pca(textures, missing_texels, variance_fraction, fill_column_mean=True, tile=3)


def build_combined_model(shape_params, texture_params, shape_weight=None, variance_fraction=0.98):
    """Combined PCA of b = [Ws·bs; bt] with Ws = r·I.

    shape_params (k, ms) mm, texture_params (k, mt); shape_weight r defaults to
    sqrt(Σλt / Σλs) over the kept modes, which gives shape and texture equal total variance.
    Returns (PCAModel with a zero mean, r). The parameters have zero mean already.
    """
    if shape_weight is None:
        vs, vt = shape_params.var(0, ddof=1).sum(), texture_params.var(0, ddof=1).sum()
        shape_weight = float(np.sqrt(vt / vs)) if vs > 0 else 1.0
    b = np.hstack([shape_weight * shape_params, texture_params])
    return build_pca(b, None, variance_fraction), float(shape_weight)


@dataclass(frozen=True, eq=False)
class AppearanceModel:
    """The shape model, and with textures the texture and combined models, of one template.

    faces (f, 3) and uv (n, 2) the template's topology and texture coordinates (zeros when it
    has none); names (k,) the training faces; texture_mask (H, W) bool, the texels the texture
    vectors cover; shape_reference (3n,) and texture_reference (3q,): align's Procrustes mean
    and mean texture, what project aligns new faces to; scaled: whether align removed size;
    provenance: the JSON record of how the model was built; landmark_triangle (9,) int and
    landmark_barycentric (9, 3): where the template's nine landmarks lie on its triangles
    (`pca --template-landmarks`; None in models built without them).
    """

    shape: PCAModel
    faces: np.ndarray
    uv: np.ndarray
    names: np.ndarray
    texture: PCAModel | None = None
    combined: PCAModel | None = None
    shape_weight: float | None = None
    texture_mask: np.ndarray | None = None
    shape_reference: np.ndarray | None = None
    texture_reference: np.ndarray | None = None
    scaled: bool = False
    variance_fraction: float | None = None
    provenance: str | None = None
    landmark_triangle: np.ndarray | None = None
    landmark_barycentric: np.ndarray | None = None

    @property
    def n_points(self):
        return len(self.shape.mean) // 3

    def parts(self):
        """The models held, combined first: a sublist of PARTS."""
        return [p for p in PARTS if getattr(self, p) is not None]

    def part(self, name):
        """The PCAModel `name` ('combined', 'shape' or 'texture'); KeyError if absent."""
        if name not in PARTS or getattr(self, name) is None:
            raise KeyError(name)
        return getattr(self, name)

    def split_combined(self, c):
        """Shape and texture parameters (bs (p, ms), bt (p, mt)) of combined parameters c
        (p, mc): b = Φc c, bs = Ws⁻¹ b[:ms], bt = b[ms:]."""
        b = np.atleast_2d(c) @ self.combined.basis.T
        ms = self.shape.n_modes
        return b[:, :ms] / self.shape_weight, b[:, ms:]

    def synthesize(self, part, params):
        """Faces from `part` parameters (p, m) in model units.

        Returns (shapes (p, 3n) mm in the paper layout, textures (p, 3q) sRGB in [0, 1], or
        None without a texture model). A shape-model face has the mean texture, a texture-model
        face the mean shape; combined parameters drive both (s = s̄ + Φs Ws⁻¹ Φc,s c,
        t = t̄ + Φt Φc,t c).
        """
        params = np.atleast_2d(params)
        p = len(params)
        bs = np.zeros((p, self.shape.n_modes))
        bt = np.zeros((p, self.texture.n_modes)) if self.texture is not None else None
        if part == "shape":
            bs = params
        elif part == "texture":
            bt = params
        elif part == "combined":
            bs, bt = self.split_combined(params)
        else:
            raise ValueError(f"unknown model part {part!r}")
        shapes = self.shape.instance(bs)
        textures = self.texture.instance(bt) if self.texture is not None else None
        return shapes, textures

    def texture_image(self, textures):
        """Texture vectors (p, 3q) to RGBA images (p, H, W, 4), sRGB in [0, 1], alpha = the
        mask; texels outside the mask are black with alpha 0."""
        textures = np.atleast_2d(textures)
        mask = self.texture_mask.astype(bool)
        h, w = mask.shape
        q = int(mask.sum())
        out = np.zeros((len(textures), h, w, 4), np.float32)
        rgb = np.clip(textures.reshape(len(textures), 3, q).transpose(0, 2, 1), 0.0, 1.0)
        out[:, mask, :3] = rgb
        out[:, mask, 3] = 1.0
        return out

    def parameters_csv(self):
        """Every training face's parameters as CSV text: name, bs1…, bt1…, c1… (model units)."""
        cols = [(p, getattr(self, p).params) for p in ("shape", "texture", "combined")
                if getattr(self, p) is not None and getattr(self, p).params is not None]
        prefix = {"shape": "bs", "texture": "bt", "combined": "c"}
        head = ["name"] + [f"{prefix[p]}{j + 1}" for p, a in cols for j in range(a.shape[1])]
        rows = [",".join(head)]
        for i, name in enumerate(self.names):
            rows.append(",".join([str(name)] + [f"{v:.10g}" for _, a in cols for v in a[i]]))
        return "\n".join(rows) + "\n"

    def project(self, vertices, valid=None, texture=None, texture_valid=None):
        """Model parameters of a new registered face.

        vertices (n, 3) in any pose (template topology), valid (n,) bool; texture (q, 3) sRGB
        over the model's texture mask with texture_valid (q,) bool, or None. The shape is
        aligned to the mean shape (rigid, scaled when the model's shapes were), the texture's
        gain and offset to the mean texture; missing points and texels are left out of the
        fits. Returns dict: bs, bt, c (parameters in model units), mahalanobis (of c, or of bs
        without a texture model), shape (3n,) and texture (3q,) reconstructions in the input's
        own frame and colour balance, rms_shape_mm, and the pose/photometric transforms.
        """
        from facecli.geometry.procrustes import rigid_fit

        n = len(vertices)
        valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
        # align as align did: onto the Procrustes mean, photometrically onto align's mean texture
        reference = self.shape.mean if self.shape_reference is None else self.shape_reference
        mean_pts = from_paper_layout(reference[None])[0]
        R, s, t = rigid_fit(vertices, mean_pts, valid.astype(float), scale=self.scaled)
        aligned = to_paper_layout((s * vertices @ R.T + t)[None])[0]
        bs = self.shape.coefficients(aligned, ~np.tile(valid, 3))
        out = {"bs": bs, "bt": None, "c": None, "rotation": R, "scale": s, "translation": t}

        def unposed(shapes):
            return to_paper_layout((((from_paper_layout(shapes)[0] - t) @ R) / s)[None])[0]

        out["shape"] = unposed(self.synthesize("shape", bs)[0])
        out["rms_shape_mm"] = float(np.sqrt(
            ((from_paper_layout(out["shape"][None])[0] - vertices)[valid] ** 2).sum(1).mean()))
        out["texture"] = None
        if texture is not None and self.texture is not None:
            q = len(texture)
            tv = np.ones(q, bool) if texture_valid is None else np.asarray(texture_valid, bool)
            ref = self.texture.mean if self.texture_reference is None else self.texture_reference
            gain, offset = gain_offset(texture[tv], ref.reshape(3, q).T[tv])
            normalized = (texture * gain + offset).T.ravel()
            bt = self.texture.coefficients(normalized, ~np.tile(tv, 3))
            c = self.combined.basis.T @ np.r_[self.shape_weight * bs, bt]
            out.update({"bt": bt, "c": c, "texture_gain": gain, "texture_offset": offset})
            shp, tex = self.synthesize("combined", c)
            out["shape"] = unposed(shp)
            out["texture"] = ((tex[0].reshape(3, q).T - offset) / gain).T.ravel()
            out["mahalanobis"] = self.combined.mahalanobis(c)
        else:
            out["mahalanobis"] = self.shape.mahalanobis(bs)
        return out

    # ------------------------------------------------------------------------- NPZ arrays

    def to_arrays(self):
        """The model.npz arrays (docs/formats.md), in the file's order."""
        a = {}
        for name in ("shape", "texture", "combined"):
            m = getattr(self, name)
            if m is None:
                continue
            if name != "combined":
                a[f"{name}_mean"] = m.mean
            a.update({f"{name}_basis": m.basis, f"{name}_variance": m.variance})
            if m.params is not None:
                a[f"{name}_params"] = m.params
            a[f"{name}_total_variance"] = np.array(m.total_variance)
            if m.residual_variance is not None:
                a[f"{name}_residual_variance"] = m.residual_variance
                a[f"{name}_residual_length"] = np.array(m.residual_length)
        if self.combined is not None:
            a["shape_weight"] = np.array(self.shape_weight)
        if self.texture is not None:
            a["texture_mask"] = self.texture_mask
            a["texture_reference"] = self.texture_reference
        if self.shape_reference is not None:
            a["shape_reference"] = self.shape_reference
        a.update({"names": self.names, "faces": self.faces, "uv": self.uv,
                  "scaled": np.array(self.scaled)})
        if self.variance_fraction is not None:
            a["variance_fraction"] = np.array(self.variance_fraction)
        if self.landmark_triangle is not None:
            a["landmark_triangle"] = np.asarray(self.landmark_triangle, np.int64)
            a["landmark_barycentric"] = np.asarray(self.landmark_barycentric, np.float64)
        if self.provenance is not None:
            a["provenance"] = np.array(self.provenance)
        return a

    @classmethod
    def from_arrays(cls, a):
        """The model of model.npz arrays (a dict name -> array, as facecli.formats.archive
        load_npz checked them)."""
        def part(name):
            if f"{name}_variance" not in a:
                return None
            d = a[f"{name}_basis"].shape[0]
            return PCAModel(a.get(f"{name}_mean", np.zeros(d)), a[f"{name}_basis"],
                            a[f"{name}_variance"], a.get(f"{name}_params"),
                            float(a.get(f"{name}_total_variance", a[f"{name}_variance"].sum())),
                            a.get(f"{name}_residual_variance"),
                            float(a[f"{name}_residual_length"])
                            if f"{name}_residual_length" in a else None)

        texture = part("texture")
        return cls(shape=part("shape"), faces=a["faces"], uv=a["uv"], names=a["names"],
                   texture=texture, combined=part("combined") if texture is not None else None,
                   shape_weight=float(a["shape_weight"]) if "shape_weight" in a else None,
                   texture_mask=a["texture_mask"].astype(bool) if "texture_mask" in a else None,
                   shape_reference=a.get("shape_reference"),
                   texture_reference=a.get("texture_reference"),
                   scaled=bool(a["scaled"]) if "scaled" in a else False,
                   variance_fraction=float(a["variance_fraction"]) if "variance_fraction" in a
                   else None,
                   provenance=str(a["provenance"]) if "provenance" in a else None,
                   landmark_triangle=a.get("landmark_triangle"),
                   landmark_barycentric=a.get("landmark_barycentric"))

    @classmethod
    def load(cls, path, lazy=False):
        """Read model.npz; raises InputError when it is not one. lazy: the shape and texture
        bases stay in the file, read by runs of rows when used (PCAModel.instance only), so
        memory does not grow with the number of modes (synth)."""
        from facecli.formats.archive import load_npz

        bases = ("shape_basis", "texture_basis") if lazy else ()
        return cls.from_arrays(load_npz(path, "model", REQUIRED_KEYS, lazy=bases))

    def save(self, path):
        from facecli.formats.archive import save_npz

        save_npz(path, "model", self.to_arrays())


def build_model(aligned, variance_fraction=0.98, shape_weight=None, provenance=None):
    """The appearance model of an aligned stack (the arrays of aligned.npz, docs/formats.md).

    Shape PCA always; with textures, the texture PCA and the combined PCA of [Ws·bs; bt].
    The stack's shapes, valid, textures and texture_valid may be row sources (archive.load_npz
    with lazy=…): then the PCAs run out of core (see build_pca). Raises ValueError when the
    faces do not vary (no variation to model).
    """
    shape = build_shape_model(aligned["shapes"], _negated(aligned["valid"]), variance_fraction)
    texture = combined = None
    if "textures" in aligned:
        texture = build_texture_model(aligned["textures"], _negated(aligned["texture_valid"]),
                                      variance_fraction)
        combined, shape_weight = build_combined_model(shape.params, texture.params, shape_weight,
                                                      variance_fraction)
    return AppearanceModel(
        shape=shape, faces=aligned["faces"], uv=aligned["uv"], names=aligned["names"],
        texture=texture, combined=combined,
        shape_weight=shape_weight if combined is not None else None,
        texture_mask=aligned.get("texture_mask") if texture is not None else None,
        shape_reference=aligned["mean_shape"],
        texture_reference=aligned.get("mean_texture") if texture is not None else None,
        scaled=bool(aligned.get("scaled", np.array(False))),
        variance_fraction=variance_fraction, provenance=provenance)


def _negated(valid):
    """~valid for an array; for a row source (NpzMember, RowStream) a RowStream of it."""
    if isinstance(valid, np.ndarray):
        return ~valid
    from facecli.formats.archive import RowStream

    return RowStream(valid.shape, bool, lambda: (~run for run in valid.runs()))

