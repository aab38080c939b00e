"""Consensus template landmarks: the template's nine landmarks placed where a first
registration pass puts the annotated scans' own landmarks on it, averaged.

The thin-plate spline carries the template's own annotation error into every registration (on
simpop_dev its manual landmarks are 1.29 mm off the exact ones, most of a 1.32 mm error shared
by every scan). Each annotated scan, registered once with the manual template landmarks, says
where on the template its own landmarks lie; the refinement does not keep the landmark pairs,
so that location tells something the template's annotation does not, and the mean over the
scans cancels the annotators' noise. Registering again with the mean as the template's
landmarks is groupwise correspondence that keeps the template's shape, topology and texture
space (docs/method.md, "Consensus template landmarks"; docs/accuracy.md measures it: from
register's default start, a smoothing spline, which takes out the same noise from the
template and the scan alone, it does not help).

Plain functions on arrays; lengths in mm.
"""

import numpy as np

from facecli.geometry.closest import closest_points, interpolate
from facecli.stages.autolandmark import OUTLIER_MM, locate


def consensus_landmarks(template_vertices, template_faces, template_points, registrations):
    """The template's consensus landmarks.

    template_vertices (n, 3), template_faces (m, 3): the (full, cleaned) template;
    template_points (9, 3): its manual landmarks; registrations: a list of (vertices (n, 3),
    landmarks (9, 3)) — the template registered onto an annotated scan (in the scan's frame)
    and that scan's own landmarks.

    Each scan's landmarks are located on its registration (closest point on the registered
    surface, in template topology) and so on the template; with the template's own they make
    k = 1 + len(registrations) locations per landmark. A location farther than OUTLIER_MM
    from their median is left out (an annotation its surface disagrees with; with k ≥ 3, as
    landmark_prior). The mean of the others is snapped onto the template.

    Returns a dict: points (9, 3) on the template, triangle (9,), barycentric (9, 3);
    located (k, 9, 3) the locations (the template's first), use (k, 9) bool; shift (9,) mm
    from the manual landmarks; spread (9,) mm the RMS distance of the used locations from
    their mean.
    """
    TV = np.asarray(template_vertices, np.float64)
    TF = np.asarray(template_faces, np.int64)
    located = [np.asarray(template_points, np.float64)]
    for vertices, points in registrations:
        tri, bary, _ = locate(np.asarray(vertices, np.float64), TF, np.asarray(points, np.float64))
        located.append(interpolate(TV, TF, tri, bary))
    located = np.stack(located)
    k = len(located)
    off = np.linalg.norm(located - np.median(located, axis=0), axis=2)
    use = off <= OUTLIER_MM if k > 2 else np.ones(off.shape, bool)
    use[:, ~use.any(0)] = True   # no landmark loses every location
    w = use.astype(np.float64)[:, :, None]
    mean = (w * located).sum(0) / w.sum(0)
    _, tri, points, bary = closest_points(TV, TF, mean)
    spread = np.sqrt((w * (located - mean) ** 2).sum((0, 2)) / w[:, :, 0].sum(0))
    return {"points": points, "triangle": tri, "barycentric": bary, "located": located,
            "use": use, "shift": np.linalg.norm(points - located[0], axis=1), "spread": spread}
