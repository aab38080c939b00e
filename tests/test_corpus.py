"""A corpus of malformed inputs, run through the command line: every reader and every command
answers a bad file with one line on stderr that names the file and the problem, the documented
exit code (facecli/errors.py, docs/errors.md), and no output file (not even a temporary one).

The bad files are made in tmp_path from small good ones (a curved patch with a texture, its
landmarks, a mini pipeline of two registrations); nothing binary is committed. The commands
run in-process through click's CliRunner (fast); test_corpus_in_a_real_process runs a few in
a subprocess as well.
"""

import json
import signal
import subprocess
import sys
import zipfile

import numpy as np
import pytest
from click.testing import CliRunner

from facecli.cli import main
from facecli.formats.archive import load_npz, save_npz
from facecli.formats.images import write_image
from facecli.formats.landmarks import LANDMARK_NAMES
from facecli.formats.mesh import Mesh, write_ply

from conftest import curved_patch, patch_landmarks

RUNNER = CliRunner()


@pytest.fixture(autouse=True)
def _keep_signal_handlers():
    """`facecli` installs SIGTERM/SIGHUP handlers in its process: here, pytest's."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGHUP)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


def cli(*args):
    return RUNNER.invoke(main, [str(a) for a in args], catch_exceptions=False)


def assert_refused(res, code, texts, outputs):
    """Exit code `code`, one line on stderr holding every text, no output, no temporary file."""
    err = res.stderr
    assert res.exit_code == code, f"exit {res.exit_code}, want {code}: {err}"
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and "internal error" not in err, err
    for t in texts:
        assert t in lines[0], f"{t!r} not in: {lines[0]}"
    for p in outputs:
        assert not p.exists(), f"{p} was written"
        assert not list(p.parent.glob(f".{p.stem}.*")), f"temporary file of {p} left behind"


# ------------------------------------------------------------------------------ good inputs

@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """Good files: a raw textured scan and its landmarks, and a mini pipeline built from it
    (clean, annotate-import, register onto itself and onto a shifted copy with a bump, prune,
    crop, texwarp, align, pca)."""
    d = tmp_path_factory.mktemp("good")
    V, F, uv = curved_patch()
    write_ply(d / "scan.ply", Mesh(V, F, uv), texture_name="scan.png")
    bump = np.c_[0 * V[:, :2], 2.0 * np.exp(-((uv - [0.5, 0.4]) ** 2).sum(1) / 0.01)]
    write_ply(d / "shifted.ply", Mesh(V + [4.0, -2.0, 1.0] + bump, F, uv), texture_name="shifted.png")
    yy, xx = np.mgrid[0:64, 0:128] / 64.0
    write_image(d / "scan.png", np.dstack([xx / 2, yy, 0.5 + 0 * xx]))
    # a texture of its own (identical textures have no variation to model: pca refuses them)
    write_image(d / "shifted.png", np.dstack([xx / 2, yy, 0.5 + 0.3 * np.sin(8 * xx) * yy]))
    L = patch_landmarks(V, uv)
    rows = "\n".join(f"{n},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}" for n, p in zip(LANDMARK_NAMES, L))
    (d / "scan.csv").write_text("name,x,y,z\n" + rows + "\n")
    (d / "shifted.csv").write_text("\n".join(
        ",".join(f"{c:.6f}" for c in p + [4.0, -2.0, 1.0]) for p in L) + "\n")
    for n in ("scan", "shifted"):
        for args in (("clean", d / f"{n}.ply", "-o", d / "clean" / f"{n}.ply", "--smooth-steps", "0"),
                     ("annotate-import", d / f"{n}.csv", "--mesh", d / "clean" / f"{n}.ply",
                      "-o", d / "lm" / f"{n}.json"),
                     ("register", d / "clean/scan.ply", d / "lm/scan.json", d / "clean" / f"{n}.ply",
                      d / "lm" / f"{n}.json", "-o", d / "full" / f"{n}.ply")):
            res = cli(*args)
            assert res.exit_code == 0, res.stderr
    steps = [("prune", d / "full/scan.ply", d / "full/shifted.ply", "--template", d / "clean/scan.ply",
              "--template-landmarks", d / "lm/scan.json", "-o", d / "template/template.ply")]
    for n in ("scan", "shifted"):
        steps += [("crop", d / "full" / f"{n}.ply", "--template", d / "template/template.ply",
                   "-o", d / "registered" / f"{n}.ply"),
                  ("texwarp", d / "clean" / f"{n}.ply", d / "lm" / f"{n}.json", "--template",
                   d / "template/template.ply", "--registered", d / "registered" / f"{n}.ply",
                   "-o", d / "textures" / f"{n}.exr")]
    steps += [("align", d / "registered/scan.ply", d / "registered/shifted.ply", "--textures",
               d / "textures", "--template", d / "template/template.ply", "-o", d / "aligned.npz"),
              ("pca", d / "aligned.npz", "-o", d / "model.npz")]
    for args in steps:
        res = cli(*args)
        assert res.exit_code == 0, (args[0], res.stderr)
    return d


# ------------------------------------------------------------------------------- builders

def ply_bytes(good):
    return (good / "scan.ply").read_bytes()


def split_ply(data):
    i = data.index(b"end_header\n") + len(b"end_header\n")
    return data[:i], data[i:]


def ascii_ply(V, F, uv=None, texture=None, vertex_type="float"):
    head = ["ply", "format ascii 1.0"] + ([f"comment TextureFile {texture}"] if texture else [])
    head += [f"element vertex {len(V)}"] + [f"property {vertex_type} {c}" for c in "xyz"]
    if uv is not None:
        head += ["property float texture_u", "property float texture_v"]
    head += [f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    rows = [" ".join(f"{x:g}" for x in list(v) + (list(uv[i]) if uv is not None else []))
            for i, v in enumerate(V)]
    rows += [" ".join(map(str, [len(f), *f])) for f in F]
    return "\n".join(head + rows) + "\n"


def patch(nx=50, ny=40):
    return curved_patch(nx, ny)


def obj_text(V, F, uv=None, mtllib=None, usemtl="skin"):
    lines = [f"mtllib {mtllib}"] if mtllib else []
    lines += [f"v {x:g} {y:g} {z:g}" for x, y, z in V]
    if uv is not None:
        lines += [f"vt {u:g} {v:g}" for u, v in uv]
        lines.append(f"usemtl {usemtl}")
        lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in F]
    else:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]
    return "\n".join(lines) + "\n"


def landmark_rows(good, transform=None, names=LANDMARK_NAMES):
    """(names, points) of the good scan's landmarks, points optionally transformed."""
    lines = (good / "scan.csv").read_text().splitlines()[1:]
    pts = np.array([[float(c) for c in r.split(",")[1:]] for r in lines])
    return list(names), (pts if transform is None else transform(pts))


