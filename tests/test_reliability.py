"""Property-based tests of the readers. Random corruptions of good files (truncation, byte
flips, inserted and deleted bytes) and random landmark documents either read, or are refused
with one of facecli's user errors (InputError, LandmarkError, LimitError), never anything else,
so the command line never shows a traceback. A read is checked against the good file: every
landmark, vertex or face whose bytes the corruption left intact reads exactly as in the good
file, and generated landmark documents read as docs/formats.md says they mean. The landmark
parsers are also called directly, where only the errors they document may come out (the
readers turn every exception into a LandmarkError, which would hide a bug). Also the
atomic-output helpers and source-level safety guards."""

import csv
import json
import os
import re

import numpy as np
import pytest
from defusedxml.ElementTree import ParseError
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from facecli.errors import InputError, LandmarkError, LimitError
from facecli.formats import landmarks as lm
from facecli.formats.archive import load_npz, save_npz
from facecli.formats.atomic import all_or_nothing, atomic_path, keep_identical, write_text
from facecli.formats.images import read_image, write_image
from facecli.formats.landmarks import LANDMARK_NAMES, read_landmarks, read_landmarks_json
from facecli.formats.mesh import Mesh, read_mesh, write_ply

from conftest import ROOT, curved_patch, patch_landmarks

FAST = settings(max_examples=100, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])
USER_ERRORS = (InputError, LandmarkError, LimitError)
N = LANDMARK_NAMES


# ------------------------------------------------------------------------ corruptions

@st.composite
def corruption(draw, size, alphabet=None, max_delete=16, at=None, kinds=None):
    """A list of edits of a file of `size` bytes: ("cut", n), ("flip", i, byte),
    ("insert", i, bytes), ("delete", i, n). With `alphabet` (bytes), flips and inserts use only
    its bytes and there are no cuts; with `at` (offsets), edits happen only there; `kinds`
    limits the kinds of edit."""
    byte = st.integers(0, 255) if alphabet is None else st.sampled_from(list(alphabet))
    kinds = kinds or ["cut", "flip", "flip", "insert", "delete"][alphabet is not None:]
    where = st.integers(0, max(size - 1, 0)) if at is None else st.sampled_from(list(at))
    edits = []
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(kinds))
        i = draw(where)
        if kind == "cut":
            edits.append(("cut", i))
        elif kind == "flip":
            edits.append(("flip", i, draw(byte)))
        elif kind == "insert":
            edits.append(("insert", i, bytes(draw(st.lists(byte, min_size=1, max_size=8)))))
        else:
            edits.append(("delete", i, draw(st.integers(1, max_delete))))
    return edits


def text_corruption(data):
    """Random corruptions of the text `data`, and half of the time digits changed, inserted or
    deleted among its digits: corruptions that often still parse, to other numbers."""
    digits = [i for i, c in enumerate(data) if chr(c).isdigit()]
    return st.one_of(corruption(len(data)),
                     corruption(len(data), b"0123456789", max_delete=1, at=digits))


def _apply(data, edits):
    """(corrupted bytes, origin): origin[j] is the offset in `data` of corrupted byte j, or -1
    for an inserted or changed byte."""
    b, origin = bytearray(data), list(range(len(data)))
    for e in edits:
        i = min(e[1], len(b))
        if e[0] == "cut":
            del b[i:], origin[i:]
        elif e[0] == "flip" and i < len(b):
            if b[i] != e[2]:
                b[i], origin[i] = e[2], -1
        elif e[0] == "insert":
            b[i:i] = e[2]
            origin[i:i] = [-1] * len(e[2])
        elif e[0] == "delete":
            del b[i:i + e[2]], origin[i:i + e[2]]
    return bytes(b), np.array(origin, np.int64)


def corrupt(data, edits):
    return _apply(data, edits)[0]


def intact(data, edits, positional=False):
    """(len(data),) bool: the bytes of `data` the edits left alone. A text byte is intact when
    it is still there, unchanged, with nothing inserted or deleted next to it; a binary byte
    (`positional`) when it is unchanged at its own offset."""
    _, origin = _apply(data, edits)
    keep = np.zeros(len(data), bool)
    if positional:
        at = np.flatnonzero(origin == np.arange(len(origin)))
        keep[at] = True
        return keep
    kept = origin[origin >= 0]
    keep[kept] = True
    new = np.flatnonzero(origin < 0)
    for j in np.r_[new - 1, new + 1]:  # the neighbours of inserted and changed bytes
        if 0 <= j < len(origin) and origin[j] >= 0:
            keep[origin[j]] = False
    gap = np.flatnonzero(np.diff(kept) != 1)  # the two sides of every deletion
    keep[kept[gap]] = keep[kept[gap + 1]] = False
    if len(kept) and kept[-1] != len(data) - 1:
        keep[kept[-1]] = False  # a cut end
    return keep


def prefix_intact(data, edits, ends, positional=False):
    """(len(ends),) bool: whether every byte of `data` before each offset in `ends` is intact."""
    keep = intact(data, edits, positional)
    first_bad = int(np.argmin(keep)) if not keep.all() else len(data)
    return np.asarray(ends) <= first_bad


def header_biased(data):
    """Corruptions concentrated on the first 400 bytes (headers) half of the time."""
    return st.one_of(corruption(min(len(data), 400)), corruption(len(data)))


def binary_corruption(data, start):
    """Corruptions of a binary file, on its header (the first `start` bytes) and anywhere, and
    a third of the time byte flips in its body only (which often still read)."""
    return st.one_of(header_biased(data),
                     corruption(len(data), at=range(start, len(data)), kinds=["flip"]))


def _write(folder, name, data):
    p = folder / "work" / name
    p.parent.mkdir(exist_ok=True)
    p.write_bytes(data)
    return p


# ------------------------------------------------------------------ landmark files, by parts
# Each good landmark file is made of parts, each owned by one landmark (its canonical index) or
# by the frame (-1: headers, brackets, separators). The files list the landmarks in ORDER, not
# the canonical one, so reading them right means matching names.

