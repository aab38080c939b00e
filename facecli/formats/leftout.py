"""Left-out markers: what a per-scan stage writes in place of its output when it refuses a scan
and the build asks to leave such scans out (`LEAVE_OUT=1`, `facecli build --leave-out`).

A marker is a short text file at the output's own path (`OUT/landmarks/NAME.json`,
`OUT/full/NAME.ply`, …), so that make and `facecli build` see the stage done and a later fix of
the scan's data rebuilds it as any output is rebuilt. Its first line is MAGIC, which no PLY,
JSON, EXR or PNG starts with (a reader that does not know markers refuses it as malformed,
never reads it as a face); then one JSON object: {"name": NAME, "stage": the stage that
refused, "reason": its error line}. The stages after it pass the marker on to their own outputs
(the scan's chain runs to its end, writing markers), and the steps over all scans (prune,
align) leave the scan out, naming it.
"""

import json

from facecli.formats.atomic import write_text

MAGIC = "facecli: left out of the build\n"


def write_left_out(path, name, stage, reason):
    """Write a left-out marker at `path` (atomically): scan `name` refused by `stage`, `reason`
    its one-line error."""
    write_text(path, MAGIC + json.dumps({"name": name, "stage": stage, "reason": reason}) + "\n")


def read_left_out(path):
    """{"name", "stage", "reason"} when the file at `path` is a left-out marker, else None (also
    when it is missing or unreadable: its reader says why)."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
            if head != MAGIC.encode():
                return None
            text = f.read(65536).decode("utf-8", "replace")
    except OSError:
        return None
    try:
        record = json.loads(text)
    except ValueError:
        record = None
    if not isinstance(record, dict):
        record = {}
    return {k: str(record.get(k, "?")) for k in ("name", "stage", "reason")}
