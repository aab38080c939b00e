"""Provenance: which facecli version, stage options and input files produced an output.

A record is a dict {"facecli": version, "stages": {stage: options}, "inputs": {file: sha256}};
each stage merges the records of its inputs with its own, so model.npz carries the whole chain.
"""

import hashlib
import json
from pathlib import Path

from facecli import __version__

PLY_TAG = "facecli-provenance "  # PLY: a header comment line
EXR_PROVENANCE = "facecli:provenance"  # EXR: a string attribute


def file_hash(path):
    """sha256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def record(stage, options, inputs, upstream=()):
    """A provenance record for `stage` run with `options` (dict) on `inputs` (paths), merged with
    the `upstream` records of the inputs it read."""
    rec = {"facecli": __version__, "stages": {}, "inputs": {}}
    for up in upstream:
        if not up:
            continue
        for k, v in up.get("stages", {}).items():
            rec["stages"].setdefault(k, v)
        rec["inputs"].update(up.get("inputs", {}))
    rec["stages"][stage] = {k: (str(v) if isinstance(v, Path) else v) for k, v in options.items()}
    for p in inputs:
        if p is not None:
            rec["inputs"][_input_key(Path(p))] = file_hash(p)
    rec["inputs"] = dict(sorted(rec["inputs"].items()))
    return rec


def to_json(rec):
    """One-line JSON of a record (for a PLY comment or an NPZ string)."""
    return json.dumps(rec, sort_keys=True, separators=(",", ":"))


def to_ply_comments(rec):
    """The PLY header comment lines that store a record."""
    return [PLY_TAG + to_json(rec)]


def from_ply_comments(comments):
    """The record stored in a PLY's comments, or None."""
    for c in comments:
        if c.startswith(PLY_TAG):
            try:
                return json.loads(c[len(PLY_TAG):])
            except ValueError:
                return None
    return None


# the folders of a dataset and of an output folder whose name tells what a file is
_ROLE_FOLDERS = {"scans", "landmarks", "clean", "full", "registered", "textures", "template"}


def _input_key(path):
    """How an input is named in a record: FOLDER/NAME inside a dataset or output folder (the
    same file name appears in several), else the bare NAME — never the user's own folder
    names, so a record does not change with where the data lie."""
    return f"{path.parent.name}/{path.name}" if path.parent.name in _ROLE_FOLDERS else path.name
