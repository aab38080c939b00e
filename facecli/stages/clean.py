"""Clean a raw scan: merge duplicates, drop degenerate faces and scanner junk, relax the rough
surface (Taubin smoothing) and fill in missing texture coordinates from their neighbours."""

import numpy as np

from facecli._imports import meshlab_with_plugin
from facecli.errors import InputError
from facecli.formats.mesh import Mesh, corner_texcoords
from facecli.geometry import meshops
from facecli.limits import SMOOTH_REACH_MM, SMOOTH_STEPS

MIN_VERTICES = 1000


def smoothing_steps(steps, spacing, reach=SMOOTH_REACH_MM):
    """The Taubin steps clean takes on a mesh of median edge `spacing` (mm): `steps`, or fewer
    where spacing × √steps would exceed `reach` (mm): round((reach / spacing)²)."""
    if steps <= 0 or not spacing > 0:
        return max(0, int(steps))
    return int(min(steps, round((reach / spacing) ** 2)))


def clean_scan(mesh, *, smooth_steps=SMOOTH_STEPS, smooth_reach=SMOOTH_REACH_MM,
               min_component=0.05, merge_tol=1e-6, max_edge=8.0):
    """Clean `mesh` (mm); returns (cleaned Mesh, report dict of counts).

    smooth_steps: Taubin iterations (λ = 0.5, μ = −0.53; 0 = none), volume-preserving; on a
    mesh whose median edge h exceeds smooth_reach / √smooth_steps only
    round((smooth_reach / h)²) of them (smoothing_steps): measured against the true surface,
    ten steps take out the noise of a 1 mm mesh but flatten the features of a 5 mm one.
    min_component: components with fewer faces than this fraction of the largest are removed.
    merge_tol: vertices closer than this (mm) are merged.
    max_edge: faces with an edge longer than this many median edge lengths are removed (the
    spikes and bridges scanner junk makes).
    The cleaned mesh carries the per-vertex property `boundary` (meshops.boundary_labels: 0
    interior, 1 outer border, 2 hole rim). Texture coordinates missing after cleaning are filled by harmonic (linear) interpolation
    from the neighbours over the mesh. Vertex colours (mesh.colors) and, on a mesh with seams,
    every face corner's texture coordinate (mesh.faces_uv) follow the vertices and faces kept.
    Raises InputError when nothing face-like is left.
    """
    V, F = mesh.vertices, mesh.faces
    uv = mesh.uv
    report = {"vertices_in": len(V), "faces_in": len(F)}
    # merge duplicate vertices (keeping the first one's texture coordinate when it has one)
    key = np.round(V / merge_tol).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    # number the merged vertices in the order of their first occurrence (scanner order stays)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    inverse, first = rank[inverse.ravel()], np.sort(first)
    report["merged_vertices"] = len(V) - len(first)
    if uv is not None:
        merged_uv = np.full((len(first), 2), np.nan)
        have = np.isfinite(uv[:, 0])
        order = np.argsort(~have, kind="stable")[::-1]  # vertices with uv written last: they win
        merged_uv[inverse[order]] = uv[order]
        uv = merged_uv
    V, F = V[first], inverse[F]
    colors = None if mesh.colors is None else mesh.colors[first]
    face_kept = np.arange(len(F))  # which input face each face is (per-corner uv follow it)
    # degenerate and duplicate faces
    degenerate = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])
    degenerate |= 2 * meshops.face_areas(V, F) < 1e-12
    longest = meshops.edge_lengths(V, F).max(axis=1)
    degenerate |= longest > max_edge * np.median(longest[~degenerate]) if (~degenerate).any() else False
    _, uniq = np.unique(np.sort(F, axis=1), axis=0, return_index=True)
    dup = np.ones(len(F), bool)
    dup[uniq] = False
    report["removed_faces"] = int((degenerate | dup).sum())
    F = F[~(degenerate | dup)]
    face_kept = face_kept[~(degenerate | dup)]
    if len(F) == 0:
        raise InputError("nothing is left of the mesh after removing degenerate faces")
    # tiny components (scanner junk)
    comp = meshops.components(F, len(V))
    face_comp = comp[F[:, 0]]
    sizes = np.bincount(face_comp, minlength=comp.max() + 1)
    keep = sizes[face_comp] >= min_component * sizes.max()
    report["removed_components"] = int((sizes > 0).sum() - len(np.unique(face_comp[keep])))
    F = F[keep]
    face_kept = face_kept[keep]
    used, F = meshops.remove_unreferenced(V, F)
    report["removed_vertices"] = len(V) - len(used)
    V = V[used]
    uv = uv[used] if uv is not None else None
    colors = colors[used] if colors is not None else None
    if len(V) < MIN_VERTICES:
        raise InputError(f"only {len(V)} vertices left after cleaning (a face scan has at least "
                         f"{MIN_VERTICES})")
    report["median_edge_mm"] = float(np.median(meshops.edge_lengths(V, F)))
    report["smooth_steps"] = smoothing_steps(smooth_steps, report["median_edge_mm"], smooth_reach)
    if report["smooth_steps"] > 0:
        V = taubin_smooth(V, F, report["smooth_steps"])
    if uv is not None:
        known = np.isfinite(uv[:, 0])
        report["filled_uv"] = int((~known).sum())
        if not known.any():
            uv = None
        else:
            uv = np.clip(meshops.harmonic_fill(F, uv, known), 0.0, 1.0)
    faces_uv = uv_table = None
    if uv is not None and (mesh.faces_uv is not None or report["merged_vertices"]):
        # seams (in the file, or made by merging the copies of a vertex a scanner wrote once
        # per texture coordinate): every kept face keeps its corners' texture coordinates; a
        # corner without one takes its vertex's filled one
        corners = (mesh.uv_table[mesh.faces_uv[face_kept]] if mesh.faces_uv is not None
                   else mesh.uv[mesh.faces[face_kept]])
        given = np.isfinite(corners).all(-1)
        corners = np.where(given[..., None], corners, uv[F])
        _, faces_uv, uv_table = corner_texcoords(F, corners, len(V))
        filled = ~given.all(axis=1) | (~known)[F].any(axis=1)  # faces with a corner filled
        if faces_uv is not None and filled.any():
            faces_uv, uv_table = _unfill_across_seams(V, F, faces_uv, uv_table, filled)
    report["vertices_out"], report["faces_out"] = len(V), len(F)
    boundary = meshops.boundary_labels(V, F)
    report["holes"] = int(_count_loops(F, boundary == meshops.HOLE_BORDER))
    return Mesh(V, F, uv, mesh.texture, {"boundary": boundary}, colors=colors,
                faces_uv=faces_uv, uv_table=uv_table), report


