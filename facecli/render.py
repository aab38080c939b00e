"""Offscreen rendering of textured, shaded face meshes: OpenGL through EGL (moderngl), no display.

Rendering runs on whatever OpenGL driver EGL offers; on a machine without a GPU that is Mesa's
software rasterizer (llvmpipe, Debian packages libegl1 libegl-mesa0 libgl1-mesa-dri, which
scripts/system-deps.sh installs). One context per process is created on first use and reused.

Coordinates are the meshes' own (mm). Images are (H, W, 4) float32: RGB sRGB-encoded in [0, 1]
already composited over the background, alpha = coverage (1 where the mesh is, 0 on the
background), row 0 at the top.

The viewing frame is computed from the face (`face_frame`): from its landmarks when known, else
from its shape (principal axes, mirror symmetry, the nose and its profile: a cropped face, a
whole head or a head-and-shoulders bust); scans come in any pose and
templates with any texture layout, so neither an axis nor the UV layout is assumed. Shading is done in linear light (textures are decoded from sRGB, lit, re-encoded).
"""

from dataclasses import dataclass, field

import numpy as np

from facecli.errors import FaceCliError

# a neutral skin tone (sRGB) for meshes without a texture or texels outside the texture's mask
SKIN = (0.80, 0.66, 0.57)
BACKGROUND = (1.0, 1.0, 1.0)


class RenderError(FaceCliError):
    """Offscreen OpenGL is not available (exit code 1)."""


# --------------------------------------------------------------------------------- the frame

@dataclass
class Frame:
    """A face's viewing frame: centre (3,) mm and orthonormal right, up, normal (3,) each.

    `right` and `up` are as an observer facing the face sees them; `normal` points out of the
    face, towards that observer (the way the nose points); right × up = normal.
    """

    center: np.ndarray
    right: np.ndarray
    up: np.ndarray
    normal: np.ndarray

    def rotation(self):
        """(3, 3) rotation with rows right, up, normal: R @ (p − center) gives frame coords."""
        return np.stack([self.right, self.up, self.normal])


def face_frame(vertices, uv=None, landmarks=None):
    """The viewing frame of a face mesh, from the face itself (never from the mesh's axes).

    vertices (n, 3) mm; landmarks (9, 3) mm in facecli's order, or None; uv (n, 2) texture
    coordinates (u right, v up, NaN missing) or None.

    With landmarks (`landmark_frame`): normal = the nose tip's side of the plane through the
    eye and mouth corners, up = chin → nose_bridge made orthogonal to it, right = up × normal
    (the observer's right). Without (`shape_frame`): from the shape alone. The texture
    coordinates only break a tie the shape leaves open (a face without a nose); the UV layout
    never decides the frame on its own. The centre is the vertices' mean. Returns a Frame.
    """
    V = np.asarray(vertices, np.float64)
    center = V[np.isfinite(V).all(1)].mean(0)
    if landmarks is not None:
        frame = landmark_frame(landmarks, center)
        if frame is not None:
            return frame
    return shape_frame(V, uv)


def landmark_frame(landmarks, center=None):
    """The Frame of the nine landmarks (9, 3) mm (facecli's order), or None when they do not
    span one (collinear, coincident, or not finite).

    normal: the unit normal of the least-squares plane through mouth_left, mouth_right and the
    four eye corners, on the nose tip's side; up: nose_bridge − chin without its component
    along the normal; right = up × normal, the observer's right (left_eye_* lie towards −right
    on a face that is not mirrored). center (3,) defaults to the landmarks' mean.
    """
    L = np.asarray(landmarks, np.float64).reshape(-1, 3)
    if len(L) < 9 or not np.isfinite(L[:9]).all():
        return None
    plane = L[[1, 2, 4, 5, 7, 8]]
    c = plane.mean(0)
    _, s, Vt = np.linalg.svd(plane - c)
    normal = Vt[2]
    tip = np.dot(L[3] - c, normal)
    if s[1] < 1e-6 * max(s[0], 1e-12) or abs(tip) < 1e-9:
        return None
    normal = normal if tip > 0 else -normal
    up = L[6] - L[0]
    up = up - np.dot(up, normal) * normal
    if np.linalg.norm(up) < 1e-9:
        return None
    up /= np.linalg.norm(up)
    right = np.cross(up, normal)
    return Frame(L.mean(0) if center is None else np.asarray(center, np.float64),
                 right, up, normal)


