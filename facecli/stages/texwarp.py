"""Warp a scan's texture map into the template's texture space.

Two methods:
- `dense`: every template texel is traced to its template triangle, to the registered points on
  the scan, to the scan's texture coordinate there, and sampled;
- `tps`: the paper's — a 2-D thin-plate spline through the landmarks' texture coordinates maps
  template texture space onto the scan's texture map.
Both crop to the template's texture mask (the texels its triangles cover, inside its closed
boundary loop) and flag texels they cannot trust: no scan surface there (holes, missing texture
coordinates), a point the scan's texture does not show (hidden behind a more outward surface of
a cylindrical texture), or a sample that would blend in the image's background.

A scan's colour may live in a texture image (per-vertex texture coordinates, or per-corner ones
on an atlas with seams: Mesh.faces_uv) or on its vertices (Mesh.colors, no image): `dense` then
interpolates the vertex colours barycentrically at each texel's point on the scan's triangles,
in linear light.
"""

import numpy as np

from facecli.geometry.projection import fit_cylinder, radial_depth
from facecli.geometry.raster import rasterize, sample_bilinear, texel_uv
from facecli.geometry.tps import tps_apply, tps_fit

HIDDEN_TOLERANCE_MM = 1.5
MIN_DEPTH_TEXELS = 16  # scan textures smaller than this per side get no hidden-surface test


def template_texels(vertices, faces, uv, width, height):
    """The model's texture space: which template triangle each texel of a W×H map shows.

    vertices (n, 3), faces (m, 3), uv (n, 2) of the (pruned) template. Where the template's own
    texture map folds (a cylindrical map under the nose), the outermost surface wins.
    Returns (mask (H, W) bool, triangle (q,), barycentric (q, 3)) for the q texels in the mask,
    in row-major order.
    """
    cyl = fit_cylinder(vertices, uv)
    depth = radial_depth(cyl, vertices) if cyl is not None else None
    tri, bary = rasterize(uv, faces, width, height, depth)
    mask = tri >= 0
    return mask, tri[mask], bary[mask]


# --- the texture space, computed once per template -----------------------------------------
# template_texels is the same for every scan: prune writes it beside the pruned template
# (TEMPLATE.texels.npz) and texwarp reads it back when its key matches (else computes it).
# TEXELS_VERSION is part of the key: change it whenever template_texels would give other arrays.
TEXELS_VERSION = 1
TEXELS_SUFFIX = ".texels.npz"


def texels_path(template_path):
    """Where the texture space of the template PLY `template_path` is kept: beside it."""
    return template_path.with_suffix(TEXELS_SUFFIX)


def texels_key(template_bytes, size):
    """The texture space's identity (sha256 hex): the template PLY's bytes, size (W, H) and
    TEXELS_VERSION. Another template, a changed one or another size has another key."""
    import hashlib

    h = hashlib.sha256(f"facecli texels {TEXELS_VERSION} {size[0]}x{size[1]}\n".encode())
    h.update(template_bytes)
    return h.hexdigest()


def texels_bytes(key, mask, triangle, bary):
    """template_texels' arrays (mask (H, W) bool, triangle (q,), bary (q, 3) float64) and their
    key as the bytes of an .npz (no pickles; the same texture space gives the same bytes, so
    prune can leave an unchanged file as it is)."""
    import io

    buf = io.BytesIO()
    np.savez(buf, key=np.array(key), mask=np.asarray(mask, bool),
             triangle=np.asarray(triangle, np.int32), barycentric=np.asarray(bary, np.float64))
    return buf.getvalue()


