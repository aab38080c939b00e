"""Triangle meshes with texture coordinates and vertex colours: PLY (ASCII and binary) and OBJ(+MTL).

Texture coordinates follow the OBJ/PLY convention (u to the right, v up; v = 0 is the bottom
image row); a vertex without one has NaN in both. One per vertex (Mesh.uv), and where a mesh has
seams (an OBJ atlas: several `vt` per vertex; a PLY's per-face `texcoord`) one per face corner
as well (Mesh.faces_uv, uv_table). Units are whatever the file holds (mm).
"""

import codecs
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facecli.errors import InputError, LimitError, OutputError
from facecli.formats.atomic import atomic_path
from facecli.hints import option_hint
from facecli.limits import MAX_VERTICES  # noqa: F401  (the reader's default)

MAX_HEADER_BYTES = 16 << 20  # a PLY header longer than this is refused
FACES_PER_VERTEX = 4  # a face scan has about 2 triangles per vertex; more faces is refused

# the type names of the PLY specification and their sized aliases, as trimesh reads them
PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
             "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
             "int64": "i8", "uint64": "u8", "float16": "f2",
             "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
UV_NAMES = (("texture_u", "texture_v"), ("s", "t"), ("u", "v"))
UCHAR_PROPS = ("valid", "border", "boundary", "label")


@dataclass
class Mesh:
    """A triangle mesh.

    vertices: (n, 3) float64, mm. faces: (m, 3) int64 vertex indices.
    uv: (n, 2) float64 texture coordinates, NaN where missing, or None for an untextured mesh.
    texture: path of the texture image, or None. props: extra per-vertex scalars, name -> (n,).
    comments: the file's comment lines (PLY), e.g. facecli's provenance record.
    atlas: for an OBJ whose materials use several textures (read with `atlas=True`), how they
    pack into one image: {"size": (W, H), "regions": [(texture Path, (x, y, w, h)), …]} in
    texels from the top left (images.compose_atlas makes it); uv already points into it.
    colors: (n, 3) float64 per-vertex colour, sRGB-encoded in [0, 1] (PLY red/green/blue, uchar
    as /255; OBJ `v x y z r g b`), or None. A scan with colours and no texture image carries its
    colour on its vertices.
    faces_uv, uv_table: per-corner texture coordinates, set only when the mesh has seams (a
    vertex whose corners have different texture coordinates, an OBJ atlas): corner c of face f
    has uv_table[faces_uv[f, c]]; faces_uv (m, 3) int64, uv_table (t, 2) float64 (NaN where
    missing). `uv` then holds one of each vertex's corners (the last in the file), for callers
    that want one per vertex; corner_uv() gives every corner's.
    notes: what the reader says about the file (a unit converted, a part ignored), one short
    phrase each, for the command to print (a reader prints nothing).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: Path | None = None
    props: dict = field(default_factory=dict)
    comments: list = field(default_factory=list)
    atlas: dict | None = None
    colors: np.ndarray | None = None
    faces_uv: np.ndarray | None = None
    uv_table: np.ndarray | None = None
    notes: list = field(default_factory=list)

    @property
    def has_seams(self):
        """Whether some vertex has corners with different texture coordinates."""
        return self.faces_uv is not None

    def corner_uv(self):
        """Texture coordinates (m, 3, 2) of every face corner (NaN where missing), or None."""
        if self.faces_uv is not None:
            return self.uv_table[self.faces_uv]
        return None if self.uv is None else self.uv[self.faces]

    def uv_mesh(self):
        """The mesh in texture space: (uv points (t, 2), faces (m, 3) into them, vertex (t,) int64
        = the mesh vertex of each uv point), or None without texture coordinates. Without seams
        the uv points are the vertices' own (t = n)."""
        if self.faces_uv is None:
            return None if self.uv is None else (self.uv, self.faces,
                                                  np.arange(len(self.vertices)))
        vertex = np.zeros(len(self.uv_table), np.int64)
        vertex[self.faces_uv.ravel()] = self.faces.ravel()
        return self.uv_table, self.faces_uv, vertex

    def unwelded(self):
        """This mesh with its seams cut open: one vertex per distinct (vertex, texture
        coordinate), so per-vertex uv describe every corner (for renderers and writers that
        take one uv per vertex). Returns (Mesh, vertex (n',) int64: each new vertex's index
        here). Without seams: (self, arange(n))."""
        tm = self.uv_mesh()
        if self.faces_uv is None:
            return self, np.arange(len(self.vertices))
        uv, faces, vertex = tm
        props = {k: np.asarray(v)[vertex] for k, v in self.props.items()}
        colors = None if self.colors is None else self.colors[vertex]
        return Mesh(self.vertices[vertex], faces, uv.copy(), self.texture, props,
                    list(self.comments), self.atlas, colors), vertex


def corner_texcoords(faces, corners, n, fill=True):
    """Per-vertex and per-corner texture coordinates from every face corner's.

    faces (m, 3) int64, corners (m, 3, 2) float64 texture coordinates (NaN where a corner has
    none), n vertices. With `fill`, a corner without one takes its vertex's (the last corner's
    that has one); without, it stays missing (an OBJ face without vt, a PLY's NaN: only where
    the mesh has seams, since without them the per-vertex uv are all there is). Returns (uv
    (n, 2): the last corner's per vertex, NaN where none; faces_uv (m, 3) and uv_table (t, 2)
    when some vertex's corners differ (seams), else None, None).
    """
    flat_f = faces.ravel()
    flat_c = corners.reshape(-1, 2)
    ok = np.isfinite(flat_c).all(axis=1)
    uv = np.full((n, 2), np.nan)
    uv[flat_f[ok]] = flat_c[ok]  # a vertex with several corners keeps the last
    filled = np.where(ok[:, None], flat_c, uv[flat_f] if fill else np.nan)
    if not (ok & (filled != uv[flat_f]).any(axis=1)).any():
        return uv, None, None
    key = np.c_[flat_f.astype(np.float64), np.nan_to_num(filled, nan=np.inf)]
    table, index = np.unique(key, axis=0, return_inverse=True)
    uv_table = table[:, 1:].copy()
    uv_table[~np.isfinite(uv_table)] = np.nan
    return uv, index.reshape(-1, 3).astype(np.int64), uv_table