ORDER = [4, 0, 8, 2, 6, 1, 7, 3, 5]
POINTS = patch_landmarks(*curved_patch()[::2])  # (9, 3) mm, canonical order
TRIANGLE = 100 + 7 * np.arange(9)
BARY = np.c_[0.05 * np.arange(9), np.full(9, 0.25), 0.75 - 0.05 * np.arange(9)]
UV = np.c_[0.1 * np.arange(9), np.where(np.arange(9) % 3 == 0, np.nan, 0.5 + 0.01 * np.arange(9))]


def _f(x, digits):
    return f"{x:.{digits}f}"


def _rounded(P, digits):
    return np.vectorize(lambda x: float(_f(x, digits)))(P)


def _joined(items, sep, head, tail):
    """Parts: head, then items [(text, owner)] with `sep` between them, then tail."""
    parts = [(head, -1)]
    for k, item in enumerate(items):
        parts += ([(sep, -1)] if k else []) + [item]
    return parts + [(tail, -1)]


def _pp():
    rows = [(f'<point x="{_f(P[0], 6)}" y="{_f(P[1], 6)}" z="{_f(P[2], 6)}" active="1" '
             f'name="{N[i]}"/>', i) for i, P in ((i, POINTS[i]) for i in ORDER)]
    return _joined(rows, "\n ", '<!DOCTYPE PickedPoints>\n<PickedPoints>\n <DocumentData>\n'
                   '  <DataFileName name=""/>\n </DocumentData>\n ', "\n</PickedPoints>\n"), \
        {"points": _rounded(POINTS, 6)}


def _named_csv():
    rows = [(f"{N[i]},{','.join(_f(c, 4) for c in POINTS[i])}", i) for i in ORDER]
    return _joined(rows, "\n", "name,x,y,z\n", "\n"), {"points": _rounded(POINTS, 4)}


def _unnamed_csv():
    rows = [(",".join(_f(c, 4) for c in POINTS[i]), i) for i in range(9)]  # canonical order
    return _joined(rows, "\n", "", "\n"), {"points": _rounded(POINTS, 4)}


def _columns_csv():
    """Columns in another order, a `label` column, capitals and blanks in the header."""
    rows = [(f"{_f(POINTS[i][2], 4)},{N[i]},{_f(POINTS[i][0], 4)},{_f(POINTS[i][1], 4)},x", i)
            for i in ORDER]
    return _joined(rows, "\n", " Z, Label ,X,y,note\n", "\n"), {"points": _rounded(POINTS, 4)}


def _fcsv(system="LPS"):
    P = POINTS * ([-1, -1, 1] if system == "RAS" else 1)  # reads back as POINTS (LPS)
    rows = [(f"id_{k},{','.join(_f(c, 3) for c in P[i])},0,0,0,1,1,1,0,{N[i]},,", i)
            for k, i in enumerate(ORDER)]
    head = (f"# Markups fiducial file version = 4.11\n# CoordinateSystem = {system}\n"
            "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n")
    return _joined(rows, "\n", head, "\n"), {"points": _rounded(P, 3) * ([-1, -1, 1] if system == "RAS" else 1)}


def _facecli_json():
    def array(key, texts):
        return _joined([(texts[i], i) for i in ORDER], ", ", f'"{key}": [', "]")

    def uv(i):
        return "[" + ", ".join("null" if np.isnan(c) else _f(c, 2) for c in UV[i]) + "]"

    parts = [("{", -1)]
    for k, (key, texts) in enumerate([
            ("names", [json.dumps(n) for n in N]),
            ("points", ["[" + ", ".join(_f(c, 4) for c in P) + "]" for P in POINTS]),
            ("triangle", [str(t) for t in TRIANGLE]),
            ("barycentric", ["[" + ", ".join(_f(c, 2) for c in b) + "]" for b in BARY]),
            ("uv", [uv(i) for i in range(9)])]):
        parts += ([(", ", -1)] if k else []) + array(key, texts)
    return parts + [("}\n", -1)], {"points": _rounded(POINTS, 4), "triangle": TRIANGLE,
                                   "barycentric": _rounded(BARY, 2), "uv": _rounded(UV, 2)}


def _scalismo_json():
    rows = [(json.dumps({"id": N[i], "coordinates": POINTS[i].tolist()}), i) for i in ORDER]
    return _joined(rows, ", ", "[", "]\n"), {"points": POINTS}


def _markups_json():
    ras = POINTS * [-1, -1, 1]  # read back to POINTS (LPS), exactly
    rows = [(json.dumps({"label": N[i], "position": ras[i].tolist()}), i) for i in ORDER]
    return _joined(rows, ", ", '{"markups": [{"type": "Fiducial", "coordinateSystem": "RAS", '
                   '"controlPoints": [', "]}]}\n"), {"points": POINTS}


LANDMARK_FILES = {"l.pp": _pp, "l.csv": _named_csv, "n.csv": _unnamed_csv, "c.csv": _columns_csv,
                  "l.fcsv": _fcsv, "r.fcsv": lambda: _fcsv("RAS"),
                  "l.json": _facecli_json, "s.json": _scalismo_json, "m.json": _markups_json}

# the parsers and what each may raise on a malformed file (read_landmarks turns these into a
# LandmarkError naming the file); anything else from a parser is a bug in it
PARSERS = {".pp": (lm._parse_pp, (ParseError, ValueError, TypeError)),  # TypeError: float(None)
           ".csv": (lm._parse_csv, (ValueError, csv.Error)),
           ".fcsv": (lm._parse_fcsv, (ValueError, csv.Error)),
           ".json": (lm._parse_json, (ValueError, KeyError, IndexError, TypeError))}


def _reader(name):
    """The reader later stages use: read_landmarks_json for .json (a dict), else read_landmarks."""
    if name.endswith(".json"):
        return read_landmarks_json
    return lambda p: {"points": read_landmarks(p)}


def _parse_or_refuse(path):
    """Run the file's parser on its text as read_landmarks reads it: True when it parsed, False
    when it raised one of its documented errors; any other exception propagates."""
    parse, errors = PARSERS[path.suffix]
    try:
        parse(path.read_text(encoding="utf-8-sig"))
    except errors:
        return False
    return True


