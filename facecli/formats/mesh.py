"""Triangle meshes with per-vertex texture coordinates: PLY (ASCII and binary) and OBJ(+MTL).

Texture coordinates follow the OBJ/PLY convention (u to the right, v up; v = 0 is the bottom
image row); a vertex without one has NaN in both. Units are whatever the file holds (mm).
"""

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facecli.errors import InputError, LimitError
from facecli.formats.atomic import atomic_path

MAX_VERTICES = 5_000_000
FACES_PER_VERTEX = 4  # a face scan has about 2 triangles per vertex; more faces is refused

PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
             "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
             "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
UV_NAMES = (("texture_u", "texture_v"), ("s", "t"), ("u", "v"))
UCHAR_PROPS = ("valid", "border", "boundary")


@dataclass
class Mesh:
    """A triangle mesh.

    vertices: (n, 3) float64, mm. faces: (m, 3) int64 vertex indices.
    uv: (n, 2) float64 texture coordinates, NaN where missing, or None for an untextured mesh.
    texture: path of the texture image, or None. props: extra per-vertex scalars, name -> (n,).
    comments: the file's comment lines (PLY), e.g. facecli's provenance record.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: Path | None = None
    props: dict = field(default_factory=dict)
    comments: list = field(default_factory=list)


def read_mesh(path, *, no_texture=False, allow_outside=False, max_vertices=MAX_VERTICES):
    """Read a PLY or OBJ scan, validate it and resolve its texture image.

    Raises InputError for a broken file, a missing referenced texture (unless `no_texture`) or a
    texture path leaving the scan's folder (unless `allow_outside`); LimitError above
    `max_vertices`. Non-triangular faces are triangulated (fan).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".ply":
            mesh, texname = _read_ply(path, max_vertices)
        elif suffix == ".obj":
            mesh, texname = _read_obj(path, max_vertices, no_texture, allow_outside)
        else:
            raise InputError(f"{path}: unknown mesh format {path.suffix!r} (want .ply or .obj)")
    except (ValueError, IndexError, KeyError, UnicodeDecodeError, OverflowError, TypeError) as e:
        raise InputError(f"{path}: malformed {suffix[1:].upper()} file ({_reason(e)})") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    _validate(path, mesh)
    if no_texture:
        mesh.texture = None
    elif isinstance(texname, Path):  # OBJ: resolved through its MTL already
        mesh.texture = texname
    elif texname is not None:
        mesh.texture = resolve_texture(path, texname, allow_outside)
    return mesh


def _reason(e):
    """A parser exception as a short phrase."""
    if isinstance(e, KeyError):
        return f"unknown name {e.args[0]!r}" if e.args else "unknown name"
    if isinstance(e, UnicodeDecodeError):
        return "not a text file where text was expected"
    return " ".join(str(e).split()) or type(e).__name__


def resolve_texture(scan_path, name, allow_outside=False):
    """The texture file `name` that scan `scan_path` references, resolved relative to its folder.

    Raises InputError when it does not exist or (unless `allow_outside`) leaves the folder tree.
    """
    return _resolve_referenced(scan_path, name, allow_outside)


def _resolve_referenced(scan_path, name, allow_outside=False, base=None, what="texture"):
    """Resolve file `name` that scan `scan_path` references (a texture, an MTL, or a map_Kd of
    an MTL: then relative to `base`, the MTL's folder). Without `allow_outside` the file must
    lie in the scan's folder tree: no absolute path, no `..` out of it, no symlink out of it.
    Raises InputError naming the scan, the reference and the problem."""
    scan_path = Path(scan_path)
    name = name.strip().strip('"')
    try:
        folder = scan_path.parent.resolve()
        target = (Path(base or folder) / name).resolve()
        if not name:
            raise InputError(f"{scan_path}: empty {what} file name")
        if not allow_outside and (Path(name).is_absolute() or not target.is_relative_to(folder)):
            raise InputError(f"{scan_path}: {what} path {name!r} leaves the scan's folder "
                             "(use --allow-outside to permit it)")
        if not target.is_file():
            raise InputError(f"{scan_path}: {what} file {name!r} not found "
                             "(use --no-texture to clean the shape only)")
    except (ValueError, OSError) as e:  # a NUL byte, a name too long, a loop of symlinks
        raise InputError(f"{scan_path}: bad {what} path {name!r} ({_reason(e)})") from None
    return target


