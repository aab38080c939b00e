"""Landmark files: MeshLab .pp, CSV, JSON (facecli, scalismo, 3D Slicer markups) and Slicer .fcsv.

Every reader returns the nine landmarks in the canonical order (LANDMARK_NAMES) as a (9, 3)
float64 array in the mesh file's frame, mm.
"""

import csv
import io
import json
from pathlib import Path

import numpy as np
from defusedxml import DefusedXmlException

from facecli.errors import LandmarkError
from facecli.formats.atomic import write_text

LANDMARK_NAMES = ("chin", "mouth_left", "mouth_right", "nose_tip", "left_eye_left",
                  "left_eye_right", "nose_bridge", "right_eye_left", "right_eye_right")


def read_landmarks(path):
    """Read a landmark file; returns (9, 3) float64 points in LANDMARK_NAMES order.

    Files with names are matched by name; files without names (and MeshLab's default numeric
    names) are read in the canonical order. Raises LandmarkError naming the file and problem.
    """
    path = Path(path)
    if not path.is_file():
        raise LandmarkError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    name = path.name.lower()
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise LandmarkError(f"{path}: {size} bytes, more than a landmark file's "
                                f"{MAX_FILE_BYTES // 1_000_000} MB: not a landmark file")
        text = path.read_text(encoding="utf-8-sig")
        if name.endswith(".pp"):
            names, points = _parse_pp(text)
        elif name.endswith(".fcsv"):
            names, points = _parse_fcsv(text)
        elif name.endswith(".csv"):
            names, points = _parse_csv(text)
        elif name.endswith(".json"):
            names, points = _parse_json(text)
        else:
            raise LandmarkError(f"{path}: unknown landmark format (want .pp, .csv, .json or .fcsv)")
        return _order(path, names, points)
    except LandmarkError:
        raise
    except UnicodeDecodeError:
        raise LandmarkError(f"{path}: not a text file (want UTF-8)") from None
    except OSError as e:
        raise LandmarkError(f"{path}: cannot read ({e.strerror or e})") from None
    except DefusedXmlException as e:
        raise LandmarkError(f"{path}: malformed landmark file: refused XML ({type(e).__name__}: "
                            "entity declarations and external references are not allowed)") from None
    except ValueError as e:  # also json.JSONDecodeError
        raise LandmarkError(f"{path}: malformed landmark file ({_short(e)})") from None
    except Exception as e:  # noqa: BLE001 - XML parser errors have no common base class
        raise LandmarkError(f"{path}: malformed landmark file ({type(e).__name__}: {_short(e)})") from None


MAX_FILE_BYTES = 10_000_000  # a landmark file holds nine points: anything larger is refused


def _short(e, limit=200):
    text = " ".join(str(e).split())
    return text if len(text) <= limit else text[:limit] + "…"


def _order(path, names, points):
    try:
        points = np.asarray(points, dtype=np.float64)
    except (ValueError, TypeError):
        raise LandmarkError(f"{path}: landmark coordinates are not all numbers") from None
    if points.ndim != 2 or points.shape[1] != 3:
        raise LandmarkError(f"{path}: want 3 coordinates per landmark")
    if names is not None:
        if isinstance(names, str) or not all(n is None or isinstance(n, str) for n in names):
            raise LandmarkError(f"{path}: landmark names must be strings")
        names = list(names)
        if len(names) != len(points):
            raise LandmarkError(f"{path}: {len(names)} names for {len(points)} points")
    if names is None or all(n is None or n.strip().isdigit() or n.strip() == "" for n in names):
        if len(points) != 9:
            raise LandmarkError(f"{path}: {len(points)} landmarks, want 9")
        ordered = points
    else:
        names = [n.strip() for n in names]
        unknown = [n for n in names if n not in LANDMARK_NAMES]
        if unknown:
            raise LandmarkError(f"{path}: unknown landmark name {unknown[0]!r} "
                                f"(want {', '.join(LANDMARK_NAMES)})")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise LandmarkError(f"{path}: duplicate landmark {dup[0]!r}")
        missing = [n for n in LANDMARK_NAMES if n not in names]
        if missing:
            raise LandmarkError(f"{path}: missing landmark {missing[0]!r}")
        ordered = points[[names.index(n) for n in LANDMARK_NAMES]]
    bad = ~np.isfinite(ordered).all(axis=1)
    if bad.any():
        raise LandmarkError(f"{path}: landmark {LANDMARK_NAMES[int(np.argmax(bad))]!r} "
                            "has a NaN or infinite coordinate")
    return ordered


def _parse_pp(text):
    from defusedxml import ElementTree

    root = ElementTree.fromstring(text, forbid_dtd=False, forbid_entities=True,
                                  forbid_external=True)
    if root.tag != "PickedPoints":
        raise ValueError(f"root element is <{root.tag}>, want <PickedPoints>")
    names, points = [], []
    for p in root.iter("point"):
        if p.get("active", "1") == "0":
            continue
        names.append(p.get("name"))
        points.append([float(p.get(c)) for c in "xyz"])
    return names, points


def _parse_csv(text):
    rows = [r for r in csv.reader(io.StringIO(text)) if r and any(c.strip() for c in r)]
    if not rows:
        raise ValueError("empty file")
    head = [c.strip().lower() for c in rows[0]]
    if "x" in head and "y" in head and "z" in head:
        ix, iy, iz = head.index("x"), head.index("y"), head.index("z")
        iname = head.index("name") if "name" in head else (head.index("label") if "label" in head else None)
        body = rows[1:]
        need = max(ix, iy, iz, -1 if iname is None else iname) + 1
        _check_columns(body, need, first_row=2)
        names = [r[iname] for r in body] if iname is not None else None
        points = [[float(r[ix]), float(r[iy]), float(r[iz])] for r in body]
        return names, points
    if len(rows[0]) == 4:
        _check_columns(rows, 4)
        return [r[0] for r in rows], [[float(c) for c in r[1:4]] for r in rows]
    _check_columns(rows, 3)
    return None, [[float(c) for c in r[:3]] for r in rows]


