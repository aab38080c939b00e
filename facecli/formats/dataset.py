"""Dataset folders (the Makefile's DATA): scans/, landmarks/ and an optional template.txt.

    DATA/scans/NAME.ply | .obj (+ .mtl) | .wrl | .glb | .gltf | .stl   texture image beside it
    DATA/landmarks/NAME.pp | .csv | .json | .fcsv | .mrk.json   nine landmarks
    DATA/template.txt                               optional: the NAME of the template scan

check_dataset validates the layout only (names, pairs, the template): each file's contents are
checked by the stage that reads it. File names reach the Makefile's shell recipes, so a NAME may
hold only letters and digits (of any script), '.', '_' and '-' and may not start with '-' or
'.'; the Makefile keeps every other name out of its recipes (docs/makefile.md), and
check_dataset refuses it, naming the file.
"""

import unicodedata
from pathlib import Path

from facecli.errors import InputError
from facecli.hints import option_hint

# the scan files (mesh.MESH_FORMATS; the Makefile's SCAN_SUFFIXES): one per NAME
SCAN_SUFFIXES = (".ply", ".obj", ".wrl", ".glb", ".gltf", ".stl")
# the Makefile's rule order; ".mrk.json" (3D Slicer markups) before ".json", which it ends with
LANDMARK_SUFFIXES = (".pp", ".csv", ".mrk.json", ".json", ".fcsv")
MAX_LISTED = 5
SAFE_PUNCTUATION = "._-"
UNSAFE_HINT = "rename it: letters, digits, '.', '_' and '-' only, not starting with '-'"


def is_safe_name(name):
    """Whether `name` (str) is a NAME the Makefile passes to the shell: one or more letters,
    digits or combining marks of any script, '.', '_' or '-', not starting with '-' or '.'."""
    return (bool(name) and name[0] not in "-." and
            all(c in SAFE_PUNCTUATION or unicodedata.category(c)[0] in "LNM" for c in name))


def is_safe_path(path):
    """Whether folder path `path` is one the Makefile accepts as DATA or OUT: the characters
    of a NAME and '/', not starting with '-'."""
    s = str(path)
    return bool(s) and not s.startswith("-") and all(
        c in SAFE_PUNCTUATION + "/" or unicodedata.category(c)[0] in "LNM" for c in s)


def template_name(text):
    """The template NAME a template.txt holds: its first line that is not empty once a leading
    UTF-8 byte-order mark, everything from a '#' on and surrounding spaces, tabs and carriage
    returns are removed; None when there is none. The Makefile reads the file by the same rule.
    The result may be several words or an unsafe name: check_dataset refuses those."""
    for line in text.split("\n"):
        line = line.removeprefix("\ufeff").split("#", 1)[0].strip(" \t\r")
        if line:
            return line
    return None


def _shown(path):
    """`path` as one printable line: control characters and undecodable bytes escaped."""
    s = str(path)
    return s if s.isprintable() else ascii(s)[1:-1]


def _split(filename, suffixes):
    """(NAME, suffix) of a file name by the longest of `suffixes` it ends with, matched
    case-insensitively; (None, None) when none fits."""
    for suffix in sorted(suffixes, key=len, reverse=True):
        if filename.lower().endswith(suffix) and len(filename) > len(suffix):
            return filename[:-len(suffix)], filename[-len(suffix):]
    return None, None


def _outside(path, root):
    """Whether file `path` resolves (through its symlinks, or its folder's) outside folder
    `root` (resolved already)."""
    try:
        return not path.resolve().is_relative_to(root)
    except (OSError, RuntimeError):  # a symlink loop: no file a build can read
        return True


def _listing(folder, suffixes, problems, root=None):
    """{NAME: [paths]} of the files in `folder` with one of `suffixes`; appends to `problems`
    the files whose name or suffix the Makefile cannot use, and (with `root`, the resolved
    dataset folder) those that resolve outside it. Hidden files are not listed (the
    Makefile's wildcards skip them too)."""
    found = {}
    for p in sorted(folder.iterdir()):
        name, suffix = _split(p.name, suffixes)
        if name is None or p.name.startswith("."):
            continue
        if suffix not in suffixes:
            problems.append(f"{_shown(p)}: upper-case suffix '{suffix}' "
                            f"(rename it {_shown(name)}{suffix.lower()})")
        elif not is_safe_name(name):
            problems.append(f"{_shown(p)}: a file name the Makefile cannot use safely "
                            f"({UNSAFE_HINT})")
        elif not p.is_file():
            problems.append(f"{_shown(p)}: not a file")
        elif root is not None and _outside(p, root):
            problems.append(f"{_shown(p)}: a symlink out of the dataset (use "
                            f"{option_hint('--allow-outside', 'CLEAN_OPTS')} if you trust it)")
        else:
            found.setdefault(name, []).append(p)
    return found