@pytest.fixture(scope="module")
def landmark_files(tmp_path_factory):
    """name -> (good bytes, (size,) owner of every byte, {key: (9, ...) wanted arrays})."""
    d = tmp_path_factory.mktemp("landmarks")
    out = {}
    for name, build in LANDMARK_FILES.items():
        parts, want = build()
        data = [t.encode() for t, _ in parts]
        owner = np.concatenate([np.full(len(b), o) for b, (_, o) in zip(data, parts)])
        out[name] = (b"".join(data), owner, want)
        (d / name).write_bytes(b"".join(data))
    out["dir"] = d
    return out


@pytest.mark.parametrize("name", list(LANDMARK_FILES))
def test_good_landmark_file_reads_the_written_points_by_name(landmark_files, name):
    good, _, want = landmark_files[name]
    path = _write(landmark_files["dir"], name, good)
    assert _parse_or_refuse(path)
    got = _reader(name)(path)
    assert set(got) == set(want)
    for key, w in want.items():
        assert np.array_equal(got[key], w, equal_nan=True), key


@pytest.mark.parametrize("name", list(LANDMARK_FILES))
def test_corrupted_landmark_file_reads_its_intact_landmarks_exactly_or_is_refused(landmark_files, name):
    """A corrupted landmark file is refused with a LandmarkError naming it, or read: then every
    landmark whose part the corruption left intact (when the frame is intact) reads as in the
    good file. Its parser, called directly, raises only the errors it documents."""
    good, owner, want = landmark_files[name]
    read = _reader(name)
    seen = {"read": 0, "refused": 0}

    @FAST
    @example(edits=[])
    @given(edits=text_corruption(good))
    def check(edits):
        path = _write(landmark_files["dir"], name, corrupt(good, edits))
        touched = set(owner[~intact(good, edits)].tolist())
        try:
            path.read_text(encoding="utf-8-sig")
        except UnicodeDecodeError:
            with pytest.raises(LandmarkError, match="not a text file"):
                read(path)
            return
        parsed = _parse_or_refuse(path)
        try:
            got = read(path)
        except LandmarkError as e:
            assert touched, f"the good file is refused: {e}"
            assert str(path) in str(e) and "\n" not in str(e), str(e)
            seen["refused"] += 1
            return
        assert parsed, "read a file its parser refuses"
        seen["read"] += 1
        for key, w in want.items():
            assert got[key].shape == w.shape, key
            if -1 in touched:
                continue  # a header or separator changed: what it means may change
            for i in set(range(9)) - touched:
                assert np.array_equal(got[key][i], w[i], equal_nan=True), (key, N[i], edits)

    check()
    assert seen["read"] >= 5 and seen["refused"] >= 5, seen  # both outcomes exercised


# --------------------------------------------------------- random landmark documents, by spec
# Generated documents with an independent statement of what they mean (docs/formats.md): the
# reader must read exactly that, or refuse exactly when the document is not nine landmarks.

OPEN = "open"  # the spec does not say (booleans or numeric strings as coordinates)


NUMBERED = re.compile(r"[A-Za-z]*[-_ ]?(\d+)")  # 0…8, F-1…F-9, F_1, F1, L-3
SPELLINGS = {re.sub(r"[\s_-]+", "", n).lower(): n for n in N}


def _label(name):
    """A label as docs/formats.md reads it: ("name", the landmark), ("number", None),
    ("none", None) for no label or a blank one, ("other", None)."""
    s = "" if name is None else name.strip()
    if not s:
        return "none", None
    key = re.sub(r"[\s_-]+", "", s).lower()
    if key in SPELLINGS:
        return "name", SPELLINGS[key]
    return ("number" if NUMBERED.fullmatch(s) else "other"), None


def spec_order(names, count):
    """The row of each canonical landmark, (9,) ints, or None when refused: labels matched by
    name ignoring case, spaces, hyphens and underscores, each at most once, the others left
    out; a file whose labels are all numbers or blank (or that has none) holds exactly the nine
    in canonical order."""
    if names is not None:
        if isinstance(names, str) or len(names) != count:
            return None
        if not all(n is None or isinstance(n, str) for n in names):
            return None
    labels = [_label(n) for n in names] if names is not None else [("none", None)] * count
    if all(kind in ("number", "none") for kind, _ in labels):
        return list(range(9)) if count == 9 else None
    found = [landmark for _, landmark in labels]
    if any(found.count(n) != 1 for n in N):
        return None  # missing or twice
    return [found.index(n) for n in N]


def spec_landmarks(names, rows):
    """(9, 3) points in canonical order for `rows` (lists of 3 floats) and `names` (None or one
    per row), or None when refused (see spec_order; the nine must be finite)."""
    P = np.array(rows, np.float64).reshape(-1, 3)
    order = spec_order(names, len(P))
    if order is None or not np.isfinite(P[order]).all():
        return None
    return P[order]


def _number(c):
    """A JSON value as a coordinate: a float, None when refused, OPEN when unspecified."""
    if isinstance(c, bool) or isinstance(c, str):
        return OPEN
    if c is None:
        return np.nan  # refused below as not finite
    if isinstance(c, (int, float)):
        try:
            return float(c)
        except OverflowError:
            return None
    return None


def _rows(entries, width=3):
    """Lists of `width` numbers, or None (refused) or OPEN."""
    if not isinstance(entries, list):
        return None
    rows, is_open = [], False
    for e in entries:
        if not isinstance(e, list) or len(e) != width:
            return None
        row = [_number(c) for c in e]
        if any(c is None for c in row):
            return None
        is_open |= any(c is OPEN for c in row)
        rows.append([np.nan if c is OPEN else c for c in row])
    return OPEN if is_open else rows


