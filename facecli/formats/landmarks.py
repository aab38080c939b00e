"""Landmark files: MeshLab .pp, CSV, JSON (facecli, scalismo, 3D Slicer markups) and Slicer .fcsv.

Every reader returns the nine landmarks in the canonical order (LANDMARK_NAMES) as a (9, 3)
float64 array in the mesh file's frame, mm. Names are matched as people write them: ignoring
case, spaces, hyphens and underscores (`Mouth Left` is `mouth_left`). Numbered labels (MeshLab's
`0`…`8`, 3D Slicer's `F-1`…`F-9`, `F_1`, `F1`, `L-3`, …) mean the canonical order. A file with
the nine named landmarks and others uses the nine; load_landmarks says which it left out.
"""

import csv
import io
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from defusedxml import DefusedXmlException

from facecli.errors import LandmarkError
from facecli.formats.atomic import write_text

LANDMARK_NAMES = ("chin", "mouth_left", "mouth_right", "nose_tip", "left_eye_left",
                  "left_eye_right", "nose_bridge", "right_eye_left", "right_eye_right")

FORMATS = (".pp", ".csv", ".json", ".mrk.json", ".fcsv")  # what read_landmarks reads

_NUMBERED = re.compile(r"[A-Za-z]*[-_ ]?(\d+)")  # MeshLab 0…8, Slicer F-1…F-9, F_1, F1


def name_key(name):
    """The form in which landmark names are compared: lower case, no spaces, hyphens or
    underscores (`Mouth Left`, `mouth-left` and `MOUTH_LEFT` are all `mouthleft`)."""
    return re.sub(r"[\s_\-]+", "", name).lower()


_CANONICAL = {name_key(n): n for n in LANDMARK_NAMES}


@dataclass(frozen=True)
class LandmarkFile:
    """What load_landmarks read from a landmark file.

    points: (9, 3) float64, LANDMARK_NAMES order, the mesh file's frame (mm, unless the file
    is in other units); notes: warnings for the user (e.g. the landmarks left out), one line
    each, without the file name; coordinate_system: "LPS" or "RAS" as a 3D Slicer file
    declares it (None for other formats); frame_fix: how to correct the file if its points
    turn out to have x and y negated (RAS where LPS is meant, or the reverse).
    """

    points: np.ndarray
    notes: tuple = ()
    coordinate_system: str | None = None
    frame_fix: str = ""


def read_landmarks(path):
    """Read a landmark file; returns (9, 3) float64 points in LANDMARK_NAMES order.

    Raises LandmarkError naming the file and problem. load_landmarks also returns the notes
    (landmarks left out, ...) that a command should print.
    """
    return load_landmarks(path).points


def load_landmarks(path):
    """Read a landmark file (.pp, .csv, .json, .mrk.json, .fcsv) into a LandmarkFile.

    Files with names are matched by name (see name_key); files without names, and files whose
    labels are all numbered defaults, are read in the canonical order. Raises LandmarkError
    naming the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise LandmarkError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    name = path.name.lower()
    info = {}
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise LandmarkError(f"{path}: {size} bytes, more than a landmark file's "
                                f"{MAX_FILE_BYTES // 1_000_000} MB: not a landmark file")
        text = path.read_text(encoding="utf-8-sig")
        if name.endswith(".pp"):
            names, points = _parse_pp(text)
        elif name.endswith(".fcsv"):
            names, points = _parse_fcsv(text, info)
        elif name.endswith(".csv"):
            names, points = _parse_csv(text)
        elif name.endswith(".mrk.json"):
            names, points = _parse_markups(text, info)
        elif name.endswith(".json"):
            names, points = _parse_json(text, info)
        else:
            raise LandmarkError(f"{path}: unknown landmark format (want .pp, .csv, .json, "
                                ".mrk.json or .fcsv)")
        points, notes = _order(path, names, points)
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
    system = info.get("coordinate_system")
    return LandmarkFile(points, tuple(notes), system, _frame_fix(info))


MAX_FILE_BYTES = 10_000_000  # a landmark file holds nine points: anything larger is refused


def _number(text, where):
    """A coordinate from the file's text, or ValueError saying where (never what: a message
    quotes no file content, which may be any file's a symlink points at)."""
    try:
        return float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: a coordinate that is not a number") from None


_LABEL = re.compile(r"[\w .,()#+\-]{1,40}")


