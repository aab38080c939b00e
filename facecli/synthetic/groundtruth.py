"""Ground-truth sidecars (DATA/gt/NAME_gt.npz, the layout of the shared simpop sets, which
facecli.synthetic.scans writes too) and the true correspondence error of a registration.

Never used by the pipeline stages: only by tests, benchmarks and `facecli evaluate`.
"""

import zipfile
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from facecli.geometry.closest import closest_points, interpolate

# the sidecar arrays correspondence_error reads
GT_KEYS = ("gt_vertices_posed", "src_triangles", "scan_src_tri", "scan_src_bary")


def sidecar_path(data, name):
    """DATA/gt/NAME_gt.npz: the ground-truth sidecar of scan NAME of dataset folder `data`."""
    return Path(data) / "gt" / f"{name}_gt.npz"


def load_gt(path, required=GT_KEYS):
    """The arrays of one sidecar as a dict (read without pickle). OSError when it cannot be
    read; ValueError naming the file when it is not an NPZ archive or lacks a `required` array."""
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            gt = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"{path}: not an NPZ archive ({e})") from None
    missing = [k for k in required if k not in gt]
    if missing:
        raise ValueError(f"{path}: no {', '.join(missing)}")
    problem = gt_problem(gt) if set(GT_KEYS) <= set(gt) else None
    if problem:
        raise ValueError(f"{path}: {problem}")
    return gt


MAX_COORDINATE_MM = 1e6  # a kilometre: no scan's
BARY_TOLERANCE = 1e-3  # the sidecars store them as float32


def gt_problem(gt):
    """What makes a sidecar's GT_KEYS arrays unusable for correspondence_error (wrong shapes or
    types, NaN or infinite numbers, indices out of range), or None. A scan vertex off the
    source surface (a raw scan's scalp, neck or clothing: `simulate --raw`) has scan_src_tri
    -1, and its barycentric row is not read."""
    V, F = gt["gt_vertices_posed"], gt["src_triangles"]
    tri, bary = gt["scan_src_tri"], gt["scan_src_bary"]
    for name, a, kind, cols in (("gt_vertices_posed", V, "fiu", 3), ("src_triangles", F, "iu", 3),
                                ("scan_src_tri", tri, "iu", None), ("scan_src_bary", bary, "fiu", 3)):
        want = (f"(p, {cols})" if cols else "(p,)") + (" integers" if kind == "iu" else " numbers")
        if a.dtype.kind not in kind or a.ndim != (2 if cols else 1) or (cols and a.shape[1] != cols) \
                or not len(a):
            return f"'{name}' has shape {a.shape} and type {a.dtype}, want {want}"
    for name, a in (("gt_vertices_posed", V), ("scan_src_bary", bary)):
        if not np.isfinite(a).all():
            return f"'{name}' holds NaN or infinite numbers"
    if np.abs(V).max() > MAX_COORDINATE_MM:
        return f"'gt_vertices_posed' holds coordinates beyond ±{MAX_COORDINATE_MM:g} mm"
    if len(bary) != len(tri):
        return f"'scan_src_bary' has {len(bary)} rows, 'scan_src_tri' {len(tri)}"
    on = bary[tri >= 0]  # the rows of vertices on the source surface
    if (on < -BARY_TOLERANCE).any() or (on > 1 + BARY_TOLERANCE).any() or \
            (np.abs(on.sum(1) - 1) > BARY_TOLERANCE).any():
        return "'scan_src_bary' holds barycentric coordinates that are not a point of a triangle"
    for name, a, lo, n, of in (("src_triangles", F, 0, len(V), "gt_vertices_posed"),
                               ("scan_src_tri", tri, -1, len(F), "src_triangles")):
        if a.min() < lo or a.max() >= n:
            return f"'{name}' holds indices out of range ({lo}..{n - 1}, the rows of '{of}')"
    return None


def source_locations(gt, points):
    """Source-surface location (triangle (p,), barycentric (p, 3)) of points (p, 3) given in the
    scan's posed frame: their closest points on the noise-free surface."""
    _, tri, _, bary = closest_points(gt["gt_vertices_posed"], gt["src_triangles"], points)
    return tri, bary


def scan_surface_tree(gt):
    """KD-tree of a scan's vertices at their noise-free positions, and their median spacing (mm).
    Vertices off the source grid (scan_src_tri -1: a raw scan's back of the head, shoulders)
    are left out."""
    tri = gt["scan_src_tri"].astype(np.int64)
    on = tri >= 0
    P = interpolate(gt["gt_vertices_posed"], gt["src_triangles"].astype(np.int64),
                    tri[on], gt["scan_src_bary"][on].astype(np.float64))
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