def spec_json(doc):
    """What a landmark JSON document means: {"points": (9, 3) canonical, and for facecli's
    layout with a "triangle" key also "triangle" (9,), "barycentric" (9, 3) and "uv" (9, 2),
    NaN for null, in the same landmark order}, None when refused, or OPEN."""
    ras = False
    if isinstance(doc, dict) and "points" in doc:
        names, entries = doc.get("names"), doc["points"]
    elif isinstance(doc, dict) and "markups" in doc:
        markups = doc["markups"]
        if not isinstance(markups, list) or not markups:
            return None
        first = ([m for m in markups if isinstance(m, dict) and m.get("type") == "Fiducial"]
                 or markups)[0]
        if not isinstance(first, dict) or not isinstance(first.get("controlPoints"), list):
            return None
        cps = first["controlPoints"]
        if not all(isinstance(c, dict) for c in cps):
            return None
        cps = [c for c in cps if c.get("positionStatus", "defined") == "defined"]  # placed
        if not all("position" in c for c in cps):
            return None
        names, entries = [c.get("label") for c in cps], [c["position"] for c in cps]
        system = first.get("coordinateSystem")
        ras = str(system if system is not None else "LPS").upper() == "RAS"
    elif isinstance(doc, list) and all(isinstance(d, dict) and "coordinates" in d for d in doc):
        names, entries = [d.get("id") for d in doc], [d["coordinates"] for d in doc]
    else:
        return None
    if names is not None and not isinstance(names, list):
        return OPEN if isinstance(names, dict) else None
    rows = _rows(entries)
    if rows is None or rows is OPEN:
        return rows
    points = spec_landmarks(names, rows)
    if points is None:
        return None
    out = {"points": points * [-1, -1, 1] if ras else points}
    if isinstance(doc, dict) and "triangle" in doc:
        if "points" not in doc:
            return OPEN  # a markups file with facecli's extras: unspecified
        extra = _spec_extras(doc, names)
        if extra is None or extra is OPEN:
            return extra
        out.update(extra)
    return out


def _spec_extras(doc, names):
    """The "triangle", "barycentric" and "uv" entries of facecli's layout, in the order of the
    points' names; None when refused, OPEN when unspecified."""
    tri, bary, uv = doc.get("triangle"), doc.get("barycentric"), doc.get("uv")
    if not (isinstance(tri, list) and len(tri) == 9):
        return None
    if any(isinstance(t, (bool, str)) or isinstance(t, float) and not t.is_integer() for t in tri):
        return OPEN  # "3", true or 2.5 as a triangle index: unspecified
    if not all(isinstance(t, (int, float)) and 0 <= t < 2 ** 63 for t in tri):
        return None
    if isinstance(uv, list) and any(isinstance(r, str) for r in uv):
        return OPEN
    bary, uv = _rows(bary), _rows(uv, width=2)
    if bary is None or uv is None or len(bary) != 9 or len(uv) != 9:
        return None
    if bary is OPEN or uv is OPEN:
        return OPEN
    bary, uv = np.array(bary), np.array(uv)
    if not np.isfinite(bary).all():
        return None
    # each a point of its triangle: coordinates in [0, 1] summing to 1 (within 1e-4)
    if (bary < -1e-4).any() or (bary > 1 + 1e-4).any() or (np.abs(bary.sum(1) - 1) > 1e-4).any():
        return None
    order = spec_order(names, len(doc["points"]))
    if max(order) >= 9:
        return None  # entry i is point i's: none for a landmark beyond the ninth point
    return {"triangle": np.array(tri, np.int64)[order], "barycentric": bary[order], "uv": uv[order]}


def _check_against_spec(path, doc, want, seen):
    """read_landmarks_json(path) against `want` (spec_json of `doc`); _parse_json directly."""
    parse, errors = PARSERS[".json"]
    try:
        parse(path.read_text(encoding="utf-8-sig"))
    except errors:
        pass
    try:
        got = read_landmarks_json(path)
    except LandmarkError as e:
        assert want is None or want is OPEN, f"refused ({e}) but means {want}: {doc}"
        assert str(path) in str(e) and "\n" not in str(e), str(e)
        seen["refused"] += 1
        return
    assert want is not None, f"read {got} from a document that is not nine landmarks: {doc}"
    seen["read"] += 1
    if want is OPEN:
        return
    assert set(got) == set(want), (set(got), doc)
    for key, w in want.items():
        assert np.array_equal(got[key], w, equal_nan=True), (key, got[key], w, doc)


GOOD_COORD = st.one_of(st.floats(-300, 300, allow_nan=False), st.integers(-300, 300))
GOOD_POINT = st.lists(GOOD_COORD, min_size=3, max_size=3)
JUNK_NAME = st.sampled_from(["", " ", "4", "nose", "Chin", None, 7])
NAME_FAULTS = ["junk", "drop", "extra", "twice", "digits", "slicer-numbers", "pad", "spelled",
               "spelled-twice"]
POINT_FAULTS = ["nan", "inf", "null", "text", "numeric-text", "true", "list", "short", "long",
                "drop-point", "extra-point"]
EXTRA_FAULTS = ["tri-negative", "tri-2.5", "tri-short", "bary-nan", "bary-1e300", "bary-sum",
                "uv-short", "uv-number", "uv-text", "extras-missing"]
BAD = {"nan": float("nan"), "inf": float("inf"), "null": None, "text": "x", "numeric-text": "1.5",
       "true": True, "list": []}


def faulty_names(draw, fault):
    """The nine names in a random order, with `fault` (one of NAME_FAULTS) if it is one: a
    wrong name, one missing, one more, one twice, MeshLab's or Slicer's numbers, blanks around
    one, one spelled another way, one twice in two spellings."""
    i = draw(st.integers(0, 8))
    names = list(draw(st.permutations(N)))
    if fault == "junk":
        names[i] = draw(JUNK_NAME)
    elif fault == "drop":
        del names[i]
    elif fault == "extra":
        names.insert(i, draw(JUNK_NAME))
    elif fault == "twice":
        names.insert(i, names[draw(st.integers(0, 8))])
    elif fault == "digits":
        names = [str(k) for k in range(9)]
    elif fault == "slicer-numbers":
        names = [f"F-{k + 1}" for k in range(9)]
    elif fault == "pad":
        names[i] = f" {names[i]}  "
    elif fault == "spelled":
        names[i] = names[i].replace("_", draw(st.sampled_from([" ", "-", ""]))).title()
    elif fault == "spelled-twice":  # one landmark in two spellings
        names.insert(i, names[i].upper())
    return names


def faulty_points(draw, n, fault):
    """n good points, with `fault` (one of POINT_FAULTS) if it is one."""
    i = draw(st.integers(0, n - 1))
    points = [draw(GOOD_POINT) for _ in range(n)]
    if fault in BAD:
        points[i][draw(st.integers(0, 2))] = BAD[fault]
    elif fault == "short":
        points[i] = points[i][:2]
    elif fault == "long":
        points[i] = points[i] + [1.0]
    elif fault == "drop-point":
        del points[i]
    elif fault == "extra-point":
        points.insert(i, draw(GOOD_POINT))
    return points