def check_dataset(folder, template=None, allow_outside=False):
    """Check dataset folder `folder` (a Path) the way the Makefile will use it.

    template: the template NAME (None or "": DATA/template.txt, else the first scan by name).
    Returns {"names": sorted scan NAMEs, "scans": {NAME: Path}, "landmarks": {NAME: Path} (the
    scans without a landmark file get theirs from landmark-auto), "template": NAME}. Raises
    InputError listing every problem (a NAME with two scan files, e.g. .ply and .wrl, a template
    without landmarks, landmarks without a scan, several landmark files for
    one NAME, a template that is not a scan, a file name or template.txt line the Makefile
    cannot use safely; unless `allow_outside`, a scan or landmark file that resolves outside
    `folder`: a symlink out of a dataset from someone else would have the build read, and
    quote, any file of the user's, as textures may not), one line.
    """
    folder = Path(folder)
    if not is_safe_path(folder):
        raise InputError(f"{_shown(folder)}: a folder path the Makefile cannot use safely "
                         f"(letters, digits, '.', '_', '-' and '/' only)")
    if not folder.is_dir():
        raise InputError(f"{folder}: no such dataset folder")
    scans_dir, lm_dir = folder / "scans", folder / "landmarks"
    if not scans_dir.is_dir():
        raise InputError(f"{folder}: no scans/ folder (want {folder}/scans/NAME.ply, .obj, "
                         ".wrl, .glb, .gltf or .stl)")
    problems, reported = [], set()
    root = None if allow_outside else folder.resolve()
    scans = {}
    for name, paths in _listing(scans_dir, SCAN_SUFFIXES, problems, root).items():
        if len(paths) > 1:
            listed = ", ".join(str(p) for p in paths[:-1]) + f" and {paths[-1]}"
            problems.append(f"{listed} {'all' if len(paths) > 2 else 'both'} exist (keep one "
                            "scan file per NAME)")
        scans[name] = paths[0]
    if not scans and not problems:
        raise InputError(f"{scans_dir}: no scans (.ply, .obj, .wrl, .glb, .gltf or .stl)")
    landmarks = {}
    found = _listing(lm_dir, LANDMARK_SUFFIXES, problems, root) if lm_dir.is_dir() else {}
    for name, paths in found.items():
        paths.sort(key=lambda q: _rank(_split(q.name, LANDMARK_SUFFIXES)[1]))
        if name not in scans:
            problems += [f"{p}: landmarks without a scan {scans_dir}/{name}.ply|.obj|.wrl|.glb|.gltf|.stl"
                         for p in paths]
        elif len(paths) > 1:
            problems.append(f"{paths[0]} and {paths[1]}: two landmark files for {name} (keep one)")
            reported.add(name)
        else:
            landmarks[name] = paths[0]
    names = sorted(scans)
    # one output per NAME (OUT/clean/NAME.ply …): two NAMEs that differ only in case would be
    # one file on a case-insensitive file system (macOS, Windows), each build overwriting the other
    by_case = {}
    for name in names:
        by_case.setdefault(name.casefold(), []).append(name)
    problems += [f"{scans[same[0]]} and {scans[same[1]]}: NAMEs that differ only in case (one "
                 f"file on a case-insensitive file system): rename one"
                 for same in by_case.values() if len(same) > 1]
    if not template:
        template_file = folder / "template.txt"
        text = None
        if template_file.exists():
            if not template_file.is_file():
                raise InputError(f"{template_file}: not a file")
            if root is not None and _outside(template_file, root):  # never read, nor quoted
                raise InputError(f"{_shown(folder)}: {_shown(template_file)}: a symlink out of "
                                 f"the dataset (use {option_hint('--allow-outside', 'CLEAN_OPTS')}"
                                 " if you trust it)")
            try:
                text = template_name(template_file.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError) as e:
                raise InputError(f"{template_file}: unreadable ({e})") from None
        origin = f" (named in {template_file})"
        template = text if text is not None else names[0] if names else None
    else:
        origin = " (given as TEMPLATE / --template)"
    if template is not None and not is_safe_name(template):
        problems.append(f"template '{_shown(template)}'{origin}: not a NAME the Makefile can "
                        f"use safely (one word of letters, digits, '.', '_' and '-')")
    elif template is not None and template not in scans:
        problems.append(f"template '{template}'{origin} is not a scan in {scans_dir} "
                        f"(scans: {', '.join(names[:MAX_LISTED])}"
                        f"{', …' if len(names) > MAX_LISTED else ''})")
    elif template is not None and template not in landmarks and template not in reported:
        # the other scans may go without: landmark-auto finds their landmarks
        problems.append(f"{scans[template]}: no landmarks (want {lm_dir}/{template}.pp, .csv, "
                        f".json, .mrk.json or .fcsv): the template scan must be annotated")
    if problems:
        more = len(problems) - MAX_LISTED
        raise InputError(f"{_shown(folder)}: " + "; ".join(problems[:MAX_LISTED]) +
                         (f"; and {more} more problem(s)" if more > 0 else ""))
    return {"names": names, "scans": scans, "landmarks": landmarks, "template": template}


def _rank(suffix):
    suffix = suffix.lower()
    return LANDMARK_SUFFIXES.index(suffix) if suffix in LANDMARK_SUFFIXES else len(LANDMARK_SUFFIXES)
