"""Dataset folders (the Makefile's DATA): scans/, landmarks/ and an optional template.txt.

    DATA/scans/NAME.ply | NAME.obj (+ NAME.mtl)   texture image beside it
    DATA/landmarks/NAME.pp | .csv | .json | .fcsv  nine landmarks
    DATA/template.txt                               optional: the NAME of the template scan

check_dataset validates the layout only (names, pairs, the template): each file's contents are
checked by the stage that reads it.
"""

from pathlib import Path

from facecli.errors import InputError

SCAN_SUFFIXES = (".ply", ".obj")
LANDMARK_SUFFIXES = (".pp", ".csv", ".json", ".fcsv")  # the Makefile's rule order
MAX_LISTED = 5


def check_dataset(folder, template=None):
    """Check dataset folder `folder` (a Path) the way the Makefile will use it.

    template: the template NAME (None or "": DATA/template.txt, else the first scan by name).
    Returns {"names": sorted scan NAMEs, "scans": {NAME: Path}, "landmarks": {NAME: Path},
    "template": NAME}. Raises InputError listing every problem (a NAME with both a .ply and an
    .obj scan, a scan without landmarks or landmarks without a scan, several landmark files for
    one NAME, a template that is not a scan), one line.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such dataset folder")
    scans_dir, lm_dir = folder / "scans", folder / "landmarks"
    if not scans_dir.is_dir():
        raise InputError(f"{folder}: no scans/ folder (want {folder}/scans/NAME.ply or .obj)")
    scans, problems = {}, []
    for p in sorted(scans_dir.iterdir()):
        if p.suffix in SCAN_SUFFIXES and p.is_file():  # lower case, as the Makefile's wildcard
            if p.stem in scans:
                problems.append(f"{scans[p.stem]} and {p} both exist (keep one scan per NAME)")
            else:
                scans[p.stem] = p
    if not scans:
        raise InputError(f"{scans_dir}: no scans (.ply or .obj)")
    landmarks = {}
    if lm_dir.is_dir():
        for p in sorted(lm_dir.iterdir(), key=lambda q: (q.stem, _rank(q.suffix))):
            if p.suffix not in LANDMARK_SUFFIXES or not p.is_file():
                continue
            if p.stem not in scans:
                hint = ""
                if p.name.endswith(".mrk.json") and p.name[:-9] in scans:
                    hint = f" (name it {p.name[:-9]}.json)"
                problems.append(f"{p}: landmarks without a scan {scans_dir}/{p.stem}.ply|.obj{hint}")
            elif p.stem in landmarks:
                problems.append(f"{landmarks[p.stem]} and {p}: two landmark files for "
                                f"{p.stem} (keep one)")
            else:
                landmarks[p.stem] = p
    for name, p in scans.items():
        if name not in landmarks:
            problems.append(f"{p}: no landmarks (want {lm_dir}/{name}.pp, .csv, .json or .fcsv)")
    names = sorted(scans)
    if not template:
        template_file = folder / "template.txt"
        text = ""
        if template_file.is_file():
            try:
                text = template_file.read_text(encoding="utf-8").strip()
            except (OSError, UnicodeDecodeError) as e:
                raise InputError(f"{template_file}: unreadable ({e})") from None
        origin = f" (named in {template_file})"
        template = text.split()[0] if text else names[0]
    else:
        origin = " (given as TEMPLATE / --template)"
    if template not in scans:
        problems.append(f"template '{template}'{origin} is not a scan in {scans_dir} "
                        f"(scans: {', '.join(names[:MAX_LISTED])}{', …' if len(names) > MAX_LISTED else ''})")
    if problems:
        more = len(problems) - MAX_LISTED
        raise InputError(f"{folder}: " + "; ".join(problems[:MAX_LISTED]) +
                         (f"; and {more} more problem(s)" if more > 0 else ""))
    return {"names": names, "scans": scans, "landmarks": landmarks, "template": template}


def _rank(suffix):
    return LANDMARK_SUFFIXES.index(suffix) if suffix in LANDMARK_SUFFIXES else len(LANDMARK_SUFFIXES)