def faulty_extras(draw, fault):
    """facecli's triangle, barycentric and uv entries, with `fault` (EXTRA_FAULTS) if it is one."""
    i = draw(st.integers(0, 8))
    tri = draw(st.lists(st.integers(0, 5000), min_size=9, max_size=9))
    bary = draw(st.lists(st.lists(st.floats(0, 1), min_size=3, max_size=3), min_size=9, max_size=9))
    bary = [[c / sum(r) for c in r] if sum(r) > 0 else [1.0, 0.0, 0.0] for r in bary]  # a point
    uv = draw(st.lists(st.lists(st.one_of(st.floats(0, 1), st.none()), min_size=2, max_size=2),
                       min_size=9, max_size=9))
    extras = {"triangle": tri, "barycentric": bary, "uv": uv}
    if fault == "tri-negative":
        tri[i] = -1
    elif fault == "tri-2.5":
        tri[i] = 2.5
    elif fault == "tri-short":
        del tri[i]
    elif fault == "bary-nan":
        bary[i][0] = float("nan")
    elif fault == "bary-1e300":  # finite, but no point of the triangle (issue 25 §4.10)
        bary[i][0] = 1e300
    elif fault == "bary-sum":
        bary[i] = [0.5, 0.5, 0.5]
    elif fault == "uv-short":
        uv[i] = uv[i][:1]
    elif fault == "uv-number":
        uv[i] = 0.5
    elif fault == "uv-text":
        uv[i] = "ab"
    elif fault == "extras-missing":
        del extras[draw(st.sampled_from(["barycentric", "uv"]))]
    return extras


JSON_FAULTS = ["none", *NAME_FAULTS, *POINT_FAULTS, *EXTRA_FAULTS, "unnamed", "unnamed-ten",
               "no-labels", "unplaced"]


@st.composite
def landmark_documents(draw, fault):
    """A facecli, scalismo or Slicer markups landmark document, with `fault` (JSON_FAULTS)."""
    layout = draw(st.sampled_from(["facecli", "scalismo", "markups"]))
    if fault in EXTRA_FAULTS:
        layout = "facecli"
    elif fault == "unplaced":
        layout = "markups"
    extras = layout == "facecli" and (fault in EXTRA_FAULTS or draw(st.booleans()))
    names = faulty_names(draw, fault)
    points = faulty_points(draw, len(names),
                           "extra-point" if fault == "unnamed-ten" else fault)
    if layout == "facecli":
        doc = {"points": points}
        if not fault.startswith("unnamed"):
            doc["names"] = names
        if extras:
            doc.update(faulty_extras(draw, fault))
        return doc
    labels = names + [None] * max(0, len(points) - len(names))
    label_key = {"scalismo": "id", "markups": "label"}[layout]
    coord_key = {"scalismo": "coordinates", "markups": "position"}[layout]
    entries = [{**({} if fault in ("no-labels", "unnamed-ten") else {label_key: labels[k]}), coord_key: p}
               for k, p in enumerate(points)]
    if layout == "scalismo":
        return entries
    if fault == "unplaced":  # a point Slicer has not placed yet, with a landmark's name
        entries.insert(draw(st.integers(0, len(entries))), {
            "label": draw(st.sampled_from(N)), "position": [0.0, 0.0, 0.0],
            "positionStatus": draw(st.sampled_from(["undefined", "preview"]))})
    markup = {"type": "Fiducial", "controlPoints": entries}
    system = draw(st.sampled_from(["RAS", "LPS", "ras", None, 0]))
    if system is not None:
        markup["coordinateSystem"] = system
    return {"markups": [markup]}


@pytest.mark.parametrize("fault", JSON_FAULTS)
def test_generated_landmark_json_reads_as_the_format_says_or_is_refused(tmp_path_factory, fault):
    d = tmp_path_factory.mktemp("json_docs")
    seen = {"read": 0, "refused": 0}

    @settings(FAST, max_examples=12)
    @given(doc=landmark_documents(fault))
    def check(doc):
        path = d / "r.json"
        path.write_text(json.dumps(doc))
        doc = json.loads(path.read_text())  # as the file holds it (NaN, tuples)
        want = spec_json(doc)
        assert want is not None or fault != "none", doc
        _check_against_spec(path, doc, want, seen)

    check()


def test_random_json_landmark_file_is_read_as_the_format_says_or_refused(tmp_path_factory):
    d = tmp_path_factory.mktemp("json_random")
    seen = {"read": 0, "refused": 0}

    @FAST
    @given(value=st.recursive(
        st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=12),
        lambda c: st.lists(c, max_size=10) | st.dictionaries(
            st.sampled_from(["names", "points", "markups", "controlPoints", "label", "position",
                             "id", "coordinates", "triangle", "uv", "barycentric"]), c, max_size=5),
        max_leaves=40))
    def check(value):
        path = d / "r.json"
        path.write_text(json.dumps(value))
        doc = json.loads(path.read_text())
        _check_against_spec(path, doc, spec_json(doc), seen)

    check()
    assert seen["refused"] >= 80, seen


def test_canonical_json_extras_follow_padded_names(tmp_path):
    """triangle, barycentric and uv belong to the same landmark as its point, also when a
    name has blanks around it (which the points' name matching ignores)."""
    names = [f" {n}" for n in reversed(N)]
    doc = {"names": names, "points": POINTS[::-1].tolist(), "triangle": TRIANGLE[::-1].tolist(),
           "barycentric": BARY[::-1].tolist(), "uv": np.nan_to_num(UV[::-1]).tolist()}
    (tmp_path / "p.json").write_text(json.dumps(doc))
    got = read_landmarks_json(tmp_path / "p.json")
    assert np.array_equal(got["points"], POINTS)
    assert np.array_equal(got["triangle"], TRIANGLE)


# a MeshLab PickedPoints document: <point> elements with attributes, by spec
ATTR_NUMBER = st.sampled_from(["", "abc", "1e", "nan", "inf", "-inf", " 2.5 ", "1,5", "0x10", "7"])


