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
