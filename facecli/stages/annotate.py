"""Import landmarks: check them, snap the nine points onto the cleaned mesh surface and record
where they lie.

The two annotation mistakes users make most are found here, on the landmarks alone (plain
functions on (9, 3) arrays in LANDMARK_NAMES order, mm):

- wrong units (check_units): a face measured between the outer eye corners and from the
  nose_bridge to the chin spans FACE_SIZE_MM; a file in centimetres or metres is off by ×10 or
  ×1000 and is named as such;
- left/right swapped (check_left_right): "left/right" is the observer's. In a y-up,
  z-towards-the-viewer frame the observer's left is −x. The frame of the face is fixed without
  the left/right labels: up = chin → nose_bridge, forward = the direction in which the nose_tip
  stands out of the other landmarks (or, for a flat set, out of the mesh); then the observer's
  right is up × forward, and every "left" landmark must lie to the left of its "right" partner.
"""

import numpy as np

from facecli.errors import LandmarkError
from facecli.formats.landmarks import LANDMARK_NAMES
from facecli.geometry.closest import closest_points, interpolate

MAX_DISTANCE_MM = 10.0

UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0}  # millimetres per unit

# accepted face size (mean of the outer eye-corner distance and the nose_bridge–chin distance),
# mm: an adult's is 90–130 (outer eye corners 80–105, nasion–chin 100–140), a newborn's about 55
# (60 and 50); the range leaves room on both sides
FACE_SIZE_MM = (35.0, 200.0)

_I = {n: i for i, n in enumerate(LANDMARK_NAMES)}

# (left, right) pairs: the first must lie on the observer's left of the second
LEFT_RIGHT_PAIRS = (("mouth_left", "mouth_right"), ("left_eye_left", "left_eye_right"),
                    ("right_eye_left", "right_eye_right"), ("left_eye_right", "right_eye_left"))

# relabelling that undoes a left/right swap (the mirror of every name)
MIRRORED_NAMES = {"mouth_left": "mouth_right", "mouth_right": "mouth_left",
                  "left_eye_left": "right_eye_right", "right_eye_right": "left_eye_left",
                  "left_eye_right": "right_eye_left", "right_eye_left": "left_eye_right"}


def face_size(points):
    """(size, outer eye-corner distance, nose_bridge–chin distance) of (9, 3) landmarks, in the
    points' units; size is the mean of the two distances."""
    P = np.asarray(points, np.float64)
    eyes = float(np.linalg.norm(P[_I["right_eye_right"]] - P[_I["left_eye_left"]]))
    height = float(np.linalg.norm(P[_I["nose_bridge"]] - P[_I["chin"]]))
    return (eyes + height) / 2.0, eyes, height


def check_units(points, units="mm"):
    """Raise LandmarkError when (9, 3) landmarks, already converted from `units` to mm, do not
    measure a face: the message names the unit the file most likely uses."""
    size, eyes, height = face_size(points)
    lo, hi = FACE_SIZE_MM
    if lo <= size <= hi:
        return size
    factor = UNITS[units]
    raw = size / factor  # in the file's own numbers
    guess = [u for u, f in UNITS.items() if lo <= raw * f <= hi]
    measured = (f"the landmarks measure {eyes / factor:.4g} between the outer eye corners and "
                f"{height / factor:.4g} from nose_bridge to chin")
    want = f"a face measures {lo:g}–{hi:g} mm (mean of the two)"
    if guess and guess[0] != units:
        raise LandmarkError(f"{measured}, {want}: the file looks like {_unit_name(guess[0])}, "
                            f"not {_unit_name(units)}; convert with --units {guess[0]} (and give "
                            f"`facecli clean` the same --units)")
    raise LandmarkError(f"{measured} ({_unit_name(units)}), {want}: not a face in mm, cm or m "
                        "(wrong file, or landmarks at the wrong places?)")


def _unit_name(u):
    return {"mm": "millimetres", "cm": "centimetres", "m": "metres"}[u]


def swap_left_right(points):
    """The (9, 3) landmarks relabelled as their mirror (mouth_left ↔ mouth_right,
    left_eye_left ↔ right_eye_right, left_eye_right ↔ right_eye_left): undoes a file annotated
    from the subject's point of view."""
    P = np.asarray(points, np.float64)
    return P[[_I[MIRRORED_NAMES.get(n, n)] for n in LANDMARK_NAMES]]