PP_FAULTS = ["none", *NAME_FAULTS, "no-name", "no-coord", "coord", "inactive", "no-active",
             "inactive-extra", "root"]


@st.composite
def pickedpoints(draw, fault):
    """(text, meaning): a PickedPoints document with `fault` (PP_FAULTS), and spec_landmarks of
    its active points (None when refused)."""
    names = faulty_names(draw, fault)
    entries = [{"name": n, **{c: draw(st.floats(-300, 300, allow_nan=False).map(repr)) for c in "xyz"},
                "active": "1"} for n in names]
    a = entries[draw(st.integers(0, len(entries) - 1))]
    if fault == "no-name":
        a.pop("name")
    elif fault == "no-coord":
        a.pop(draw(st.sampled_from("xyz")))
    elif fault == "coord":
        a[draw(st.sampled_from("xyz"))] = draw(ATTR_NUMBER)
    elif fault == "inactive":
        a["active"] = "0"
    elif fault == "no-active":
        a.pop("active")
    elif fault == "inactive-extra":  # an inactive point with a name already used, as MeshLab keeps
        entries.append({**a, "active": "0"})
    rows, refused = [], False
    for a in entries:
        if a.get("active") == "0":
            continue
        try:
            rows.append([float(a[c]) for c in "xyz"])
        except (KeyError, ValueError):
            refused = True
    text = "".join(f" <point {' '.join(f'{k}={json.dumps(str(v))}' for k, v in a.items() if v is not None)}/>\n"
                   for a in entries)
    root = "Points" if fault == "root" else "PickedPoints"
    head = draw(st.sampled_from(["", "<!DOCTYPE PickedPoints>\n", '<?xml version="1.0"?>\n']))
    text = f"{head}<{root}>\n <DocumentData/>\n{text}</{root}>\n"
    active_names = [None if a.get("name") is None else str(a["name"]) for a in entries
                    if a.get("active") != "0"]
    if refused or root != "PickedPoints" or not rows:
        return text, None
    return text, spec_landmarks(active_names, rows)


@pytest.mark.parametrize("fault", PP_FAULTS)
def test_generated_pickedpoints_xml_reads_as_the_format_says_or_is_refused(tmp_path_factory, fault):
    d = tmp_path_factory.mktemp("pp_docs")

    @settings(FAST, max_examples=12)
    @given(doc=pickedpoints(fault))
    def check(doc):
        text, want = doc
        assert want is not None or fault != "none", text
        path = d / "r.pp"
        path.write_text(text)
        assert _parse_or_refuse(path) or want is None, text
        try:
            got = read_landmarks(path)
        except LandmarkError as e:
            assert want is None, f"refused ({e}) but means {want}:\n{text}"
            return
        assert want is not None, f"read {got} from a document that is not nine landmarks:\n{text}"
        assert np.array_equal(got, want), text

    check()


@FAST
@given(text=st.text(alphabet=st.sampled_from(list("<>/=\"' \n!&;[]%#xyzpointnamePickedPoints0123456789.-")),
                    max_size=300))
def test_random_xml_landmark_file_parses_or_raises_only_documented_errors(tmp_path_factory, text):
    p = tmp_path_factory.getbasetemp() / "r.pp"
    p.write_text(text)
    parsed = _parse_or_refuse(p)
    try:
        got = read_landmarks(p)
    except LandmarkError as e:
        assert str(p) in str(e) and "\n" not in str(e)
        return
    assert parsed and got.shape == (9, 3)


# --------------------------------------------------------------------------- meshes, by record
# For each good mesh: its bytes and the end offset of every vertex and face record, so that a
# read of a corrupted file can be compared with the good mesh up to the first corrupted byte.

MESH_V, MESH_F, MESH_UV = curved_patch(12, 10)
MESH_UV[3] = np.nan


def _ascii_ply():
    uv = np.nan_to_num(MESH_UV, nan=0.5)
    head = ["ply", "format ascii 1.0", "comment TextureFile t.png", f"element vertex {len(MESH_V)}",
            "property float x", "property float y", "property float z", "property float s",
            "property float t", f"element face {len(MESH_F)}",
            "property list uchar int vertex_indices", "end_header"]
    rows = [" ".join(f"{c:g}" for c in (*v, *w)) for v, w in zip(MESH_V, uv)]
    rows += [f"3 {a} {b} {c}" for a, b, c in MESH_F]
    return "\n".join(head) + "\n", rows, len(MESH_V)


def _obj():
    uv = np.nan_to_num(MESH_UV, nan=0.5)
    rows = [f"v {x:g} {y:g} {z:g}" for x, y, z in MESH_V]
    vt = [f"vt {u:g} {v:g}" for u, v in uv] + ["usemtl skin"]
    faces = [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in MESH_F]
    return "mtllib a.mtl\n", rows + vt + faces, len(MESH_V), len(MESH_V) + len(vt)


@pytest.fixture(scope="module")
def mesh_files(tmp_path_factory):
    """name -> (good bytes, vertex record ends, face record ends, positional); the good meshes."""
    d = tmp_path_factory.mktemp("meshes")
    write_ply(d / "b.ply", Mesh(MESH_V, MESH_F, MESH_UV, props={"valid": np.ones(len(MESH_V))}),
              texture_name="t.png")
    data = (d / "b.ply").read_bytes()
    start = data.index(b"end_header\n") + len(b"end_header\n")
    stride, nv = 8 * 7 + 1, len(MESH_V)  # double x y z texture_u texture_v s t, uchar valid
    face_start = start + stride * nv
    out = {"b.ply": (data, start + stride * np.arange(1, nv + 1),
                     face_start + 13 * np.arange(1, len(MESH_F) + 1), True)}

    def text_ends(head, rows):
        return len(head.encode()) + np.cumsum([len(r) + 1 for r in rows])

    head, rows, nv = _ascii_ply()
    ends = text_ends(head, rows)
    out["a.ply"] = ((head + "\n".join(rows) + "\n").encode(), ends[:nv], ends[nv:], False)
    head, rows, nv, nf = _obj()
    ends = text_ends(head, rows)
    out["a.obj"] = ((head + "\n".join(rows) + "\n").encode(), ends[:nv], ends[nf:], False)
    for name, (data, *_) in out.items():
        (d / name).write_bytes(data)
    (d / "a.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd t.png\n")
    write_image(d / "t.png", np.random.default_rng(0).random((8, 16, 3)))
    work = d / "work"
    work.mkdir()
    for extra in ("t.png", "a.mtl"):  # what the corrupted scans reference
        (work / extra).write_bytes((d / extra).read_bytes())
    out["dir"] = d
    out["good"] = {name: read_mesh(d / name) for name in ("b.ply", "a.ply", "a.obj")}
    return out