# the scan files read_mesh reads (any case) and what their format is called in messages
MESH_FORMATS = {".ply": "PLY", ".obj": "OBJ", ".wrl": "VRML", ".glb": "glTF", ".gltf": "glTF",
                ".stl": "STL"}


def read_mesh(path, *, no_texture=False, allow_outside=False, max_vertices=MAX_VERTICES,
              atlas=False, unread=None):
    """Read a scan — PLY, OBJ(+MTL), VRML 2.0 (.wrl), glTF 2.0 (.glb, .gltf) or STL, the suffix
    in any case — validate it and resolve its texture.

    Raises InputError for a broken file, a missing referenced texture (unless `no_texture`) or a
    texture path leaving the scan's folder (unless `allow_outside`); LimitError above
    `max_vertices`. Non-triangular faces are triangulated (fan). An OBJ whose materials use
    several textures is refused, unless `atlas`: then its texture coordinates point into the
    atlas that Mesh.atlas describes (mesh.texture is None). glTF positions are converted from
    metres to mm (mesh.notes says so); every other format is taken as mm. An embedded glTF
    texture is written to a temporary file (mesh.texture), removed when the process ends.
    unread: the name of a per-vertex property (`valid`) whose 0 marks vertices whose
    coordinates mean nothing: they may be NaN or infinite (and are then set to 0).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    suffix = path.suffix.lower()
    notes = []

    def check(p, n, faces):
        _check_count(p, n, max_vertices, faces)

    try:
        if suffix == ".ply":
            mesh, texname = _read_ply(path, max_vertices)
        elif suffix == ".obj":
            mesh, texname = _read_obj(path, max_vertices, no_texture, allow_outside, atlas)
        elif suffix == ".wrl":  # the other formats' readers are imported when used
            from facecli.formats.vrml import read_vrml

            mesh, texname, notes = read_vrml(path, max_vertices, check)
        elif suffix in (".glb", ".gltf"):
            from facecli.formats.gltf import read_gltf

            mesh, texname, notes = read_gltf(path, max_vertices, check, no_texture, allow_outside)
        elif suffix == ".stl":
            from facecli.formats.stl import read_stl

            mesh, texname = read_stl(path, max_vertices, check)
        else:
            raise InputError(f"{path}: unknown mesh format {path.suffix!r} (want "
                             f"{', '.join(MESH_FORMATS)})")
    except RecursionError:
        raise InputError(f"{path}: malformed {MESH_FORMATS[suffix]} file (nested too deep)") from None
    except (ValueError, IndexError, KeyError, UnicodeDecodeError, OverflowError, TypeError) as e:
        raise InputError(f"{path}: malformed {MESH_FORMATS[suffix]} file ({_reason(e)})") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    mesh.notes = [*mesh.notes, *notes]  # the PLY and OBJ readers' own, then the others'
    if unread is not None and unread in mesh.props:
        skip = ~(np.asarray(mesh.props[unread]) > 0)
        # never read; finite so the checks below hold
        mesh.vertices = np.where(skip[:, None], 0.0, mesh.vertices)
    _validate(path, mesh)
    if no_texture:
        mesh.texture, mesh.atlas, mesh.colors = None, None, None
    elif isinstance(texname, Path):  # OBJ: resolved through its MTL already
        mesh.texture = texname
    elif texname is not None:
        mesh.texture = resolve_texture(path, texname, allow_outside)
    return mesh


def scan_colour(path, allow_outside=False):
    """Where scan file `path` keeps its colour, as `facecli clean` would keep it: "texture" (a
    texture image it references, with texture coordinates), "vertex" (per-vertex colours), or
    None (shape only). A PLY is judged by its header; an OBJ is read. Raises what read_mesh
    raises (a referenced texture that is missing, a broken file)."""
    path = Path(path)
    if path.suffix.lower() != ".ply":
        mesh = read_mesh(path, allow_outside=allow_outside)
        if mesh.texture is not None and mesh.uv is not None:
            return "texture"
        return "vertex" if mesh.colors is not None else None
    try:
        with open(path, "rb") as f:
            _, elements, comments, _ = _parse_ply_header(_read_head(f))
    except (ValueError, IndexError, KeyError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: malformed PLY file ({_reason(e)})") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    props = {name: {p[0] for p in ps} for name, _, ps in elements}
    vert, face = props.get("vertex", set()), props.get("face", set())
    texname = None
    for c in comments:
        w = c.split(None, 1)
        if len(w) == 2 and w[0].lower() == "texturefile":
            texname = w[1].strip()
    has_uv = any(a in vert and b in vert for a, b in UV_NAMES) or "texcoord" in face
    if texname is not None and has_uv:
        resolve_texture(path, texname, allow_outside)
        return "texture"
    return "vertex" if any(all(c in vert for c in names) for names in COLOR_NAMES) else None


def dataset_colour(paths, allow_outside=False):
    """Whether a dataset's scans (paths: {NAME: scan file}) carry colour: "textured" when every
    one does (scan_colour), "shape" when none does; scans that cannot be read do not count (the
    build stops at their `clean`, with its own line). Raises InputError naming the scans
    without colour when some have it and some do not."""
    kinds = {}
    for name, p in sorted(paths.items()):
        try:
            kinds[name] = scan_colour(p, allow_outside)
        except InputError:
            continue  # a broken scan: its own `facecli clean` says what is wrong with it
    without = [paths[n] for n, k in kinds.items() if k is None]
    if not without:
        return "textured"
    if len(without) == len(kinds):
        return "shape"
    listed = ", ".join(str(p) for p in without[:5]) + (f" and {len(without) - 5} more"
                                                        if len(without) > 5 else "")
    raise InputError(f"{len(without)} of {len(kinds)} scans carry no colour (no texture image "
                     f"with texture coordinates, no vertex colours): {listed}; a model needs "
                     "colour on every scan, or on none (clean with "
                     f"{option_hint('--no-texture', 'CLEAN_OPTS')} for a shape-only model)")


def _reason(e):
    """A parser exception as a short phrase."""
    if isinstance(e, KeyError):
        return f"unknown name {e.args[0]!r}" if e.args else "unknown name"
    if isinstance(e, UnicodeDecodeError):
        return "not a text file where text was expected"
    text = " ".join(str(e).split()) or type(e).__name__
    # float()'s own message quotes the text: say what it is, never what the file holds
    return re.sub(r"could not convert string to float: .*", "a value that is not a number", text)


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
        name = os.fsdecode(name.encode("utf-8"))  # the UTF-8 name as this process spells paths
        folder = scan_path.parent.resolve()
        target = (Path(base or folder) / name).resolve()
        if not name:
            raise InputError(f"{scan_path}: empty {what} file name")
        if not allow_outside and (Path(name).is_absolute() or not target.is_relative_to(folder)):
            raise InputError(f"{scan_path}: {what} path {name!r} leaves the scan's folder "
                             f"(use {option_hint('--allow-outside')} to permit it)")
        if not target.is_file():
            raise InputError(f"{scan_path}: {what} file {name!r} not found "
                             f"(use {option_hint('--no-texture')} to clean the shape only)")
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
    for uv in (mesh.uv, mesh.uv_table):
        if uv is None:
            continue
        missing = ~np.isfinite(uv).all(axis=1)
        uv[missing] = np.nan
        out = ~missing & ((uv < -1e-6) | (uv > 1 + 1e-6)).any(axis=1)
        if out.sum() > 0.5 * (~missing).sum():
            raise InputError(f"{path}: {int(out.sum())} of {int((~missing).sum())} texture "
                             "coordinates outside [0, 1] (pixel units? want u right, v up in [0, 1])")
        # a few outside the image (scanner rows beyond the texture): no colour there, so missing
        uv[out] = np.nan
        np.clip(uv, 0.0, 1.0, out=uv)
    if mesh.faces_uv is not None and len(mesh.faces_uv) != len(F):
        raise InputError(f"{path}: {len(mesh.faces_uv)} faces with texture coordinates, "
                         f"{len(F)} faces")
    if mesh.colors is not None and not np.isfinite(mesh.colors).all():
        raise InputError(f"{path}: vertex colours with NaN or infinite values")


def _check_count(path, n, max_vertices, faces=0):
    if n > max_vertices:
        raise LimitError(f"{path}: {n} vertices exceed the limit of {max_vertices} "
                         f"(raise it with {option_hint('--max-vertices N')})")
    if faces > FACES_PER_VERTEX * max_vertices:
        raise LimitError(f"{path}: {faces} faces exceed the limit of {FACES_PER_VERTEX} × "
                         f"{max_vertices} (raise it with {option_hint('--max-vertices N')})")


# ----------------------------------------------------------------------------------------- PLY

PLY_NEEDED = ("vertex", "face")  # other elements (range_grid, edge, material, …) are skipped
FACE_LISTS = ("vertex_indices", "vertex_index", "texcoord")


def _read_head(f):
    """The bytes of an open PLY file up to and including its header (at most
    MAX_HEADER_BYTES, read in 64 kB blocks; the body may follow in the same bytes)."""
    head = f.read(65536)
    while _end_of_header(head) is None and len(head) < MAX_HEADER_BYTES:
        more = f.read(65536)
        if not more:
            break
        head += more
    return head


def _read_ply(path, max_vertices):
    with open(path, "rb") as f:
        fmt, elements, comments, start = _parse_ply_header(_read_head(f))
        counts = {name: n for name, n, _ in elements}
        _check_count(path, counts.get("vertex", 0), max_vertices, counts.get("face", 0))
        f.seek(start)
        body = f.read()
    if fmt == "ascii":
        tables = _read_ply_ascii(body, elements)
    else:
        tables = _read_ply_binary(body, elements, "<" if fmt == "binary_little_endian" else ">")
    del body
    if "vertex" not in tables:
        raise ValueError("no vertex element")
    vert = tables["vertex"]
    types = {name: {p[0]: p[1] for p in props if p[1] != "list"} for name, _, props in elements}
    faces_uv = uv_table = None
    for c in "xyz":
        if c not in vert:
            raise ValueError(f"no vertex property {c!r}")
    V = np.stack([vert.pop(c) for c in "xyz"], axis=1).astype(np.float64)
    uv = None
    for a, b in UV_NAMES:  # the first pair present; the others (facecli writes s/t beside
        if a in vert and b in vert:  # texture_u/texture_v, for Blender) are not props
            pair = np.stack([vert.pop(a), vert.pop(b)], axis=1).astype(np.float64)
            uv = pair if uv is None else uv
    notes = []
    colors = _ply_colors(vert, types.get("vertex", {}), notes)
    face = tables.get("face", {})
    polys = face.get("vertex_indices", face.get("vertex_index"))
    F = np.zeros((0, 3), np.int64)
    if polys is not None:
        counts, flat = polys
        if (counts < 3).any():
            raise ValueError("a face has fewer than 3 vertices")
        if np.any(flat != np.round(flat)):
            raise ValueError("a face index is not an integer")
        F = _fan(counts, flat.astype(np.int64))
        wedge = face.get("texcoord")
        if wedge is not None and (counts == 3).all() and (wedge[0] == 6).all():
            # one (u, v) per triangle corner (MeshLab's wedge texture coordinates)
            vuv, faces_uv, uv_table = corner_texcoords(F, wedge[1].reshape(-1, 3, 2), len(V),
                                                       fill=False)
            uv = vuv if uv is None else uv
        elif uv is None and wedge is not None:
            uv = np.full((len(V), 2), np.nan)
    texname = None
    for c in comments:
        w = c.split(None, 1)
        if len(w) == 2 and w[0].lower() == "texturefile":
            texname = w[1].strip()
    props = {k: v.astype(np.float64) for k, v in vert.items() if isinstance(v, np.ndarray)}
    return Mesh(V, F, uv, None, props, comments, colors=colors, faces_uv=faces_uv,
                uv_table=uv_table, notes=notes), texname


COLOR_NAMES = (("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"),
               ("r", "g", "b"))


def _ply_colors(vert, types, notes):
    """Per-vertex colours (n, 3) float64 in [0, 1] from a PLY vertex table (the properties are
    removed from it; alpha dropped), or None. Integers: integer_colours' rule (8-bit values in a
    wider type read as 8-bit); floats: float_colours' ([0, 1], or 0…255 when most values are
    above 1). types: {property: numpy type code}; what was read is appended to `notes`."""
    for names in COLOR_NAMES:
        if all(c in vert for c in names):
            alpha = {"red": "alpha", "diffuse_red": "diffuse_alpha", "r": "a"}[names[0]]
            vert.pop(alpha, None)
            rgb = np.stack([vert.pop(c) for c in names], axis=1).astype(np.float64)
            t = np.dtype(types.get(names[0], "f8"))
            if t.kind in "iu":
                return integer_colours(rgb, t, notes)
            return float_colours(rgb, notes)
    return None


# the bit depths integer colours are stored in: a value range that fits one of them in a wider
# type is read as that depth (a writer that stores 0…255 in an int, or 0…65535 in a uint)
COLOUR_DEPTHS = (255, 65535)


def integer_colours(rgb, dtype, notes):
    """Integer colour values (n, 3) of PLY type `dtype` as floats in [0, 1]: divided by the
    smallest of 255, 65535 and the type's maximum that holds them all (an int or ushort
    holding 0…255 is 8-bit colour: divided by its type's maximum it would be black). A signed
    8-bit type with negative values holds unsigned bytes (what its writer meant: uchar)."""
    if dtype.kind == "i" and dtype.itemsize == 1 and np.nanmin(rgb, initial=0.0) < 0:
        rgb = np.where(rgb < 0, rgb + 256.0, rgb)
        notes.append("char vertex colours with negative values: read as unsigned 8-bit (uchar)")
    top = float(np.iinfo(dtype).max)
    high = float(np.nanmax(rgb, initial=0.0))
    scale = next((d for d in COLOUR_DEPTHS if high <= d < top), top if high <= top else 255.0)
    if high > top:  # an ASCII value beyond its declared type (char 0…255): its depth decides
        scale = next((d for d in COLOUR_DEPTHS if high <= d), high)
    if scale != top and high > 0:
        bits = {255: "8", 65535: "16"}.get(scale)
        notes.append(f"{dtype.name} vertex colours hold 0…{int(high)}: read as "
                     f"{bits + '-bit' if bits else f'0…{int(scale)}'} colour (÷{int(scale)})")
    return np.clip(rgb / scale, 0.0, 1.0)


def float_colours(rgb, notes):
    """Float colour values (n, 3) as floats in [0, 1]. Colours in [0, 1] are taken as they are
    (values a little out of range, a colour correction's 1.02, are clipped, and a note says how
    many); colours in 0…255 (some writers' habit) are divided by 255. Which one a file holds is
    decided by most of its values, never by one: 0…255 when more than half of the values that
    are not 0 exceed 1 (a [0, 1] scan has few such values, a 0…255 scan few at or below 1)."""
    finite = rgb[np.isfinite(rgb)]
    above = int(np.count_nonzero(finite > 1.0))
    if not above:
        return np.clip(rgb, 0.0, 1.0)
    if above > 0.5 * np.count_nonzero(finite):
        notes.append("float vertex colours in 0…255: divided by 255")
        return np.clip(rgb / 255.0, 0.0, 1.0)
    notes.append(f"{above} of {finite.size} float vertex colour values above 1 (up to "
                 f"{float(finite.max()):.3g}): colours in [0, 1], those clipped to 1")
    return np.clip(rgb, 0.0, 1.0)


def _end_of_header(head):
    """(start, end) of the `end_header` line in the bytes `head`, or None."""
    m = re.search(rb"(?:\A|\n)end_header[ \t]*\r?\n", head)
    return None if m is None else (m.start(), m.end())


def _parse_ply_header(data):
    """Parse a PLY header from the first bytes `data` of the file.

    Returns (format, [(element name, count, properties)], comments, byte offset of the body);
    a property is (name, numpy type) or (name, "list", count type, item type). Comments may
    hold any bytes (decoded as UTF-8, undecodable bytes replaced); a `TextureFile` name must be
    UTF-8; every other line ASCII/UTF-8 text.
    """
    span = _end_of_header(data) if data.startswith(b"ply") else None
    if span is None:
        raise ValueError("no PLY header" + (f" (no end_header line in the first "
                                            f"{MAX_HEADER_BYTES >> 20} MiB)"
                                            if len(data) >= MAX_HEADER_BYTES else ""))
    fmt, elements, comments = None, [], []
    for raw in data[:span[0]].split(b"\n")[1:]:
        w = raw.split()
        if not w:
            continue
        if w[0] in (b"comment", b"obj_info"):
            text = raw.strip().split(None, 1)[1] if len(w) > 1 else b""
            if text[:11].lower() == b"texturefile":
                try:
                    text.decode("utf-8")
                except UnicodeDecodeError:
                    raise ValueError("the TextureFile name is not UTF-8 text") from None
            comments.append(text.decode("utf-8", "replace"))
            continue
        line = raw.decode("utf-8").strip()
        w = line.split()
        try:
            if w[0] == "format":
                fmt = w[1]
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
    return fmt, elements, comments, span[1]


def _wanted(name, props):
    """The properties of element `name` facecli uses (all of a vertex's, a face's lists)."""
    if name == "vertex":
        return {p[0] for p in props}
    if name == "face":
        return {p[0] for p in props if p[0] in FACE_LISTS}
    return set()


def _last_needed(elements):
    """Index of the last element facecli uses: the elements after it are not read at all."""
    idx = [i for i, (name, _, _) in enumerate(elements) if name in PLY_NEEDED]
    return max(idx, default=-1)


def _read_ply_binary(body, elements, bo):
    """Tables {element: {property: (n,) array, or (counts (n,), flat values) for a list}} of
    the elements facecli uses; the others are skipped (their bytes still counted)."""
    tables, off = {}, 0
    for name, n, props in elements[:_last_needed(elements) + 1]:
        want = _wanted(name, props)
        if all(p[1] != "list" for p in props):
            dt = np.dtype([(p[0], bo + p[1]) for p in props])
            if off + n * dt.itemsize > len(body):
                raise ValueError(f"truncated {name} data")
            if want:
                arr = np.frombuffer(body, dt, n, off)
                tables.setdefault(name, {k: arr[k].copy() for k in dt.names})
            off += n * dt.itemsize
            continue
        table, off = _read_list_element(body, off, name, n, props, bo, want)
        if want:
            tables.setdefault(name, table)
    return tables


def _read_list_element(body, off, name, n, props, bo, want):
    """One binary element with list properties: (table, offset after it)."""
    if n == 0:
        return {p[0]: (np.zeros(0, np.int64), np.zeros(0)) if p[1] == "list" else np.zeros(0)
                for p in props if p[0] in want}, off
    # fast path: every record has the list lengths of the first one
    fields, probe = [], off
    for p in props:
        if p[1] == "list":
            ct, it = np.dtype(bo + p[2]), np.dtype(bo + p[3])
            if probe + ct.itemsize > len(body):
                raise ValueError(f"truncated {name} data")
            c0 = int(np.frombuffer(body, ct, 1, probe)[0])
            if c0 < 0:
                raise ValueError(f"negative list length {c0} in {p[0]}")
            fields.append((p[0] + "__n", ct))
            fields.append((p[0], it, (c0,)) if c0 > 0 else (p[0] + "__e", "V0"))
            probe += ct.itemsize + c0 * it.itemsize
        else:
            fields.append((p[0], np.dtype(bo + p[1])))
            probe += np.dtype(bo + p[1]).itemsize
    dt = np.dtype(fields)
    if off + n * dt.itemsize <= len(body):
        arr = np.frombuffer(body, dt, n, off)
        lists = [p for p in props if p[1] == "list"]
        heads = [int(arr[p[0] + "__n"][0]) for p in lists]
        if all((arr[p[0] + "__n"] == h).all() for p, h in zip(lists, heads)):
            table = {}
            for p, h in zip(lists, heads):
                if p[0] in want:
                    flat = arr[p[0]].ravel() if h > 0 else np.zeros(0)
                    table[p[0]] = (np.full(n, h, np.int64), flat.astype(np.float64))
            for p in props:
                if p[1] != "list" and p[0] in want:
                    table[p[0]] = arr[p[0]].astype(np.float64)
            return table, off + n * dt.itemsize
    # list lengths vary (triangles and quads, a Stanford range_grid): record by record
    import struct

    steps = []  # per property: ("list", count struct, item size, name) or ("scalar", size, name)
    for p in props:
        if p[1] == "list":
            ct, it = np.dtype(bo + p[2]), np.dtype(bo + p[3])
            steps.append((True, struct.Struct(bo + ct.char), ct.itemsize, it, p[0]))
        else:
            dt1 = np.dtype(bo + p[1])
            steps.append((False, None, dt1.itemsize, dt1, p[0]))
    starts = {s[4]: [] for s in steps if s[4] in want}
    counts = {s[4]: [] for s in steps if s[0] and s[4] in want}
    size = len(body)
    for _ in range(n):
        for is_list, cs, csize, it, pname in steps:
            if not is_list:
                if pname in starts:
                    starts[pname].append(off)
                off += csize
                continue
            if off + csize > size:
                raise ValueError(f"truncated {name} data")
            c = cs.unpack_from(body, off)[0]
            off += csize
            if c < 0:
                raise ValueError(f"negative list length {c} in {pname}")
            if pname in starts:
                starts[pname].append(off)
                counts[pname].append(c)
            off += c * it.itemsize
    if off > size:
        raise ValueError(f"truncated {name} data")
    table = {}
    raw = np.frombuffer(body, np.uint8)
    for is_list, _, _, it, pname in steps:
        if pname not in starts:
            continue
        s = np.asarray(starts[pname], np.int64)
        c = np.asarray(counts[pname], np.int64) if is_list else np.ones(n, np.int64)
        item = np.repeat(s, c) + _ranks(c) * it.itemsize  # byte offset of every item
        b = raw[item[:, None] + np.arange(it.itemsize)].reshape(-1)
        values = b.view(it).astype(np.float64)
        table[pname] = (c, values) if is_list else values
    return table, off


def _ranks(counts):
    """0, 1, …, c−1 for every count c in `counts` (k,), concatenated."""
    total = int(counts.sum())
    return np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)


def _fan(counts, flat):
    """Fan-triangulate polygons given as (counts (m,), flat indices (Σ counts,)): (t, 3) int64,
    polygon by polygon in order, triangle (p0, pi, pi+1)."""
    counts = np.asarray(counts, np.int64)
    if len(counts) and (counts == 3).all():
        return flat.reshape(-1, 3)
    first = np.cumsum(counts) - counts
    ntri = np.maximum(counts - 2, 0)
    base = np.repeat(first, ntri)
    k = _ranks(ntri)
    return np.stack([flat[base], flat[base + k + 1], flat[base + k + 2]], axis=1).reshape(-1, 3)


def _numbers(text):
    """Every whitespace-separated number of ASCII bytes `text` as float64, parsed in C.

    Returns (values, complete): parsing stops at the first token that is not a number."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        values = np.fromstring(text, dtype=np.float64, sep=" ")
    return values, not caught


def _read_ply_ascii(body, elements):
    """As _read_ply_binary, for an ASCII body (any whitespace between the numbers)."""
    flat, complete = _numbers(body)
    tables, pos = {}, 0

    def need(k, name):
        if pos + k > len(flat):
            raise ValueError(f"truncated {name} data" if complete else
                             f"a value that is not a number in the {name} data")

    for name, n, props in elements[:_last_needed(elements) + 1]:
        want = _wanted(name, props)
        if n == 0:
            if want:
                tables.setdefault(name, {p[0]: (np.zeros(0, np.int64), np.zeros(0)) if p[1] == "list"
                                         else np.zeros(0) for p in props if p[0] in want})
            continue
        if all(p[1] != "list" for p in props):
            k = len(props)
            need(n * k, name)
            if want:
                arr = flat[pos:pos + n * k].reshape(n, k)
                tables.setdefault(name, {p[0]: arr[:, i] for i, p in enumerate(props)})
            pos += n * k
            continue
        # fast path: every record has the list lengths of the first one
        row, probe = [], pos
        for p in props:
            if p[1] == "list":
                need(probe - pos + 1, name)
                c0 = flat[probe]
                if c0 < 0 or c0 != int(c0):
                    raise ValueError(f"bad list length {c0:g} in {p[0]}")
                row.append((p[0], probe - pos, int(c0)))
                probe += 1 + int(c0)
            else:
                row.append((p[0], probe - pos, None))
                probe += 1
        width = probe - pos
        table = {}
        if pos + n * width <= len(flat):
            rows = flat[pos:pos + n * width].reshape(n, width)
            if all((rows[:, at] == c).all() for _, at, c in row if c is not None):
                for pname, at, c in row:
                    if pname in want:
                        table[pname] = (rows[:, at + 1:at + 1 + c].ravel() if c is not None
                                        else rows[:, at].copy())
                        if c is not None:
                            table[pname] = (np.full(n, c, np.int64), table[pname])
                pos += n * width
                if want:
                    tables.setdefault(name, table)
                continue
        # list lengths vary: record by record
        starts = {pname: [] for pname, _, _ in row if pname in want}
        counts = {pname: [] for pname, _, c in row if c is not None and pname in want}
        for _ in range(n):
            for pname, _, c in row:
                need(1, name)
                if c is None:
                    if pname in starts:
                        starts[pname].append(pos)
                    pos += 1
                    continue
                c = flat[pos]
                if c < 0 or c != int(c):
                    raise ValueError(f"bad list length {c:g} in {pname}")
                c = int(c)
                need(1 + c, name)
                if pname in starts:
                    starts[pname].append(pos + 1)
                    counts[pname].append(c)
                pos += 1 + c
        for pname, _, c in row:
            if pname in starts:
                s = np.asarray(starts[pname], np.int64)
                if c is None:
                    table[pname] = flat[s]
                else:
                    cc = np.asarray(counts[pname], np.int64)
                    table[pname] = (cc, flat[np.repeat(s, cc) + _ranks(cc)])
        if want:
            tables.setdefault(name, table)
    return tables


# the header line that says the coordinates' unit (every PLY facecli writes has one)
UNITS_COMMENT = {"mm": "units mm (millimetres)", "m": "units m (metres)"}


def write_ply(path, mesh, *, texture_name=None, comments=(), single=False, float_props=False,
              units="mm"):
    """Write `mesh` as binary little-endian PLY, atomically.

    Vertices as double (float when `single`, as scanners write them) x, y, z in `units` ("mm",
    or "m" for an export: the caller scales them), said in a `comment units …` line;
    texture_u/texture_v (MeshLab's names) and the same again as s/t (Blender's, which reads no
    other) (NaN where missing) when `mesh.uv` is set; every entry of `mesh.props` as a per-vertex property (uchar when named `valid`,
    `border` or `boundary`, else double); `mesh.colors` as uchar red/green/blue (sRGB, as
    MeshLab writes them); with seams (`mesh.faces_uv`) every corner's texture coordinate as the
    face list `texcoord` (float, u v per corner, as MeshLab writes wedge texture coordinates);
    `texture_name` as a `comment TextureFile` line (a bare file name, UTF-8). With
    `float_props` the per-vertex props other than the uchar ones are float, not double.
    """
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.int64)
    real = "<f4" if single else "<f8"
    fields = [("x", real), ("y", real), ("z", real)]
    cols = [V[:, 0], V[:, 1], V[:, 2]]
    if mesh.uv is not None:
        fields += [("texture_u", real), ("texture_v", real), ("s", real), ("t", real)]
        cols += [mesh.uv[:, 0], mesh.uv[:, 1], mesh.uv[:, 0], mesh.uv[:, 1]]
    if mesh.colors is not None:
        rgb = np.round(np.clip(np.asarray(mesh.colors, np.float64), 0.0, 1.0) * 255.0)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        cols += [rgb[:, 0], rgb[:, 1], rgb[:, 2]]
    for k, v in mesh.props.items():
        fields.append((k, "u1" if k in UCHAR_PROPS else "<f4" if float_props else "<f8"))
        cols.append(np.asarray(v))
    vert = np.empty(len(V), np.dtype(fields))
    for (k, _), c in zip(fields, cols):
        vert[k] = c
    face_fields = [("n", "u1"), ("i", "<i4", (3,))]
    if mesh.faces_uv is not None:
        face_fields += [("nt", "u1"), ("t", "<f4", (6,))]
    face = np.empty(len(F), np.dtype(face_fields))
    face["n"] = 3
    face["i"] = F
    if mesh.faces_uv is not None:
        face["nt"] = 6
        face["t"] = mesh.uv_table[mesh.faces_uv].reshape(-1, 6)
    head = ["ply", "format binary_little_endian 1.0"]
    if texture_name:
        head.append(f"comment TextureFile {texture_name}")
    head.append(f"comment {UNITS_COMMENT[units]}")
    head += [f"comment {c}" for c in comments]
    if any("\n" in h or "\r" in h for h in head):
        raise OutputError(f"{path}: a texture name or comment holds a line break")
    head.append(f"element vertex {len(V)}")
    names = {"u1": "uchar", "<f4": "float", "<f8": "double"}
    head += [f"property {names[t]} {k}" for k, t in fields]
    head += [f"element face {len(F)}", "property list uchar int vertex_indices"]
    if mesh.faces_uv is not None:
        head.append("property list uchar float texcoord")
    head.append("end_header")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            # names are UTF-8; a name that came from the file system in an ASCII locale holds
            # its bytes as surrogates: surrogateescape writes those bytes back
            f.write(("\n".join(head) + "\n").encode("utf-8", "surrogateescape"))
            f.write(vert.tobytes())
            f.write(face.tobytes())


