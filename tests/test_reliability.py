"""Property-based tests of the readers: random corruptions of good files (truncation, byte
flips, inserted and deleted bytes) either read, or raise one of facecli's user errors
(InputError, LandmarkError, LimitError): never anything else, so the command line never shows
a traceback. Also the atomic-output helpers."""

import json
import os

import numpy as np
import pytest
from conftest import ROOT, curved_patch, patch_landmarks
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facecli.errors import InputError, LandmarkError, LimitError
from facecli.formats.archive import load_npz, save_npz
from facecli.formats.atomic import all_or_nothing, atomic_path, write_text
from facecli.formats.images import read_image, write_image
from facecli.formats.landmarks import LANDMARK_NAMES, read_landmarks, read_landmarks_json, write_pp
from facecli.formats.mesh import Mesh, read_mesh, write_ply

FAST = settings(max_examples=100, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])
USER_ERRORS = (InputError, LandmarkError, LimitError)


@st.composite
def corruption(draw, size):
    """A list of edits of a file of `size` bytes: ("cut", n), ("flip", i, byte),
    ("insert", i, bytes), ("delete", i, n)."""
    edits = []
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["cut", "flip", "flip", "insert", "delete"]))
        i = draw(st.integers(0, max(size - 1, 0)))
        if kind == "cut":
            edits.append(("cut", i))
        elif kind == "flip":
            edits.append(("flip", i, draw(st.integers(0, 255))))
        elif kind == "insert":
            edits.append(("insert", i, draw(st.binary(min_size=1, max_size=8))))
        else:
            edits.append(("delete", i, draw(st.integers(1, 16))))
    return edits


def corrupt(data, edits):
    b = bytearray(data)
    for e in edits:
        i = min(e[1], len(b))
        if e[0] == "cut":
            b = b[:i]
        elif e[0] == "flip" and i < len(b):
            b[i] = e[2]
        elif e[0] == "insert":
            b[i:i] = e[2]
        elif e[0] == "delete":
            del b[i:i + e[2]]
    return bytes(b)


def header_biased(data):
    """Corruptions concentrated on the first 400 bytes (headers) half of the time."""
    return st.one_of(corruption(min(len(data), 400)), corruption(len(data)))


# ------------------------------------------------------------------------------ good files

@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("good")
    V, F, uv = curved_patch(12, 10)
    uv[3] = np.nan
    write_ply(d / "b.ply", Mesh(V, F, uv, props={"valid": np.ones(len(V))}), texture_name="t.png")
    head = ["ply", "format ascii 1.0", "comment TextureFile t.png", f"element vertex {len(V)}",
            "property float x", "property float y", "property float z", "property float s",
            "property float t", f"element face {len(F)}", "property list uchar int vertex_indices",
            "end_header"]
    rows = [" ".join(f"{c:g}" for c in (*v, *w)) for v, w in zip(V, np.nan_to_num(uv, nan=0.5))]
    rows += [f"3 {a} {b} {c}" for a, b, c in F]
    (d / "a.ply").write_text("\n".join(head + rows) + "\n")
    obj = ["mtllib a.mtl"] + [f"v {x:g} {y:g} {z:g}" for x, y, z in V]
    obj += [f"vt {u:g} {v:g}" for u, v in np.nan_to_num(uv, nan=0.5)] + ["usemtl skin"]
    obj += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in F]
    (d / "a.obj").write_text("\n".join(obj) + "\n")
    (d / "a.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd t.png\n")
    write_image(d / "t.png", np.random.default_rng(0).random((8, 16, 3)))
    write_image(d / "t.exr", np.random.default_rng(1).random((8, 16, 4)))
    L = patch_landmarks(*curved_patch()[::2])
    write_pp(d / "l.pp", LANDMARK_NAMES, L)
    (d / "l.csv").write_text("name,x,y,z\n" + "\n".join(
        f"{n},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f}" for n, p in zip(LANDMARK_NAMES, L)) + "\n")
    (d / "l.fcsv").write_text(
        "# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n"
        "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n" +
        "\n".join(f"id_{i},{p[0]:.3f},{p[1]:.3f},{p[2]:.3f},0,0,0,1,1,1,0,{n},,"
                  for i, (n, p) in enumerate(zip(LANDMARK_NAMES, L))) + "\n")
    (d / "l.json").write_text(json.dumps({
        "names": list(LANDMARK_NAMES), "points": np.round(L, 4).tolist(),
        "triangle": list(range(9)), "barycentric": [[1, 0, 0]] * 9, "uv": [[0.5, None]] * 9}))
    (d / "s.json").write_text(json.dumps([{"id": n, "coordinates": p.tolist()}
                                          for n, p in zip(LANDMARK_NAMES, L)]))
    (d / "m.json").write_text(json.dumps({"markups": [{"coordinateSystem": "RAS", "controlPoints": [
        {"label": n, "position": p.tolist()} for n, p in zip(LANDMARK_NAMES, L)]}]}))
    k, n = 3, len(V)
    save_npz(d / "model.npz", "model", {
        "shape_mean": np.zeros(3 * n), "shape_basis": np.eye(3 * n, 2),
        "shape_variance": np.array([2.0, 1.0]), "shape_params": np.zeros((k, 2)),
        "faces": F, "uv": np.nan_to_num(uv), "names": np.array(["a", "b", "c"])})
    return d


