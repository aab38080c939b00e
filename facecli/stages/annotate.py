"""Import landmarks: check them, snap the nine points onto the cleaned mesh surface and record
where they lie.

The annotation mistakes users make are found here, on the landmarks (plain functions on (9, 3)
arrays in LANDMARK_NAMES order, mm), each with a line that names the problem and the landmarks:

- wrong units (check_units): a face measured between the outer eye corners and from the
  nose_bridge to the chin spans FACE_SIZE_MM; a file in centimetres or metres is off by ×10 or
  ×1000 and is named as such;
- landmarks that cannot be a face's (check_landmarks, face_problems): coplanar or collinear
  sets, no left–right spread, pairs out of the observer's left/right order, chin, nose tip or
  nose bridge at the wrong height, a nose tip that does not stand out towards the observer;
  thresholds from facial anthropometry, generous enough for children and every population;
- left/right mirrored (the whole file annotated from the subject's point of view) and two
  landmarks swapped are told apart from other mistakes: `--left-right swap` is suggested only
  when relabelling every left as right makes a plausible face;
- points far off the mesh that fit it after negating x and y (RAS for LPS, snap_landmarks).

import_landmarks runs them all in order (what annotate-import does).
"""

import numpy as np

from facecli.errors import LandmarkError
from facecli.formats.landmarks import LANDMARK_NAMES
from facecli.geometry.closest import closest_points, interpolate
from facecli.limits import MAX_DISTANCE_MM, UNITS  # noqa: F401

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


def check_units(points, units="mm", mesh_vertices=None):
    """Raise LandmarkError when (9, 3) landmarks, already converted from `units` to mm, do not
    measure a face: the message names the unit the file most likely uses, and the fix: the
    landmark file's own --units when the mesh (mesh_vertices, (n, 3) mm) is face-sized in mm,
    else the scan's too."""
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
        looks = f"{measured}, {want}: the file looks like {_unit_name(guess[0])}, not {_unit_name(units)}"
        from facecli.hints import option_hint

        fix = f"--units {guess[0]}"
        if mesh_vertices is not None and _scan_in_mm(mesh_vertices):
            raise LandmarkError(f"{looks}, while its scan is in millimetres: convert the landmark "
                                f"file alone with annotate-import's "
                                f"{option_hint(fix, 'ANNOTATE_OPTS')}")
        raise LandmarkError(f"{looks}: clean the scan with {option_hint(fix, 'CLEAN_OPTS')} "
                            "(annotate-import follows it)")
    raise LandmarkError(f"{measured} ({_unit_name(units)}), {want}: not a face in mm, cm or m "
                        "(wrong file, or landmarks at the wrong places?)")


def _scan_in_mm(vertices):
    """Whether a scan's (n, 3) vertices span what a face scan spans in mm (its largest extent
    1.5–4 face sizes, a little more for a bust)."""
    extent = float(np.ptp(np.asarray(vertices, np.float64), axis=0).max())
    return FACE_SIZE_MM[0] <= extent <= 8 * FACE_SIZE_MM[1]


def _unit_name(u):
    return {"mm": "millimetres", "cm": "centimetres", "m": "metres"}[u]


def swap_left_right(points):
    """The (9, 3) landmarks relabelled as their mirror (mouth_left ↔ mouth_right,
    left_eye_left ↔ right_eye_right, left_eye_right ↔ right_eye_left): undoes a file annotated
    from the subject's point of view."""
    P = np.asarray(points, np.float64)
    return P[[_I[MIRRORED_NAMES.get(n, n)] for n in LANDMARK_NAMES]]


