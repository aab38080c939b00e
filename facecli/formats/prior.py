"""The landmark prior (landmark-prior writes it, landmark-auto reads it): where each annotated
scan put the nine landmarks on the template, as triangle + barycentric coordinates.

    {"names": [9 landmark names], "template_faces": m, "scans": [k NAMEs, template first],
     "triangle": [[9 int] × k], "barycentric": [[[3 numbers] × 9] × k],
     "use": [[9 bool] × k], "disagreement": [[9 mm] × k], "fit": [k mm], "provenance": {…}}
"""

import json
from pathlib import Path

import numpy as np

from facecli.errors import InputError
from facecli.formats.atomic import write_text
from facecli.formats.landmarks import LANDMARK_NAMES

MAX_FILE_BYTES = 64 << 20


def write_prior(path, scans, template_faces, prior, provenance=None):
    """Write a landmark prior atomically. scans: k NAMEs; template_faces: m, the template's
    face count; prior: stages.autolandmark.landmark_prior's dict."""
    doc = {"names": list(LANDMARK_NAMES), "template_faces": int(template_faces),
           "scans": [str(s) for s in scans],
           "triangle": np.asarray(prior["triangle"], np.int64).tolist(),
           "barycentric": np.round(np.asarray(prior["barycentric"], np.float64), 8).tolist(),
           "use": np.asarray(prior["use"], bool).tolist(),
           "disagreement": np.round(np.asarray(prior["disagreement"], np.float64), 4).tolist(),
           "fit": np.round(np.asarray(prior["fit"], np.float64), 4).tolist()}
    if provenance is not None:
        doc["provenance"] = provenance
    write_text(path, json.dumps(doc, indent=1) + "\n")


def read_prior(path, template_faces):
    """Read a landmark prior made for a template with `template_faces` (m) faces. Returns a
    dict: scans (k NAMEs), triangle (k, 9) int64, barycentric (k, 9, 3), use (k, 9) bool,
    provenance (dict or None). Raises InputError naming the file and the problem."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_FILE_BYTES:
            raise InputError(f"{path}: larger than {MAX_FILE_BYTES >> 20} MiB: not a landmark prior")
        doc = json.loads(path.read_text(encoding="utf-8"))
        tri = np.asarray(doc["triangle"], np.int64)
        bary = np.asarray(doc["barycentric"], np.float64)
        use = np.asarray(doc["use"], bool)
        scans = [str(s) for s in doc["scans"]]
        names, faces = doc["names"], int(doc["template_faces"])
    except OSError as e:
        raise InputError(f"{path}: cannot read it ({e.strerror or e})") from None
    except RecursionError:  # a "JSON bomb": nested deeper than Python parses
        raise InputError(f"{path}: not a landmark prior (JSON nested too deep)") from None
    except (ValueError, KeyError, TypeError, OverflowError, AttributeError, IndexError):
        raise InputError(f"{path}: not a landmark prior (as landmark-prior writes it)") from None
    k = len(scans)
    if (names != list(LANDMARK_NAMES) or k == 0 or tri.shape != (k, 9)
            or bary.shape != (k, 9, 3) or use.shape != (k, 9)):
        raise InputError(f"{path}: not a landmark prior (want the nine landmarks of k scans)")
    if faces != template_faces or (tri < 0).any() or (tri >= template_faces).any():
        raise InputError(f"{path}: made for a template with {faces} faces, this one has "
                         f"{template_faces}: rebuild it with landmark-prior")
    if not np.isfinite(bary).all():
        raise InputError(f"{path}: non-finite barycentric coordinates")
    # a point of its triangle: each coordinate in [0, 1], the three summing to 1 (landmark-prior
    # writes them to 8 decimals); others would place a landmark anywhere (1e300: overflow)
    if (bary < -BARY_TOLERANCE).any() or (bary > 1 + BARY_TOLERANCE).any() or \
            (np.abs(bary.sum(2) - 1) > BARY_TOLERANCE).any():
        raise InputError(f"{path}: barycentric coordinates that are not a point of their "
                         "triangle (each in [0, 1], the three summing to 1): rebuild it with "
                         "landmark-prior")
    from facecli.provenance import as_record

    return {"scans": scans, "triangle": tri, "barycentric": bary, "use": use,
            "provenance": as_record(doc.get("provenance"))}


BARY_TOLERANCE = 1e-4