def csv_text(names, pts):
    return "name,x,y,z\n" + "\n".join(f"{n},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}"
                                       for n, p in zip(names, pts)) + "\n"


def pp_text(names, pts):
    return ("<!DOCTYPE PickedPoints>\n<PickedPoints>\n" +
            "".join(f' <point x="{p[0]}" y="{p[1]}" z="{p[2]}" active="1" name="{n}"/>\n'
                    for n, p in zip(names, pts)) + "</PickedPoints>\n")


def swap_lr(names):
    m = {"mouth_left": "mouth_right", "mouth_right": "mouth_left",
         "left_eye_left": "right_eye_right", "right_eye_right": "left_eye_left",
         "left_eye_right": "right_eye_left", "right_eye_left": "left_eye_right"}
    return [m.get(n, n) for n in names]


def bad_npz(good, tmp, edit):
    """A copy of the good model.npz with `edit(dict)` applied (saved as a facecli archive)."""
    data = load_npz(good / "model.npz", "model")
    data = {k: v for k, v in data.items() if k not in ("kind", "format_version")}
    kind = edit(data) or "model"
    save_npz(tmp / "bad.npz", kind, data)
    return tmp / "bad.npz"


# ------------------------------------------------------------------------------- the corpus
# Each case: (id, make(good, tmp) -> (args, outputs), exit code, texts in the error line).
# `args` is a facecli command line; `outputs` the files that must not exist afterwards.

def _clean(name, content, binary=False, extra=()):
    def make(good, tmp):
        p = tmp / name
        (p.write_bytes if binary else p.write_text)(content(good) if callable(content) else content)
        out = tmp / "out" / "c.ply"
        return ["clean", p, "-o", out, *extra], [out, out.with_suffix(".png")]
    return make


