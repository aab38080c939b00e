"""STL, binary and ASCII: shape only, the triangle soup welded into shared vertices.

An STL stores every triangle's three corners on their own (and a normal, which facecli does
not read: it recomputes what it needs); corners at exactly the same position (bit for bit, as
the writer stored them) become one vertex, numbered in the order of their first corner. There
are no texture coordinates, colours or units in the format: positions are taken as mm.

Binary: an 80-byte header, a uint32 triangle count, then 50 bytes per triangle (normal,
three corners as float32 little-endian, a 2-byte attribute); a file whose size does not match
its count is refused (a count larger than the file: truncated). A file that starts with `solid`
is ASCII unless its size is exactly what its binary count says (some binary writers begin
their header with `solid` too). ASCII: `facet normal … outer loop vertex x y z ×3 endloop
endfacet`, several `solid` blocks allowed.
"""

import re

import numpy as np

HEADER = 80
RECORD = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attribute", "<u2")])


def read_stl(path, max_vertices, check_count):
    """(Mesh, None) of STL file `path`. check_count(path, vertices, faces) raises LimitError
    above the limits (called before the triangles are decoded). Raises ValueError for a broken
    file: no triangles, a count that does not fit the file, an ASCII line that is not STL."""
    from facecli.formats.mesh import Mesh

    data = path.read_bytes()
    if len(data) >= HEADER + 4:
        count = int(np.frombuffer(data, "<u4", 1, HEADER)[0])
        binary_size = HEADER + 4 + count * RECORD.itemsize
    else:
        count, binary_size = None, None
    if data.lstrip()[:5].lower() == b"solid" and len(data) != binary_size:
        corners = _ascii_corners(data, path, max_vertices, check_count)
    else:
        if count is None:
            raise ValueError(f"{len(data)} bytes: shorter than a binary STL's 84-byte header")
        if count == 0:
            raise ValueError("no triangles (the binary header's count is 0)")
        check_count(path, 0, count)
        room = (len(data) - HEADER - 4) // RECORD.itemsize
        if count > room:
            raise ValueError(f"the header declares {count} triangles, the file holds "
                             f"{room} (truncated)")
        if len(data) != binary_size:
            raise ValueError(f"the header declares {count} triangles ({binary_size} bytes), "
                             f"the file has {len(data)} bytes")
        corners = np.frombuffer(data, RECORD, count, HEADER + 4)["corners"].reshape(-1, 3)
    del data
    V, F = weld(corners)
    check_count(path, len(V), len(F))
    return Mesh(V.astype(np.float64), F), None


def weld(corners):
    """Vertices (n, 3) and faces (m, 3) int64 of corners (3m, 3): exactly equal positions are
    one vertex, numbered by first occurrence."""
    corners = np.ascontiguousarray(corners)
    key = corners.view(np.dtype((np.void, corners.dtype.itemsize * 3))).ravel()
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    order = np.argsort(first, kind="stable")
    rank[order] = np.arange(len(first))
    return corners[first[order]], rank[inverse.ravel()].reshape(-1, 3)


_VERTEX = re.compile(rb"^[ \t]*vertex[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)[ \t\r]*$", re.M | re.I)
_VERTEX_LINE = re.compile(rb"^[ \t]*vertex(?=[ \t\r]|$)", re.M | re.I)
# a line whose first word is not an ASCII STL keyword
_OTHER = re.compile(rb"^[ \t]*(?!(?:solid|endsolid|facet|endfacet|outer|endloop|vertex)(?:[ \t\r]|$))\S+",
                    re.M | re.I)


def _ascii_corners(data, path, max_vertices, check_count):
    """Corners (3m, 3) float64 of an ASCII STL's bytes."""
    if b"\0" in data:
        raise ValueError("starts with 'solid' but holds NUL bytes and does not have the size "
                         "its binary triangle count says (a truncated binary STL?)")
    corners = len(_VERTEX_LINE.findall(data))
    check_count(path, 0, corners // 3)
    rows = _VERTEX.findall(data)
    if len(rows) != corners:
        raise ValueError("a 'vertex' line that is not 'vertex x y z'")
    other = _OTHER.search(data)
    if other is not None:
        lineno = data.count(b"\n", 0, other.start()) + 1
        word = data[other.start():other.end()].strip()[:20].decode("ascii", "replace")
        raise ValueError(f"line {lineno}: {word!r} is not an ASCII STL keyword")
    if not rows:
        raise ValueError("no triangles (no 'vertex' lines)")
    if len(rows) % 3:
        raise ValueError(f"{len(rows)} vertex lines, not three per facet")
    flat = np.array(rows, dtype=np.float64)  # bytes parsed as numbers (ValueError if not)
    return flat.reshape(-1, 3)