# ----------------------------------------------------------------------------------------- OBJ

MTL_OPTIONS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1,
               "-imfchan": 1, "-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1, "-type": 1}
NUMERIC_MTL_OPTIONS = ("-bm", "-boost", "-mm", "-o", "-s", "-t", "-texres")


def _text_lines(path, data):
    """The lines of an OBJ or MTL file's bytes, a UTF-8 byte-order mark dropped; NUL bytes
    mean a binary file."""
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8):]
    if b"\0" in data:
        raise ValueError("not a text file where text was expected (NUL bytes)")
    return data.splitlines()


def _name(raw, key, lineno):
    """A name (file, material) of an OBJ/MTL line, which must be UTF-8 text."""
    try:
        return raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise ValueError(f"the {key} name on line {lineno} is not UTF-8 text") from None


def _read_obj(path, max_vertices, no_texture, allow_outside, atlas=False):
    v_rows, vt_rows, f_rows = [], [], []
    runs, last = [], None  # (first face row, v count, vt count, material) where one changes
    mtllib, current, materials = None, None, {}
    for lineno, line in enumerate(_text_lines(path, path.read_bytes()), 1):
        w = line.split(None, 1)
        if not w:
            continue
        key = w[0]
        if key == b"v":
            v_rows.append(w[1] if len(w) > 1 else b"")
        elif key == b"vt":
            vt_rows.append(w[1] if len(w) > 1 else b"")
        elif key == b"f":
            state = (len(v_rows), len(vt_rows), current)
            if state != last:
                runs.append((len(f_rows), *state))
                last = state
            f_rows.append(w[1] if len(w) > 1 else b"")
        elif key == b"mtllib" and len(w) > 1:
            mtllib = _name(w[1], "mtllib", lineno)
        elif key == b"usemtl":
            current = materials.setdefault(_name(w[1] if len(w) > 1 else b"", "usemtl", lineno),
                                           len(materials))
    _check_count(path, len(v_rows), max_vertices, len(f_rows))
    if not v_rows:
        raise ValueError("no vertices (no 'v' lines)")
    notes = []
    V, colors = _rows_to_array(v_rows, 3, "v", extra=notes)
    del v_rows
    VT = _rows_to_array(vt_rows, 2, "vt") if vt_rows else np.zeros((0, 2))
    del vt_rows
    n, nt = len(V), len(VT)
    counts, vi, ti = _parse_faces(f_rows)
    del f_rows
    # relative (negative) indices count back from the end of the v/vt lists at their line
    run_start = np.array([r[0] for r in runs] + [len(counts)], np.int64)
    per_face = np.diff(run_start)
    corner_run = np.repeat(np.repeat(np.arange(len(runs)), per_face), counts)
    nv_at = np.array([r[1] for r in runs], np.int64)[corner_run]
    nvt_at = np.array([r[2] for r in runs], np.int64)[corner_run]
    if (vi == 0).any() or (ti == 0).any():
        raise ValueError("face index 0 (OBJ indices start at 1)")
    vi = np.where(vi > 0, vi - 1, nv_at + vi)
    has_t = ti != MISSING
    ti = np.where(~has_t, -1, np.where(ti > 0, ti - 1, nvt_at + ti))
    if has_t.any() and (ti[has_t].max() >= nt or ti[has_t].min() < 0):
        raise ValueError("texture coordinate index out of range")
    F, T = _fan(counts, vi), _fan(counts, ti)
    face_material = np.repeat(np.array([-1 if r[3] is None else r[3] for r in runs], np.int64),
                              per_face)
    material = np.repeat(face_material, counts - 2)  # per triangle
    uv = faces_uv = uv_table = None
    if nt:
        # every corner's vt (a vertex with several, on a seam, keeps them all: Mesh.faces_uv)
        uv, faces_uv, uv_table = corner_texcoords(F, _corners(VT, T), n, fill=False)
    mesh = Mesh(V, F, uv, None, {}, colors=colors, faces_uv=faces_uv, uv_table=uv_table,
                notes=notes)
    if not mtllib or no_texture:
        return mesh, None
    mtl = _resolve_referenced(path, mtllib, allow_outside, what="material (mtllib)")
    maps = _mtl_maps(mtl)
    names = sorted(materials, key=materials.get)
    used = [names[m] for m in np.unique(material[material >= 0])]
    textures = {}  # resolved texture -> the used materials showing it
    for m in used:
        if m in maps:
            t = _resolve_referenced(path, maps[m], allow_outside, base=mtl.parent,
                                    what=f"texture (map_Kd of {mtl.name})")
            textures.setdefault(t, []).append(m)
    if len(textures) <= 1:
        texname = next(iter(textures), None)
        if texname is None and maps:  # no used material has a map_Kd: the MTL's first one
            texname = _resolve_referenced(path, next(iter(maps.values())), allow_outside,
                                          base=mtl.parent, what=f"texture (map_Kd of {mtl.name})")
        return mesh, texname
    if not atlas:
        listed = "; ".join(f"{', '.join(repr(m) for m in ms)}: {t.name}" for t, ms in textures.items())
        raise InputError(f"{path}: {len(textures)} textures for its materials ({listed}); this "
                         "command reads one texture per scan (merge them into one image, or use "
                         f"{option_hint('--no-texture')})")
    mesh.atlas = _pack_atlas(mesh, T, material, VT, list(textures.items()),
                             {m: i for i, m in enumerate(names)})
    return mesh, None


