"""Test-only oracles: the true correspondence error of a whole build, the true texture error of a
warped texture (against the simulator's ground-truth albedo), the covered part of a rendered
image (these read files, which the library's measures never do), and an in-memory generalized
Procrustes analysis (what align streams). Only the tests use them.
"""

from pathlib import Path

import numpy as np

from facecli.evaluate.registration import template_scan
from facecli.formats.build import Build
from facecli.formats.images import linear_to_srgb, read_image
from facecli.formats.mesh import read_mesh
from facecli.geometry.closest import interpolate
from facecli.geometry.procrustes import rigid_fit
from facecli.geometry.raster import rasterize, sample_bilinear
from facecli.synthetic.groundtruth import correspondence_error, load_gt, sidecar_path, source_locations


def build_correspondence_errors(data, out):
    """True correspondence error of every OUT/registered/NAME.ply of a build of dataset `data`.

    Needs DATA/gt/NAME_gt.npz for the template and each scan. Returns {NAME: (error (n,) mm,
    counted (n,) bool)} for every scan but the template's (the scan whose registration is the
    template itself: OUT/template/template.ply lies in its frame).
    """
    build = Build(out)
    template = read_mesh(build.template, no_texture=True)
    regs = {n: read_mesh(p, no_texture=True).vertices
            for n, p in zip(build.names("registered"), build.registrations())}
    tname = template_scan(template.vertices, regs)
    gt_t = load_gt(sidecar_path(data, tname))
    return {n: correspondence_error(template.vertices, v, gt_t, load_gt(sidecar_path(data, n)))
            for n, v in regs.items() if n != tname}


def true_texture(template_points, gt_template, gt_target, albedo):
    """The true colour of the target at the correspondents of template surface points.

    template_points (q, 3) in the template scan's posed frame (e.g. one per texel);
    albedo (512, 512, 3) the target's ground-truth texture on the source UV layout
    (DATA/gt/NAME_gt_texture.png, sRGB in [0, 1]). Returns (q, 3) sRGB in [0, 1].
    """
    tri, bary = source_locations(gt_template, template_points)
    uv = interpolate(gt_target["src_uv"].astype(np.float64), gt_target["src_tri_uv"].astype(np.int64),
                     tri, bary)
    return sample_bilinear(albedo, uv)[0]


def texture_error(warped, truth, ok):
    """Mean absolute texture error (8-bit grey levels) of warped (q, 3) sRGB against truth (q, 3)
    over texels `ok` (q,) bool, after removing a per-channel gain and offset (least squares, an
    implementation of its own: the scan's colour balance, which texwarp keeps by design).
    Returns (mean error, per-texel (q,))."""
    err = np.full(len(warped), np.nan)
    fitted = np.empty_like(warped)
    for c in range(3):
        A = np.c_[warped[ok, c], np.ones(int(ok.sum()))]
        coef, *_ = np.linalg.lstsq(A, truth[ok, c], rcond=None)
        fitted[:, c] = warped[:, c] * coef[0] + coef[1]
    err[ok] = np.abs(fitted[ok] - truth[ok]).mean(1) * 255.0
    return float(np.nanmean(err)), err


def evaluate_texture(data, out, name, texture_path, template_name):
    """Texture error (8-bit grey levels, see texture_error) of a warped texture of scan `name`
    (EXR from texwarp) against the ground-truth albedo, over its valid texels.

    Returns (mean error, share of the template's texels that are valid)."""
    template = read_mesh(Build(out).template, no_texture=True)
    img = read_image(texture_path)
    h, w = img.shape[:2]
    tri, bary = rasterize(template.uv, template.faces, w, h)
    mask = tri >= 0
    pts = np.einsum("qk,qkd->qd", bary[mask], template.vertices[template.faces[tri[mask]]])
    albedo = read_image(Path(data) / "gt" / f"{name}_gt_texture.png")[:, :, :3]
    truth = true_texture(pts, load_gt(sidecar_path(data, template_name)),
                         load_gt(sidecar_path(data, name)), albedo)
    ok = img[mask][:, 3] > 0.5
    err, _ = texture_error(linear_to_srgb(img[mask][:, :3]), truth, ok)
    return err, float(ok.mean())


def coverage_center(image, threshold=0.5):
    """Centre (x, y) in pixels of the covered pixels (alpha ≥ threshold) of an RGBA image, and
    their bounding box (x0, y0, x1, y1); None when nothing is covered."""
    ys, xs = np.nonzero(image[:, :, 3] >= threshold)
    if len(xs) == 0:
        return None
    return (xs.mean(), ys.mean()), (xs.min(), ys.min(), xs.max(), ys.max())


def generalized_procrustes(shapes, weights=None, scale=False, tol=1e-9, max_iter=100):
    """Generalized (partial by default) Procrustes analysis of k shapes held in memory: the
    oracle of facecli.stages.align.align_shapes, which streams them.

    shapes: (k, n, 3) mm; weights: (k, n) in [0, 1] (0 = missing point) or None.
    Each shape is rotated and translated (and scaled when `scale`) onto the evolving mean.
    The mean is kept in the frame of the first shape; with `scale` its centroid size is
    pinned to the inputs' mean centroid size. Returns (aligned (k, n, 3), mean (n, 3),
    transforms: list of (R, s, t) with aligned_i = s R shape_i + t).
    """
    shapes = np.asarray(shapes, np.float64)
    k, n, _ = shapes.shape
    w = np.ones((k, n)) if weights is None else np.asarray(weights, np.float64)
    mean = shapes[0].copy()
    size0 = None
    if scale:
        sizes = [np.sqrt(((s - s.mean(0)) ** 2).sum()) for s in shapes]
        size0 = float(np.mean(sizes))
    aligned = shapes.copy()
    transforms = [(np.eye(3), 1.0, np.zeros(3))] * k
    prev = np.inf
    for _ in range(max_iter):
        transforms = [rigid_fit(shapes[i], mean, w[i], scale) for i in range(k)]
        aligned = np.stack([s * shapes[i] @ R.T + t for i, (R, s, t) in enumerate(transforms)])
        wsum = w.sum(0)
        new_mean = (aligned * w[:, :, None]).sum(0) / np.maximum(wsum, 1e-12)[:, None]
        new_mean[wsum == 0] = aligned[:, wsum == 0].mean(0)
        if scale:
            c = new_mean.mean(0)
            new_mean = c + (new_mean - c) * size0 / np.sqrt(((new_mean - c) ** 2).sum())
        change = np.sqrt(((new_mean - mean) ** 2).sum(1).mean())
        mean = new_mean
        if change < tol or abs(prev - change) < tol * 1e-3:
            break
        prev = change
    # the returned transforms are the fits onto the returned mean
    transforms = [rigid_fit(shapes[i], mean, w[i], scale) for i in range(k)]
    aligned = np.stack([s * shapes[i] @ R.T + t for i, (R, s, t) in enumerate(transforms)])
    return aligned, mean, transforms