def _validate(path, mesh):
    V, F = mesh.vertices, mesh.faces
    if len(V) == 0:
        raise InputError(f"{path}: the mesh has no vertices")
    if len(F) == 0:
        raise InputError(f"{path}: the mesh has no faces")
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        raise InputError(f"{path}: {int(bad.sum())} vertices have NaN or infinite coordinates "
                         f"(first: vertex {int(np.argmax(bad))})")
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(f"{path}: face indices out of range (0..{len(V) - 1}): "
                         f"min {int(F.min())}, max {int(F.max())}")
    if mesh.uv is not None:
        uv = mesh.uv
        missing = ~np.isfinite(uv).all(axis=1)
        uv[missing] = np.nan
        out = ~missing & ((uv < -1e-6) | (uv > 1 + 1e-6)).any(axis=1)
        if out.sum() > 0.5 * (~missing).sum():
            raise InputError(f"{path}: {int(out.sum())} of {int((~missing).sum())} texture "
                             "coordinates outside [0, 1] (pixel units? want u right, v up in [0, 1])")
        # a few outside the image (scanner rows beyond the texture): no colour there, so missing
        uv[out] = np.nan
        np.clip(uv, 0.0, 1.0, out=uv)


def _check_count(path, n, max_vertices, faces=0):
    if n > max_vertices:
        raise LimitError(f"{path}: {n} vertices exceed the limit of {max_vertices} "
                         "(raise it with --max-vertices)")
    if faces > FACES_PER_VERTEX * max_vertices:
        raise LimitError(f"{path}: {faces} faces exceed the limit of {FACES_PER_VERTEX} × "
                         f"{max_vertices} (raise it with --max-vertices)")


def _triangulate(polys):
    """Fan-triangulate a list of index lists into an (m, 3) int64 array."""
    tris = [(p[0], p[i], p[i + 1]) for p in polys for i in range(1, len(p) - 1)]
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


# ----------------------------------------------------------------------------------------- PLY

