"""The statistical face model: build from an aligned stack, synthesize, load and save.

Shape vectors use the paper's layout s = (x0…xn, y0…yn, z0…zn), mm, in the Procrustes frame.
"""

import numpy as np

from facecli.errors import FaceCliError
from facecli.formats.archive import load_npz
from facecli.stages.pca import pca

MODEL_KEYS = ("shape_mean", "shape_basis", "shape_variance", "faces", "uv")


def build_shape_model(shapes, missing_points, variance_fraction=0.98):
    """Shape PCA of aligned shapes (k, 3n) with missing points (k, n) bool.

    Returns dict of model arrays: shape_mean (3n,), shape_basis (3n, m), shape_variance (m,),
    shape_params (k, m) and shape_total_variance (mm²).
    """
    missing = np.tile(missing_points, (1, 3))  # paper layout: x block, y block, z block
    p = pca(shapes, variance_fraction, missing)
    return {"shape_mean": p["mean"], "shape_basis": p["basis"], "shape_variance": p["variance"],
            "shape_params": p["params"], "shape_total_variance": np.array(p["total_variance"])}


def load_model(path):
    """Read model.npz (see docs/formats.md); raises InputError when it is not one."""
    return load_npz(path, "model", MODEL_KEYS)


def parameters(model, part, *, mode=None, sd=None, values=None, random=None, seed=0):
    """Model parameter vectors for `part` ('shape').

    mode/sd: mode `mode` (1-based) at `sd` standard deviations; values: explicit parameters in
    standard deviations (a sequence, shorter ones padded with zeros); random: that many draws from
    the model's Gaussian (seeded). Nothing: the mean (zeros). Returns (p, m) parameters in model
    units (mm for shape), one row per face.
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


def synthesize_shape(model, b):
    """Shape vectors (p, 3n) for shape parameters b (p, m): s = s̄ + Φs b."""
    return model["shape_mean"] + np.atleast_2d(b) @ model["shape_basis"].T