# the nose profile: depth of the midline this far (mm) above and below the nose tip, in bands
# NOSE_STRIP wide and NOSE_BAND high; the side nearer the viewer is up (the nasal ridge rises
# slowly towards the bridge, below the tip the profile drops to the lip: 10-20 mm on faces)
NOSE_OFFSETS = (8.0, 12.0, 16.0)
NOSE_STRIP, NOSE_BAND, NOSE_TIE, NOSE_DEPTH = 6.0, 2.0, 2.0, 40.0
# the nose tip: the peak against the surface this far (mm) above, below and beside it, within
# PEAK_SIDE mm of the mirror plane
PEAK_OFFSETS, PEAK_BAND, PEAK_SIDE = (12, 18, 24), 3.0, 30.0
# the face around the nose tip, within this many mm, gives the profile its normal
NOSE_FACE = 50.0
# mirror planes whose residual is within this factor of the best are told apart by the nose
# profile of their midline, when it is stronger by more than PROFILE_TIE mm and a nose's (at
# least PROFILE_NOSE mm: real faces' midlines measured 4.9-8.7 mm, a cut across the nose 0-6.5)
SYMMETRY_TIE, PROFILE_TIE, PROFILE_NOSE = 1.5, 1.0, 4.0


def shape_frame(vertices, uv=None, max_points=10000, seed=0):
    """The viewing frame of a face from its shape alone (vertices (n, 3) mm).

    normal: the least-variance principal axis, signed so the middle of the surface is nearer
    the viewer than its rim (a face bulges); right: of the two other principal axes, the one
    the surface is most mirror-symmetric across (a plane through the most protruding point of
    the middle), refined by iterated mirror pairs; the nose tip: the point near that plane that stands out furthest
    beyond the surface above, below and beside it (`_midline_peak`); on a head or a bust
    (a front and a back, `_two_sided`) the normal is signed by that instead (the side with
    the nose); up: the remaining axis, signed by the nose profile in the frame of the face
    around the tip (the midline above the tip, towards the bridge, stands out further than
    below it, towards the lip). When the profile does not tell (under NOSE_TIE mm: no nose),
    the texture coordinates uv (n, 2) decide the sign (the way v grows), else +y. Points
    further than 4× the median distance from the median point are ignored (scanner junk).
    Returns a Frame centred on the vertices' mean.
    """
    from scipy.spatial import cKDTree

    V = np.asarray(vertices, np.float64)
    finite = np.isfinite(V).all(1)
    center = V[finite].mean(0)
    med = np.median(V[finite], axis=0)
    dist = np.linalg.norm(V - med, axis=1)
    keep = finite & (dist <= 4 * np.median(dist[finite]) + 1e-9)
    idx = np.flatnonzero(keep)
    sub = idx[:: max(1, len(idx) // max_points)]
    P = V[sub]
    if len(P) < 4:
        return Frame(center, np.eye(3)[0], np.eye(3)[1], np.eye(3)[2])
    c = P.mean(0)
    X = P - c
    _, _, Vt = np.linalg.svd(X, full_matrices=False)
    a, b, normal = Vt
    d = X @ normal
    r = np.hypot(X @ a, X @ b)
    if np.corrcoef(r, d)[0, 1] > 0:
        normal = -normal
        d = -d
    # the nose tip: the most protruding point within the middle half of the face
    middle = r <= 0.5 * r.max()
    tip = P[middle][np.argmax(d[middle])] if middle.any() else P[np.argmax(d)]
    tree = cKDTree(P)
    probe = P[np.random.default_rng(seed).permutation(len(P))[:1500]]
    starts = (a, b, (a + b) / np.sqrt(2), (a - b) / np.sqrt(2))
    planes = [_mirror_plane(P, tree, probe, w, tip) for w in starts]
    # bands and strips at least a few vertices wide on a coarse scan
    h = max(1.0, float(np.median(tree.query(probe[:500], k=2)[0][:, 1])))
    planes.sort(key=lambda p: p[1])
    near = [p for p in planes if p[1] <= SYMMETRY_TIE * planes[0][1]]
    right, _, mid = planes[0]
    if len(near) > 1:
        # a face cropped round is nearly as symmetric top to bottom as left to right: of
        # the planes about as symmetric as the best, the midline is the one with a clearly
        # stronger nose profile (the ridge above the tip, the drop to the lip below), not a
        # cut across the nose
        profile = [abs(_plane_profile(V[keep], p, normal, tip, h)) for p in near]
        k = int(np.argmax(profile))
        if profile[k] >= PROFILE_NOSE and profile[k] > profile[0] + PROFILE_TIE:
            right, _, mid = near[k]
    normal = normal - np.dot(normal, right) * right
    normal /= np.linalg.norm(normal)
    up = np.cross(normal, right)
    up /= np.linalg.norm(up)
    tip, rise = _midline_peak(V[keep], mid, right, up, normal, tip, h)
    if _two_sided(P, normal, right, up):
        # a head or a bust: the face is the side with the nose (its back bulges as much)
        back, back_rise = _midline_peak(V[keep], mid, right, -up, -normal, tip, h)
        if back_rise > rise:
            tip, normal, up = back, -normal, -up
    sign = _nose_profile(V[keep], *_nose_frame(V[keep], tip, right, normal, h), h)
    if abs(sign) < NOSE_TIE:
        sign = _uv_sign(V[keep], None if uv is None else np.asarray(uv, np.float64)[keep], up)
    if sign == 0:
        sign = up[1] if up[1] != 0 else 1.0
    if sign < 0:
        up = -up
    right = np.cross(up, normal)
    return Frame(center, right / np.linalg.norm(right), up, normal)


def _plane_profile(V, plane, normal, tip, spacing):
    """The nose profile (`_nose_profile`, mm) of the midline of a mirror plane (its unit
    normal, residual, a point on it: `_mirror_plane`'s triple) on the face V (n, 3) whose
    principal normal is `normal`; `tip` the fallback nose tip."""
    right, _, mid = plane
    n = normal - np.dot(normal, right) * right
    n /= np.linalg.norm(n)
    up = np.cross(n, right)
    peak, _ = _midline_peak(V, mid, right, up, n, tip, spacing)
    return _nose_profile(V, *_nose_frame(V, peak, right, n, spacing), spacing)


def _mirror_plane(P, tree, probe, w, origin, iterations=15):
    """The plane the points P (n, 3) (in `tree`) are most mirror-symmetric across, from the
    plane through `origin` (3,) with unit normal w (3,): each probe point (k, 3) is paired with
    the point of P nearest its mirror image, the plane's normal is the principal direction of
    the pairs' differences and it passes through their midpoints (the nearer half of the pairs
    only). Returns (unit normal (3,), median distance of the mirrored probe points to P, mm,
    a point (3,) on the plane)."""
    c = np.asarray(origin, np.float64)
    for _ in range(iterations):
        mirrored = probe - 2 * ((probe - c) @ w)[:, None] * w
        dist, j = tree.query(mirrored)
        near = dist <= np.median(dist)
        D = probe[near] - P[j[near]]
        _, vecs = np.linalg.eigh(D.T @ D)
        w_new = vecs[:, -1] * (1.0 if vecs[:, -1] @ w >= 0 else -1.0)
        c = ((probe[near] + P[j[near]]) / 2).mean(0)
        converged = w_new @ w > np.cos(np.radians(0.1))
        w = w_new
        if converged:
            break
    mirrored = probe - 2 * ((probe - c) @ w)[:, None] * w
    return w, float(np.median(tree.query(mirrored)[0])), c


def _midline_peak(V, origin, right, up, normal, fallback, spacing=1.0):
    """The nose tip (3,): of the surface within PEAK_SIDE mm of the mirror plane through
    `origin` (a head may be turned or shifted on its body), the point that stands out furthest
    towards the viewer beyond the surface PEAK_OFFSETS mm above, below, left and right of it
    (front-most surfaces on a grid of PEAK_BAND mm cells, or 1.5 vertex spacings (mm) on a
    coarse mesh). The nose stands out of the lip, the bridge and the cheeks alike; a chin not
    above the lip, a collar or a brow not beyond its sides, a chest or a forehead nowhere. The
    sign of `up` is not used. Returns (the tip, its prominence: mm summed over PEAK_OFFSETS),
    (`fallback`, −inf) when no cell has all its neighbours."""
    X = V - origin
    x, y, z = X @ right, X @ up, X @ normal
    step = max(PEAK_BAND, 1.5 * spacing)
    ks = [max(1, int(round(d / step))) for d in PEAK_OFFSETS]
    reach = PEAK_SIDE + (max(ks) + 1) * step
    near = np.abs(x) < reach
    if near.sum() < 10:
        return fallback, -np.inf
    x, y, z = x[near], y[near], z[near]
    col = np.floor((x + reach) / step).astype(np.int64)
    row = np.floor((y - y.min()) / step).astype(np.int64)
    front = np.full((int(row.max()) + 1, int(col.max()) + 1), -np.inf)
    np.maximum.at(front, (row, col), z)
    n, m = front.shape
    prominence = np.zeros_like(front)
    for k in ks:
        if n <= 2 * k or m <= 2 * k:
            return fallback, -np.inf
        pad = np.pad(front, k, constant_values=-np.inf)
        around = np.stack([pad[:n, k:k + m], pad[2 * k:, k:k + m],
                           pad[k:k + n, :m], pad[k:k + n, 2 * k:]]).max(0)
        ok = np.isfinite(around) & np.isfinite(front)
        rise = np.minimum(front - np.where(ok, around, 0.0), NOSE_DEPTH)
        prominence = np.where(ok, prominence + rise, -np.inf)
    centres = (np.arange(m) + 0.5) * step - reach
    prominence[:, np.abs(centres) > PEAK_SIDE] = -np.inf
    best = np.unravel_index(int(np.argmax(prominence)), prominence.shape)
    if not np.isfinite(prominence[best]):
        return fallback, -np.inf
    on = np.flatnonzero((row == best[0]) & (col == best[1]))
    return V[near][on[np.argmax(z[on])]], float(prominence[best])


def _two_sided(P, normal, right, up, cell=10.0, share=0.5):
    """Whether the points P (n, 3) are a head rather than a face's shell: in at least `share`
    of the `cell` mm squares across the view (right, up) they span more than NOSE_FACE mm in
    depth along `normal` (a front and a back)."""
    X = P - P.mean(0)
    ij = np.floor(np.c_[X @ right, X @ up] / cell).astype(np.int64)
    key = np.unique(ij, axis=0, return_inverse=True)[1].ravel()
    z = X @ normal
    hi = np.full(key.max() + 1, -np.inf)
    lo = np.full(key.max() + 1, np.inf)
    np.maximum.at(hi, key, z)
    np.minimum.at(lo, key, z)
    return float(np.mean(hi - lo > NOSE_FACE)) >= share


def _nose_frame(V, tip, right, normal, spacing=1.0):
    """(tip (3,), right, up, normal (3,) each) about the nose tip `tip`: the normal of the face
    around it (the least-variance axis of the surface within NOSE_FACE mm, signed as `normal`
    and square to `right`; a face leans against the body of a bust, a face scan's principal
    plane against its eyes and mouth), the tip the point of the midline within NOSE_DEPTH / 2
    that stands out furthest along it; `up` either way (its sign is what the profile tells)."""
    X = V - tip
    near = np.einsum("ij,ij->i", X, X) < NOSE_FACE ** 2
    if near.sum() < 10:
        return tip, right, np.cross(normal, right), normal
    Y = X[near] - X[near].mean(0)
    n = np.linalg.eigh(Y.T @ Y)[1][:, 0]
    n = n - (n @ right) * right
    if np.linalg.norm(n) < 1e-9:
        n = normal
    n = np.sign(n @ normal or 1.0) * n / np.linalg.norm(n)
    close = (near & (np.abs(X @ right) < max(NOSE_STRIP, 1.5 * spacing))
             & (np.linalg.norm(X, axis=1) < NOSE_DEPTH / 2))
    if close.any():
        tip = V[close][np.argmax(X[close] @ n)]
    return tip, right, np.cross(n, right), n


def _nose_profile(P, tip, right, up, normal, spacing=1.0):
    """Depth (mm) of the midline above the nose tip minus below it, summed over NOSE_OFFSETS
    (positive: `up` points up); 0 when a band is empty. Only the surface within NOSE_DEPTH mm
    behind the tip counts (not the back of a head); the strip and bands widen to 1.5 and 1
    vertex spacings (mm) on a coarse mesh."""
    X = P - tip
    x, y, z = X @ right, X @ up, X @ normal
    half = max(NOSE_BAND, spacing)
    strip = (np.abs(x) < max(NOSE_STRIP, 1.5 * spacing)) & (z > -NOSE_DEPTH)
    total = 0.0
    for dy in NOSE_OFFSETS:
        above = strip & (np.abs(y - dy) < half)
        below = strip & (np.abs(y + dy) < half)
        if not above.any() or not below.any():
            return 0.0
        total += np.median(z[above]) - np.median(z[below])
    return total / len(NOSE_OFFSETS)


def _uv_sign(V, uv, up):
    """+1 when v grows along `up` on the mesh, −1 when against it, 0 without usable uv."""
    if uv is None or len(uv) != len(V):
        return 0.0
    ok = np.isfinite(uv).all(1)
    if ok.sum() < 10 or np.ptp(uv[ok, 1]) < 1e-6:
        return 0.0
    h = (V[ok] - V[ok].mean(0)) @ up
    cor = np.corrcoef(h, uv[ok, 1])[0, 1]
    return 0.0 if not np.isfinite(cor) or abs(cor) < 0.5 else float(np.sign(cor))


# -------------------------------------------------------------------------------- the camera

@dataclass
class Camera:
    """A perspective camera: eye, target and up (3,) mm, vertical field of view in degrees."""

    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fov: float = 15.0
    near: float = 1.0
    far: float = 10000.0

    def view_matrix(self):
        """(4, 4) world → camera (camera looks down −z, y up)."""
        f = self.target - self.eye
        f = f / np.linalg.norm(f)
        r = np.cross(f, self.up)
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        M = np.eye(4)
        M[0, :3], M[1, :3], M[2, :3] = r, u, -f
        M[:3, 3] = -M[:3, :3] @ self.eye
        return M

    def projection_matrix(self, aspect):
        """(4, 4) OpenGL perspective projection for width/height `aspect`."""
        t = 1.0 / np.tan(np.radians(self.fov) / 2)
        n, f = self.near, self.far
        return np.array([[t / aspect, 0, 0, 0], [0, t, 0, 0],
                         [0, 0, (f + n) / (n - f), 2 * f * n / (n - f)], [0, 0, -1, 0]])

    def project(self, points, width, height):
        """Pixel coordinates (p, 2) (x right, y down from the top-left corner) of points (p, 3)."""
        P = np.c_[np.asarray(points, np.float64), np.ones(len(points))]
        clip = P @ (self.projection_matrix(width / height) @ self.view_matrix()).T
        ndc = clip[:, :2] / clip[:, 3:4]
        return np.c_[(ndc[:, 0] + 1) / 2 * width, (1 - ndc[:, 1]) / 2 * height]


VIEWS = ("front", "profile")


def view_camera(frame, view, points, aspect, fov=15.0, margin=1.1):
    """A camera that frames `points` (p, 3) (or a list of such arrays) in `view` of `frame`.

    view: 'front' (looking at the face along −normal) or 'profile' (from the face's own right
    side, so the nose points to the right of the image), or an angle in degrees of rotation
    about `frame.up` from the front view (90 = profile). The points' bounding box in the view,
    enlarged by `margin`, fills the image of width/height `aspect` and is centred in it.
    """
    angle = {"front": 0.0, "profile": 90.0}.get(view, view)
    a = np.radians(float(angle))
    # the direction from the face to the eye
    back = np.cos(a) * frame.normal - np.sin(a) * frame.right
    screen_right = np.cross(frame.up, back)
    P = np.concatenate([np.asarray(p, np.float64).reshape(-1, 3) for p in
                        (points if isinstance(points, (list, tuple)) else [points])])
    X = P - frame.center
    x, y, z = X @ screen_right, X @ frame.up, X @ back
    cx, cy = (x.max() + x.min()) / 2, (y.max() + y.min()) / 2
    half = max((y.max() - y.min()) / 2, (x.max() - x.min()) / 2 / aspect, 1e-3) * margin
    dist = z.max() + half / np.tan(np.radians(fov) / 2)
    target = frame.center + cx * screen_right + cy * frame.up
    eye = target + dist * back
    return Camera(eye, target, frame.up.copy(), fov, near=max(dist - z.max() - 10 * half, 0.1),
                  far=dist - z.min() + 10 * half)


# -------------------------------------------------------------------------------- the layers

@dataclass
class Surface:
    """A triangle mesh to draw: vertices (n, 3) mm, faces (m, 3).

    Colour, in order of preference: `texture` (H, W, 3|4) sRGB in [0, 1] through `uv` (n, 2),
    u right, v up, NaN missing (such vertices, and texels with alpha 0, take `color`);
    `colors` (n, 3) sRGB per vertex; else the uniform `color` (sRGB). `depth_bias` (in units of
    the depth range, e.g. 1e-4) pulls it towards the camera, to draw over a coincident surface.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    colors: np.ndarray | None = None
    color: tuple = SKIN
    depth_bias: float = 0.0
    normals: np.ndarray | None = field(default=None, repr=False)


def fill_outside_mask(rgba):
    """Texture (H, W, 4) with texels of alpha < ½ replaced by the nearest texel inside the mask.

    Keeps bilinear filtering and mipmaps from bleeding black in from outside the mask.
    Returns (H, W, 3) float32, or the RGB unchanged when there is no alpha or nothing masked.
    """
    rgba = np.asarray(rgba, np.float32)
    if rgba.ndim == 2:
        rgba = np.repeat(rgba[:, :, None], 3, axis=2)
    if rgba.shape[2] < 4:
        return np.repeat(rgba, 3, axis=2) if rgba.shape[2] == 1 else rgba[:, :, :3]
    inside = rgba[:, :, 3] >= 0.5
    if inside.all() or not inside.any():
        return rgba[:, :, :3] if inside.any() else np.broadcast_to(
            np.array(SKIN, np.float32), rgba.shape[:2] + (3,)).copy()
    ii, jj = _nearest_inside(inside)
    return rgba[ii, jj, :3]


_NEAREST = {}


def _nearest_inside(inside):
    """Row and column (H, W) of the nearest True texel of mask `inside`; cached per mask (the
    faces of one model share their texture mask)."""
    import hashlib

    from scipy.ndimage import distance_transform_edt

    key = (inside.shape, hashlib.blake2b(np.packbits(inside).tobytes(), digest_size=16).digest())
    if key not in _NEAREST:
        if len(_NEAREST) > 4:
            _NEAREST.clear()
        _, (ii, jj) = distance_transform_edt(~inside, return_indices=True)
        _NEAREST[key] = (ii, jj)
    return _NEAREST[key]


def vertex_normals(vertices, faces):
    """(n, 3) area-weighted unit vertex normals (zero for unused vertices)."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    T = V[F]
    N = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    idx = F.ravel()
    VN = np.stack([np.bincount(idx, np.repeat(N[:, k], 3), minlength=len(V)) for k in range(3)], 1)
    L = np.linalg.norm(VN, axis=1, keepdims=True)
    return np.divide(VN, L, out=np.zeros_like(VN), where=L > 0)


def icospheres(centers, radius, subdivisions=2):
    """Spheres of `radius` mm at centers (k, 3).

    Returns (vertices (k·v, 3), faces (k·f, 3), owner (k·v,): the sphere of each vertex)."""
    t = (1 + 5 ** 0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])
    for _ in range(subdivisions):
        V, F = _subdivide(V, F)
    V = V / np.linalg.norm(V, axis=1, keepdims=True)
    C = np.asarray(centers, np.float64).reshape(-1, 3)
    k = len(C)
    verts = (C[:, None, :] + radius * V[None]).reshape(-1, 3)
    faces = (F[None] + len(V) * np.arange(k)[:, None, None]).reshape(-1, 3)
    return verts, faces, np.repeat(np.arange(k), len(V))


def _subdivide(V, F):
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    mid = len(V) + inv.reshape(3, -1).T  # (m, 3): midpoints of edges 01, 12, 20
    V2 = np.r_[V, (V[uniq[:, 0]] + V[uniq[:, 1]]) / 2]
    a, b, c = F.T
    ab, bc, ca = mid.T
    F2 = np.concatenate([np.c_[a, ab, ca], np.c_[b, bc, ab], np.c_[c, ca, bc], np.c_[ab, bc, ca]])
    return V2, F2


# ------------------------------------------------------------------------------ the renderer

_VERTEX = """
#version 330
uniform mat4 mvp;
uniform mat4 view;
uniform float depth_bias;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec3 in_uv;
out vec3 v_pos;
out vec3 v_normal;
out vec3 v_color;
out vec3 v_uv;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    gl_Position.z -= depth_bias * gl_Position.w;
    v_pos = (view * vec4(in_pos, 1.0)).xyz;
    v_normal = mat3(view) * in_normal;
    v_color = in_color;
    v_uv = in_uv;
}
"""

_FRAGMENT = """
#version 330
uniform int mode;          // 0 uniform colour, 1 vertex colours, 2 texture
uniform vec3 base_color;   // linear
uniform sampler2D tex;
in vec3 v_pos;
in vec3 v_normal;
in vec3 v_color;
in vec3 v_uv;              // u, v, 1 when the vertex has texture coordinates
out vec4 f_color;

vec3 to_srgb(vec3 c) {
    c = clamp(c, 0.0, 1.0);
    return mix(c * 12.92, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}

void main() {
    vec3 albedo = base_color;
    if (mode == 1) albedo = v_color;
    if (mode == 2 && v_uv.z > 0.999) albedo = texture(tex, v_uv.xy).rgb;
    vec3 n = normalize(v_normal);
    vec3 e = normalize(-v_pos);
    if (dot(n, e) < 0.0) n = -n;               // two-sided: scans have either winding
    vec3 key = normalize(vec3(-0.45, 0.55, 1.0));
    vec3 fill = normalize(vec3(0.7, -0.15, 0.7));
    float diffuse = 0.72 * max(dot(n, key), 0.0) + 0.22 * max(dot(n, fill), 0.0) + 0.16;
    float spec = 0.10 * pow(max(dot(n, normalize(key + e)), 0.0), 28.0);
    f_color = vec4(to_srgb(albedo * diffuse + spec), 1.0);
}
"""

_CONTEXT = {}
GL_SRGB8_ALPHA8 = 0x8C43


def _gl():
    """The process's moderngl context and shader program (created on first use)."""
    if "ctx" not in _CONTEXT:
        try:
            import moderngl
        except ImportError as e:
            raise RenderError(f"rendering needs the moderngl package ({e}); run `make venv`") \
                from None
        try:
            ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as e:  # glcontext raises plain Exceptions for a missing driver
            raise RenderError(
                f"no offscreen OpenGL (EGL) here ({str(e).strip() or type(e).__name__}); install "
                "Debian's libegl1 libegl-mesa0 libgl1-mesa-dri (scripts/system-deps.sh)") from None
        prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        _CONTEXT.update(ctx=ctx, prog=prog, fbos={})
    return _CONTEXT


def gl_info():
    """The OpenGL renderer and version strings, e.g. 'llvmpipe (LLVM 15.0.6, 256 bits)'."""
    ctx = _gl()["ctx"]
    return f"{ctx.info['GL_RENDERER']}, OpenGL {ctx.info['GL_VERSION']}"


def _framebuffers(ctx, width, height, samples):
    key = (width, height, samples)
    fbos = _CONTEXT["fbos"]
    if key not in fbos:
        if len(fbos) > 8:
            for f in fbos.values():
                for x in f:
                    x.release()
            fbos.clear()
        ms = ctx.framebuffer(ctx.renderbuffer((width, height), 4, samples=samples),
                             ctx.depth_renderbuffer((width, height), samples=samples))
        out = ctx.framebuffer(ctx.renderbuffer((width, height), 4))
        fbos[key] = (ms, out)
    return fbos[key]


def srgb_to_linear(c):
    c = np.asarray(c, np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def render(surfaces, camera, width=800, height=800, background=BACKGROUND, samples=4):
    """Draw `surfaces` (a list of Surface) through `camera` into a (height, width, 4) image.

    Returns float32 RGBA: RGB sRGB composited over `background`, alpha = coverage. Multisampled
    (`samples` per pixel) against jagged edges.
    """
    import moderngl

    g = _gl()
    ctx, prog = g["ctx"], g["prog"]
    ms, out = _framebuffers(ctx, width, height, samples)
    ms.use()
    bg = tuple(float(x) for x in background)
    ctx.clear(*bg, 0.0)
    ctx.enable(moderngl.DEPTH_TEST)
    ctx.disable(moderngl.CULL_FACE)
    view = camera.view_matrix()
    mvp = camera.projection_matrix(width / height) @ view
    prog["mvp"].write(mvp.T.astype("f4").tobytes())
    prog["view"].write(view.T.astype("f4").tobytes())
    released = []
    try:
        for s in surfaces:
            released += _draw(ctx, prog, s)
        ctx.copy_framebuffer(out, ms)
        raw = out.read(components=4, dtype="f1")
    except moderngl.Error as e:
        raise RenderError(f"OpenGL failed while drawing ({e})") from None
    finally:
        for r in released:
            r.release()
    img = np.frombuffer(raw, np.uint8).reshape(height, width, 4)[::-1].astype(np.float32) / 255.0
    # the alpha channel was cleared to 0 and written as 1: after the resolve it is coverage
    return np.ascontiguousarray(img)


def _draw(ctx, prog, s):
    import moderngl

    V = np.ascontiguousarray(s.vertices, np.float32)
    F = np.ascontiguousarray(s.faces, np.int32)
    n = len(V)
    res = []

    def buf(a):
        b = ctx.buffer(np.ascontiguousarray(a, np.float32).tobytes())
        res.append(b)
        return b

    normals = s.normals if s.normals is not None else vertex_normals(s.vertices, F)
    colors = np.zeros((n, 3), np.float32)
    uvw = np.zeros((n, 3), np.float32)
    prog["depth_bias"].value = float(s.depth_bias)
    prog["base_color"].value = tuple(float(x) for x in srgb_to_linear(s.color))
    mode = 0
    if s.texture is not None and s.uv is not None:
        mode = 2
        uv = np.asarray(s.uv, np.float64)
        ok = np.isfinite(uv).all(1)
        uvw[ok, :2], uvw[ok, 2] = uv[ok], 1.0
        rgb = fill_outside_mask(s.texture)
        h, w = rgb.shape[:2]
        rgba = np.full((h, w, 4), 255, np.uint8)
        # image row 0 is the top (v = 1); OpenGL's first row is v = 0
        rgba[:, :, :3] = np.round(np.clip(rgb[::-1], 0, 1) * 255)
        # an sRGB texture: the sampler decodes to linear light (and filters there)
        tex = ctx.texture((w, h), 4, rgba.tobytes(), internal_format=GL_SRGB8_ALPHA8)
        tex.build_mipmaps()
        tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        tex.repeat_x = tex.repeat_y = False
        tex.use(0)
        prog["tex"].value = 0
        res.append(tex)
    elif s.colors is not None:
        mode = 1
        colors[:] = srgb_to_linear(np.asarray(s.colors, np.float32)[:, :3])
    prog["mode"].value = mode
    content = [(buf(V), "3f", "in_pos"), (buf(normals), "3f", "in_normal"),
               (buf(colors), "3f", "in_color"), (buf(uvw), "3f", "in_uv")]
    idx = ctx.buffer(F.tobytes())
    res.append(idx)
    vao = ctx.vertex_array(prog, content, idx, index_element_size=4)
    res.append(vao)
    vao.render(moderngl.TRIANGLES)
    return res

