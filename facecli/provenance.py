"""Provenance: which facecli version, stage options and input files produced an output.

A record is a dict {"facecli": version, "stages": {stage: options}, "inputs": {file: sha256}},
plus "condensed": {sha256: count} when some inputs upstream were condensed (below). Each stage
merges the records of its inputs with its own, so aligned.npz and model.npz carry the chain.

A PLY header carries a bounded form of the record (`to_ply_comments`), because the number of
inputs grows with the number of scans while MeshLab reads header lines of about 500 characters
and facecli's reader a 64 kB header: up to PLY_INPUTS inputs are listed as they are; beyond that,
the inputs the stage read itself are (when there are at most PLY_INPUTS of them) and every
other input, with the condensed entries of the records merged, becomes one entry of
"condensed": the sha256 of the JSON of {"inputs": {file: sha256}, "condensed": {…}} left out,
with how many input files it stands for. The JSON is split over numbered header lines
`comment facecli-provenance I/N TEXT` of at most MAX_LINE characters (spaces escaped, so a
line holds no blank); a record that fits one line is written as one `facecli-provenance {…}`,
as facecli always wrote it.
"""

import hashlib
import json
import os
import re
from pathlib import Path

from facecli import __version__

PLY_TAG = "facecli-provenance "  # PLY: header comment lines
EXR_PROVENANCE = "facecli:provenance"  # EXR: a string attribute
MAX_LINE = 500  # characters of a PLY header line, "comment " included (MeshLab reads 509)
PLY_INPUTS = 16  # inputs a PLY header lists by name
MAX_PLY_RECORD = 8000  # characters of a PLY header's record JSON
MAX_PLY_OPTIONS = 400  # characters of one stage's options in a PLY header (longer: a digest)
_PART = re.compile(r"(\d+)/(\d+) (\S+)")


_newest = [0]  # the newest mtime (ns since the epoch) of the inputs of the command running


def note_inputs(paths):
    """Remember the newest mtime of `paths` (files the command running reads): an output is
    dated no earlier than its inputs (formats.atomic), so that make, which compares times, does
    not rebuild it again when an input is dated in the future (a camera's clock)."""
    for p in paths:
        if p is not None:
            _newest[0] = max(_newest[0], os.stat(p).st_mtime_ns)


def newest_input():
    """The newest mtime (ns) note_inputs has seen since forget_inputs (0: none)."""
    return _newest[0]


def forget_inputs():
    """A new command starts (its inputs are its own)."""
    _newest[0] = 0


class Record(dict):
    """A provenance record (a dict, as above) that also knows the keys of the inputs its stage
    read itself (`direct`; not part of the JSON)."""

    direct = ()


