"""VRML 2.0 / VRML 97 (`.wrl`), as the facial-expression archives (BU-3DFE, BU-4DFE) ship scans.

What is read: every `Shape` whose geometry is an `IndexedFaceSet` — `coord Coordinate`,
`coordIndex` (polygons of any size, fan-triangulated; `ccw FALSE` flips them), `texCoord
TextureCoordinate` with `texCoordIndex` (none: `coordIndex` indexes the texture coordinates
too), a per-vertex `color Color` (`colorPerVertex TRUE`, with or without `colorIndex`) and the
`appearance Appearance { texture ImageTexture { url … } }` — with the transforms of the
`Transform` nodes above it (translation, rotation, scale, scaleOrientation, center) applied;
`Group`, `Anchor`, `Billboard`, `Collision` children, `Switch` (its `whichChoice`), `LOD` (its
first level); DEF/USE; `#` comments. Several Shapes become one mesh; the faces of a Shape
without texture coordinates have none (NaN). Everything else (lights, viewpoints, materials,
normals, PROTO, ROUTE, Script, Inline, other geometry) is skipped: nothing in the file is ever
run or fetched.

A small parser of its own: no maintained Python library reads VRML 2.0 with its texture
coordinates (trimesh does not read it at all; pymeshlab's X3D/VRML importer is not in its
Python wheels' formats). It is safe on a stranger's file: a bounded nesting depth, a bound on
node instances (a chain of USEs of USEs is not expanded without end), and the vertex limit
checked before the merged mesh is made.
"""

import re

import numpy as np

from facecli.hints import option_hint

MAX_DEPTH = 200  # nesting of nodes and lists
MAX_INSTANCES = 1_000_000  # node instances visited while the scene graph is flattened
NUMERIC_LISTS = {b"point", b"coordIndex", b"texCoordIndex", b"color", b"colorIndex",
                 b"normalIndex", b"vector"}
GROUPS = {b"Transform", b"Group", b"Anchor", b"Billboard", b"Collision"}
INTERFACE = {b"field", b"exposedField", b"eventIn", b"eventOut"}

# a string (kept) or a comment (blanked), the two things that can hold the other's marks
_STRING_OR_COMMENT = re.compile(rb'"(?:[^"\\]|\\.)*"|#[^\n\r]*')
_TOKEN = re.compile(rb'[\s,]*("(?:[^"\\]|\\.)*"|[{}\[\]]|[^\s,{}\[\]"]+)')


class Node:
    """A parsed node: its type name (bytes) and fields {name (bytes): value}; a value is a
    Node, None (NULL), a list of tokens (bytes: numbers, strings with their quotes, words), a
    numpy array (a numeric list) or a list of Nodes."""

    __slots__ = ("type", "fields")

    def __init__(self, type_):
        self.type, self.fields = type_, {}