def _check_columns(rows, need, first_row=1):
    for i, r in enumerate(rows):
        if len(r) < need:
            raise ValueError(f"row {i + first_row} has {len(r)} columns, want {need}")


def _parse_fcsv(text):
    lps, columns, rows = False, None, []
    for line in text.splitlines():
        if line.startswith("#"):
            low = line.lower()
            if "coordinatesystem" in low:
                lps = "lps" in low or low.rstrip().endswith("= 1")
            if low.startswith("# columns"):
                columns = [c.strip() for c in line.split("=", 1)[1].split(",")]
            continue
        if line.strip():
            rows.append(next(csv.reader([line])))
    columns = columns or ["id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock",
                          "label", "desc", "associatedNodeID"]
    ix, iy, iz = columns.index("x"), columns.index("y"), columns.index("z")
    il = columns.index("label") if "label" in columns else None
    _check_columns(rows, max(ix, iy, iz, -1 if il is None else il) + 1)
    points = np.array([[float(r[ix]), float(r[iy]), float(r[iz])] for r in rows]).reshape(-1, 3)
    if not lps:
        points[:, :2] *= -1.0
    names = [r[il] for r in rows] if il is not None else None
    return names, points


def _parse_json(text):
    data = json.loads(text)
    if isinstance(data, dict) and "points" in data:
        return data.get("names"), data["points"]
    if isinstance(data, dict) and "markups" in data:
        cps = data["markups"][0]["controlPoints"]
        pts = np.array([cp["position"] for cp in cps], dtype=np.float64).reshape(-1, 3)
        system = str(data["markups"][0].get("coordinateSystem", "LPS")).upper()
        if system == "RAS":
            pts[:, :2] *= -1.0
        return [cp.get("label") for cp in cps], pts
    if isinstance(data, list) and all(isinstance(d, dict) and "coordinates" in d for d in data):
        return [d.get("id") for d in data], [d["coordinates"] for d in data]
    raise ValueError("not a facecli, scalismo or 3D Slicer landmark JSON")


def write_pp(path, names, points):
    """Write landmarks as a MeshLab PickedPoints file, atomically. points: (k, 3) mm."""
    lines = ["<!DOCTYPE PickedPoints>", "<PickedPoints>", " <DocumentData>",
             '  <DataFileName name=""/>', " </DocumentData>"]
    lines += [f' <point x="{p[0]:.6f}" y="{p[1]:.6f}" z="{p[2]:.6f}" active="1" name="{n}"/>'
              for n, p in zip(names, np.asarray(points, np.float64))]
    lines.append("</PickedPoints>")
    write_text(path, "\n".join(lines) + "\n")


def write_landmarks_json(path, points, *, triangle=None, barycentric=None, uv=None,
                         provenance=None):
    """Write facecli's canonical landmark JSON, atomically.

    points: (9, 3) mm; triangle: (9,) int; barycentric: (9, 3); uv: (9, 2), NaN -> null;
    provenance: a facecli provenance record (dict).
    """
    doc = {"names": list(LANDMARK_NAMES), "points": np.round(points, 6).tolist()}
    if triangle is not None:
        doc["triangle"] = [int(t) for t in triangle]
    if barycentric is not None:
        doc["barycentric"] = np.round(barycentric, 8).tolist()
    if uv is not None:
        doc["uv"] = [[None if not np.isfinite(c) else round(float(c), 8) for c in row] for row in uv]
    if provenance is not None:
        doc["provenance"] = provenance
    write_text(path, json.dumps(doc, indent=1) + "\n")


def read_landmarks_json(path):
    """Read facecli's canonical landmark JSON: dict with points (9,3) and, if present,
    triangle (9,), barycentric (9,3), uv (9,2, NaN where null)."""
    path = Path(path)
    points = read_landmarks(path)
    out = {"points": points}
    if not path.name.lower().endswith(".json"):
        return out
    doc = json.loads(path.read_text(encoding="utf-8-sig"))  # parsed by read_landmarks already
    if not isinstance(doc, dict) or "triangle" not in doc:
        return out
    names = doc.get("names")
    order = ([names.index(n) for n in LANDMARK_NAMES] if isinstance(names, list)
             and sorted(map(str, names)) == sorted(LANDMARK_NAMES) else list(range(9)))
    try:
        tri = np.asarray(doc["triangle"], np.int64)
        bary = np.asarray(doc["barycentric"], np.float64)
        uv = np.array([[np.nan if c is None else c for c in r] for r in doc["uv"]], np.float64)
    except (KeyError, TypeError, ValueError, OverflowError):
        raise LandmarkError(f"{path}: 'triangle', 'barycentric' and 'uv' must be 9 integers, "
                            "9 × 3 and 9 × 2 numbers (as annotate-import writes them)") from None
    if tri.shape != (9,) or bary.shape != (9, 3) or uv.shape != (9, 2):
        raise LandmarkError(f"{path}: 'triangle', 'barycentric' and 'uv' must be 9, 9 × 3 and "
                            f"9 × 2 (got {tri.shape}, {bary.shape}, {uv.shape})")
    if (tri < 0).any() or not np.isfinite(bary).all():
        raise LandmarkError(f"{path}: negative triangle index or non-finite barycentric coordinate")
    out.update({"triangle": tri[order], "barycentric": bary[order], "uv": uv[order]})
    return out