def _with_files(files, args_of):
    """Write `files` {name: text|bytes|callable(good)} in tmp, then args_of(good, tmp)."""
    def make(good, tmp):
        for name, content in files.items():
            content = content(good) if callable(content) else content
            p = tmp / name
            p.parent.mkdir(parents=True, exist_ok=True)
            (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
        return args_of(good, tmp)
    return make


def _annotate(name, content, extra=()):
    def args_of(good, tmp):
        out = tmp / "out" / "lm.json"
        return ["annotate-import", tmp / name, "--mesh", good / "clean/scan.ply", "-o", out,
                *extra], [out]
    return _with_files({name: content}, args_of)


def _check_data(files, extra=()):
    def args_of(good, tmp):
        return ["check-data", tmp / "data", *extra], []
    return _with_files({f"data/{k}": v for k, v in files.items()}, args_of)


def _synth(edit):
    def make(good, tmp):
        out = tmp / "out" / "face.ply"
        return ["synth", bad_npz(good, tmp, edit), "-o", out], [out, out.with_suffix(".png"),
                                                                 out.with_suffix(".exr")]
    return make


V0, F0, UV0 = patch()
GOOD_ASCII = ascii_ply(V0, F0)
HEAD = "ply\nformat ascii 1.0\n"
TRI = "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
XYZ = "property float x\nproperty float y\nproperty float z\n"


def _lm_csv(transform=None, names=LANDMARK_NAMES):
    return lambda good: csv_text(*landmark_rows(good, transform, names))


def _far(pts):
    pts = pts.copy()
    pts[3, 2] += 25.0  # nose_tip 25 mm off the surface
    return pts


def _mouth_swapped(good):
    names = list(LANDMARK_NAMES)
    names[1], names[2] = names[2], names[1]
    return csv_text(*landmark_rows(good, names=names))


def _nan_vertex(good):
    V = V0.copy()
    V[17, 1] = np.nan
    return ascii_ply(V, F0)


def _inf_vertex(good):
    V = V0.copy()
    V[5, 0] = np.inf
    return ascii_ply(V, F0)


def _texture_ply(texture, uv=UV0):
    def content(good):
        return ascii_ply(V0, F0, uv, texture=texture)
    return content


def _obj_case(files, scan="s.obj", extra=()):
    def args_of(good, tmp):
        out = tmp / "out" / "c.ply"
        return ["clean", tmp / scan, "-o", out, *extra], [out, out.with_suffix(".png")]
    return _with_files(files, args_of)


def _png(good):
    return (good / "scan.png").read_bytes()


CASES = [
    # --- meshes: PLY -----------------------------------------------------------------------
    ("ply-empty-file", _clean("s.ply", b"", binary=True), 3, ["s.ply", "no PLY header"]),
    ("ply-not-ply", _clean("s.ply", "solid cube\nfacet normal 0 0 1\n"), 3, ["no PLY header"]),
    ("ply-no-end-header", _clean("s.ply", HEAD + "element vertex 3\n" + XYZ), 3, ["no PLY header"]),
    ("ply-unknown-format", _clean("s.ply", "ply\nformat binary_middle_endian 1.0\n" + TRI), 3,
     ["unknown format"]),
    ("ply-unknown-type", _clean("s.ply", HEAD + "element vertex 3\nproperty float96 x\n" + TRI), 3,
     ["unknown property type 'float96'"]),
    ("ply-incomplete-header-line", _clean("s.ply", HEAD + "element vertex\n" + XYZ + TRI), 3,
     ["incomplete header line"]),
    ("ply-negative-count", _clean("s.ply", HEAD + "element vertex -3\n" + XYZ + TRI), 3,
     ["negative element count"]),
    ("ply-no-vertex-element", _clean("s.ply", HEAD + TRI + "3 0 1 2\n"), 3, ["no vertex element"]),
    ("ply-no-z", _clean("s.ply", HEAD + "element vertex 1\nproperty float x\nproperty float y\n"
                        + TRI + "0 0\n3 0 0 0\n"), 3, ["no vertex property 'z'"]),
    ("ply-no-vertices", _clean("s.ply", HEAD + "element vertex 0\n" + XYZ + TRI + "3 0 1 2\n"), 3,
     ["no vertices"]),
    ("ply-no-faces", _clean("s.ply", lambda g: ascii_ply(V0, np.zeros((0, 3), int))), 3,
     ["no faces"]),
    ("ply-nan-vertex", _clean("s.ply", _nan_vertex), 3, ["NaN or infinite", "vertex 17"]),
    ("ply-inf-vertex", _clean("s.ply", _inf_vertex), 3, ["NaN or infinite", "vertex 5"]),
    ("ply-index-out-of-range", _clean("s.ply", lambda g: ascii_ply(V0, np.r_[F0, [[0, 1, 99999]]])),
     3, ["face indices out of range", "99999"]),
    ("ply-negative-index", _clean("s.ply", lambda g: ascii_ply(V0, np.r_[F0, [[0, -4, 2]]])), 3,
     ["face indices out of range"]),
    ("ply-two-vertex-face", _clean("s.ply", lambda g: GOOD_ASCII.replace("\n3 0 1 51\n", "\n2 0 1\n")),
     3, ["fewer than 3 vertices"]),
    ("ply-ascii-truncated", _clean("s.ply", GOOD_ASCII[:len(GOOD_ASCII) // 2]), 3, ["truncated"]),
    ("ply-binary-truncated-vertices", _clean("s.ply", lambda g: split_ply(ply_bytes(g))[0] +
                                             split_ply(ply_bytes(g))[1][:1000], binary=True), 3,
     ["truncated vertex data"]),
    ("ply-binary-truncated-faces", _clean("s.ply", lambda g: ply_bytes(g)[:-10], binary=True), 3,
     ["truncated"]),
    ("ply-too-few-vertices", _clean("s.ply", lambda g: ascii_ply(*curved_patch(10, 10)[:2]),
                                    extra=["--no-texture"]), 3,
     ["at least 1000"]),
    ("ply-vertex-limit", _clean("s.ply", GOOD_ASCII, extra=["--max-vertices", "100"]), 5,
     ["2000 vertices exceed the limit of 100", "--max-vertices"]),
    ("ply-face-limit", _clean("s.ply", HEAD + "element vertex 3\n" + XYZ +
                              "element face 999999999\nproperty list uchar int vertex_indices\n"
                              "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"), 5,
     ["faces exceed", "--max-vertices"]),
    ("ply-uv-pixel-units", _clean("s.ply", lambda g: ascii_ply(V0, F0, UV0 * 512)), 3,
     ["outside [0, 1]"]),
    ("ply-texture-missing", _with_files({"s.ply": _texture_ply("gone.png")},
                                        _obj_case({}, "s.ply")), 3, ["gone.png", "not found", "--no-texture"]),
    ("ply-texture-absolute", _with_files({"s.ply": _texture_ply("/etc/hostname")},
                                         _obj_case({}, "s.ply")), 3, ["leaves the scan's folder", "--allow-outside"]),
    ("ply-texture-dotdot", _with_files({"sub/s.ply": _texture_ply("../scan.png"), "scan.png": _png},
                                       _obj_case({}, "sub/s.ply")), 3, ["'../scan.png' leaves the scan's folder"]),
    ("ply-texture-symlink-out", _with_files({"sub/s.ply": _texture_ply("t.png"), "secret.png": _png},
                                            lambda g, t: (_symlink(t / "sub/t.png", t / "secret.png") or
                                                          _obj_case({}, "sub/s.ply")(g, t))), 3,
     ["'t.png' leaves the scan's folder"]),
    ("ply-texture-nul", _with_files({"s.ply": _texture_ply("a\x00b.png")}, _obj_case({}, "s.ply")), 3,
     ["bad texture path"]),
    ("ply-texture-unreadable", _with_files({"s.ply": _texture_ply("t.png"), "t.png": b"\x89PNG junk"},
                                           _obj_case({}, "s.ply")), 3, ["t.png", "unreadable image"]),
    ("ply-texture-too-large", _with_files({"s.ply": _texture_ply("t.png"), "t.png": _png},
                                          _obj_case({}, "s.ply", ["--max-texels", "100"])), 5,
     ["128x64 exceeds 100", "--max-texels"]),
    ("mesh-unknown-suffix", _clean("s.3ds", "solid x\n"), 3, ["unknown mesh format '.3ds'"]),
    ("mesh-missing", lambda g, t: (["clean", t / "nope.ply", "-o", t / "o.ply"], [t / "o.ply"]), 3,
     ["nope.ply: no such file"]),
    # --- meshes: OBJ + MTL -------------------------------------------------------------------
    ("obj-empty", _clean("s.obj", "# nothing\n"), 3, ["s.obj", "no vertices"]),
    ("obj-short-vertex", _clean("s.obj", "v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n"), 3,
     ["'v' line 2 has 2 numbers, want 3"]),
    ("obj-not-a-number", _clean("s.obj", "v 0 0 zero\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"), 3,
     ["malformed OBJ"]),
    ("obj-binary", _clean("s.obj", b"\xff\xfe\x00v 1 2 3\x9c", binary=True), 3, ["not a text file"]),
    ("obj-index-out-of-range", _clean("s.obj", lambda g: obj_text(V0, F0) + "f 1 2 5000\n"), 3,
     ["face indices out of range"]),
    ("obj-index-zero", _clean("s.obj", lambda g: obj_text(V0, F0) + "f 0 1 2\n"), 3,
     ["face index 0 (OBJ indices start at 1)"]),
    ("obj-nan-vertex", _clean("s.obj", lambda g: obj_text(np.r_[V0[:-1], [[np.nan, 0, 0]]], F0)), 3,
     ["NaN or infinite"]),
    ("obj-vt-out-of-range", _clean("s.obj", lambda g: obj_text(V0, F0, UV0) + "f 1/9999 2/1 3/1\n"),
     3, ["texture coordinate index out of range"]),
    ("obj-mtl-missing", _obj_case({"s.obj": lambda g: obj_text(V0, F0, UV0, "gone.mtl")}), 3,
     ["material (mtllib) file 'gone.mtl' not found"]),
    ("obj-mtl-outside", _obj_case({"s.obj": lambda g: obj_text(V0, F0, UV0, "../../x.mtl")}), 3,
     ["material (mtllib) path '../../x.mtl' leaves the scan's folder"]),
    ("mtl-map-kd-dotdot", _obj_case({"sub/s.obj": lambda g: obj_text(V0, F0, UV0, "s.mtl"),
                                     "sub/s.mtl": "newmtl skin\nmap_Kd ../scan.png\n",
                                     "scan.png": _png}, "sub/s.obj"), 3,
     ["map_Kd of s.mtl", "leaves the scan's folder"]),
    ("mtl-map-kd-absolute", _obj_case({"s.obj": lambda g: obj_text(V0, F0, UV0, "s.mtl"),
                                       "s.mtl": "newmtl skin\nmap_Kd /etc/hostname\n"}), 3,
     ["'/etc/hostname' leaves the scan's folder"]),
    ("mtl-map-kd-missing", _obj_case({"s.obj": lambda g: obj_text(V0, F0, UV0, "s.mtl"),
                                      "s.mtl": "newmtl skin\nmap_Kd -s 1 1 1 gone.png\n"}), 3,
     ["'gone.png' not found"]),
    ("mtl-in-subfolder-escapes", _obj_case({"s.obj": lambda g: obj_text(V0, F0, UV0, "m/s.mtl"),
                                            "m/s.mtl": "newmtl skin\nmap_Kd ../../t.png\n"}), 3,
     ["'../../t.png' leaves the scan's folder"]),
    # --- landmark files ------------------------------------------------------------------------
    ("lm-missing-file", lambda g, t: (["annotate-import", t / "no.csv", "--mesh", g / "clean/scan.ply",
                                       "-o", t / "o.json"], [t / "o.json"]), 4, ["no.csv: no such file"]),
    ("lm-unknown-format", _annotate("l.txt", "1,2,3\n"), 4, ["unknown landmark format"]),
    ("lm-csv-eight", _annotate("l.csv", lambda g: "\n".join(
        ",".join(map(str, p)) for p in landmark_rows(g)[1][:8])), 4, ["8 landmarks, want 9"]),
    ("lm-csv-unknown-name", _annotate("l.csv", _lm_csv(names=["chin", "mouth_left", "mouth_right",
                                                              "nose", *LANDMARK_NAMES[4:]])), 4,
     ["unknown landmark name 'nose'"]),
    ("lm-csv-duplicate", _annotate("l.csv", _lm_csv(names=[*LANDMARK_NAMES[:8], "chin"])), 4,
     ["duplicate landmark 'chin'"]),
    ("lm-csv-missing-name", _annotate("l.csv", lambda g: "\n".join(_lm_csv()(g).splitlines()[:-1])), 4,
     ["missing landmark 'right_eye_right'"]),
    ("lm-csv-nan", _annotate("l.csv", _lm_csv(lambda p: np.where(np.arange(9)[:, None] == 6, np.nan, p))),
     4, ["'nose_bridge' has a NaN"]),
    ("lm-csv-not-numbers", _annotate("l.csv", "name,x,y,z\nchin,a,b,c\n"), 4, ["malformed"]),
    ("lm-csv-short-row", _annotate("l.csv", "name,x,y,z\nchin,1,2\n"), 4,
     ["row 2 has 3 columns, want 4"]),
    ("lm-csv-empty", _annotate("l.csv", "\n\n"), 4, ["empty file"]),
    ("lm-not-text", _annotate("l.csv", b"\xff\xd8\xff\xe0 jpeg"), 4, ["not a text file"]),
    ("lm-too-large", _annotate("l.csv", lambda g: "0,0,0\n" * 2_000_000), 4, ["not a landmark file"]),
    ("lm-pp-malformed-xml", _annotate("l.pp", "<PickedPoints><point x="), 4, ["malformed"]),
    ("lm-pp-wrong-root", _annotate("l.pp", "<Points><point x='1' y='2' z='3'/></Points>"), 4,
     ["want <PickedPoints>"]),
    ("lm-pp-entity-bomb", _annotate("l.pp", '<?xml version="1.0"?><!DOCTYPE PickedPoints ['
                                    '<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;&a;">]>'
                                    '<PickedPoints><point name="&b;" x="0" y="0" z="0"/></PickedPoints>'),
     4, ["refused XML", "entity"]),
    ("lm-pp-external-entity", _annotate("l.pp", '<?xml version="1.0"?><!DOCTYPE PickedPoints ['
                                        '<!ENTITY x SYSTEM "file:///etc/passwd">]><PickedPoints>'
                                        '<point name="&x;" x="0" y="0" z="0"/></PickedPoints>'),
     4, ["refused XML"]),
    ("lm-pp-missing-attribute", _annotate("l.pp", lambda g: pp_text(*landmark_rows(g)).replace(' y="', ' w="', 1)),
     4, ["malformed"]),
    ("lm-json-malformed", _annotate("l.json", '{"names": ['), 4, ["malformed"]),
    ("lm-mrk-json-not-markups", _annotate("l.mrk.json", lambda g: json.dumps(
        {"names": list(LANDMARK_NAMES), "points": landmark_rows(g)[1].tolist()})), 4,
     ["l.mrk.json", "not a 3D Slicer markups file"]),
    ("lm-json-unknown-layout", _annotate("l.json", '{"landmarks": []}'), 4,
     ["not a facecli, scalismo or 3D Slicer landmark JSON"]),
    ("lm-json-names-not-strings", _annotate("l.json", json.dumps({"names": list(range(9)),
                                                                   "points": [[0, 0, 0]] * 9})), 4,
     ["names must be strings"]),
    ("lm-json-names-count", _annotate("l.json", json.dumps({"names": list(LANDMARK_NAMES[:5]),
                                                             "points": [[0, 0, 0]] * 9})), 4,
     ["5 names for 9 points"]),
    ("lm-json-points-not-numbers", _annotate("l.json", json.dumps({"points": [["a", 0, 0]] * 9})), 4,
     ["not all numbers"]),
    ("lm-json-two-coordinates", _annotate("l.json", json.dumps({"points": [[0, 0]] * 9})), 4,
     ["want 3 coordinates"]),
    ("lm-mrk-json-no-points", _annotate("l.json", json.dumps({"markups": [{"type": "Fiducial"}]})), 4,
     ["malformed"]),
    ("lm-fcsv-short-rows", _annotate("l.fcsv", "# Markups fiducial file version = 4.11\n"
                                     "# CoordinateSystem = LPS\nid_1,1,2\n"), 4, ["columns"]),
    ("lm-fcsv-no-points", _annotate("l.fcsv", "# Markups fiducial file version = 4.11\n"), 4,
     ["0 landmarks, want 9"]),
    ("lm-far-from-surface", _annotate("l.csv", _lm_csv(_far)), 4,
     ["farther than 10 mm", "nose_tip (2"]),
    ("lm-left-right-swapped", _annotate("l.csv", lambda g: csv_text(
        swap_lr(LANDMARK_NAMES), landmark_rows(g)[1])), 4, ["left and right are swapped", "--left-right swap"]),
    ("lm-mouth-swapped", _annotate("l.csv", _mouth_swapped), 4, ["mouth_left and mouth_right are swapped"]),
    ("lm-in-centimetres", _annotate("l.csv", _lm_csv(lambda p: p / 10)), 4,
     ["looks like centimetres", "--units cm"]),
    ("lm-in-metres", _annotate("l.csv", _lm_csv(lambda p: p / 1000)), 4, ["looks like metres", "--units m"]),
    ("lm-wrong-units-option", _annotate("l.csv", _lm_csv(), extra=["--units", "cm"]), 4,
     ["looks like millimetres, not centimetres", "--units mm"]),
    ("lm-not-a-face-size", _annotate("l.csv", _lm_csv(lambda p: p * 4)), 4, ["not a face in mm, cm or m"]),
    ("lm-mesh-broken", lambda g, t: (t.joinpath("m.ply").write_text("ply\n") and
                                     ["annotate-import", g / "scan.csv", "--mesh", t / "m.ply", "-o",
                                      t / "o.json"], [t / "o.json"]), 3, ["m.ply", "no PLY header"]),
    # --- canonical landmark JSON read by the later stages ---------------------------------------
    ("lm-canonical-bad-triangle", lambda g, t: (
        t.joinpath("b.json").write_text(json.dumps({**json.loads((g / "lm/scan.json").read_text()),
                                                    "triangle": [1, 2]})) and
        ["register", g / "clean/scan.ply", t / "b.json", g / "clean/scan.ply", g / "lm/scan.json",
         "-o", t / "r.ply"], [t / "r.ply"]), 4, ["b.json", "'triangle', 'barycentric' and 'uv'"]),
    # --- dataset folders ----------------------------------------------------------------------
    ("data-no-scans-folder", _check_data({"landmarks/a.csv": "0,0,0\n"}), 3, ["no scans/ folder"]),
    ("data-no-scans", _check_data({"scans/readme.txt": "x"}), 3, ["no scans (.ply, .obj, .wrl, .glb, .gltf or .stl)"]),
    ("data-template-without-landmarks", _check_data({"scans/a.ply": "", "scans/b.ply": "",
                                                    "landmarks/b.pp": ""}), 3,
     ["a.ply: no landmarks", "the template scan must be annotated"]),
    ("data-landmarks-without-scan", _check_data({"scans/a.ply": "", "landmarks/a.pp": "",
                                                 "landmarks/z.csv": ""}), 3,
     ["z.csv: landmarks without a scan"]),
    ("data-ply-and-obj", _check_data({"scans/a.ply": "", "scans/a.obj": "", "landmarks/a.pp": ""}), 3,
     ["a.obj and", "a.ply both exist"]),
    ("data-two-landmark-files", _check_data({"scans/a.ply": "", "landmarks/a.pp": "",
                                             "landmarks/a.csv": ""}), 3, ["two landmark files for a"]),
    ("data-template-txt-unknown", _check_data({"scans/a.ply": "", "landmarks/a.pp": "",
                                               "template.txt": "face99\n"}), 3,
     ["template 'face99'", "template.txt"]),
    ("data-template-option-unknown", _check_data({"scans/a.ply": "", "landmarks/a.pp": ""},
                                                 ["--template", "b"]), 3, ["template 'b'"]),
    # --- NPZ archives -------------------------------------------------------------------------
    ("npz-not-a-zip", _with_files({"m.npz": b"PK\x03\x04 not really"},
                                  lambda g, t: (["synth", t / "m.npz", "-o", t / "f.ply"], [t / "f.ply"])),
     3, ["m.npz: not a readable NPZ archive"]),
    ("npz-plain-numpy", lambda g, t: (np.savez(t / "m.npz", x=np.arange(3)) or
                                      ["synth", t / "m.npz", "-o", t / "f.ply"], [t / "f.ply"]), 3,
     ["not a facecli archive"]),
    ("npz-pickled-object", lambda g, t: (np.savez(t / "m.npz", kind=np.array([{"a": 1}], dtype=object))
                                         or ["synth", t / "m.npz", "-o", t / "f.ply"], [t / "f.ply"]),
     3, ["not a readable NPZ archive", "allow_pickle"]),
    ("npz-wrong-kind-synth", lambda g, t: (["synth", g / "aligned.npz", "-o", t / "f.ply"], [t / "f.ply"]),
     3, ["is a 'aligned' archive, want 'model'"]),
    ("npz-wrong-kind-pca", lambda g, t: (["pca", g / "model.npz", "-o", t / "m.npz"],
                                         [t / "m.npz", t / "m.csv"]), 3, ["want 'aligned'"]),
    ("npz-wrong-version", lambda g, t: (_version_99(t / "v.npz") or
                                        ["synth", t / "v.npz", "-o", t / "f.ply"], [t / "f.ply"]), 3,
     ["format version 99"]),
    ("npz-missing-key", _synth(lambda d: [d.pop("shape_basis"), None][1]), 3, ["missing key 'shape_basis'"]),
    ("npz-basis-shape", _synth(lambda d: d.update(shape_basis=d["shape_basis"][:-3])), 3,
     ["not a valid model archive", "'shape_basis' has"]),
    ("npz-negative-variance", _synth(lambda d: d.update(shape_variance=-d["shape_variance"])), 3,
     ["'shape_variance' must be"]),
    ("npz-faces-out-of-range", _synth(lambda d: d.update(faces=d["faces"] + 10**6)), 3,
     ["'faces' index out of range"]),
    ("npz-texture-mask", _synth(lambda d: d.update(texture_mask=_one_texel(d["texture_mask"]))), 3,
     ["'texture_mask'", "does not fit"]),
    ("npz-truncated", lambda g, t: (t.joinpath("m.npz").write_bytes((g / "model.npz").read_bytes()[:5000])
                                    and ["synth", t / "m.npz", "-o", t / "f.ply"], [t / "f.ply"]), 3,
     ["not a readable NPZ archive"]),
    ("npz-aligned-inconsistent", lambda g, t: (_edit_aligned(g, t) and
                                               ["pca", t / "a.npz", "-o", t / "m.npz"],
                                               [t / "m.npz", t / "m.csv"]), 3,
     ["not a valid aligned archive", "'valid'"]),
    # --- other stages' inputs -------------------------------------------------------------------
    ("crop-not-pruned", lambda g, t: (["crop", g / "full/scan.ply", "--template", g / "clean/scan.ply",
                                       "-o", t / "c.ply"], [t / "c.ply"]), 3, ["not a pruned template"]),
    ("prune-foreign-registration", lambda g, t: (
        ["prune", g / "template/template.ply", "--template", g / "clean/scan.ply",
         "--template-landmarks", g / "lm/scan.json", "-o", t / "t.ply"], [t / "t.ply", t / "t.json"]),
     3, ["not a registration of", "no per-vertex 'border' property"]),
    ("texwarp-no-texture", lambda g, t: (write_ply(t / "n.ply", Mesh(V0, F0)) or
                                         ["texwarp", t / "n.ply", g / "lm/scan.json", "--template",
                                          g / "template/template.ply", "--registered",
                                          g / "registered/scan.ply", "-o", t / "w.exr"],
                                         [t / "w.exr", t / "w.png"]), 3, ["n.ply: has no ", " to warp"]),
    ("align-other-topology", lambda g, t: (_small_mesh(t / "s.ply") or
                                           ["align", g / "registered/scan.ply", t / "s.ply",
                                            "-o", t / "a.npz"], [t / "a.npz"]), 3,
     ["not in the topology of"]),
    ("align-textures-without-texture-space", lambda g, t: (
        ["align", g / "registered/scan.ply", g / "registered/shifted.ply", "--textures",
         g / "textures", "-o", t / "a.npz"], [t / "a.npz"]), 3,
     ["scan.ply: no texture coordinates", "give --template"]),
    ("align-template-of-another-topology", lambda g, t: (_small_mesh(t / "s.ply") or
                                                         ["align", g / "registered/scan.ply",
                                                          g / "registered/shifted.ply",
                                                          "--template", t / "s.ply",
                                                          "-o", t / "a.npz"], [t / "a.npz"]), 3,
     ["s.ply: not the template of"]),
    ("synth-sd-without-mode", lambda g, t: (["synth", g / "model.npz", "--sd", "2", "-o", t / "f.ply"],
                                            [t / "f.ply"]), 1, ["--sd needs --mode"]),
    ("project-wrong-vertex-count", lambda g, t: (_small_mesh(t / "s.ply") or
                                                 ["project", g / "model.npz", t / "s.ply",
                                                  "-o", t / "p.ply", "--json", t / "p.json"],
                                                 [t / "p.ply", t / "p.json"]), 3, ["vertices, the model has"]),
]


def _npy(value):
    import io

    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asarray(value), allow_pickle=False)
    return buf.getvalue()


def _symlink(link, target):
    link.symlink_to(target)


def _small_mesh(path):
    write_ply(path, Mesh(*curved_patch(33, 31)[:2]))


def _one_texel(mask):
    out = np.zeros_like(mask)
    out[0, 0] = True
    return out


def _version_99(path):
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("kind.npy", _npy("model"))
        z.writestr("format_version.npy", _npy(99))


def _edit_aligned(good, tmp):
    data = load_npz(good / "aligned.npz", "aligned")
    data = {k: v for k, v in data.items() if k not in ("kind", "format_version")}
    data["valid"] = data["valid"][:, :-1]
    save_npz(tmp / "a.npz", "aligned", data)
    return True


def test_corpus_covers_every_user_error_and_every_landmark_format(good, tmp_path):
    """The corpus exercises the exit code of every user error class in facecli.errors, and
    refuses a file of every landmark format the reader knows (formats.landmarks.FORMATS)."""
    import facecli.errors as errors
    from facecli.formats.landmarks import FORMATS

    assert len({c[0] for c in CASES}) == len(CASES)
    classes = [c for c in vars(errors).values()
               if isinstance(c, type) and issubclass(c, errors.FaceCliError)]
    # exit 6 (OutputError): test_failure_after_the_first_output_removes_it
    codes = {c.exit_code for c in classes} - {errors.OutputError.exit_code}
    assert codes <= {c[2] for c in CASES}, codes - {c[2] for c in CASES}
    refused = set()
    for i, (_name, make, code, _) in enumerate(CASES):
        if code == 4:
            (tmp_path / str(i)).mkdir()
            args, _ = make(good, tmp_path / str(i))
            if args[0] == "annotate-import":
                refused.add(str(args[1]).lower())
    for suffix in FORMATS:
        assert any(f.endswith(suffix) and not (suffix == ".json" and f.endswith(".mrk.json"))
                   for f in refused), f"no refused {suffix} landmark file in the corpus"


@pytest.mark.parametrize("make, code, texts", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_malformed_input_is_refused(good, tmp_path, make, code, texts):
    args, outputs = make(good, tmp_path)
    res = cli(*args)
    assert_refused(res, code, texts, outputs)
    assert not list(tmp_path.rglob(".*.tmp*")), "temporary file left behind"


# --------------------------------------------------------------------------- fixes by option

def test_units_option_converts_and_is_taken_from_clean(good, tmp_path):
    """A scan in centimetres: clean --units cm, then annotate-import converts its landmarks too."""
    V, F, uv = curved_patch()
    write_ply(tmp_path / "cm.ply", Mesh(V / 10, F, uv), texture_name="cm.png")
    (tmp_path / "cm.png").write_bytes((good / "scan.png").read_bytes())
    (tmp_path / "cm.csv").write_text(_lm_csv(lambda p: p / 10)(good))
    res = cli("clean", tmp_path / "cm.ply", "-o", tmp_path / "c.ply", "--smooth-steps", "0")
    assert res.exit_code == 0 and "--units cm" in res.stderr, res.stderr  # a warning
    res = cli("clean", tmp_path / "cm.ply", "-o", tmp_path / "c.ply", "--smooth-steps", "0",
              "--units", "cm", "-q")
    assert res.exit_code == 0 and res.stderr == "", res.stderr
    res = cli("annotate-import", tmp_path / "cm.csv", "--mesh", tmp_path / "c.ply", "-o", tmp_path / "l.json")
    assert res.exit_code == 0, res.stderr
    want = json.loads((good / "lm/scan.json").read_text())["points"]
    assert np.abs(np.array(json.loads((tmp_path / "l.json").read_text())["points"]) - want).max() < 1e-3


def test_left_right_swap_option_relabels(good, tmp_path):
    (tmp_path / "s.csv").write_text(csv_text(swap_lr(LANDMARK_NAMES), landmark_rows(good)[1]))
    out = tmp_path / "l.json"
    res = cli("annotate-import", tmp_path / "s.csv", "--mesh", good / "clean/scan.ply", "-o", out,
              "--left-right", "swap")
    assert res.exit_code == 0, res.stderr
    assert out.read_bytes().split(b'"provenance"')[0] == \
        (good / "lm/scan.json").read_bytes().split(b'"provenance"')[0]
    res = cli("annotate-import", good / "scan.csv", "--mesh", good / "clean/scan.ply", "-o",
              tmp_path / "x.json", "--left-right", "swap")
    # a right file relabelled: told it was right, never to swap
    assert_refused(res, 4, ["the file already labels left and right from the observer's point "
                            "of view", "default --left-right check"], [tmp_path / "x.json"])
    assert "--left-right swap" not in res.stderr
    res = cli("annotate-import", tmp_path / "s.csv", "--mesh", good / "clean/scan.ply", "-o",
              tmp_path / "y.json", "--left-right", "ignore")
    assert res.exit_code == 0, res.stderr


def test_quads_are_triangulated_and_allow_outside_permits(good, tmp_path):
    """A PLY mixing triangles and quads, its texture in the parent folder: refused without
    --allow-outside (naming the path); with it, read with each quad split into two triangles
    along its first diagonal, and cleaned with that texture."""
    from facecli.formats.images import read_image
    from facecli.formats.mesh import read_mesh

    V, F, uv = curved_patch()
    quads = np.array([[i, i + 1, i + 51, i + 50] for i in range(0, 49)])
    text = ascii_ply(V, F, uv, texture="../scan.png").replace(
        f"element face {len(F)}", f"element face {len(F) + len(quads)}")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub/q.ply").write_text(text + "\n".join(f"4 {' '.join(map(str, q))}" for q in quads) + "\n")
    (tmp_path / "scan.png").write_bytes((good / "scan.png").read_bytes())
    m = read_mesh(tmp_path / "sub/q.ply", allow_outside=True)
    fan = np.stack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], axis=1).reshape(-1, 3)
    assert np.array_equal(m.faces, np.r_[F, fan])
    assert m.texture == (tmp_path / "scan.png").resolve()
    out = tmp_path / "c.ply"
    res = cli("clean", tmp_path / "sub/q.ply", "-o", out)
    assert_refused(res, 3, ["'../scan.png' leaves the scan's folder", "--allow-outside"], [out])
    res = cli("clean", tmp_path / "sub/q.ply", "-o", out, "--allow-outside")
    assert res.exit_code == 0, res.stderr
    c = read_mesh(out)
    assert len(c.vertices) == len(V) and np.isfinite(c.uv).all()
    assert np.array_equal(read_image(c.texture), read_image(tmp_path / "scan.png"))


def test_check_data_accepts_a_good_dataset(tmp_path):
    for f in ("scans/a.ply", "scans/b.obj", "landmarks/a.pp", "landmarks/b.json"):
        (tmp_path / f).parent.mkdir(exist_ok=True)
        (tmp_path / f).write_text("")
    (tmp_path / "template.txt").write_text("b\n")
    res = cli("check-data", tmp_path)
    assert res.exit_code == 0 and "2 scans, each with a landmark file, template b" in res.stderr, res.stderr
    (tmp_path / "landmarks/a.pp").unlink()  # the count is of the landmark files (was: of scans)
    (tmp_path / "scans/c.stl").write_text("")
    res = cli("check-data", tmp_path)
    assert res.exit_code == 0, res.stderr
    assert ("3 scans, 1 with a landmark file, 2 to be landmarked automatically (landmark-auto), "
            "template b") in res.stderr, res.stderr


# -------------------------------------------------------- a failing command leaves nothing

@pytest.mark.parametrize("command", ["clean", "texwarp", "pca", "synth", "prune"])
def test_failure_after_the_first_output_removes_it(good, tmp_path, monkeypatch, command):
    """Multi-file commands: the last write fails, the files written before it are removed."""
    import facecli.formats.archive as archive
    import facecli.formats.images as images
    import facecli.formats.mesh as mesh

    def boom(*a, **k):
        raise OSError(28, "No space left on device", str(a[0]))

    d, o = good, tmp_path / "o"
    if command == "clean":
        monkeypatch.setattr(mesh, "write_ply", boom)
        args, outs = ["clean", d / "scan.ply", "-o", o / "c.ply"], [o / "c.ply", o / "c.png"]
    elif command == "texwarp":
        real = images.write_image
        monkeypatch.setattr(images, "write_image", lambda p, x, **kw: boom(p) if str(p).endswith(".exr") else real(p, x, **kw))
        args = ["texwarp", d / "clean/scan.ply", d / "lm/scan.json", "--template", d / "template/template.ply",
                "--registered", d / "registered/scan.ply", "-o", o / "w.exr"]
        outs = [o / "w.exr", o / "w.png"]
    elif command == "pca":
        monkeypatch.setattr(archive, "save_npz", boom)
        args, outs = ["pca", d / "aligned.npz", "-o", o / "m.npz"], [o / "m.npz", o / "m.csv"]
    elif command == "synth":
        monkeypatch.setattr(mesh, "write_ply", boom)
        args = ["synth", d / "model.npz", "--random", "2", "-o", o / "f.ply"]
        outs = [o / f"f_00{i}{s}" for i in (1, 2) for s in (".ply", ".png", ".exr")]
    else:
        monkeypatch.setattr(mesh, "write_ply", boom)
        args = ["prune", d / "full/scan.ply", "--template", d / "clean/scan.ply",
                "--template-landmarks", d / "lm/scan.json", "-o", o / "t.ply"]
        outs = [o / "t.ply", o / "t.json", o / "t.png"]
    res = cli(*args)
    assert_refused(res, 6, ["No space left on device"], outs)
    assert not list(o.glob("*")) if o.exists() else True


SIGTERM_DRIVER = r"""
import os, signal, sys
import facecli.formats.mesh as mesh
real = mesh.write_ply
def write_then_die(path, *a, **k):
    import facecli.formats.atomic as atomic
    with atomic.atomic_path(str(path) + ".half.ply") as tmp:
        open(tmp, "wb").write(b"ply\n")  # a temporary file exists now
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(10**7):  # the handler raises here
            pass
mesh.write_ply = write_then_die
from facecli.cli import main
sys.argv = ["facecli"] + sys.argv[1:]
main()
"""


def test_sigterm_removes_temporary_and_partial_outputs(good, tmp_path):
    """A SIGTERM'd command (as make sends on a kill): exit 143, no temporary file, and the
    texture it had already written is removed."""
    out = tmp_path / "o" / "c.ply"
    res = subprocess.run([sys.executable, "-c", SIGTERM_DRIVER, "clean", str(good / "scan.ply"),
                          "-o", str(out), "--smooth-steps", "0"], capture_output=True, text=True)
    assert res.returncode == 143, res.stderr
    assert "interrupted (SIGTERM)" in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert list(out.parent.iterdir()) == [], list(out.parent.iterdir())


def test_corpus_in_a_real_process(good, tmp_path):
    """A few cases through `python -m facecli`: the real exit code and stderr."""
    for name in ("ply-binary-truncated-faces", "lm-pp-entity-bomb", "npz-pickled-object",
                 "lm-left-right-swapped"):
        make, code, texts = next(c[1:] for c in CASES if c[0] == name)
        d = tmp_path / name
        d.mkdir()
        args, outputs = make(good, d)
        res = subprocess.run([sys.executable, "-m", "facecli", *map(str, args)],
                             capture_output=True, text=True)
        assert res.returncode == code, (name, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and all(t in lines[0] for t in texts), (name, res.stderr)
        assert not any(p.exists() for p in outputs)