MISSING = np.iinfo(np.int64).min  # a corner without a vt index


def _corners(VT, T):
    """Texture coordinates (m, 3, 2) of the corners whose vt indices are T (m, 3) (−1: none,
    NaN) in the table VT (t, 2)."""
    out = np.full((*T.shape, 2), np.nan)
    ok = T >= 0
    out[ok] = VT[T[ok]]
    return out


def _parse_faces(rows):
    """OBJ face rows (the bytes after `f`) as (corner counts (m,), vertex indices (Σ,),
    vt indices (Σ,), MISSING where a corner has none), indices as written (1-based, negative
    relative). Corners `a`, `a/t`, `a/t/n`, `a//n`."""
    m = len(rows)
    if m == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    text = b"\n".join(rows)
    a = np.frombuffer(text, np.uint8)
    line_end = np.flatnonzero(a == 10)
    sep = a <= 32
    token = np.flatnonzero(~sep & np.r_[True, sep[:-1]])
    corners = np.bincount(np.searchsorted(line_end, token), minlength=m)
    slashes = np.bincount(np.searchsorted(line_end, np.flatnonzero(a == 47)), minlength=m)
    double = np.flatnonzero((a[:-1] == 47) & (a[1:] == 47))
    doubles = np.bincount(np.searchsorted(line_end, double), minlength=m)
    del sep, token, double
    # per row: numbers per corner and where its vt is (1) or none (0)
    per = np.where(slashes == 0, 1, np.where(slashes == corners, 2, 3))
    with_t = (slashes > 0) & (doubles == 0)
    per = np.where(doubles == corners, 2, per)
    regular = ((slashes == 0) | (slashes == corners) | ((slashes == 2 * corners)
                                                        & ((doubles == 0) | (doubles == corners))))
    if (corners < 3).any():
        raise ValueError("a face has fewer than 3 vertices")
    if regular.all():
        numbers, complete = _numbers(text.replace(b"/", b" "))
        if complete and len(numbers) == int((per * corners).sum()):
            if np.any(numbers != np.round(numbers)):
                raise ValueError("a face index is not an integer")
            numbers = numbers.astype(np.int64)
            cpc = np.repeat(per, corners)  # numbers per corner
            start = np.cumsum(cpc) - cpc
            vi = numbers[start]
            ti = np.where(np.repeat(with_t, corners), numbers[np.minimum(start + 1, len(numbers) - 1)],
                          MISSING)
            return corners.astype(np.int64), vi, ti
    # irregular rows (corners of different forms in one face) or a bad number: row by row
    counts, vi, ti = [], [], []
    for row in rows:
        cs = row.split()
        counts.append(len(cs))
        for c in cs:
            parts = c.split(b"/")
            vi.append(int(parts[0]))
            ti.append(int(parts[1]) if len(parts) > 1 and parts[1] else MISSING)
    return np.array(counts, np.int64), np.array(vi, np.int64), np.array(ti, np.int64)


