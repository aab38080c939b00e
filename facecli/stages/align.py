"""Align the registered shapes (generalized partial Procrustes, size kept unless asked) and
their warped textures (1-D Procrustes: intensity and colour balance removed)."""

import numpy as np

from facecli.geometry.layout import to_paper_layout
from facecli.geometry.pca import gain_offset
from facecli.geometry.procrustes import generalized_procrustes


def align_shapes(shapes, valid, scale=False):
    """Generalized Procrustes analysis of registered shapes with missing points.

    shapes: (k, n, 3) mm, each in its scan's frame; valid: (k, n) bool (False = missing, given
    zero weight). scale: also remove size (full Procrustes); default keeps size.
    Returns dict: aligned (k, n, 3), mean (n, 3), rotations (k, 3, 3), scales (k,),
    translations (k, 3), with aligned_i = scale_i · R_i · shape_i + t_i.
    """
    aligned, mean, tr = generalized_procrustes(shapes, valid.astype(np.float64), scale=scale)
    return {"aligned": aligned, "mean": mean,
            "rotations": np.stack([R for R, _, _ in tr]),
            "scales": np.array([s for _, s, _ in tr]),
            "translations": np.stack([t for _, _, t in tr])}


def align_textures(textures, valid, tol=1e-7, max_iter=100):
    """1-D Procrustes of textures: remove each one's intensity and colour balance.

    textures: (k, q, 3) sRGB values in [0, 1]; valid: (k, q) bool (False = missing texel, no
    weight). Each texture's channels get a gain and an offset fitted (least squares over its
    valid texels) to the evolving mean texture, until the mean settles. The mean is pinned so
    that it stays displayable: per channel, its mean and standard deviation over the texels are
    those of the inputs' plain average. Returns dict: aligned (k, q, 3), mean (q, 3),
    gain (k, 3), offset (k, 3), with aligned = gain · texture + offset.
    """
    T = np.asarray(textures, np.float64)
    w = np.asarray(valid, np.float64)
    k = len(T)
    wsum = np.maximum(w.sum(0), 1e-12)[:, None]
    average = (T * w[:, :, None]).sum(0) / wsum
    seen = w.sum(0) > 0
    target_mean, target_std = average[seen].mean(0), average[seen].std(0)
    mean = average.copy()
    gain, offset = np.ones((k, 3)), np.zeros((k, 3))
    for _ in range(max_iter):
        for i in range(k):
            ok = w[i] > 0
            gain[i], offset[i] = gain_offset(T[i, ok], mean[ok])
        aligned = T * gain[:, None] + offset[:, None]
        new = (aligned * w[:, :, None]).sum(0) / wsum
        m, s = new[seen].mean(0), new[seen].std(0)
        new = (new - m) / np.where(s > 0, s, 1.0) * target_std + target_mean
        change = np.abs(new - mean)[seen].max(initial=0.0)
        mean = new
        if change < tol:
            break
    # one last fit onto the final mean
    for i in range(k):
        ok = w[i] > 0
        gain[i], offset[i] = gain_offset(T[i, ok], mean[ok])
    return {"aligned": T * gain[:, None] + offset[:, None], "mean": mean, "gain": gain,
            "offset": offset}


def stack_textures(images, min_coverage=0.5):
    """The texels to model and their values, from warped textures.

    images: (k, H, W, 4) linear RGB with alpha = mask (texwarp's EXRs). Texels valid (alpha >
    0.5) in at least `min_coverage` of the scans form the texture mask. Returns (textures
    (k, q, 3) sRGB-encoded in [0, 1] (what the paper's 8-bit images hold), valid (k, q) bool,
    mask (H, W) bool).
    """
    from facecli.formats.images import linear_to_srgb

    texel_ok = images[..., 3] > 0.5  # (k, H, W)
    mask = texel_ok.mean(0) >= max(min_coverage, 1e-9)
    return linear_to_srgb(images[:, mask, :3]), texel_ok[:, mask], mask


def align(shapes, valid, faces, uv, names, scale=False, images=None, min_coverage=0.5):
    """Align registered shapes (k, n, 3) mm with valid (k, n) bool and, given, their warped
    textures `images` (k, H, W, 4) (see stack_textures); faces (m, 3), uv (n, 2) and names (k,)
    are the stack's topology, texture coordinates (zeros: none) and face names.

    Returns (arrays, report): the aligned.npz arrays of docs/formats.md in the file's order but
    for provenance (shapes (k, 3n) and mean_shape (3n,) in the paper layout, valid, rotations,
    scales, translations, scaled; with images also textures (k, 3q), texture_valid,
    mean_texture (3q,), texture_gain, texture_offset (k, 3), texture_mask (H, W)), and a report
    dict (rms_mm: RMS distance to the mean; missing_points; texels; missing_texels).
    """
    res = align_shapes(shapes, valid, scale=scale)
    arrays = {"names": names, "shapes": to_paper_layout(res["aligned"]), "valid": valid,
              "mean_shape": to_paper_layout(res["mean"][None])[0],
              "rotations": res["rotations"], "scales": res["scales"],
              "translations": res["translations"], "faces": faces, "uv": uv,
              "scaled": np.array(scale)}
    report = {"rms_mm": float(np.sqrt(((res["aligned"] - res["mean"]) ** 2).sum(2).mean())),
              "missing_points": int((~valid).sum())}
    if images is not None:
        tex, tvalid, mask = stack_textures(images, min_coverage)
        tres = align_textures(tex, tvalid)
        k = len(tex)
        arrays.update({
            "textures": np.ascontiguousarray(tres["aligned"].transpose(0, 2, 1)).reshape(k, -1),
            "texture_valid": tvalid, "mean_texture": tres["mean"].T.ravel(),
            "texture_gain": tres["gain"], "texture_offset": tres["offset"],
            "texture_mask": mask})
        report.update({"texels": int(mask.sum()), "missing_texels": int((~tvalid).sum())})
    return arrays, report