def _parse_ply_header(data):
    m = re.search(rb"end_header\r?\n", data[:65536])
    if not data.startswith(b"ply") or m is None:
        raise ValueError("no PLY header")
    lines = data[:m.start()].decode("ascii").splitlines()
    fmt, elements, comments = None, [], []
    for line in lines[1:]:
        w = line.split()
        if not w:
            continue
        try:
            if w[0] == "format":
                fmt = w[1]
            elif w[0] in ("comment", "obj_info"):
                comments.append(line.split(None, 1)[1] if len(w) > 1 else "")
            elif w[0] == "element":
                elements.append((w[1], int(w[2]), []))
            elif w[0] == "property":
                if not elements:
                    raise ValueError("property before element")
                if w[1] == "list":
                    elements[-1][2].append((w[4], "list", PLY_TYPES[w[2]], PLY_TYPES[w[3]]))
                else:
                    elements[-1][2].append((w[2], PLY_TYPES[w[1]]))
            else:
                raise ValueError(f"unknown header line {line!r}")
        except KeyError as e:
            raise ValueError(f"unknown property type {e.args[0]!r} in header line {line!r}") from None
        except IndexError:
            raise ValueError(f"incomplete header line {line!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"unknown format {fmt!r}")
    if any(n < 0 for _, n, _ in elements):
        raise ValueError("negative element count")
    return fmt, elements, comments, m.end()


def _read_ply(path, max_vertices):
    data = path.read_bytes()
    fmt, elements, comments, start = _parse_ply_header(data)
    counts = {name: n for name, n, _ in elements}
    _check_count(path, counts.get("vertex", 0), max_vertices, counts.get("face", 0))
    if fmt == "ascii":
        tables = _read_ply_ascii(data[start:], elements)
    else:
        tables = _read_ply_binary(data[start:], elements, "<" if fmt == "binary_little_endian" else ">")
    if "vertex" not in tables:
        raise ValueError("no vertex element")
    vert = tables["vertex"]
    for c in "xyz":
        if c not in vert:
            raise ValueError(f"no vertex property {c!r}")
    V = np.stack([vert.pop(c).astype(np.float64) for c in "xyz"], axis=1)
    uv = None
    for a, b in UV_NAMES:
        if a in vert and b in vert:
            uv = np.stack([vert.pop(a), vert.pop(b)], axis=1).astype(np.float64)
            break
    face = tables.get("face", {})
    polys = face.get("vertex_indices", face.get("vertex_index"))
    F = np.zeros((0, 3), np.int64) if polys is None else polys
    wedge = face.get("texcoord")
    if uv is None and wedge is not None and polys is not None:
        uv = _wedge_to_vertex_uv(len(V), F, wedge.reshape(len(F), -1, 2) if wedge.ndim == 2 else None)
    if F.ndim != 2 or F.shape[1] != 3:
        F = _triangulate(F)
    texname = None
    for c in comments:
        w = c.split(None, 1)
        if len(w) == 2 and w[0].lower() == "texturefile":
            texname = w[1].strip()
    props = {k: v.astype(np.float64) for k, v in vert.items() if v.ndim == 1}
    return Mesh(V, F.astype(np.int64), uv, None, props, comments), texname


def _wedge_to_vertex_uv(n, F, wedge):
    uv = np.full((n, 2), np.nan)
    if wedge is not None and wedge.shape[1] == F.shape[1]:
        uv[F.ravel()] = wedge.reshape(-1, 2)
    return uv


def _read_ply_binary(body, elements, bo):
    tables, off = {}, 0
    for name, n, props in elements:
        if all(p[1] != "list" for p in props):
            dt = np.dtype([(p[0], bo + p[1]) for p in props])
            if off + n * dt.itemsize > len(body):
                raise ValueError(f"truncated {name} data")
            arr = np.frombuffer(body, dt, n, off)
            off += n * dt.itemsize
            tables[name] = {k: arr[k].copy() for k in dt.names}
            continue
        # list properties: fast path when every list has the length of the first one
        tables[name], off = _read_list_element(body, off, n, props, bo)
    return tables


def _read_list_element(body, off, n, props, bo):
    if n == 0:
        return {p[0]: np.zeros((0, 3), np.int64) for p in props}, off
    fields, probe = [], off
    for p in props:
        if p[1] == "list":
            ct = np.dtype(bo + p[2])
            if probe + ct.itemsize > len(body):
                raise ValueError("truncated list data")
            c0 = int(np.frombuffer(body, ct, 1, probe)[0])
            if c0 < 0:
                raise ValueError(f"negative list length {c0} in {p[0]}")
            fields.append((p[0] + "__n", ct))
            fields.append((p[0], np.dtype(bo + p[3]), (c0,)) if c0 > 0 else (p[0] + "__e", "V0"))
            probe += ct.itemsize + c0 * np.dtype(bo + p[3]).itemsize
        else:
            fields.append((p[0], np.dtype(bo + p[1])))
            probe += np.dtype(bo + p[1]).itemsize
    dt = np.dtype(fields)
    if off + n * dt.itemsize <= len(body):
        arr = np.frombuffer(body, dt, n, off)
        firsts = [arr[p[0] + "__n"] for p in props if p[1] == "list"]
        heads = [int(f[0]) for f in firsts]
        if all((f == h).all() for f, h in zip(firsts, heads)):
            out = {p[0]: arr[p[0]].astype(np.int64 if p[0].startswith("vertex") else np.float64)
                   for p in props if p[1] == "list" and p[0] in dt.names}
            return out, off + n * dt.itemsize
    # mixed list lengths: element by element
    lists = {p[0]: [] for p in props}
    for _ in range(n):
        for p in props:
            if p[1] == "list":
                ct, it = np.dtype(bo + p[2]), np.dtype(bo + p[3])
                if off + ct.itemsize > len(body):
                    raise ValueError("truncated list data")
                c = int(np.frombuffer(body, ct, 1, off)[0])
                off += ct.itemsize
                if c < 0:
                    raise ValueError(f"negative list length {c} in {p[0]}")
                if off + c * it.itemsize > len(body):
                    raise ValueError("truncated list data")
                lists[p[0]].append(np.frombuffer(body, it, c, off).tolist())
                off += c * it.itemsize
            else:
                off += np.dtype(bo + p[1]).itemsize
    out = {}
    for k, v in lists.items():
        if k.startswith("vertex"):
            if any(len(x) < 3 for x in v):
                raise ValueError("a face has fewer than 3 vertices")
            out[k] = _triangulate(v)
    return out, off


def _read_ply_ascii(body, elements):
    tokens = body.split()
    tables, pos = {}, 0
    for name, n, props in elements:
        if all(p[1] != "list" for p in props):
            k = len(props)
            if pos + n * k > len(tokens):
                raise ValueError(f"truncated {name} data")
            arr = np.array(tokens[pos:pos + n * k], dtype=np.float64).reshape(n, k)
            pos += n * k
            tables[name] = {p[0]: arr[:, i] for i, p in enumerate(props)}
            continue
        lists = {p[0]: [] for p in props}
        for _ in range(n):
            for p in props:
                if p[1] == "list":
                    if pos >= len(tokens):
                        raise ValueError(f"truncated {name} data")
                    c = int(tokens[pos])
                    if c < 0 or pos + 1 + c > len(tokens):
                        raise ValueError(f"truncated {name} data" if c >= 0 else
                                         f"negative list length {c} in {p[0]}")
                    lists[p[0]].append([float(t) for t in tokens[pos + 1:pos + 1 + c]])
                    pos += 1 + c
                else:
                    if pos >= len(tokens):
                        raise ValueError(f"truncated {name} data")
                    pos += 1
        out = {}
        for k, v in lists.items():
            if k.startswith("vertex"):
                if any(len(x) < 3 for x in v):
                    raise ValueError("a face has fewer than 3 vertices")
                out[k] = _triangulate([[int(i) for i in x] for x in v])
            elif v and all(len(x) == len(v[0]) for x in v):
                out[k] = np.array(v, dtype=np.float64)
        tables[name] = out
    return tables


def write_ply(path, mesh, *, texture_name=None, comments=(), single=False):
    """Write `mesh` as binary little-endian PLY, atomically.

    Vertices as double (float when `single`, as scanners write them) x, y, z; texture_u/texture_v
    (NaN where missing) when `mesh.uv` is set; every entry of `mesh.props` as a per-vertex property (uchar when named `valid`,
    `border` or `boundary`, else double); `texture_name` as a `comment TextureFile` line (a bare file name).
    """
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.int64)
    real = "<f4" if single else "<f8"
    fields = [("x", real), ("y", real), ("z", real)]
    cols = [V[:, 0], V[:, 1], V[:, 2]]
    if mesh.uv is not None:
        fields += [("texture_u", real), ("texture_v", real)]
        cols += [mesh.uv[:, 0], mesh.uv[:, 1]]
    for k, v in mesh.props.items():
        fields.append((k, "u1" if k in UCHAR_PROPS else "<f8"))
        cols.append(np.asarray(v))
    vert = np.empty(len(V), np.dtype(fields))
    for (k, _), c in zip(fields, cols):
        vert[k] = c
    face = np.empty(len(F), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    face["n"] = 3
    face["i"] = F
    head = ["ply", "format binary_little_endian 1.0"]
    if texture_name:
        head.append(f"comment TextureFile {texture_name}")
    head += [f"comment {c}" for c in comments]
    head.append(f"element vertex {len(V)}")
    names = {"u1": "uchar", "<f4": "float", "<f8": "double"}
    head += [f"property {names[t]} {k}" for k, t in fields]
    head += [f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(head) + "\n").encode("ascii"))
            f.write(vert.tobytes())
            f.write(face.tobytes())