@pytest.mark.parametrize("name", ["b.ply", "a.ply", "a.obj"])
def test_good_mesh_reads_as_written(mesh_files, name):
    m = mesh_files["good"][name]
    tol = 0 if name == "b.ply" else 5e-5 * np.abs(MESH_V).max()  # %g keeps 6 digits
    assert np.abs(m.vertices - MESH_V).max() <= tol and np.array_equal(m.faces, MESH_F)
    uv = MESH_UV if name == "b.ply" else np.nan_to_num(MESH_UV, nan=0.5)
    assert np.allclose(m.uv, uv, atol=1e-5, equal_nan=True)
    assert m.texture == (mesh_files["dir"] / "t.png").resolve()


@pytest.mark.parametrize("name", ["b.ply", "a.ply", "a.obj"])
def test_corrupted_mesh_reads_its_intact_records_exactly_or_is_refused(mesh_files, name):
    """A corrupted scan is refused with a user error, or read as a valid mesh whose vertices
    (and per-vertex texture coordinates and properties, PLY) and faces up to the first
    corrupted byte are the good file's."""
    good_bytes, v_ends, f_ends, positional = mesh_files[name]
    good = mesh_files["good"][name]
    seen = {"read": 0, "refused": 0}
    body = good_bytes.index(b"end_header\n") + len(b"end_header\n") if positional else 0

    @FAST
    @example(edits=[])
    @given(edits=binary_corruption(good_bytes, body) if positional else text_corruption(good_bytes))
    def check(edits):
        path = _write(mesh_files["dir"], name, corrupt(good_bytes, edits))
        try:
            m = read_mesh(path, max_vertices=100_000)
        except USER_ERRORS as e:
            assert edits, f"the good file is refused: {e}"
            assert "\n" not in str(e), str(e)
            seen["refused"] += 1
            return
        seen["read"] += 1
        assert np.isfinite(m.vertices).all() and m.faces.ndim == 2 and m.faces.shape[1] == 3
        assert m.faces.min() >= 0 and m.faces.max() < len(m.vertices)
        if m.uv is not None:
            ok = np.isfinite(m.uv).all(1)
            assert ((m.uv[ok] >= 0) & (m.uv[ok] <= 1)).all()
        iv = np.flatnonzero(prefix_intact(good_bytes, edits, v_ends, positional))
        iv = iv[iv < len(m.vertices)]
        assert np.array_equal(m.vertices[iv], good.vertices[iv]), edits
        if len(iv) and name.endswith(".ply"):  # OBJ texture coordinates come with the faces
            assert np.array_equal(m.uv[iv], good.uv[iv], equal_nan=True), edits
            for k, v in good.props.items():
                assert np.array_equal(m.props[k][iv], v[iv]), (k, edits)
        jf = np.flatnonzero(prefix_intact(good_bytes, edits, f_ends, positional))
        jf = jf[jf < len(m.faces)]
        assert np.array_equal(m.faces[jf], good.faces[jf]), edits

    check()
    assert seen["read"] >= 5 and seen["refused"] >= 5, seen


# -------------------------------------------------------------------------- NPZ, images

MODEL_ARRAYS = {
    "shape_mean": np.arange(3 * len(MESH_V), dtype=float), "shape_basis": np.eye(3 * len(MESH_V), 2),
    "shape_variance": np.array([2.0, 1.0]), "shape_params": np.arange(6.0).reshape(3, 2),
    "faces": MESH_F, "uv": np.nan_to_num(MESH_UV), "names": np.array(["a", "b", "c"])}
IMAGES = {"t.png": np.random.default_rng(0).random((8, 16, 3)),
          "t.exr": np.random.default_rng(1).random((8, 16, 4)).astype(np.float32)}


@pytest.fixture(scope="module")
def npz_and_images(tmp_path_factory):
    d = tmp_path_factory.mktemp("npz")
    save_npz(d / "model.npz", "model", MODEL_ARRAYS)
    for name, img in IMAGES.items():
        write_image(d / name, img)
    return d


def test_good_npz_and_images_read_as_written(npz_and_images):
    d = npz_and_images
    got = load_npz(d / "model.npz", "model", required=tuple(MODEL_ARRAYS))
    assert set(got) == set(MODEL_ARRAYS) | {"kind", "format_version"}
    for k, v in MODEL_ARRAYS.items():
        assert got[k].dtype == v.dtype and np.array_equal(got[k], v), k
    save_npz(d / "short.npz", "model", {k: v for k, v in MODEL_ARRAYS.items() if k != "uv"})
    with pytest.raises(InputError, match="missing key 'uv'"):
        load_npz(d / "short.npz", "model", required=tuple(MODEL_ARRAYS))
    assert np.abs(read_image(d / "t.png") - IMAGES["t.png"]).max() <= 0.5 / 255 + 1e-6
    assert np.array_equal(read_image(d / "t.exr"), IMAGES["t.exr"])


def test_corrupted_model_npz_reads_the_good_arrays_or_is_refused(npz_and_images):
    """The archive's members are CRC-checked: a corrupted NPZ either reads to exactly the good
    arrays, every one of them, or is refused with an InputError naming it."""
    d = npz_and_images
    good_bytes = (d / "model.npz").read_bytes()
    good = load_npz(d / "model.npz", "model")
    keys = tuple(good)
    seen = {"read": 0, "refused": 0}

    @FAST
    @example(edits=[])
    @given(edits=corruption(len(good_bytes)))
    def check(edits):
        path = _write(d, "m.npz", corrupt(good_bytes, edits))
        try:
            got = load_npz(path, "model", required=keys)
        except InputError as e:
            assert edits and str(path) in str(e), str(e)
            seen["refused"] += 1
            return
        seen["read"] += 1
        assert set(got) == set(keys)
        for k in keys:
            assert got[k].dtype == good[k].dtype and np.array_equal(got[k], good[k]), k

    check()
    assert seen["refused"] >= 20, seen