def read_texels(path, key, size, n_faces):
    """The texture space kept at `path` if it is the one of `key` (texels_key), size (W, H) and
    a template of n_faces faces: (mask (H, W) bool, triangle (q,) int64, bary (q, 3) float64);
    None when the file is missing, unreadable, of another key or not well formed (the caller
    computes it then). Reads arrays only (no pickles)."""
    import zipfile

    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):  # a bare .npy
            return None
        with z:
            if set(z.files) != {"key", "mask", "triangle", "barycentric"} or str(z["key"]) != key:
                return None
            mask, tri, bary = z["mask"], z["triangle"], z["barycentric"]
    except (OSError, ValueError, EOFError, MemoryError, zipfile.BadZipFile):
        return None  # MemoryError: a header that claims more texels than there is memory
    q = int(mask.sum()) if mask.dtype == bool else -1
    if (mask.dtype != bool or mask.shape != (size[1], size[0]) or tri.shape != (q,)
            or tri.dtype != np.int32 or bary.shape != (q, 3) or bary.dtype != np.float64
            or (q and (tri.min() < 0 or tri.max() >= n_faces))):
        return None
    return mask, tri.astype(np.int64), bary


BAND_TEXELS = 1 << 22  # a large scan texture is rasterized this many texels at a time


def scan_coverage(scan, image_shape):
    """Where a scan's texture image shows the scan, and how far out.

    scan: cleaned Mesh with uv (NaN where unknown); image_shape (h, w). Returns dict:
    covered (h, w) bool, texels whose centre some scan triangle covers, eroded by one texel so
    that bilinear samples never reach the background; hit (h, w) bool, the same not eroded; depth (h, w) float64 radial depth of the
    outermost surface (NaN outside, or None without a cylindrical fit); cylinder (fit_cylinder's
    dict). An image of more than BAND_TEXELS texels is rasterized in bands of rows, so memory
    beyond the two (h, w) results stays bounded.
    """
    h, w = image_shape[:2]
    # the hidden-surface test compares a point's depth with the image's depth at its texel: an
    # image of a few texels per side has one depth for a large part of the face (a 1 × 1
    # texture: one for all of it), which would call most of the surface hidden
    cyl = fit_cylinder(scan.vertices, scan.uv) if min(h, w) >= MIN_DEPTH_TEXELS else None
    uv_points, uv_faces, vertex = scan.uv_mesh()  # per corner on an atlas with seams
    vdepth = radial_depth(cyl, scan.vertices)[vertex] if cyl is not None else None
    covered = np.zeros((h, w), bool)
    depth = None if vdepth is None else np.full((h, w), np.nan)
    for r0, r1, uv, faces in _bands(uv_points, uv_faces, w, h):
        tri, bary = rasterize(uv, faces, w, r1 - r0, vdepth)
        hit = tri >= 0
        covered[r0:r1] = hit
        if depth is not None:
            depth[r0:r1][hit] = (vdepth[faces[tri[hit]]] * bary[hit]).sum(1)
        del tri, bary
    return {"covered": _erode(covered), "hit": covered,
            "depth": depth, "cylinder": cyl}


def _erode(mask):
    """mask (h, w) bool eroded by one texel: True where the texel and its eight neighbours are.
    Outside the image counts as True (scipy.ndimage.binary_erosion with a 3 × 3 square and
    border_value=1): a bilinear sample's taps are clamped at the image's edge, so beyond it
    lies the edge texel itself, never background. (Counting it False left an image of one or
    two texels per side no texel at all: a 1 × 1 texture warped to nothing.)"""
    h, w = mask.shape
    padded = np.ones((h + 2, w + 2), bool)
    padded[1:-1, 1:-1] = mask
    out = mask.copy()
    for dy in range(3):
        for dx in range(3):
            out &= padded[dy:dy + h, dx:dx + w]
    return out