def _rows_to_array(rows, k, key="v", extra=None):
    """`v`/`vt` rows (bytes after the key) as an (n, k) float64 array (extra numbers dropped).
    With `extra` (a list, for the notes on the colours), returns (array, colours (n, 3) in
    [0, 1] or None): the colours of `v x y z r g b` rows (MeshLab's and photogrammetry tools'
    vertex colours, in [0, 1] or 0…255: float_colours), when every row has them."""
    text = b"\n".join(rows)
    numbers, complete = _numbers(text)
    first = len(rows[0].split())
    if complete and first >= k and len(numbers) == first * len(rows):
        a = np.frombuffer(text, np.uint8)
        sep = a <= 32
        token = np.flatnonzero(~sep & np.r_[True, sep[:-1]])
        per_row = np.bincount(np.searchsorted(np.flatnonzero(a == 10), token), minlength=len(rows))
        if (per_row == first).all():
            table = numbers.reshape(len(rows), first)
            if extra is None:
                return table[:, :k].copy()
            colors = None
            if first == k + 3:  # x y z r g b
                colors = float_colours(table[:, k:k + 3], extra)
            return table[:, :k].copy(), colors
    out = np.empty((len(rows), k))
    for i, r in enumerate(rows):
        w = r.split()[:k]
        if len(w) < k:
            raise ValueError(f"'{key}' line {i + 1} has {len(w)} numbers, want {k}")
        out[i] = [float(x) for x in w]
    return (out, None) if extra is not None else out