def _label(name):
    """A landmark label as a message quotes it: a label's characters (letters, digits, spaces,
    a little punctuation), at most 40, else only its length (never what an arbitrary file
    holds: a key, a password line)."""
    if isinstance(name, str) and _LABEL.fullmatch(name):
        return repr(name)
    return f"(a label of {len(name) if isinstance(name, str) else 0} characters, not shown)"


def _short(e, limit=200):
    text = " ".join(str(e).split())
    # numpy's and float()'s own message quotes the text: say what, not the file's content
    text = re.sub(r"could not convert string to float: .*", "a coordinate that is not a number",
                  text)
    return text if len(text) <= limit else text[:limit] + "…"


def _frame_fix(info):
    """How to correct a file whose points have x and y negated, in the file's own terms."""
    kind, system = info.get("kind"), info.get("coordinate_system")
    other = {"LPS": "RAS", "RAS": "LPS"}.get(system)
    if kind == "fcsv":
        if info.get("declared"):
            return (f"the header says {system} but the points are {other} coordinates: change "
                    f"its line `# CoordinateSystem = {info['declared']}` to "
                    f"`# CoordinateSystem = {other}`")
        return (f"the file declares no coordinate system (so it is read as {system}) but the "
                f"points are {other} coordinates: add the header line "
                f"`# CoordinateSystem = {other}`")
    if kind == "markups":
        if info.get("declared"):
            return (f"the file says \"coordinateSystem\": \"{info['declared']}\" but the points "
                    f"are {other} coordinates: change it to \"coordinateSystem\": \"{other}\"")
        return (f"the file declares no \"coordinateSystem\" (so it is read as {system}) but the "
                f"points are {other} coordinates: add \"coordinateSystem\": \"{other}\" to its "
                "markup")
    return ("the points look like 3D Slicer RAS coordinates while the mesh file's frame is LPS: "
            "negate their x and y in the file (or export them from Slicer in LPS)")


def _classify(names):
    """Per label: 'name' (one of the nine, as name_key matches it), 'number' (a numbered
    default label), 'none' (no label) or 'other'."""
    out = []
    for n in names:
        s = "" if n is None else n.strip()
        if not s:
            out.append("none")
        elif name_key(s) in _CANONICAL:
            out.append("name")
        elif _NUMBERED.fullmatch(s):
            out.append("number")
        else:
            out.append("other")
    return out


def _order(path, names, points):
    """The (9, 3) points in canonical order, and notes; raises LandmarkError."""
    try:
        points = np.asarray(points, dtype=np.float64)
    except (ValueError, TypeError):
        raise LandmarkError(f"{path}: landmark coordinates are not all numbers") from None
    if points.ndim != 2 or points.shape[1] != 3:
        raise LandmarkError(f"{path}: want 3 coordinates per landmark")
    index, notes = _select(path, names, len(points))
    ordered = points[index]
    bad = ~np.isfinite(ordered).all(axis=1)
    if bad.any():
        raise LandmarkError(f"{path}: landmark {LANDMARK_NAMES[int(np.argmax(bad))]!r} "
                            "has a NaN or infinite coordinate")
    return ordered, notes