def file_hash(path):
    """sha256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def record(stage, options, inputs, upstream=()):
    """A provenance Record for `stage` run with `options` (dict) on `inputs` (paths), merged with
    the `upstream` records of the inputs it read."""
    rec = Record({"facecli": __version__, "stages": {}, "inputs": {}})
    condensed = {}
    for up in upstream:
        if not isinstance(up, dict):
            continue
        for k, v in _dict(up.get("stages")).items():
            rec["stages"].setdefault(k, v)
        rec["inputs"].update(_dict(up.get("inputs")))
        condensed.update(_dict(up.get("condensed")))
    rec["stages"][stage] = {k: (str(v) if isinstance(v, Path) else v) for k, v in options.items()}
    direct = []
    for p in inputs:
        if p is not None:
            direct.append(_input_key(Path(p)))
            rec["inputs"][direct[-1]] = file_hash(p)
    rec["inputs"] = dict(sorted(rec["inputs"].items()))
    if condensed:
        rec["condensed"] = dict(sorted(condensed.items()))
    rec.direct = tuple(direct)
    return rec


def _dict(value):
    return value if isinstance(value, dict) else {}


def to_json(rec):
    """One-line JSON of a record (for an NPZ string or an EXR attribute)."""
    return json.dumps(rec, sort_keys=True, separators=(",", ":"))


def _digest(obj):
    return hashlib.sha256(to_json(obj).encode()).hexdigest()


def for_ply(rec):
    """The bounded form of record `rec` that a PLY header carries (module docstring): its JSON
    is at most MAX_PLY_RECORD characters, whatever the number of inputs."""
    inputs, condensed = rec.get("inputs", {}), rec.get("condensed", {})
    out = {k: v for k, v in rec.items() if k not in ("inputs", "condensed")}
    if len(inputs) <= PLY_INPUTS and len(condensed) <= 1:
        out["inputs"] = dict(inputs)
        if condensed:
            out["condensed"] = dict(condensed)
    else:
        direct = [k for k in getattr(rec, "direct", ()) if k in inputs]
        keep = {k: inputs[k] for k in sorted(direct)} if len(direct) <= PLY_INPUTS else {}
        rest = {k: v for k, v in inputs.items() if k not in keep}
        out["inputs"] = keep
        out["condensed"] = {_digest({"inputs": rest, "condensed": condensed}):
                            len(rest) + sum(n for n in condensed.values() if isinstance(n, int))}
    if len(to_json(out)) > MAX_PLY_RECORD:  # options typed at length (or not facecli's record)
        out["stages"] = {k: v if len(to_json(v)) <= MAX_PLY_OPTIONS else {"sha256": _digest(v)}
                         for k, v in out.get("stages", {}).items()}
    if len(to_json(out)) > MAX_PLY_RECORD:
        out = {"facecli": str(rec.get("facecli"))[:100], "stages": {}, "inputs": {},
               "condensed": {_digest(rec): len(inputs)}}
    return out


def to_ply_comments(rec):
    """The PLY header comment lines (without "comment ") that store record `rec`: each line
    at most MAX_LINE characters with its "comment ", together at most about MAX_PLY_RECORD."""
    text = to_json(for_ply(rec)).replace(" ", "\\u0020")
    room = MAX_LINE - len("comment ") - len(PLY_TAG)
    if len(text) <= room:
        return [PLY_TAG + text]
    n = -(-len(text) // (room - 8))  # "III/NNN " takes at most 8 characters
    width = -(-len(text) // n)
    return [f"{PLY_TAG}{i + 1}/{n} {text[i * width:(i + 1) * width]}" for i in range(n)]


def from_ply_comments(comments):
    """The record stored in a PLY's comment lines (as `to_ply_comments` writes them, or on
    the one line of earlier facecli versions), or None when there is none or it is damaged."""
    parts = {}
    for c in comments:
        if not c.startswith(PLY_TAG):
            continue
        body = c[len(PLY_TAG):]
        if body.startswith("{"):
            return _loads(body)
        m = _PART.fullmatch(body)
        if m is None:
            return None
        parts[int(m[1])] = (int(m[2]), m[3])
    if not parts:
        return None
    n = parts[min(parts)][0]
    if sorted(parts) != list(range(1, n + 1)) or any(t != n for t, _ in parts.values()):
        return None
    return _loads("".join(parts[i][1] for i in range(1, n + 1)))


def _loads(text):
    return parse_record(text)


MAX_RECORD_CHARS = 16 << 20  # a record of 100 000 inputs takes about 10 MB
MAX_RECORD_DEPTH = 32  # facecli's records nest 4 deep


def parse_record(text):
    """The provenance record (a dict) in JSON `text` (str or bytes), or None when there is none
    or it is not one a facecli stage wrote: not JSON, not an object (or its `stages`, `inputs`
    not objects), longer than MAX_RECORD_CHARS or nested deeper than MAX_RECORD_DEPTH (a "JSON
    bomb": json's parser recurses, so depth is refused before it is parsed, and nothing that
    reads the record later can hit Python's recursion limit). Never raises: a record is
    metadata, and a damaged one is left out, not a reason to fail."""
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    if not isinstance(text, str) or len(text) > MAX_RECORD_CHARS:
        return None
    if _depth(text) > MAX_RECORD_DEPTH:
        return None
    try:
        rec = json.loads(text)
    except (ValueError, RecursionError):
        return None
    if not isinstance(rec, dict) or not all(isinstance(rec.get(k, {}), dict)
                                            for k in ("stages", "inputs", "condensed")):
        return None
    return rec


def as_record(obj):
    """`obj` (a value parsed from JSON already: a landmark file's or prior's "provenance") if it
    is a record parse_record would return, else None."""
    if not isinstance(obj, dict) or _value_depth(obj) > MAX_RECORD_DEPTH:
        return None
    if not all(isinstance(obj.get(k, {}), dict) for k in ("stages", "inputs", "condensed")):
        return None
    return obj


def _value_depth(obj):
    """How deep lists and dicts nest in `obj` (iteratively: no recursion limit to hit), or
    MAX_RECORD_DEPTH + 1 as soon as it is deeper."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, (dict, list)):
            if depth > MAX_RECORD_DEPTH:
                return depth
            deepest = max(deepest, depth)
            stack += [(v, depth + 1) for v in (value.values() if isinstance(value, dict) else value)]
    return deepest


def _depth(text):
    """How deep the brackets of JSON `text` nest, outside strings (an upper bound of the
    parsed value's depth), without parsing it."""
    import re

    # strings hold any brackets: drop them first (escaped quotes included)
    bare = re.sub(r'"(?:[^"\\]|\\.)*"', "", text)
    depth = deepest = 0
    for c in re.findall(r"[\[\]{}]", bare):
        depth += 1 if c in "[{" else -1
        deepest = max(deepest, depth)
    return deepest


# the folders of a dataset and of an output folder whose name tells what a file is
_ROLE_FOLDERS = {"scans", "landmarks", "clean", "full", "registered", "textures", "template"}


def _input_key(path):
    """How an input is named in a record: FOLDER/NAME inside a dataset or output folder (the
    same file name appears in several), else the bare NAME — never the user's own folder
    names, so a record does not change with where the data lie."""
    return f"{path.parent.name}/{path.name}" if path.parent.name in _ROLE_FOLDERS else path.name