SEAM_STRETCH = 9.0  # a face's uv area per mm² this many times the median's: across a seam


def _unfill_across_seams(V, F, faces_uv, uv_table, filled):
    """On a mesh with seams, texture coordinates filled over the mesh (harmonic_fill, which
    knows no charts) next to a seam can blend two charts into a triangle stretched across the
    atlas (as can a face without texture coordinates between two charts, whose corners take
    their vertices'): its colours would be invented. Faces with a filled corner whose texture area per
    surface area exceeds SEAM_STRETCH times the median lose their corners' texture
    coordinates (a NaN row of the table), so texwarp flags their texels instead.
    V (n, 3), F (m, 3), faces_uv (m, 3), uv_table (t, 2), filled (m,) bool: the faces with a
    corner filled. Returns (faces_uv, uv_table)."""
    c = uv_table[faces_uv]
    uv_area = 0.5 * np.abs((c[:, 1, 0] - c[:, 0, 0]) * (c[:, 2, 1] - c[:, 0, 1])
                           - (c[:, 2, 0] - c[:, 0, 0]) * (c[:, 1, 1] - c[:, 0, 1]))
    area = meshops.face_areas(V, F)
    ratio = uv_area / np.maximum(area, 1e-12)
    touched = filled
    if touched.all():
        return faces_uv, uv_table
    bad = touched & (ratio > SEAM_STRETCH * np.median(ratio[~touched]))
    if not bad.any():
        return faces_uv, uv_table
    faces_uv = faces_uv.copy()
    faces_uv[bad] = len(uv_table)
    return faces_uv, np.vstack([uv_table, [[np.nan, np.nan]]])


def taubin_smooth(vertices, faces, steps, lam=0.5, mu=-0.53):
    """Taubin λ|μ smoothing (pymeshlab) of (n, 3) vertices; topology and order unchanged."""
    meshlab = meshlab_with_plugin("filter_unsharp")
    ms = meshlab.MeshSet()
    ms.add_mesh(meshlab.Mesh(vertex_matrix=np.ascontiguousarray(vertices, np.float64),
                             face_matrix=np.ascontiguousarray(faces, np.int32)))
    ms.apply_filter("apply_coord_taubin_smoothing", lambda_=lam, mu=mu, stepsmoothnum=steps)
    out = ms.current_mesh().vertex_matrix().astype(np.float64)
    if out.shape != vertices.shape:
        raise RuntimeError("pymeshlab changed the vertex count while smoothing")
    return out


def _count_loops(faces, on_loop):
    """Number of boundary loops among the vertices flagged `on_loop` (n,) bool."""
    e = meshops.boundary_edges(faces)
    e = e[on_loop[e[:, 0]] & on_loop[e[:, 1]]]
    if len(e) == 0:
        return 0
    return len(np.unique(meshops.components(np.c_[e, e[:, 0]], len(on_loop))[e[:, 0]]))