def _select(path, names, count):
    """Which of `count` labelled points are the nine, in canonical order: (index list (9,),
    notes); raises LandmarkError."""
    notes = []
    if names is not None:
        if isinstance(names, str) or not all(n is None or isinstance(n, str) for n in names):
            raise LandmarkError(f"{path}: landmark names must be strings")
        names = list(names)
        if len(names) != count:
            raise LandmarkError(f"{path}: {len(names)} names for {count} points")
    kinds = _classify(names) if names is not None else ["none"] * count
    if "name" not in kinds and "other" not in kinds:
        if count != 9:
            raise LandmarkError(f"{path}: {count} landmarks, want 9 (a file without "
                                "landmark names holds the nine in order)")
        numbers = [int(_NUMBERED.fullmatch(n.strip()).group(1))
                   for n, k in zip(names or [], kinds) if k == "number"]
        if any(b <= a for a, b in zip(numbers, numbers[1:])):
            notes.append(f"numbered labels {', '.join(map(str, numbers))} are not in increasing "
                         "order; read in the file's order as " + ", ".join(LANDMARK_NAMES))
        return list(range(9)), notes
    keys = [_CANONICAL.get(name_key(n.strip())) if k == "name" else None
            for n, k in zip(names, kinds)]
    dup = sorted({c for c in keys if c is not None and keys.count(c) > 1})
    if dup:
        spelled = [n.strip() for n, c in zip(names, keys) if c == dup[0]]
        raise LandmarkError(f"{path}: duplicate landmark {dup[0]!r}"
                            + (f" ({' and '.join(map(_label, spelled))})"
                               if len(set(spelled)) > 1 else ""))
    missing = [n for n in LANDMARK_NAMES if n not in keys]
    if missing:
        unknown = [n for n, k in zip(names, kinds) if k == "other"]
        want = (f"(want {', '.join(LANDMARK_NAMES)}; case, spaces, hyphens and underscores "
                "do not matter)")
        if unknown:
            raise LandmarkError(f"{path}: unknown landmark name {_label(unknown[0].strip())} and "
                                f"missing landmark {missing[0]!r} {want}")
        raise LandmarkError(f"{path}: missing landmark {missing[0]!r} {want}")
    rest = [n.strip() if n is not None else "(unnamed)" for n, c in zip(names, keys) if c is None]
    if rest:
        notes.append(f"{len(rest)} landmark{'s' if len(rest) > 1 else ''} besides the nine "
                     f"left out: {', '.join(map(_label, rest))}")
    return [keys.index(n) for n in LANDMARK_NAMES], notes


def _parse_pp(text):
    from defusedxml import ElementTree

    root = ElementTree.fromstring(text, forbid_dtd=False, forbid_entities=True,
                                  forbid_external=True)
    if root.tag != "PickedPoints":
        raise ValueError("an unexpected root element (want <PickedPoints>)")
    names, points = [], []
    for p in root.iter("point"):
        if p.get("active", "1") == "0":
            continue
        names.append(p.get("name"))
        points.append([_number(p.get(c), f"point {len(points) + 1}") for c in "xyz"])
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
        points = [[_number(r[i], f"row {k}") for i in (ix, iy, iz)] for k, r in enumerate(body, 2)]
        return names, points
    if len(rows[0]) == 4:
        _check_columns(rows, 4)
        return [r[0] for r in rows], [[_number(c, f"row {k}") for c in r[1:4]]
                                      for k, r in enumerate(rows, 1)]
    _check_columns(rows, 3)
    return None, [[_number(c, f"row {k}") for c in r[:3]] for k, r in enumerate(rows, 1)]


def _check_columns(rows, need, first_row=1):
    for i, r in enumerate(rows):
        if len(r) < need:
            raise ValueError(f"row {i + first_row} has {len(r)} columns, want {need}")


def _parse_fcsv(text, info=None):
    """Slicer .fcsv: (names, points (k, 3) in LPS). info (a dict), when given, gets the file's
    coordinate system: kind "fcsv", coordinate_system "LPS"/"RAS" (as read; RAS when the header
    says none, as Slicer before 4.11 wrote), declared (the header's own value, or None)."""
    lps, declared, columns, rows = False, None, None, []
    for line in text.splitlines():
        if line.startswith("#"):
            low = line.lower()
            if "coordinatesystem" in low:
                lps = "lps" in low or low.rstrip().endswith("= 1")
                declared = line.split("=", 1)[1].strip() if "=" in line else line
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
    points = np.array([[_number(r[i], f"row {k}") for i in (ix, iy, iz)]
                       for k, r in enumerate(rows, 1)]).reshape(-1, 3)
    if not lps:
        points[:, :2] *= -1.0
    names = [r[il] for r in rows] if il is not None else None
    if info is not None:
        info.update(kind="fcsv", coordinate_system="LPS" if lps else "RAS", declared=declared)
    return names, points


def _parse_json(text, info=None):
    data = json.loads(text)
    if isinstance(data, dict) and "points" in data:
        return data.get("names"), data["points"]
    if isinstance(data, dict) and "markups" in data:
        return _markups(data, info)
    if isinstance(data, list) and all(isinstance(d, dict) and "coordinates" in d for d in data):
        return [d.get("id") for d in data], [d["coordinates"] for d in data]
    raise ValueError("not a facecli, scalismo or 3D Slicer landmark JSON")