def snap_landmarks(points, mesh, max_distance=MAX_DISTANCE_MM, frame_fix=None, check=True):
    """Snap (9, 3) landmark points onto the surface of `mesh`.

    Returns a dict: points (9, 3) on the surface, triangle (9,), barycentric (9, 3), uv (9, 2)
    (NaN when the mesh has no texture coordinates), distance (9,) mm moved. Raises
    LandmarkError naming the landmarks farther than `max_distance` mm from the surface, saying
    so when the mesh's extent and the landmarks' differ by a unit factor, and when the points
    fit the mesh after negating x and y (RAS for LPS): then `frame_fix` (from the landmark
    file, formats.landmarks.LandmarkFile.frame_fix) says how to correct the file. With check,
    the snapped landmarks must pass check_landmarks(..., "ignore") (a flat surface gives none).
    """
    dist, tri, snapped, bary = closest_points(mesh.vertices, mesh.faces, points)
    far = np.flatnonzero(dist > max_distance)
    if len(far):
        which = ", ".join(f"{LANDMARK_NAMES[i]} ({dist[i]:.1f} mm)" for i in far)
        head = f"landmarks farther than {max_distance:g} mm from the mesh surface: {which}"
        flipped = np.asarray(points, np.float64) * [-1.0, -1.0, 1.0]
        fdist = closest_points(mesh.vertices, mesh.faces, flipped)[0]
        if (fdist <= max_distance).all():
            raise LandmarkError(f"{head}; with x and y negated all nine lie within "
                                f"{fdist.max():.1f} mm of it: {frame_fix or _FRAME_FIX}")
        raise LandmarkError(f"{head} ({_scale_hint(points, mesh.vertices) or 'wrong units, wrong file'}"
                            ", or raise --max-distance)")
    if check:
        check_landmarks(snapped, "ignore")
    uv = interpolate(mesh.uv, mesh.faces, tri, bary) if mesh.uv is not None else np.full((9, 2), np.nan)
    return {"points": snapped, "triangle": tri, "barycentric": bary, "uv": uv, "distance": dist}


_FRAME_FIX = ("the file looks like RAS where LPS is meant, or the reverse (a 3D Slicer file: "
              "set its coordinate system to the other one, in an .fcsv the header line "
              "`# CoordinateSystem = …`, in an .mrk.json \"coordinateSystem\"; other formats: "
              "negate x and y)")


def import_landmarks(points, mesh, units="mm", left_right="check", max_distance=MAX_DISTANCE_MM,
                     frame_fix=None):
    """What annotate-import does to a landmark file's (9, 3) points (in `units`, LANDMARK_NAMES
    order) on `mesh` (a Mesh): convert to mm, check_units, relabel when left_right is "swap",
    check_landmarks (left_right "check"/"swap": labels too; "ignore": shape only), snap onto the
    surface (snap_landmarks, with frame_fix for its RAS hint).

    Returns snap_landmarks' dict. Raises LandmarkError (one line, without the file name).
    """
    points = np.asarray(points, np.float64) * UNITS[units]
    check_units(points, units, mesh.vertices)
    if left_right == "swap":
        points = swap_left_right(points)
    check_landmarks(points, left_right)
    return snap_landmarks(points, mesh, max_distance, frame_fix=frame_fix)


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


# ------------------------------------------------------------------ can these be a face's?
#
# Thresholds, as fractions of the face size s (face_size: the mean of the outer eye-corner
# distance and the nose_bridge–chin distance; adults about 90–130 mm, newborns about 55). They
# come from facial anthropometry (Farkas' norms for adults of several populations and for
# children from birth), and each sits at a third to a half of the smallest value a real face
# gives, so that children, flat-nosed and long-faced adults, open mouths and annotation noise
# pass, while configurations that are no face (collinear, coplanar, all on the midline, a
# plane, landmarks at the wrong places) do not:
# - the nine points' thickness (rms distance from their best-fitting plane): faces 0.06–0.15 s
#   (the nose tip stands out, the outer eye corners lie back); at least 0.02 s;
# - the outer eye corners' left–right spread: faces 0.75–1.2 s; at least 0.35 s;
# - each left/right pair (eye fissures en–ex 0.25–0.35 s, inner eye corners 0.2–0.4 s, mouth
#   corners 0.35–0.6 s) in the observer's order, at least 0.05 s apart; the midline landmarks
#   between their neighbours left to right (nose bridge between the inner eye corners, which
#   stand 0.1–0.2 s to either side; nose tip and chin between the mouth corners, 0.2–0.3 s);
# - the nose tip stands out of the plane of the eye and mouth corners towards the observer
#   (adults 0.2–0.4 s, 20–40 mm; newborns ~0.2 s); at least 0.06 s;
# - heights, measured from the mouth corners up towards the eye corners in units of the
#   mouth–eye height h (itself 0.5–0.75 s; at least 0.25 s): chin −0.5 to −0.85 (at most −0.15),
#   nose tip 0.3–0.5 (0.1 to 0.85), nose bridge 0.9–1.1 (0.6 to 1.8).
THICKNESS_MIN = 0.02
EYE_SPREAD_MIN = 0.35
PAIR_MIN = 0.05
NOSE_OUT_MIN = 0.06
MOUTH_EYE_MIN = 0.25
BETWEEN = {"nose_bridge": ("left_eye_right", "right_eye_left"),
           "nose_tip": ("mouth_left", "mouth_right"), "chin": ("mouth_left", "mouth_right")}