@pytest.mark.parametrize("name", ["t.png", "t.exr"])
def test_corrupted_image_reads_the_good_pixels_or_is_refused(npz_and_images, name):
    """A corrupted image is refused, or read with the good image's size and channels; a PNG
    (CRC-checked chunks) with exactly the good pixels. EXR has no checksum: its pixels may
    change, but stay finite floats."""
    d = npz_and_images
    good_bytes = (d / name).read_bytes()
    good = read_image(d / name)
    seen = {"read": 0, "refused": 0}

    @settings(FAST, max_examples=60)
    @example(edits=[])
    @given(edits=corruption(len(good_bytes)))
    def check(edits):
        try:
            img = read_image(_write(d, name, corrupt(good_bytes, edits)))
        except USER_ERRORS as e:
            assert edits, f"the good image is refused: {e}"
            seen["refused"] += 1
            return
        seen["read"] += 1
        assert img.shape == good.shape and img.dtype == np.float32
        assert np.isfinite(img).all()
        if name.endswith(".png"):
            assert np.array_equal(img, good)

    check()
    assert seen["refused"] >= 10, seen


# ------------------------------------------------------------------------------ atomic output

def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(tmp_path / "x.ply") as tmp:
            tmp.write_bytes(b"half")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_all_or_nothing_removes_what_the_failing_block_wrote(tmp_path):
    write_text(tmp_path / "before.txt", "kept")
    with pytest.raises(RuntimeError):
        with all_or_nothing():
            write_text(tmp_path / "a.txt", "a")
            with all_or_nothing():
                write_text(tmp_path / "b.txt", "b")
            raise RuntimeError
    assert sorted(p.name for p in tmp_path.iterdir()) == ["before.txt"]
    with all_or_nothing() as written:
        write_text(tmp_path / "c.txt", "c")
    assert written == [tmp_path / "c.txt"] and (tmp_path / "c.txt").read_text() == "c"


def test_keep_identical_leaves_a_file_with_the_same_bytes_untouched(tmp_path):
    """Inside keep_identical() the same bytes keep the file (and its mtime, which make reads);
    other bytes replace it; outside it every write replaces the file."""
    path = tmp_path / "t.txt"
    write_text(path, "same")
    os.utime(path, ns=(10**18, 10**18))
    with keep_identical():
        write_text(path, "same")
    assert path.stat().st_mtime_ns == 10**18 and sorted(tmp_path.iterdir()) == [path]
    with keep_identical():
        write_text(path, "other")
    assert path.read_text() == "other" and path.stat().st_mtime_ns != 10**18
    os.utime(path, ns=(10**18, 10**18))
    write_text(path, "other")
    assert path.stat().st_mtime_ns != 10**18


def test_atomic_outputs_get_the_umask_permissions(tmp_path):
    write_text(tmp_path / "p.txt", "x")
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "p.txt").stat().st_mode & 0o777 == 0o666 & ~mask


# ------------------------------------------------------------------------------ safety guards

SOURCES = sorted((ROOT / "facecli").rglob("*.py"))


def test_every_npz_is_loaded_without_pickle():
    """np.load anywhere in facecli passes allow_pickle=False (a pickle in an NPZ runs code)."""
    import re

    for p in SOURCES:
        for m in re.finditer(r"np\.load\((.*)", p.read_text()):
            assert "allow_pickle=False" in m.group(1), f"{p}: np.load without allow_pickle=False"
        assert "import pickle" not in p.read_text(), p


def test_xml_is_parsed_only_by_defusedxml():
    import re

    for p in SOURCES:
        text = p.read_text()
        assert not re.search(r"^\s*(import|from) (xml\.|lxml)", text, re.M), f"{p}: parses XML unsafely"


def _file_writes(tree, text):
    """(call source, what it writes to) for every open(…, "w"/"a"/"x"…), .write_text(…),
    .write_bytes(…) and .savefig(…) call in a parsed module (not in strings or comments)."""
    import ast

    calls = sorted((n for n in ast.walk(tree) if isinstance(n, ast.Call)),
                   key=lambda n: (n.lineno, n.col_offset))
    for node in calls:
        f = node.func
        target = None
        if isinstance(f, ast.Name) and f.id == "open" and node.args:
            mode = node.args[1] if len(node.args) > 1 else next(
                (k.value for k in node.keywords if k.arg == "mode"), None)
            if isinstance(mode, ast.Constant) and isinstance(mode.value, str) and mode.value[:1] in "wax":
                target = node.args[0]
        elif isinstance(f, ast.Attribute) and f.attr in ("write_text", "write_bytes"):
            target = f.value
        elif isinstance(f, ast.Attribute) and f.attr == "savefig" and node.args:
            target = node.args[0]
        if target is not None:
            yield ast.get_source_segment(text, node), ast.get_source_segment(text, target)


def test_every_file_is_written_through_atomic():
    """Writers in facecli write to the temporary path of facecli.formats.atomic only: a bare
    open(…, "w"), Path.write_text/write_bytes or savefig on a final path would leave a half-written
    output when interrupted."""
    import ast

    found = 0
    for p in SOURCES:
        if p.name == "atomic.py":
            continue
        text = p.read_text()
        for call, target in _file_writes(ast.parse(text), text):
            found += 1
            assert "tmp" in target, f"{p}: {call!r} bypasses facecli.formats.atomic"
    assert found > 0  # the writers are seen at all


def test_the_atomic_guard_sees_bare_writes_and_not_docstrings():
    import ast

    text = ('open(out, "w").write(x)\nPath(p).write_bytes(b)\nfig.savefig(path, dpi=1)\n'
            'open(tmp, "wb")\nopen(p)\nopen(p, mode="a")\n"""fig.savefig(path)"""\n# open(q, "w")\n')
    found = [t for _, t in _file_writes(ast.parse(text), text)]
    assert found == ["out", "Path(p)", "path", "tmp", "p"], found