# ----------------------------------------------------------------------------------------- OBJ

def _read_obj(path, max_vertices, no_texture, allow_outside):
    text = path.read_text(encoding="utf-8", errors="strict")
    v_rows, vt_rows, face_rows, mtllib, materials = [], [], [], None, []
    current = None
    for line in text.splitlines():
        if not line or line[0] == "#":
            continue
        key, _, rest = line.strip().partition(" ")
        if "\t" in key:
            key, _, more = key.partition("\t")
            rest = more + " " + rest
        if key == "v":
            v_rows.append(rest)
        elif key == "vt":
            vt_rows.append(rest)
        elif key == "f":
            face_rows.append(rest.split())
        elif key == "mtllib":
            mtllib = rest.strip()
        elif key == "usemtl":
            current = rest.strip()
            materials.append(current)
    _check_count(path, len(v_rows), max_vertices, len(face_rows))
    if not v_rows:
        raise ValueError("no vertices (no 'v' lines)")
    V = _rows_to_array(v_rows, 3, "v")
    VT = _rows_to_array(vt_rows, 2, "vt") if vt_rows else np.zeros((0, 2))
    n, nt = len(V), len(VT)
    polys, wedges = [], []
    for corners in face_rows:
        if len(corners) < 3:
            raise ValueError("a face has fewer than 3 vertices")
        vi, ti = [], []
        for c in corners:
            parts = c.split("/")
            i = int(parts[0])
            if i == 0:
                raise ValueError("face index 0 (OBJ indices start at 1)")
            vi.append(i - 1 if i > 0 else n + i)
            if len(parts) > 1 and parts[1]:
                t = int(parts[1])
                ti.append(t - 1 if t > 0 else nt + t)
            else:
                ti.append(-1)
        polys.append(vi)
        wedges.append(ti)
    if any(len(p) != 3 for p in polys):
        F, T = _triangulate(polys), _triangulate(wedges)
    else:
        F, T = np.array(polys, np.int64).reshape(-1, 3), np.array(wedges, np.int64).reshape(-1, 3)
    uv = None
    if nt:
        if T.max(initial=-1) >= nt:
            raise ValueError("texture coordinate index out of range")
        uv = np.full((n, 2), np.nan)
        has = T >= 0
        ok = (F >= 0) & (F < n)
        uv[F[has & ok]] = VT[T[has & ok]]
    texture = None
    if mtllib and not no_texture:
        mtl = _resolve_referenced(path, mtllib, allow_outside, what="material (mtllib)")
        texname = _texture_from_mtl(mtl, materials)
        if texname is not None:  # map_Kd paths are relative to the MTL file
            texture = _resolve_referenced(path, texname, allow_outside, base=mtl.parent,
                                          what=f"texture (map_Kd of {mtl.name})")
    return Mesh(V, F, uv, None, {}), texture


def _rows_to_array(rows, k, key="v"):
    first = len(rows[0].split())
    if all(len(r.split()) == first for r in rows[:1000]) and first >= k:
        arr = np.array(" ".join(rows).split(), dtype=np.float64)
        if arr.size == first * len(rows):
            return arr.reshape(len(rows), first)[:, :k].copy()
    out = []
    for i, r in enumerate(rows):
        w = r.split()[:k]
        if len(w) < k:
            raise ValueError(f"'{key}' line {i + 1} has {len(w)} numbers, want {k}")
        out.append([float(x) for x in w])
    return np.array(out, dtype=np.float64).reshape(-1, k)


def _texture_from_mtl(mtl, materials):
    """The first `map_Kd` of the used materials (or of any material) in MTL file `mtl`."""
    maps, current = {}, None
    for line in mtl.read_text(encoding="utf-8", errors="replace").splitlines():
        w = line.strip().split(None, 1)
        if len(w) == 2 and w[0] == "newmtl":
            current = w[1].strip()
        elif len(w) == 2 and w[0] == "map_Kd":
            maps.setdefault(current, w[1].split()[-1])
    for m in materials:
        if m in maps:
            return maps[m]
    return next(iter(maps.values()), None)