class _Parser:
    def __init__(self, text):
        self.text = text
        self.pos = 0
        self.defs = {}
        self.depth = 0

    def peek(self):
        m = _TOKEN.match(self.text, self.pos)
        return None if m is None else m.group(1)

    def next(self):
        m = _TOKEN.match(self.text, self.pos)
        if m is None:
            raise ValueError("unexpected end of file")
        self.pos = m.end()
        return m.group(1)

    def expect(self, token):
        t = self.next()
        if t != token:
            raise ValueError(f"expected {token.decode()!r}, found {_shown(t)} at byte {self.pos}")

    def statements(self, end=None):
        """Nodes until `end` (a closing bracket) or the end of the file."""
        nodes = []
        while True:
            t = self.peek()
            if t is None:
                if end is not None:
                    raise ValueError(f"unexpected end of file (want {end.decode()!r})")
                return nodes
            if t == end:
                self.next()
                return nodes
            if t == b"PROTO":
                self.next(), self.next()  # PROTO, its name
                self.skip_block(b"[", b"]")
                self.skip_block(b"{", b"}")
            elif t == b"EXTERNPROTO":
                self.next(), self.next()
                self.skip_block(b"[", b"]")
                self.value_tokens()  # its url(s)
            elif t == b"ROUTE":
                for _ in range(4):  # ROUTE a.b TO c.d
                    self.next()
            else:
                node = self.node()
                if node is not None:
                    nodes.append(node)

    def skip_block(self, open_, close):
        self.expect(open_)
        level = 1
        while level:
            t = self.next()
            level += (t == open_) - (t == close)

    def node(self):
        t = self.next()
        if t == b"NULL":
            return None
        if t == b"USE":
            name = self.next()
            if name not in self.defs:
                raise ValueError(f"USE {_shown(name)} before its DEF")
            return self.defs[name]
        name = None
        if t == b"DEF":
            name, t = self.next(), self.next()
        if not _is_word(t):
            raise ValueError(f"expected a node, found {_shown(t)} at byte {self.pos}")
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise ValueError(f"nodes nested more than {MAX_DEPTH} deep")
        node = Node(t)
        self.expect(b"{")
        while (f := self.next()) != b"}":
            if not _is_word(f):
                raise ValueError(f"expected a field name in {t.decode('ascii', 'replace')}, "
                                 f"found {_shown(f)} at byte {self.pos}")
            if f in INTERFACE:  # a Script's (or PROTO's) declarations: type, name[, value]
                self.next(), self.next()
                if f in (b"field", b"exposedField"):
                    self.value(f)
                continue
            if self.peek() == b"IS":  # inside a PROTO body (skipped anyway)
                self.next(), self.next()
                continue
            node.fields[f] = self.value(f)
        self.depth -= 1
        if name is not None:
            self.defs[name] = node  # after its body: a node never USEs itself
        return node

    def value(self, field):
        t = self.peek()
        if t is None:
            raise ValueError("unexpected end of file")
        if t == b"[":
            self.next()
            if field in NUMERIC_LISTS:
                end = self.text.find(b"]", self.pos)
                if end < 0:
                    raise ValueError("a list without its closing ']'")
                chunk = self.text[self.pos:end].replace(b",", b" ")
                values = _numbers(chunk)
                if values is not None:
                    self.pos = end + 1
                    return values
            t2 = self.peek()
            if t2 is not None and _is_word(t2) and not _is_scalar(t2):
                self.depth += 1
                if self.depth > MAX_DEPTH:
                    raise ValueError(f"nodes nested more than {MAX_DEPTH} deep")
                nodes = self.statements(end=b"]")
                self.depth -= 1
                return nodes
            items = []
            while (x := self.next()) != b"]":
                if x in (b"[", b"{", b"}"):
                    raise ValueError(f"unexpected {_shown(x)} in a list at byte {self.pos}")
                items.append(x)
            return items
        if _is_word(t) and not _is_scalar(t):
            return self.node()
        return self.value_tokens()

    def value_tokens(self):
        items = []
        while (t := self.peek()) is not None and _is_scalar(t):
            items.append(self.next())
        if not items:
            t = self.peek()
            if t == b"[":
                self.next()
                while (x := self.next()) != b"]":
                    items.append(x)
                return items
            raise ValueError(f"a field without a value at byte {self.pos}")
        return items


_NUMBER = re.compile(rb"[+-]?(\d+\.?\d*([eE][+-]?\d+)?|\.\d+([eE][+-]?\d+)?|0[xX][0-9a-fA-F]+)\Z")


def _is_scalar(t):
    """A token of a field's value: a number, a string, TRUE/FALSE."""
    return t[:1] == b'"' or t in (b"TRUE", b"FALSE") or _NUMBER.match(t) is not None


def _is_word(t):
    return t not in (b"{", b"}", b"[", b"]") and t[:1] != b'"'


def _shown(t):
    return repr(t[:30].decode("utf-8", "replace"))