HEIGHTS = {"chin": (-np.inf, -0.15), "nose_tip": (0.1, 0.85), "nose_bridge": (0.6, 1.8)}

_EYES = [_I[n] for n in ("left_eye_left", "left_eye_right", "right_eye_left", "right_eye_right")]
_MOUTH = [_I["mouth_left"], _I["mouth_right"]]
# the symmetric pairs whose sum points to the observer's right
_ACROSS = (("left_eye_left", "right_eye_right"), ("left_eye_right", "right_eye_left"),
           ("mouth_left", "mouth_right"))


def face_frame(points):
    """The face's frame from the labels of the eye and mouth corners.

    Returns (right (3,), up (3,), forward (3,), h, centre (3,)): right = the observer's right
    (the sum of the left→right vectors of the symmetric eye and mouth pairs), up = from the
    mouth corners towards the eye corners (perpendicular to right), forward = right × up (towards
    the observer for a correctly labelled face), h = the mouth–eye height, centre = the mean of
    the six eye and mouth corners. None when right or up vanish.
    """
    P = np.asarray(points, np.float64)
    right = sum(P[_I[b]] - P[_I[a]] for a, b in _ACROSS)
    if np.linalg.norm(right) == 0:
        return None
    right = right / np.linalg.norm(right)
    up = P[_EYES].mean(0) - P[_MOUTH].mean(0)
    up = up - (up @ right) * right
    h = float(np.linalg.norm(up))
    if h == 0:
        return None
    up = up / h
    return right, up, np.cross(right, up), h, P[_EYES + _MOUTH].mean(0)


def face_problems(points, labels=True):
    """Why (9, 3) landmarks (mm, LANDMARK_NAMES order) cannot be a face's: a list of short
    problem texts, empty for a plausible face (thresholds: see the comment above).

    labels=False checks only what does not depend on the left/right and up/down labels
    (coplanar, spread, the nose tip's protrusion either way); labels=True also the observer's
    left/right order of the pairs, the heights of chin, nose tip and nose bridge, and that the
    nose tip stands out towards the observer.
    """
    P = np.asarray(points, np.float64)
    s = face_size(P)[0]
    if not s > 0:
        return ["the landmarks coincide"]
    thick = float(np.linalg.svd(P - P.mean(0), compute_uv=False)[2]) / 3.0
    if thick < THICKNESS_MIN * s:
        return [f"the nine landmarks lie in one plane ({thick:.1f} mm from it, rms; a face's "
                f"stand {THICKNESS_MIN * s:.0f} mm or more out of it: the nose stands out, the "
                "outer eye corners lie back): all on the midline, or on a flat surface?"]
    frame = face_frame(P)
    if frame is None:
        return ["the eye and mouth corners do not span a face (left–right or up–down)"]
    right, up, forward, h, centre = frame
    spread = abs(float((P[_I["right_eye_right"]] - P[_I["left_eye_left"]]) @ right))
    if spread < EYE_SPREAD_MIN * s:
        return [f"the outer eye corners are {spread:.1f} mm apart left to right (a face's, "
                f"{EYE_SPREAD_MIN * s:.0f} mm or more at this size): left and right landmarks "
                "on the midline?"]
    problems = []
    out = float((P[_I["nose_tip"]] - centre) @ forward)
    if not labels:
        if abs(out) < NOSE_OUT_MIN * s:
            problems.append(_nose_text(out, s))
        return problems
    for a, b in LEFT_RIGHT_PAIRS:
        d = float((P[_I[b]] - P[_I[a]]) @ right)
        if d < PAIR_MIN * s:
            problems.append(f"{a} lies {'right of' if d < 0 else 'at'} {b} ({d:+.1f} mm "
                            "towards the observer's right)")
    for name, (a, b) in BETWEEN.items():
        if not (P[_I[name]] - P[_I[a]]) @ right > 0 < (P[_I[b]] - P[_I[name]]) @ right:
            problems.append(f"{name} does not lie between {a} and {b} (left to right)")
    if h < MOUTH_EYE_MIN * s:
        problems.append(f"the eye corners stand {h:.1f} mm above the mouth corners (a face's, "
                        f"{MOUTH_EYE_MIN * s:.0f} mm or more)")
    else:
        mouth = P[_MOUTH].mean(0)
        where = {"chin": "below the mouth corners", "nose_tip": "between the mouth and the eyes",
                 "nose_bridge": "at the height of the eye corners"}
        for name, (lo, hi) in HEIGHTS.items():
            u = float((P[_I[name]] - mouth) @ up) / h
            if not lo <= u <= hi:
                problems.append(f"{name} is not {where[name]} (at {u:.2f} of the mouth–eye "
                                "height above the mouth corners)")
    if out < NOSE_OUT_MIN * s:
        problems.append(_nose_text(out, s))
    return problems


