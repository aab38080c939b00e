"""Import landmarks: snap the nine points onto the cleaned mesh surface and record where they lie."""

import numpy as np

from facecli.errors import LandmarkError
from facecli.formats.landmarks import LANDMARK_NAMES
from facecli.geometry.closest import closest_points, interpolate

MAX_DISTANCE_MM = 10.0


def snap_landmarks(points, mesh, max_distance=MAX_DISTANCE_MM):
    """Snap (9, 3) landmark points onto the surface of `mesh`.

    Returns a dict: points (9, 3) on the surface, triangle (9,), barycentric (9, 3), uv (9, 2)
    (NaN when the mesh has no texture coordinates), distance (9,) mm moved. Raises
    LandmarkError naming the landmarks farther than `max_distance` mm from the surface.
    """
    dist, tri, snapped, bary = closest_points(mesh.vertices, mesh.faces, points)
    far = np.flatnonzero(dist > max_distance)
    if len(far):
        which = ", ".join(f"{LANDMARK_NAMES[i]} ({dist[i]:.1f} mm)" for i in far)
        raise LandmarkError(f"landmarks farther than {max_distance:g} mm from the mesh surface: "
                            f"{which} (wrong units, wrong file, or raise --max-distance)")
    uv = interpolate(mesh.uv, mesh.faces, tri, bary) if mesh.uv is not None else np.full((9, 2), np.nan)
    return {"points": snapped, "triangle": tri, "barycentric": bary, "uv": uv, "distance": dist}
