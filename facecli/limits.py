"""The defaults that bound what facecli accepts, in a module that imports nothing, so the
command line can show them as option defaults without loading numpy (docs/formats.md, Limits)."""

MAX_VERTICES = 5_000_000  # vertices of a scan
MAX_TEXELS = 16384  # texels of a texture image's longer side
MAX_DISTANCE_MM = 10.0  # a landmark's distance from the mesh surface
UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0}  # millimetres per length unit
MAX_POINTS = 30_000  # evaluate: specificity distances above this many points use a random subset
MAX_FOLDS = 100  # evaluate: generalization averages over a seeded subset of this many left-out faces
DENSE_MODES = 20  # evaluate: every M up to this many modes, then a geometric grid (MODE_STEP)
MODE_STEP = 1.25
COMPLETE_NOISE_MM = 0.25  # complete: a registered point's noise (s.d. per coordinate)
COMPLETE_LANDMARK_NOISE_MM = 1.0  # complete: a landmark's placement error (s.d. per coordinate)