def _numbers(chunk):
    """The numbers of a list's text as float64, or None when it holds something else."""
    import warnings

    if not chunk.strip():
        return np.zeros(0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        values = np.fromstring(chunk, dtype=np.float64, sep=" ")
    if caught:
        return None
    return values


def parse(data):
    """The top-level nodes of a VRML 2.0 file's bytes. Raises ValueError when it is not one."""
    first = data.split(b"\n", 1)[0].strip()
    if first.startswith(b"#VRML V1.0"):
        raise ValueError("VRML 1.0, which facecli does not read (want VRML 2.0 / VRML 97: "
                         "'#VRML V2.0 utf8')")
    if not first.startswith(b"#VRML V2.0"):
        raise ValueError("no '#VRML V2.0' header line")
    if b"\0" in data:
        raise ValueError("NUL bytes in a text file")
    text = _STRING_OR_COMMENT.sub(lambda m: m.group(0) if m.group(0)[:1] == b'"' else b" ", data)
    return _Parser(text).statements()


# ------------------------------------------------------------------ the scene, flattened

def _floats(value, k, what):
    """A field value (tokens or an array) as float64 (n, k)."""
    if isinstance(value, np.ndarray):
        a = value
    elif isinstance(value, list) and all(isinstance(x, bytes) for x in value):
        a = np.array([float(x) for x in value], np.float64)
    else:
        raise ValueError(f"{what} is not a list of numbers")
    if len(a) % k:
        raise ValueError(f"{what} holds {len(a)} numbers, not a multiple of {k}")
    return a.reshape(-1, k)


def _field_floats(node, name, default):
    v = node.fields.get(name)
    if v is None:
        return np.asarray(default, np.float64)
    return _floats(v, len(default), f"{node.type.decode()} {name.decode()}")[0]


def _rotation(axis_angle):
    x, y, z, a = axis_angle
    n = np.linalg.norm([x, y, z])
    if n == 0 or a == 0:
        return np.eye(3)
    x, y, z = x / n, y / n, z / n
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def transform_matrix(node):
    """The 4×4 matrix of a Transform node: T·C·R·SR·S·SR⁻¹·C⁻¹ (the VRML 97 specification)."""
    def affine(m3=None, t=None):
        M = np.eye(4)
        if m3 is not None:
            M[:3, :3] = m3
        if t is not None:
            M[:3, 3] = t
        return M

    t = _field_floats(node, b"translation", (0, 0, 0))
    c = _field_floats(node, b"center", (0, 0, 0))
    r = _rotation(_field_floats(node, b"rotation", (0, 0, 1, 0)))
    s = _field_floats(node, b"scale", (1, 1, 1))
    sr = _rotation(_field_floats(node, b"scaleOrientation", (0, 0, 1, 0)))
    return (affine(t=t) @ affine(t=c) @ affine(r) @ affine(sr) @ affine(np.diag(s))
            @ affine(sr.T) @ affine(t=-c))


def _children(node):
    if node.type == b"Switch":
        choice = node.fields.get(b"whichChoice", [b"-1"])
        kids = node.fields.get(b"choice", [])
        try:
            i = int(float(choice[0]))
        except (ValueError, IndexError, TypeError):
            i = -1
        return [kids[i]] if isinstance(kids, list) and 0 <= i < len(kids) else []
    if node.type == b"LOD":
        level = node.fields.get(b"level", [])
        return level[:1] if isinstance(level, list) else [level]
    kids = node.fields.get(b"children", [])
    return kids if isinstance(kids, list) else [kids]


def shapes(nodes):
    """[(Shape node, 4×4 matrix)] of the IndexedFaceSet shapes under the top-level `nodes`,
    in file order, each with the product of the transforms above it."""
    out, visits = [], [0]

    def walk(node, M, depth):
        visits[0] += 1
        if visits[0] > MAX_INSTANCES:
            raise ValueError(f"the scene instantiates more than {MAX_INSTANCES} nodes "
                             "(USE of USE…)")
        if depth > MAX_DEPTH:
            raise ValueError(f"nodes nested more than {MAX_DEPTH} deep (through USE)")
        if not isinstance(node, Node):
            return
        if node.type == b"Shape":
            geometry = node.fields.get(b"geometry")
            if isinstance(geometry, Node) and geometry.type == b"IndexedFaceSet":
                out.append((node, M))
            return
        if node.type == b"Transform":
            M = M @ transform_matrix(node)
        if node.type in GROUPS or node.type in (b"Switch", b"LOD"):
            for kid in _children(node):
                walk(kid, M, depth + 1)

    for n in nodes:
        walk(n, np.eye(4), 0)
    return out


def _polygons(index, what):
    """coordIndex-like values (−1 ends a polygon; the last may go without) as (counts (p,),
    flat indices (Σ,)) int64."""
    index = np.asarray(index, np.float64)
    if len(index) and np.any(index != np.round(index)):
        raise ValueError(f"{what}: an index that is not an integer")
    index = index.astype(np.int64)
    if len(index) and index[-1] != -1:
        index = np.r_[index, -1]
    ends = np.flatnonzero(index == -1)
    counts = np.diff(np.r_[-1, ends]) - 1
    keep = counts > 0  # an empty polygon (-1 -1) is nothing
    return counts[keep], index[index != -1]


def _texture_url(shape):
    app = shape.fields.get(b"appearance")
    tex = app.fields.get(b"texture") if isinstance(app, Node) else None
    if not isinstance(tex, Node):
        return None, None
    if tex.type != b"ImageTexture":
        return None, f"a {tex.type.decode('ascii', 'replace')} (not an ImageTexture) is ignored"
    urls = [u for u in tex.fields.get(b"url", []) if isinstance(u, bytes) and u[:1] == b'"']
    if not urls:
        return None, "an ImageTexture without a url is ignored"
    raw = urls[0][1:-1]
    raw = re.sub(rb'\\(.)', rb'\1', raw)
    try:
        return raw.decode("utf-8"), None
    except UnicodeDecodeError:
        raise ValueError("an ImageTexture url that is not UTF-8 text") from None


def read_vrml(path, max_vertices, check_count):
    """(Mesh, texture file name or None, notes [str]) of VRML file `path`."""
    from facecli.errors import InputError
    from facecli.formats.mesh import Mesh, _fan, corner_texcoords, float_colours

    found = shapes(parse(path.read_bytes()))
    if not found:
        raise InputError(f"{path}: a VRML scene without a mesh (no IndexedFaceSet)")
    parts, notes, urls = [], [], []
    total = 0
    for shape, M in found:
        ifs = shape.fields[b"geometry"]
        coord = ifs.fields.get(b"coord")
        if not isinstance(coord, Node) or b"point" not in coord.fields:
            continue  # a face set without coordinates is nothing
        P = _floats(coord.fields[b"point"], 3, "Coordinate point")
        total += len(P)
        check_count(path, total, 0)
        counts, flat = _polygons(ifs.fields.get(b"coordIndex", np.zeros(0)), "coordIndex")
        if not len(counts):
            continue
        if (counts < 3).any():
            raise ValueError("a polygon of coordIndex has fewer than 3 vertices")
        if flat.min() < 0 or flat.max() >= len(P):
            raise ValueError(f"coordIndex {int(flat.max())} out of range "
                             f"(0..{len(P) - 1} points)")
        ccw = ifs.fields.get(b"ccw", [b"TRUE"])
        F = _fan(counts, flat)
        corners = np.full((len(F), 3, 2), np.nan)
        tc = ifs.fields.get(b"texCoord")
        if isinstance(tc, Node) and b"point" in tc.fields:
            T = _floats(tc.fields[b"point"], 2, "TextureCoordinate point")
            tci = ifs.fields.get(b"texCoordIndex")
            if tci is not None and len(tci):
                tcounts, tflat = _polygons(tci, "texCoordIndex")
                if not np.array_equal(tcounts, counts):
                    raise ValueError("texCoordIndex does not have coordIndex's polygons")
            else:
                tflat = flat
            if len(tflat) and (tflat.min() < 0 or tflat.max() >= len(T)):
                raise ValueError(f"texture coordinate index {int(tflat.max())} out of range "
                                 f"(0..{len(T) - 1})")
            corners = T[_fan(counts, tflat)]
        colors = None
        col = ifs.fields.get(b"color")
        if isinstance(col, Node) and b"color" in col.fields:
            if ifs.fields.get(b"colorPerVertex", [b"TRUE"]) == [b"FALSE"]:
                notes.append("per-face colours (colorPerVertex FALSE) are ignored")
            else:
                C = _floats(col.fields[b"color"], 3, "Color color")
                ci = ifs.fields.get(b"colorIndex")
                cflat = _polygons(ci, "colorIndex")[1] if ci is not None and len(ci) else flat
                if len(cflat) != len(flat) or (len(cflat) and (cflat.min() < 0 or cflat.max() >= len(C))):
                    raise ValueError("colorIndex does not fit coordIndex and the colours")
                colors = np.full((len(P), 3), np.nan)
                colors[flat] = C[cflat]
        if ccw == [b"FALSE"]:
            F, corners = F[:, ::-1], corners[:, ::-1]
        V = np.c_[P, np.ones(len(P))] @ M.T
        url, note = _texture_url(shape)
        if note:
            notes.append(note)
        parts.append((V[:, :3] / V[:, 3:], F, corners, colors, url))
        if url is not None:
            urls.append(url)
    if not parts:
        raise InputError(f"{path}: a VRML scene without a mesh (its IndexedFaceSets have no "
                         "faces)")
    offsets = np.cumsum([0] + [len(p[0]) for p in parts])
    V = np.concatenate([p[0] for p in parts])
    F = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
    check_count(path, len(V), len(F))
    texname = None
    if urls:
        distinct = sorted(set(urls))
        if len(distinct) > 1:
            raise InputError(f"{path}: {len(distinct)} textures for its shapes "
                             f"({', '.join(repr(u) for u in distinct[:4])}); facecli reads one "
                             "texture per scan (merge them into one image, or use "
                             f"{option_hint('--no-texture')})")
        texname = distinct[0]
    # texture coordinates of shapes that show no texture are no texture coordinates
    corners = np.concatenate([p[2] if (p[4] is not None or not urls) else np.full_like(p[2], np.nan)
                              for p in parts])
    uv = faces_uv = uv_table = None
    if np.isfinite(corners).any():
        uv, faces_uv, uv_table = corner_texcoords(F, corners, len(V), fill=False)
    colors = None
    if all(p[3] is not None for p in parts):
        colors = float_colours(np.concatenate([p[3] for p in parts]), notes)
        if not np.isfinite(colors).all():  # a point no face uses has no colour: not used
            colors = np.nan_to_num(colors, nan=0.0)
    elif any(p[3] is not None for p in parts):
        notes.append("vertex colours on only some shapes are ignored")
    return Mesh(V, F, uv, None, {}, colors=colors, faces_uv=faces_uv, uv_table=uv_table), \
        texname, notes