def _nose_text(out, s):
    where = (f"lies {-out:.1f} mm behind" if out <= -0.05 else
             f"stands only {max(out, 0.0):.1f} mm out of")
    return (f"nose_tip {where} the plane of the eye and mouth corners (a face's stands "
            f"{NOSE_OUT_MIN * s:.0f} mm or more out of it towards the observer)")


def check_landmarks(points, left_right="check"):
    """Raise LandmarkError when (9, 3) landmarks (mm, LANDMARK_NAMES order) cannot be a face's,
    with one line that names the problem and the landmarks involved.

    left_right "check" (or "swap", already applied by the caller) checks the labels too and
    diagnoses: a mirror-image annotation (left for right throughout: the only case that
    suggests --left-right swap, and only when the relabelled file is a plausible face; with
    "swap", the points were relabelled already and a mirror image means the file was right: then
    the advice is the default, check), or two landmarks swapped (the one exchange of two labels
    that makes the file a plausible face).
    "ignore" checks only what does not depend on the labels (face_problems(labels=False)).
    """
    P = np.asarray(points, np.float64)
    if left_right == "ignore":
        problems = face_problems(P, labels=False)
        if problems:
            raise LandmarkError(f"not a face's landmarks: {problems[0]}")
        return
    problems = face_problems(P)
    if not problems:
        return
    mirror = len(face_problems(P, labels=False)) == 0 and not face_problems(swap_left_right(P))
    if mirror and left_right == "swap":  # the caller relabelled a file that was right
        raise LandmarkError(
            "relabelling every left as right made these landmarks a mirror image of a face's "
            "(left_eye_*, mouth_left on the observer's right): the file already labels left "
            "and right from the observer's point of view, as facecli does; import it with the "
            "default --left-right check")
    if mirror:
        raise LandmarkError(
            "left and right are swapped: left_eye_*, mouth_left lie on the observer's right "
            "(the nose tip stands out away from the observer in the frame their labels give: a "
            "mirror image of a face's); facecli's left/right is the observer's, not the "
            "subject's: relabel the file, or import it with --left-right swap (unless the "
            "scan itself is a mirror image)")
    fixes = [(a, b) for i, a in enumerate(LANDMARK_NAMES) for b in LANDMARK_NAMES[i + 1:]
             if not face_problems(_exchange(P, a, b))]
    if len(fixes) == 1:
        a, b = fixes[0]
        raise LandmarkError(f"{a} and {b} are swapped ({'; '.join(problems)}; exchanging the "
                            "two makes a face; left/right is the observer's): fix the file "
                            "(--left-right ignore skips the label checks)")
    raise LandmarkError(f"the landmarks cannot be a face's: {'; '.join(problems)} (wrong file, "
                        "or landmarks misplaced?)")


def _exchange(P, a, b):
    Q = P.copy()
    Q[[_I[a], _I[b]]] = P[[_I[b], _I[a]]]
    return Q
