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
"""

import numpy as np

from facecli.geometry.closest import closest_points, interpolate
from facecli.geometry.projection import fit_cylinder, radial_depth
from facecli.geometry.raster import rasterize, sample_bilinear, texel_uv
from facecli.geometry.tps import tps_apply, tps_fit

HIDDEN_TOLERANCE_MM = 1.5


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


BAND_TEXELS = 1 << 22  # a large scan texture is rasterized this many texels at a time


def scan_coverage(scan, image_shape):
    """Where a scan's texture image shows the scan, and how far out.

    scan: cleaned Mesh with uv (NaN where unknown); image_shape (h, w). Returns dict:
    covered (h, w) bool, texels whose centre some scan triangle covers, eroded by one texel so
    that bilinear samples never reach the background; depth (h, w) float64 radial depth of the
    outermost surface (NaN outside, or None without a cylindrical fit); cylinder (fit_cylinder's
    dict). An image of more than BAND_TEXELS texels is rasterized in bands of rows, so memory
    beyond the two (h, w) results stays bounded.
    """
    from scipy.ndimage import binary_erosion

    h, w = image_shape[:2]
    cyl = fit_cylinder(scan.vertices, scan.uv)
    vdepth = radial_depth(cyl, scan.vertices) if cyl is not None else None
    covered = np.zeros((h, w), bool)
    depth = None if vdepth is None else np.full((h, w), np.nan)
    for r0, r1, uv, faces in _bands(scan, w, h):
        tri, bary = rasterize(uv, faces, w, r1 - r0, vdepth)
        hit = tri >= 0
        covered[r0:r1] = hit
        if depth is not None:
            depth[r0:r1][hit] = (vdepth[faces[tri[hit]]] * bary[hit]).sum(1)
        del tri, bary
    return {"covered": binary_erosion(covered, np.ones((3, 3), bool)), "depth": depth,
            "cylinder": cyl}


def _bands(scan, w, h):
    """(first row, end row, uv, faces) for each band of rows of a w × h scan texture, each an
    image of its own: uv moved so that rows r0..r1 of the texture are its rows, and only the
    faces that reach the band. A texture of at most BAND_TEXELS texels is one band, as is."""
    rows = max(1, BAND_TEXELS // w)
    if rows >= h:
        yield 0, h, scan.uv, scan.faces
        return
    y = (1.0 - scan.uv[:, 1]) * h  # pixel rows of the vertices (raster.uv_to_pixel's)
    fy = y[scan.faces]
    top, bottom = fy.min(axis=1), fy.max(axis=1)  # NaN for a face with a missing corner
    del fy
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        sel = (bottom >= r0 - 1) & (top <= r1 + 1)
        yield r0, r1, np.stack([scan.uv[:, 0], 1.0 - (y - r0) / (r1 - r0)], axis=1), scan.faces[sel]


def warp_dense(template_faces, texel_triangle, texel_bary, registered, valid, scan, image,
               coverage, hidden_tolerance=HIDDEN_TOLERANCE_MM):
    """Dense texture warp through the registration.

    template_faces (m, 3); texel_triangle (q,), texel_bary (q, 3) from template_texels;
    registered (n, 3) the template's points on the scan (scan frame), valid (n,) bool;
    scan: the cleaned Mesh (with uv); image (h, w, 3) linear RGB; coverage: scan_coverage.
    Returns (rgb (q, 3) linear, ok (q,) bool, where (q, 3) the scan surface point each texel's
    colour came from, mm).
    """
    corners = template_faces[texel_triangle]
    points = np.einsum("qk,qkd->qd", texel_bary, registered[corners])
    _, stri, where, sbary = closest_points(scan.vertices, scan.faces, points)
    suv = interpolate(scan.uv, scan.faces, stri, sbary)
    ok = valid[corners].all(1) & np.isfinite(suv).all(1)
    suv = np.where(ok[:, None], suv, 0.5)
    rgb, taps = sample_bilinear(image, suv)
    ok &= coverage["covered"].ravel()[taps].all(1)
    if coverage["depth"] is not None:
        # NaN (no surface) in a tap makes `shown` NaN and the test False: hidden (no copy)
        shown, _ = sample_bilinear(coverage["depth"][:, :, None], suv)
        ok &= radial_depth(coverage["cylinder"], where) >= shown[:, 0] - hidden_tolerance
    return rgb, ok, where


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
                 template_landmark_uv=None, scan_landmark_uv=None):
    """A scan's texture in the template's texture space, as texwarp writes it.

    template: the pruned template Mesh (its uv define the texture space); scan: the cleaned
    scan Mesh with uv; image (h, w, 3) its texture, linear RGB; size (W, H). method 'dense'
    needs `registered`, the scan's registration Mesh (template topology, property `valid`);
    'tps' needs the landmarks' texture coordinates (9, 2) on template and scan. Returns (RGBA
    (H, W, 4) float32: linear RGB, alpha 1 where the scan supplies the texel, else 0 (and
    black); the template's texture mask (H, W) bool). Raises InputError when the inputs do not
    belong together.
    """
    from facecli.errors import InputError

    width, height = size
    mask, ttri, tbary = template_texels(template.vertices, template.faces, template.uv, width,
                                        height)
    coverage = scan_coverage(scan, image.shape)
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
