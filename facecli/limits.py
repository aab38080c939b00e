"""The defaults that bound what facecli accepts, and the methods' defaults the command line
shows, in a module that imports nothing, so the command line can show them as option defaults
without loading numpy (docs/formats.md, Limits). The library modules take them from here."""

MAX_VERTICES = 5_000_000  # vertices of a scan
MAX_TEXELS = 16384  # texels of a texture image's longer side
MAX_DISTANCE_MM = 10.0  # a landmark's distance from the mesh surface
UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0}  # millimetres per length unit
MAX_POINTS = 30_000  # evaluate: specificity distances above this many points use a random subset
MAX_FOLDS = 100  # evaluate: generalization averages over a seeded subset of this many left-out faces
DENSE_MODES = 20  # evaluate: every M up to this many modes, then a geometric grid (MODE_STEP)
MODE_STEP = 1.25
# clean: Taubin smoothing spreads over about (median edge) × √steps; on coarse meshes the steps
# are cut so that it reaches no farther than this (mm): there it flattened the eye corners and
# the nose instead of the noise (docs/method.md, "clean")
SMOOTH_STEPS = 10
SMOOTH_REACH_MM = 10.0
COMPLETE_NOISE_MM = 0.25  # complete: a registered point's noise (s.d. per coordinate)
COMPLETE_LANDMARK_NOISE_MM = 1.0  # complete: a landmark's placement error (s.d. per coordinate)
# register: the refinement starts from the smoothest TPS within this RMS (mm) of the landmark
# pairs (geometry.tps.tps_fit_within), not from the exact interpolant: hand-placed landmarks
# are about a millimetre off each, and a warp bent through both sets' errors slides the
# template along the surface, which the refinement does not undo (docs/accuracy.md)
LANDMARK_RMS = 1.0
TEXTURE_SIZE = (800, 400)  # W × H of a texture space facecli makes (prune --texture-size)
DISTANCE_SCALE_MM = 1.0  # render registration: the top of the distance colour scale (mm)
AUTO_ITERATIONS = 30  # landmark-prior, and landmark-auto shape only: non-rigid ICP iterations
AUTO_START_ITERATIONS = 15  # landmark-auto with colour: its first registration's (the second
                            # round registers again through the first round's landmarks)
MAX_CONFIDENCE_MM = 5.0  # landmark-auto: a landmark less sure than this is an error
SEGMENT_NEAR_MM = 4.0  # segment: a scan vertex this near the registered template may be face
SEGMENT_SKIN_SIGMA = 4.0  # segment: a colour this many (Mahalanobis) sds from the skin model is not skin
SEGMENT_ITERATIONS = 10  # segment: non-rigid ICP iterations (30 label the same to within 0.3 % IoU)
SEGMENT_LANDMARK_ITERATIONS = 0  # segment --landmarks: none (affine placement by the landmarks: face IoU 0.950 against 0.954 with 10, on raw busts)