def _write(files, name, data):
    p = files / "work" / name
    p.parent.mkdir(exist_ok=True)
    p.write_bytes(data)
    for extra in ("t.png", "a.mtl"):  # what the corrupted scans reference
        q = p.parent / extra
        if not q.exists():
            q.write_bytes((files / extra).read_bytes())
    return p


def _mesh_reads_or_refuses(path):
    try:
        m = read_mesh(path, max_vertices=100_000)
    except USER_ERRORS:
        return
    assert np.isfinite(m.vertices).all() and m.faces.ndim == 2 and m.faces.shape[1] == 3
    assert m.faces.min() >= 0 and m.faces.max() < len(m.vertices)
    if m.uv is not None:
        ok = np.isfinite(m.uv).all(1)
        assert ((m.uv[ok] >= 0) & (m.uv[ok] <= 1)).all()


# ------------------------------------------------------------------------------ properties

@pytest.mark.parametrize("name", ["b.ply", "a.ply", "a.obj"])
def test_corrupted_meshes_read_or_refuse(files, name):
    good = (files / name).read_bytes()

    @FAST
    @given(edits=header_biased(good))
    def check(edits):
        _mesh_reads_or_refuses(_write(files, name, corrupt(good, edits)))

    check()


@pytest.mark.parametrize("name", ["l.pp", "l.csv", "l.fcsv", "l.json", "s.json", "m.json"])
def test_corrupted_landmark_files_read_or_refuse(files, name):
    good = (files / name).read_bytes()
    reader = read_landmarks_json if name == "l.json" else read_landmarks

    @FAST
    @given(edits=corruption(len(good)))
    def check(edits):
        try:
            out = reader(_write(files, name, corrupt(good, edits)))
        except USER_ERRORS:
            return
        pts = out["points"] if isinstance(out, dict) else out
        assert pts.shape == (9, 3) and np.isfinite(pts).all()

    check()


def test_corrupted_model_npz_reads_or_refuses(files):
    good = (files / "model.npz").read_bytes()

    @FAST
    @given(edits=corruption(len(good)))
    def check(edits):
        try:
            load_npz(_write(files, "m.npz", corrupt(good, edits)), "model")
        except USER_ERRORS:
            pass

    check()


@pytest.mark.parametrize("name", ["t.png", "t.exr"])
def test_corrupted_images_read_or_refuse(files, name):
    good = (files / name).read_bytes()

    @settings(FAST, max_examples=60)
    @given(edits=corruption(len(good)))
    def check(edits):
        try:
            img = read_image(_write(files, name, corrupt(good, edits)))
        except USER_ERRORS:
            return
        assert img.ndim == 3 and img.dtype == np.float32

    check()


@FAST
@given(text=st.text(alphabet=st.sampled_from(list("<>/=\"' \n!&;[]%#xyzpointnamePickedPoints0123456789.-")),
                    max_size=300))
def test_random_xml_is_read_or_refused(tmp_path, text):
    p = tmp_path / "r.pp"
    p.write_text(text)
    try:
        read_landmarks(p)
    except LandmarkError:
        pass


@FAST
@given(value=st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=12),
                          lambda c: st.lists(c, max_size=10) | st.dictionaries(
                              st.sampled_from(["names", "points", "markups", "controlPoints",
                                               "label", "position", "id", "coordinates",
                                               "triangle", "uv", "barycentric"]), c, max_size=5),
                          max_leaves=40))
def test_random_json_is_read_or_refused(tmp_path, value):
    p = tmp_path / "r.json"
    p.write_text(json.dumps(value))
    try:
        read_landmarks_json(p)
    except LandmarkError:
        pass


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


def test_every_file_is_written_through_atomic():
    """Writers in facecli write to the temporary path of facecli.formats.atomic only: a bare
    open(…, "w"), Path.write_text/write_bytes or savefig on a final path would leave a half-written
    output when interrupted."""
    import re

    patterns = [r"open\(([^,()]+),\s*[\"'][wax]", r"([\w.()\[\]/ \"']+)\.write_(?:text|bytes)\(",
                r"savefig\(([^,()]+)"]
    for p in SOURCES:
        if p.name == "atomic.py":
            continue
        for pat in patterns:
            for m in re.finditer(pat, p.read_text()):
                assert "tmp" in m.group(1), f"{p}: {m.group(0)!r} bypasses facecli.formats.atomic"