def _mtl_maps(mtl):
    """{material: map_Kd file name} of MTL file `mtl` (the first map_Kd of each material); the
    name is the rest of the line after the map's options, spaces included."""
    maps, current = {}, None
    for lineno, line in enumerate(_text_lines(mtl, mtl.read_bytes()), 1):
        w = line.split(None, 1)
        if len(w) < 2:
            continue
        if w[0] == b"newmtl":
            current = _name(w[1], "newmtl", lineno)
        elif w[0] == b"map_Kd":
            maps.setdefault(current, _map_file(_name(w[1], "map_Kd", lineno)))
    return maps


def _map_file(rest):
    """The file name of a map statement's arguments `rest`: after the options (`-s 1 1 1`,
    `-clamp on`, …), the rest of the line, inner spaces kept (`my face.jpg` is one name)."""
    words = rest.split()
    i = 0
    while i < len(words) - 1 and words[i] in MTL_OPTIONS:
        option, i = words[i], i + 1
        if option in NUMERIC_MTL_OPTIONS:  # up to n numbers
            for _ in range(MTL_OPTIONS[option]):
                if i < len(words) - 1 and _is_number(words[i]):
                    i += 1
        elif i < len(words) - 1:  # one word (on/off, a channel, a type)
            i += 1
    pos = 0
    for w in words[:i]:
        pos = rest.index(w, pos) + len(w)
    return rest[pos:].strip()