def check_left_right(points, mesh_vertices=None):
    """Raise LandmarkError when left and right are swapped in (9, 3) landmarks (all of them:
    the handedness of the eye–eye–nose–chin frame is a mirror face's; or some pairs only).

    Returns the signed handedness: positive for a face's, None when the landmarks (and
    `mesh_vertices`, (n, 3), used when the landmarks lie nearly in a plane) cannot tell.
    """
    P = np.asarray(points, np.float64)
    size = face_size(P)[0]
    up = P[_I["nose_bridge"]] - P[_I["chin"]]
    if size <= 0 or np.linalg.norm(up) < 1e-3 * size:
        return None
    up = up / np.linalg.norm(up)
    forward = _across(P[_I["nose_tip"]] - np.delete(P, _I["nose_tip"], axis=0).mean(0), up)
    if np.linalg.norm(forward) < 0.02 * size and mesh_vertices is not None and len(mesh_vertices):
        # a flat landmark set: the scan surface lies behind the nose tip (it wraps back)
        forward = _across(P[_I["nose_tip"]] - np.asarray(mesh_vertices).mean(0), up)
    if np.linalg.norm(forward) < 0.02 * size:
        return None
    right = np.cross(up, forward / np.linalg.norm(forward))  # observer's right (+x)
    sep = {(a, b): float((P[_I[b]] - P[_I[a]]) @ right) for a, b in LEFT_RIGHT_PAIRS}
    swapped = [pair for pair, d in sep.items() if d < -0.02 * size]
    if len(swapped) == len(LEFT_RIGHT_PAIRS):
        raise LandmarkError(
            "left and right are swapped: left_eye_*, mouth_left lie on the observer's right "
            "(the eye–eye–nose–chin frame is a mirror image of a face's); facecli's left/right "
            "is the observer's, not the subject's: relabel the file, or import it with "
            "--left-right swap")
    if swapped:
        which = ", ".join(f"{a} and {b}" for a, b in swapped)
        raise LandmarkError(f"{which} are swapped ({swapped[0][0]} lies on the observer's right "
                            f"of {swapped[0][1]}; left/right is the observer's): fix the file "
                            "(--left-right ignore skips this check)")
    return float(np.linalg.det(np.stack([P[_I["right_eye_right"]] - P[_I["left_eye_left"]],
                                         up, forward])))


def _across(v, up):
    """The part of vector v perpendicular to unit vector up."""
    return v - (v @ up) * up


def snap_landmarks(points, mesh, max_distance=MAX_DISTANCE_MM):
    """Snap (9, 3) landmark points onto the surface of `mesh`.

    Returns a dict: points (9, 3) on the surface, triangle (9,), barycentric (9, 3), uv (9, 2)
    (NaN when the mesh has no texture coordinates), distance (9,) mm moved. Raises
    LandmarkError naming the landmarks farther than `max_distance` mm from the surface (and,
    when the mesh's extent and the landmarks' differ by a unit factor, saying so).
    """
    dist, tri, snapped, bary = closest_points(mesh.vertices, mesh.faces, points)
    far = np.flatnonzero(dist > max_distance)
    if len(far):
        which = ", ".join(f"{LANDMARK_NAMES[i]} ({dist[i]:.1f} mm)" for i in far)
        raise LandmarkError(f"landmarks farther than {max_distance:g} mm from the mesh surface: "
                            f"{which} ({_scale_hint(points, mesh.vertices) or 'wrong units, wrong file'}"
                            ", or raise --max-distance)")
    uv = interpolate(mesh.uv, mesh.faces, tri, bary) if mesh.uv is not None else np.full((9, 2), np.nan)
    return {"points": snapped, "triangle": tri, "barycentric": bary, "uv": uv, "distance": dist}


def _scale_hint(points, vertices):
    """'the mesh is about 10× larger than the landmarks: …' when the extents differ by a unit
    factor, else ''."""
    spread = np.ptp(np.asarray(points), axis=0).max()
    extent = np.ptp(np.asarray(vertices), axis=0).max()
    if spread <= 0 or extent <= 0:
        return ""
    ratio = extent / spread  # about 1.5–4 for a face scan and its landmarks
    if ratio > 15:
        return f"the mesh is about {ratio / 2.5:.3g}× larger than the landmarks: other units?"
    if ratio < 0.3:
        return f"the landmarks are about {2.5 / ratio:.3g}× larger than the mesh: other units?"
    return ""
