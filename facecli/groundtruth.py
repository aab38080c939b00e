"""Ground-truth correspondence error from simulator sidecars (DATA/gt/NAME_gt.npz).

Never used by the pipeline stages: only by tests, benchmarks and `facecli evaluate`.
"""

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from facecli.geometry.closest import closest_points, interpolate


def load_gt(path):
    """The arrays of one sidecar as a dict (read without pickle)."""
    with np.load(Path(path), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def source_locations(gt, points):
    """Source-surface location (triangle (p,), barycentric (p, 3)) of points (p, 3) given in the
    scan's posed frame: their closest points on the noise-free surface."""
    _, tri, _, bary = closest_points(gt["gt_vertices_posed"], gt["src_triangles"], points)
    return tri, bary


def scan_surface_tree(gt):
    """KD-tree of a scan's vertices at their noise-free positions, and their median spacing (mm)."""
    P = interpolate(gt["gt_vertices_posed"], gt["src_triangles"].astype(np.int64),
                    gt["scan_src_tri"].astype(np.int64), gt["scan_src_bary"].astype(np.float64))
    tree = cKDTree(P)
    spacing = float(np.median(tree.query(P[:2000], k=2)[0][:, 1]))
    return tree, spacing


def correspondence_error(template_points, registered, gt_template, gt_target):
    """True correspondence error of a registration.

    template_points: (n, 3) template vertices in the template scan's posed frame;
    registered: (n, 3) their registered positions in the target scan's posed frame.
    Returns (error (n,) mm, counted (n,) bool): counted where the true correspondent lies on
    the target's scanned surface (not cropped away, not in a hole).
    """
    tri, bary = source_locations(gt_template, template_points)
    truth = interpolate(gt_target["gt_vertices_posed"], gt_target["src_triangles"].astype(np.int64),
                        tri, bary)
    tree, spacing = scan_surface_tree(gt_target)
    d, _ = tree.query(truth)
    counted = d < 1.5 * spacing
    return np.linalg.norm(registered - truth, axis=1), counted


def evaluate_registrations(data, out):
    """True correspondence error of every OUT/registered/NAME.ply of a build of dataset `data`.

    Needs DATA/gt/NAME_gt.npz for the template and each scan. Returns {NAME: (error (n,) mm,
    counted (n,) bool)} for every scan but the template, whose name is read from the pruned
    template's provenance-free companion: OUT/template/template.ply lies in its frame.
    """
    from facecli.formats.mesh import read_mesh

    data, out = Path(data), Path(out)
    template = read_mesh(out / "template" / "template.ply", no_texture=True)
    names = sorted(p.stem for p in (out / "registered").glob("*.ply"))
    # the template scan is the one whose registration is the template itself
    regs = {n: read_mesh(out / "registered" / f"{n}.ply", no_texture=True).vertices for n in names}
    tname = min(names, key=lambda n: np.abs(regs[n] - template.vertices).max())
    gt_t = load_gt(data / "gt" / f"{tname}_gt.npz")
    return {n: correspondence_error(template.vertices, regs[n], gt_t, load_gt(data / "gt" / f"{n}_gt.npz"))
            for n in names if n != tname}


def true_texture(template_points, gt_template, gt_target, albedo):
    """The true colour of the target at the correspondents of template surface points.

    template_points (q, 3) in the template scan's posed frame (e.g. one per texel);
    albedo (512, 512, 3) the target's ground-truth texture on the source UV layout
    (DATA/gt/NAME_gt_texture.png, sRGB in [0, 1]). Returns (q, 3) sRGB in [0, 1].
    """
    from facecli.geometry.raster import sample_bilinear

    tri, bary = source_locations(gt_template, template_points)
    uv = interpolate(gt_target["src_uv"].astype(np.float64), gt_target["src_tri_uv"].astype(np.int64),
                     tri, bary)
    return sample_bilinear(albedo, uv)[0]


def texture_error(warped, truth, ok):
    """Mean absolute texture error (8-bit grey levels) of warped (q, 3) sRGB against truth (q, 3)
    over texels `ok` (q,) bool, after removing a per-channel gain and offset (least squares): the
    scan's colour balance, which texwarp keeps by design. Returns (mean error, per-texel (q,))."""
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
    from facecli.formats.images import linear_to_srgb, read_image
    from facecli.formats.mesh import read_mesh
    from facecli.geometry.raster import rasterize

    data, out = Path(data), Path(out)
    template = read_mesh(out / "template" / "template.ply", no_texture=True)
    img = read_image(texture_path)
    h, w = img.shape[:2]
    tri, bary = rasterize(template.uv, template.faces, w, h)
    mask = tri >= 0
    pts = np.einsum("qk,qkd->qd", bary[mask], template.vertices[template.faces[tri[mask]]])
    albedo = read_image(data / "gt" / f"{name}_gt_texture.png")[:, :, :3]
    truth = true_texture(pts, load_gt(data / "gt" / f"{template_name}_gt.npz"),
                         load_gt(data / "gt" / f"{name}_gt.npz"), albedo)
    ok = img[mask][:, 3] > 0.5
    err, _ = texture_error(linear_to_srgb(img[mask][:, :3]), truth, ok)
    return err, float(ok.mean())