def _is_number(word):
    try:
        float(word)
    except ValueError:
        return False
    return True


# ---------------------------------------------------------------------------- texture atlas

ATLAS_GAP = 4  # texels between two packed textures: bilinear samples never bleed across


def _pack_atlas(mesh, T, material, VT, textures, material_index):
    """Stack the textures of an OBJ's materials into one atlas (top to bottom, in order of
    use, ATLAS_GAP rows apart, padded on the right to the widest) and move every corner's
    texture coordinate into its material's region; mesh.uv, faces_uv and uv_table are rebuilt
    from them (a vertex shared by two materials is a seam). Corners of materials without a
    texture lose their texture coordinate. Returns the atlas description (Mesh.atlas)."""
    from facecli.formats.images import image_size

    sizes = [image_size(t) for t, _ in textures]
    W = max(w for w, _ in sizes)
    H = sum(h for _, h in sizes) + ATLAS_GAP * (len(sizes) - 1)
    regions, y = [], 0
    tri_texture = np.full(len(T), -1, np.int64)
    for k, ((t, ms), (w, h)) in enumerate(zip(textures, sizes)):
        regions.append((t, (0, y, w, h)))
        for m in ms:
            tri_texture[material == material_index[m]] = k
        y += h + ATLAS_GAP
    corners = np.full((*T.shape, 2), np.nan)
    for k, (_, (x0, y0, w, h)) in enumerate(regions):
        sel = (tri_texture == k)[:, None] & (T >= 0)
        corner_uv = VT[T[sel]]
        # pixel (x, y from the top) in the region -> the same texel in the atlas
        u = (x0 + corner_uv[:, 0] * w) / W
        v = 1.0 - (y0 + (1.0 - corner_uv[:, 1]) * h) / H
        corners[sel] = np.stack([u, v], axis=1)
    mesh.uv, mesh.faces_uv, mesh.uv_table = corner_texcoords(mesh.faces, corners,
                                                             len(mesh.vertices), fill=False)
    return {"size": (W, H), "regions": regions}