def _parse_markups(text, info=None):
    """A 3D Slicer markups file (NAME.mrk.json): (labels, points (k, 3) in LPS)."""
    data = json.loads(text)
    if not isinstance(data, dict) or "markups" not in data:
        raise ValueError("not a 3D Slicer markups file (no \"markups\" list)")
    return _markups(data, info)


def _markups(data, info):
    """The first point list of a Slicer markups document (the first "Fiducial" markup, else the
    first markup); control points whose positionStatus is not "defined" (Slicer's placeholders
    for points not yet placed) are left out. RAS files get x and y negated."""
    markups = data["markups"]
    if not isinstance(markups, list) or not markups:
        raise ValueError("\"markups\" is not a list of markups")
    fiducial = [m for m in markups if isinstance(m, dict) and m.get("type") == "Fiducial"]
    markup = (fiducial or markups)[0]
    cps = [cp for cp in markup["controlPoints"]
           if cp.get("positionStatus", "defined") == "defined"]
    pts = np.array([cp["position"] for cp in cps], dtype=np.float64).reshape(-1, 3)
    declared = markup.get("coordinateSystem")
    system = str(declared if declared is not None else "LPS").upper()
    if system == "RAS":
        pts[:, :2] *= -1.0
    if info is not None:
        info.update(kind="markups", coordinate_system="RAS" if system == "RAS" else "LPS",
                    declared=None if declared is None else str(declared))
    return [cp.get("label") for cp in cps], pts


def write_pp(path, names, points):
    """Write landmarks as a MeshLab PickedPoints file, atomically. points: (k, 3) mm."""
    lines = ["<!DOCTYPE PickedPoints>", "<PickedPoints>", " <DocumentData>",
             '  <DataFileName name=""/>', " </DocumentData>"]
    lines += [f' <point x="{p[0]:.6f}" y="{p[1]:.6f}" z="{p[2]:.6f}" active="1" name="{n}"/>'
              for n, p in zip(names, np.asarray(points, np.float64))]
    lines.append("</PickedPoints>")
    write_text(path, "\n".join(lines) + "\n")


def write_landmarks_json(path, points, *, triangle=None, barycentric=None, uv=None,
                         provenance=None, source=None, confidence=None):
    """Write facecli's canonical landmark JSON, atomically.

    points: (9, 3) mm; triangle: (9,) int; barycentric: (9, 3); uv: (9, 2), NaN -> null;
    provenance: a facecli provenance record (dict); source: "manual" (imported) or "auto"
    (found by landmark-auto); confidence: (9,) mm, how far each landmark may be off.
    """
    doc = {"names": list(LANDMARK_NAMES), "points": np.round(points, 6).tolist()}
    if source is not None:
        doc["source"] = source
    if confidence is not None:
        doc["confidence"] = np.round(np.asarray(confidence, np.float64), 4).tolist()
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
    try:
        order, _ = _select(path, doc.get("names"), len(doc["points"]))  # as the points were
        tri = np.asarray(doc["triangle"], np.int64)
        bary = np.asarray(doc["barycentric"], np.float64)
        uv = np.array([[np.nan if c is None else c for c in r] for r in doc["uv"]], np.float64)
    except (KeyError, TypeError, ValueError, OverflowError):
        raise LandmarkError(f"{path}: 'triangle', 'barycentric' and 'uv' must be 9 integers, "
                            "9 × 3 and 9 × 2 numbers (as annotate-import writes them)") from None
    if tri.shape != (9,) or bary.shape != (9, 3) or uv.shape != (9, 2):
        raise LandmarkError(f"{path}: 'triangle', 'barycentric' and 'uv' must be 9, 9 × 3 and "
                            f"9 × 2 (got {tri.shape}, {bary.shape}, {uv.shape})")
    if max(order) >= 9:
        raise LandmarkError(f"{path}: 'triangle', 'barycentric' and 'uv' hold 9 entries, for "
                            f"{len(doc['points'])} points (want one per point)")
    if (tri < 0).any() or not np.isfinite(bary).all():
        raise LandmarkError(f"{path}: negative triangle index or non-finite barycentric coordinate")
    if (bary < -1e-4).any() or (bary > 1 + 1e-4).any() or (np.abs(bary.sum(1) - 1) > 1e-4).any():
        raise LandmarkError(f"{path}: barycentric coordinates that are not a point of their "
                            "triangle (each in [0, 1], the three summing to 1)")
    out.update({"triangle": tri[order], "barycentric": bary[order], "uv": uv[order]})
    return out
