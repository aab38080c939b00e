"""Texture space: rasterize triangles into a texel grid and sample images bilinearly.

Conventions (design guide): a W×H image's texel (column i, row j) has its centre at
u = (i + ½)/W, v = 1 − (j + ½)/H; row 0 is the top (v = 1).
"""

import numpy as np


def uv_to_pixel(uv, width, height):
    """Texture coordinates (…, 2) to continuous pixel coordinates (x right, y down) (…, 2),
    texel (i, j) covering [i, i+1) × [j, j+1)."""
    uv = np.asarray(uv, np.float64)
    return np.stack([uv[..., 0] * width, (1.0 - uv[..., 1]) * height], axis=-1)


def texel_uv(width, height):
    """Texture coordinates (H, W, 2) of every texel centre."""
    i, j = np.meshgrid(np.arange(width), np.arange(height))
    return np.stack([(i + 0.5) / width, 1.0 - (j + 0.5) / height], axis=-1)


def rasterize(uv, faces, width, height, depth=None):
    """Which triangle covers each texel centre, and where.

    uv: (n, 2) texture coordinates of the vertices; faces: (m, 3); depth: optional (n,) per-vertex
    depth — where triangles overlap, the one with the largest interpolated depth wins (the
    outermost surface, as a scanner's texture shows it); otherwise the lowest index wins.
    Triangles with a missing (NaN) corner are skipped.
    Returns (triangle (H, W) int64, −1 where no triangle; barycentric (H, W, 3) float64).
    """
    P = uv_to_pixel(uv, width, height)[faces]  # (m, 3, 2)
    ok = np.isfinite(P).all(axis=(1, 2))
    tri_ids = np.flatnonzero(ok)
    P = P[ok]
    p0, p1, p2 = P[:, 0], P[:, 1], P[:, 2]  # (P.min(axis=1) is slower over the short axis)
    lo = np.floor(np.minimum(np.minimum(p0, p1), p2) - 0.5).astype(np.int64)
    hi = np.ceil(np.maximum(np.maximum(p0, p1), p2) - 0.5).astype(np.int64)
    lo = np.clip(lo, 0, [width - 1, height - 1])
    hi = np.clip(hi, -1, [width - 1, height - 1])
    spans = np.maximum(hi - lo + 1, 0)  # (m, 2) texel columns, rows of each box
    coef = _barycentric_coefficients(P)  # (m, 2, 3): λ1, λ2 = coef @ (x, y, 1)
    pix, tri, bary = [], [], []
    # group triangles by the size of their bounding box, columns × rows, each up to 8 as it is
    # and larger ones rounded up to a power of two (class k: 2^(k−5)); vectorized within a group
    k = np.where(spans <= 8, spans, 5 + np.ceil(np.log2(np.maximum(spans, 1))).astype(np.int64))
    group = k[:, 0] * 64 + k[:, 1]
    todo = np.flatnonzero((spans > 0).all(axis=1))
    for g in np.flatnonzero(np.bincount(group[todo])):
        sel = todo[group[todo] == g]
        sx, sy = (int(v) if v <= 8 else 1 << int(v - 5) for v in k[sel[0]])
        ox, oy = np.arange(sx), np.arange(sy)
        for chunk in np.array_split(sel, len(sel) * sx * sy // 2_000_000 + 1):
            if len(chunk) == 0:
                continue
            x = lo[chunk, 0, None] + ox  # (c, sx) texel columns, (c, sy) rows of each box
            y = lo[chunk, 1, None] + oy
            cx, cy = x + 0.5, y + 0.5
            c = coef[chunk]
            # (c, sy rows, sx columns), each λ summed as c0·x + c1·y + c2 in that order
            l1 = ((c[:, 0, 0, None] * cx)[:, None, :] + (c[:, 0, 1, None] * cy)[:, :, None]
                  + c[:, 0, 2, None, None])
            l2 = ((c[:, 1, 0, None] * cx)[:, None, :] + (c[:, 1, 1, None] * cy)[:, :, None]
                  + c[:, 1, 2, None, None])
            l0 = 1.0 - l1 - l2
            eps = -1e-9
            inside = ((l0 >= eps) & (l1 >= eps) & (l2 >= eps)
                      & (x <= hi[chunk, 0, None])[:, None, :] & (y <= hi[chunk, 1, None])[:, :, None])
            r, qy, qx = np.nonzero(inside)
            pix.append(y[r, qy] * width + x[r, qx])
            tri.append(chunk[r])
            bary.append(np.stack([l0[r, qy, qx], l1[r, qy, qx], l2[r, qy, qx]], axis=1))
    triangle = np.full(height * width, -1, np.int64)
    barycentric = np.zeros((height * width, 3))
    if pix:
        pix, tri, bary = np.concatenate(pix), np.concatenate(tri), np.concatenate(bary)
        # each texel's winner: the largest depth (a NaN loses), then the triangle of the
        # smaller square box (side the next power of two of its longer side), then the lower
        # index; without depth the lower index
        win = np.ones(len(pix), bool)
        rank = tri
        if depth is not None and len(pix):
            d = (np.asarray(depth, np.float64)[faces[tri_ids[tri]]] * bary).sum(1)
            d[np.isnan(d)] = -np.inf
            top = np.full(height * width, -np.inf)
            np.maximum.at(top, pix, d)
            win = d == top[pix]
            side = np.ceil(np.log2(np.maximum(spans.max(axis=1), 1))).astype(np.int64)
            rank = side[tri] * len(P) + tri
        best = np.full(height * width, np.iinfo(np.int64).max)
        np.minimum.at(best, pix[win], rank[win])
        first = win & (rank == best[pix])
        triangle[pix[first]] = tri_ids[tri[first]]
        barycentric[pix[first]] = bary[first]
    return triangle.reshape(height, width), barycentric.reshape(height, width, 3)


def _barycentric_coefficients(T):
    """Affine maps (m, 2, 3) from pixel (x, y, 1) to barycentric (λ1, λ2) of triangles T (m, 3, 2);
    degenerate triangles get maps that put every point outside."""
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    v0, v1 = b - a, c - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    bad = np.abs(den) < 1e-15
    den = np.where(bad, 1.0, den)
    # λ1 = ((x−ax)·v1y − (y−ay)·v1x)/den, λ2 = ((y−ay)·v0x − (x−ax)·v0y)/den
    r1 = np.stack([v1[:, 1], -v1[:, 0], -a[:, 0] * v1[:, 1] + a[:, 1] * v1[:, 0]], 1) / den[:, None]
    r2 = np.stack([-v0[:, 1], v0[:, 0], a[:, 0] * v0[:, 1] - a[:, 1] * v0[:, 0]], 1) / den[:, None]
    coef = np.stack([r1, r2], axis=1)
    coef[bad] = [[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]]
    return coef


def sample_bilinear(image, uv):
    """Sample (H, W, C) `image` at texture coordinates uv (p, 2), bilinearly, clamped at the edge.

    Returns (values (p, C), taps (p, 4) flat indices of the four texels used).
    """
    h, w = image.shape[:2]
    xy = uv_to_pixel(uv, w, h) - 0.5
    x0 = np.floor(xy[:, 0])
    y0 = np.floor(xy[:, 1])
    fx, fy = xy[:, 0] - x0, xy[:, 1] - y0
    xs = np.clip(np.stack([x0, x0 + 1]), 0, w - 1).astype(np.int64)
    ys = np.clip(np.stack([y0, y0 + 1]), 0, h - 1).astype(np.int64)
    flat = image.reshape(h * w, -1)
    taps = np.stack([ys[0] * w + xs[0], ys[0] * w + xs[1], ys[1] * w + xs[0], ys[1] * w + xs[1]], 1)
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    return np.einsum("pk,pkc->pc", wts, flat[taps]), taps