def _bands(uv, faces, w, h):
    """(first row, end row, uv, faces) for each band of rows of a w × h scan texture, each an
    image of its own: uv (t, 2) moved so that rows r0..r1 of the texture are its rows, and only
    the faces (m, 3) into uv that reach the band. A texture of at most BAND_TEXELS texels is one
    band, as is."""
    rows = max(1, BAND_TEXELS // w)
    if rows >= h:
        yield 0, h, uv, faces
        return
    y = (1.0 - uv[:, 1]) * h  # pixel rows of the uv points (raster.uv_to_pixel's)
    fy = y[faces]
    top, bottom = fy.min(axis=1), fy.max(axis=1)  # NaN for a face with a missing corner
    del fy
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        sel = (bottom >= r0 - 1) & (top <= r1 + 1)
        yield r0, r1, np.stack([uv[:, 0], 1.0 - (y - r0) / (r1 - r0)], axis=1), faces[sel]


def scan_uv_at(scan, triangle, bary):
    """Texture coordinates (q, 2) of points on a scan's triangles (q,) at barycentric (q, 3):
    through every corner's own texture coordinate (an atlas's seams stay sharp); NaN where a
    corner has none."""
    corners = (scan.uv_table[scan.faces_uv[triangle]] if scan.faces_uv is not None
               else scan.uv[scan.faces[triangle]])
    return np.einsum("qk,qkd->qd", bary, corners)


def warp_dense(template_faces, texel_triangle, texel_bary, registered, valid, scan, image,
               coverage, hidden_tolerance=HIDDEN_TOLERANCE_MM):
    """Dense texture warp through the registration.

    template_faces (m, 3); texel_triangle (q,), texel_bary (q, 3) from template_texels;
    registered (n, 3) the template's points on the scan (scan frame), valid (n,) bool;
    scan: the cleaned Mesh (with uv, per corner where it has seams); image (h, w, 3) linear
    RGB; coverage: scan_coverage. With image None, the colour is the scan's vertex colours
    (scan.colors, sRGB-encoded), decoded to linear light and interpolated over its triangles
    (coverage unused). Returns (rgb (q, 3) linear, ok (q,) bool, where (q, 3) the scan surface
    point each texel's colour came from, mm).
    """
    from facecli.geometry.closest import closest_points, interpolate  # igl: not for prune

    corners = template_faces[texel_triangle]
    points = np.einsum("qk,qkd->qd", texel_bary, registered[corners])
    _, stri, where, sbary = closest_points(scan.vertices, scan.faces, points)
    if image is None:
        from facecli.formats.images import srgb_to_linear

        colour = srgb_to_linear(scan.colors).astype(np.float64)
        rgb = interpolate(colour, scan.faces, stri, sbary).astype(np.float32)
        return rgb, valid[corners].all(1), where
    suv = scan_uv_at(scan, stri, sbary)
    ok = valid[corners].all(1) & np.isfinite(suv).all(1)
    suv = np.where(ok[:, None], suv, 0.5)
    rgb, taps = sample_bilinear(image, suv)
    inside = coverage["covered"].ravel()[taps].all(1)
    shown = None
    if coverage["depth"] is not None:
        # NaN (no surface) in a tap makes `shown` NaN and the test False: hidden (no copy)
        shown = sample_bilinear(coverage["depth"][:, :, None], suv)[0][:, 0]
    if scan.faces_uv is not None:
        # an atlas: a chart's edge (a seam) runs through the face, and the texels along it
        # have taps outside their chart; take the nearest texel of the chart instead
        edge = ok & ~inside
        tap = _nearest_hit(suv[edge], taps[edge], coverage["hit"])
        got = tap >= 0
        idx = np.flatnonzero(edge)[got]
        rgb[idx] = image.reshape(-1, image.shape[2])[tap[got]]
        inside[idx] = True
        if shown is not None:
            shown[idx] = coverage["depth"].ravel()[tap[got]]
    ok &= inside
    if shown is not None:
        ok &= radial_depth(coverage["cylinder"], where) >= shown - hidden_tolerance
    return rgb, ok, where


def _nearest_hit(uv, taps, hit):
    """For samples at uv (p, 2) with bilinear taps (p, 4) (flat texel indices) into an image
    whose texels `hit` (h, w) a scan triangle covers: the covered tap nearest each sample, or
    −1 where none is covered."""
    h, w = hit.shape
    xy = np.stack([uv[:, 0] * w, (1.0 - uv[:, 1]) * h], axis=1)  # raster.uv_to_pixel
    centre = np.stack([taps % w + 0.5, taps // w + 0.5], axis=-1)  # (p, 4, 2)
    d = ((centre - xy[:, None, :]) ** 2).sum(-1)
    d[~hit.ravel()[taps]] = np.inf
    best = np.argmin(d, axis=1)
    return np.where(np.isfinite(d.min(axis=1, initial=np.inf)),
                    np.take_along_axis(taps, best[:, None], 1)[:, 0], -1)


def warp_tps(template_uv_texels, template_landmark_uv, scan_landmark_uv, image, coverage):
    """The paper's texture warp: a 2-D TPS through the landmarks' texture coordinates.

    template_uv_texels (q, 2) texture coordinates of the mask texels; landmark uv (9, 2) each.
    Returns (rgb (q, 3), ok (q,) bool: the sample lies inside the scanned part of the image).
    """
    suv = np.clip(tps_apply(tps_fit(template_landmark_uv, scan_landmark_uv), template_uv_texels),
                  0.0, 1.0)
    rgb, taps = sample_bilinear(image, suv)
    return rgb, coverage["covered"].ravel()[taps].all(1)


def texel_coordinates(mask):
    """Texture coordinates (q, 2) of the texel centres in `mask` (H, W), row-major."""
    h, w = mask.shape
    return texel_uv(w, h)[mask]


def warp_texture(template, scan, image, size, method="dense", registered=None,
                 template_landmark_uv=None, scan_landmark_uv=None, texels=None):
    """A scan's texture in the template's texture space, as texwarp writes it.

    template: the pruned template Mesh (its uv define the texture space); scan: the cleaned
    scan Mesh with uv; image (h, w, 3) its texture, linear RGB, or None for a scan whose colour
    is on its vertices (scan.colors; 'dense' only); size (W, H). method 'dense'
    needs `registered`, the scan's registration Mesh (template topology, property `valid`);
    'tps' needs the landmarks' texture coordinates (9, 2) on template and scan; texels: the
    template's texture space at `size` (template_texels' three arrays, e.g. read_texels'), or
    None to compute it. Returns (RGBA
    (H, W, 4) float32: linear RGB, alpha 1 where the scan supplies the texel, else 0 (and
    black); the template's texture mask (H, W) bool). Raises InputError when the inputs do not
    belong together.
    """
    from facecli.errors import InputError

    width, height = size
    if template.uv is None:
        raise InputError("the template has no texture coordinates (a shape-only template)")
    if image is None and (scan.colors is None or method != "dense"):
        raise InputError("the scan has no texture image" + (
            "" if scan.colors is None else " (its colour is on its vertices: --method dense "
                                           "warps it, tps needs a texture map)"))
    mask, ttri, tbary = texels or template_texels(template.vertices, template.faces, template.uv,
                                                  width, height)
    coverage = scan_coverage(scan, image.shape) if image is not None else None
    if method == "dense":
        if len(registered.vertices) != len(template.vertices):
            raise InputError(f"{len(registered.vertices)} vertices, the template has "
                             f"{len(template.vertices)}")
        valid = registered.props.get("valid", np.ones(len(registered.vertices))) > 0
        rgb, ok, _ = warp_dense(template.faces, ttri, tbary, registered.vertices, valid, scan,
                                image, coverage)
    elif method == "tps":
        if not (np.isfinite(template_landmark_uv).all() and np.isfinite(scan_landmark_uv).all()):
            raise InputError("a landmark has no texture coordinate")
        rgb, ok = warp_tps(texel_coordinates(mask), template_landmark_uv, scan_landmark_uv,
                           image, coverage)
    else:
        raise ValueError(f"unknown texture warp method {method!r}")
    out = np.zeros((height, width, 4), np.float32)
    out[mask, :3] = np.where(ok[:, None], rgb, 0.0)
    out[mask, 3] = ok
    return out, mask
