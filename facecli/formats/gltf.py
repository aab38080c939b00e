"""glTF 2.0: binary `.glb`, or `.gltf` (JSON) with its buffers and images beside it or embedded
as data URIs, as phone and photogrammetry apps export scans.

What is read: every mesh primitive (triangles; strips and fans are converted; points and lines
are skipped) of the default scene (`scene`, else the first), with the transforms of the nodes
above it (`matrix`, or translation · rotation · scale) applied; POSITION; the texture
coordinates the material's base-colour texture uses (`TEXCOORD_0` unless it names another
set), v flipped (glTF's v runs down from the top of the image, facecli's runs up); the
base-colour texture's image (in the file's binary buffer, a data URI, or a file beside it — not
outside the scan's folder, as for every format); `COLOR_0` as per-vertex colour (glTF stores it
in linear light: it is sRGB-encoded on reading, as facecli keeps vertex colours). Positions are
in metres by the format's definition and are converted to millimetres. Ignored: normals,
tangents, the other materials' maps, animations, skins, morph targets, cameras and
`KHR_texture_transform`; a file that requires an extension facecli does not read (Draco or
meshopt compression) is refused, as are sparse accessors.

A small reader of its own (JSON and numpy views of the buffers): trimesh reads glTF but is a
test dependency only (the tests' independent writer), and its scene loader merges materials
and converts images through Pillow, where facecli wants the embedded image's bytes untouched.
"""

import atexit
import base64
import json
import shutil
import struct
import tempfile
import urllib.parse
from pathlib import Path

import numpy as np

GLB_MAGIC = b"glTF"
CHUNK_JSON, CHUNK_BIN = 0x4E4F534A, 0x004E4942
COMPONENTS = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
TYPES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
MAX_DEPTH = 100  # nesting of nodes
MAX_INSTANCES = 100_000  # node instances of the scene
READ_EXTENSIONS = {"KHR_texture_transform", "KHR_materials_unlit", "KHR_materials_emissive_strength"}
MIME_SUFFIX = {"image/png": ".png", "image/jpeg": ".jpg"}
METRES = 1000.0  # mm per glTF unit


def read_gltf(path, max_vertices, check_count, no_texture, allow_outside):
    """(Mesh, texture Path or None, notes [str]) of glTF file `path` (.glb or .gltf), in mm.
    Raises ValueError for a broken file, InputError for a referenced file that is missing or
    outside the scan's folder."""
    try:
        return _read(path, max_vertices, check_count, no_texture, allow_outside)
    except AttributeError:  # a JSON value of the wrong kind where an object was wanted
        raise ValueError("a JSON value that is not the object glTF wants there") from None


def _read(path, max_vertices, check_count, no_texture, allow_outside):
    from facecli.formats.images import linear_to_srgb
    from facecli.formats.mesh import Mesh, corner_texcoords, float_colours

    data = path.read_bytes()
    doc, bin_chunk = _container(data, path.suffix.lower() == ".glb")
    del data
    version = str(doc.get("asset", {}).get("version", ""))
    if not version.startswith("2"):
        raise ValueError(f"asset version {version!r} (want glTF 2.0)")
    required = set(doc.get("extensionsRequired", [])) - READ_EXTENSIONS
    if required:
        raise ValueError(f"requires {', '.join(sorted(required))}, which facecli does not read "
                         "(export without compression)")
    g = _Document(path, doc, bin_chunk, allow_outside)
    instances = g.instances()
    if not instances:
        raise ValueError("no mesh in the default scene")
    notes = ["glTF is in metres: converted to millimetres"]
    parts, skipped, total = [], 0, 0
    for mesh_index, M in instances:
        for prim in _list(_item(doc, "meshes", mesh_index), "primitives"):
            mode = prim.get("mode", 4)
            if mode not in (4, 5, 6):
                skipped += 1
                continue
            attrs = prim.get("attributes", {})
            if "POSITION" not in attrs:
                raise ValueError(f"mesh {mesh_index}: a primitive without POSITION")
            n = int(_item(doc, "accessors", attrs["POSITION"]).get("count", 0))
            total += n
            check_count(path, total, 0)
            P = g.accessor(attrs["POSITION"], 3).astype(np.float64)
            if "indices" in prim:
                idx = g.accessor(prim["indices"], 1).ravel()
                if len(idx) and np.any(idx != np.round(idx)):
                    raise ValueError("an index that is not an integer")
                idx = idx.astype(np.int64)
            else:
                idx = np.arange(len(P))
            F = _triangles(idx, mode)
            if len(F) and (F.min() < 0 or F.max() >= len(P)):
                raise ValueError(f"mesh {mesh_index}: index {int(F.max())} out of range "
                                 f"(0..{len(P) - 1})")
            texture, uv_set = g.base_colour(prim.get("material"), notes)
            uv = None
            if f"TEXCOORD_{uv_set}" in attrs:
                uv = g.accessor(attrs[f"TEXCOORD_{uv_set}"], 2).astype(np.float64)
                if len(uv) != len(P):
                    raise ValueError(f"TEXCOORD_{uv_set} has {len(uv)} entries, POSITION {len(P)}")
                uv[:, 1] = 1.0 - uv[:, 1]  # glTF's v runs down from the top row
            colors = None
            if "COLOR_0" in attrs:
                c = g.accessor(attrs["COLOR_0"], None).astype(np.float64)
                if c.shape[1] not in (3, 4) or len(c) != len(P):
                    raise ValueError("COLOR_0 is not one RGB or RGBA colour per vertex")
                colors = linear_to_srgb(float_colours(c[:, :3], notes)).astype(np.float64)
            V = P @ M[:3, :3].T + M[:3, 3]
            if np.linalg.det(M[:3, :3]) < 0:  # a mirroring node: keep the faces' orientation
                F = F[:, ::-1]
            parts.append((V * METRES, F, uv, colors, texture))
    if skipped:
        notes.append(f"{skipped} primitives of points or lines are skipped")
    if not parts or not any(len(p[1]) for p in parts):
        raise ValueError("no triangles in the default scene's meshes")
    offsets = np.cumsum([0] + [len(p[0]) for p in parts])
    V = np.concatenate([p[0] for p in parts])
    F = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
    check_count(path, len(V), len(F))
    textures = {p[4] for p in parts if p[4] is not None}
    if len(textures) > 1 and not no_texture:
        from facecli.errors import InputError
        from facecli.hints import option_hint

        raise InputError(f"{path}: {len(textures)} base-colour textures for its primitives; "
                         "facecli reads one texture per scan (merge them into one image, or use "
                         f"{option_hint('--no-texture')})")
    texture = next(iter(textures), None)
    uv = faces_uv = uv_table = None
    if any(p[2] is not None for p in parts):
        # texture coordinates where the texture shows; with no texture at all, as they are
        corner_parts = []
        for (_, Fp, uvp, _, tex) in parts:
            if uvp is None or (texture is not None and tex is None):
                corner_parts.append(np.full((len(Fp), 3, 2), np.nan))
            else:
                corner_parts.append(uvp[Fp])
        uv, faces_uv, uv_table = corner_texcoords(F, np.concatenate(corner_parts), len(V),
                                                  fill=False)
    colors = None
    if all(p[3] is not None for p in parts):
        colors = np.concatenate([p[3] for p in parts])
    elif any(p[3] is not None for p in parts):
        notes.append("COLOR_0 on only some primitives is ignored")
    if no_texture:
        texture = None
    elif texture is not None:
        texture = g.image_file(texture)
    return (Mesh(V, F, uv, None, {}, colors=colors, faces_uv=faces_uv, uv_table=uv_table),
            texture, notes)


def _container(data, glb):
    """(JSON document, the GLB's BIN chunk bytes or None)."""
    if not glb:
        if data.startswith(GLB_MAGIC):
            raise ValueError("a binary glTF (.glb) named .gltf")
        return _json(data), None
    if len(data) < 20 or data[:4] != GLB_MAGIC:
        raise ValueError("no glTF binary header (want 'glTF' and version 2)")
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise ValueError(f"GLB version {version} (want 2)")
    if length != len(data):
        raise ValueError(f"the header says {length} bytes, the file has {len(data)} (truncated "
                         "or broken)")
    doc, binary, off = None, None, 12
    while off < len(data):
        if off + 8 > len(data):
            raise ValueError("a chunk header runs past the end of the file")
        size, kind = struct.unpack_from("<II", data, off)
        if off + 8 + size > len(data):
            raise ValueError(f"a chunk of {size} bytes runs past the end of the file (broken)")
        chunk = data[off + 8:off + 8 + size]
        if doc is None:
            if kind != CHUNK_JSON:
                raise ValueError("the first chunk is not JSON")
            doc = _json(chunk)
        elif kind == CHUNK_BIN and binary is None:
            binary = chunk
        off += 8 + size + (-size % 4 if off + 8 + size < len(data) else 0)
    if doc is None:
        raise ValueError("no JSON chunk")
    return doc, binary


def _json(data):
    try:
        doc = json.loads(data.decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise ValueError("the JSON is not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"not JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(doc, dict):
        raise ValueError("the JSON is not an object")
    return doc


def _list(obj, key):
    v = obj.get(key, []) if isinstance(obj, dict) else None
    if not isinstance(v, list):
        raise ValueError(f"{key!r} is not a list")
    return v


def _item(doc, key, i):
    items = _list(doc, key)
    if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < len(items) \
            or not isinstance(items[i], dict):
        raise ValueError(f"{key}[{i!r}] does not exist")
    return items[i]


def _node_matrix(node):
    if "matrix" in node:
        m = np.asarray(node["matrix"], np.float64)
        if m.shape != (16,):
            raise ValueError("a node matrix without 16 numbers")
        return m.reshape(4, 4).T  # column-major
    t = np.asarray(node.get("translation", [0, 0, 0]), np.float64)
    x, y, z, w = np.asarray(node.get("rotation", [0, 0, 0, 1]), np.float64)
    s = np.asarray(node.get("scale", [1, 1, 1]), np.float64)
    if t.shape != (3,) or s.shape != (3,):
        raise ValueError("a node translation or scale without 3 numbers")
    norm = np.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    M = np.eye(4)
    M[:3, :3] = R * s
    M[:3, 3] = t
    return M


def _triangles(idx, mode):
    if mode == 4:
        if len(idx) % 3:
            raise ValueError(f"{len(idx)} triangle indices, not a multiple of 3")
        return idx.reshape(-1, 3)
    k = np.arange(max(len(idx) - 2, 0))
    if mode == 5:  # strip: every other triangle turned to keep the winding
        tri = np.stack([idx[k], idx[k + 1], idx[k + 2]], 1)
        odd = k % 2 == 1
        tri[odd] = tri[odd][:, [1, 0, 2]]
        return tri
    return np.stack([np.full(len(k), idx[0]) if len(idx) else k, idx[k + 1], idx[k + 2]], 1)


class _Document:
    """A glTF document's buffers and accessors, read on demand."""

    def __init__(self, path, doc, bin_chunk, allow_outside):
        self.path, self.doc, self.bin, self.allow_outside = path, doc, bin_chunk, allow_outside
        self.buffers = {}

    def instances(self):
        """[(mesh index, 4×4 matrix)] of the default scene."""
        doc = self.doc
        scenes = _list(doc, "scenes")
        if not scenes:  # no scene: every mesh as it is
            return [(i, np.eye(4)) for i in range(len(_list(doc, "meshes")))]
        scene = _item(doc, "scenes", doc.get("scene", 0))
        out, visits = [], [0]

        def walk(i, M, stack):
            visits[0] += 1
            if visits[0] > MAX_INSTANCES:
                raise ValueError(f"the scene has more than {MAX_INSTANCES} node instances")
            if i in stack or len(stack) > MAX_DEPTH:
                raise ValueError("the nodes form a cycle or nest too deep")
            node = _item(doc, "nodes", i)
            M = M @ _node_matrix(node)
            if "mesh" in node:
                _item(doc, "meshes", node["mesh"])
                out.append((node["mesh"], M))
            for c in _list(node, "children"):
                walk(c, M, stack + (i,))

        for i in _list(scene, "nodes"):
            walk(i, np.eye(4), ())
        return out

    def buffer(self, i):
        if i in self.buffers:
            return self.buffers[i]
        b = _item(self.doc, "buffers", i)
        length = b.get("byteLength")
        if "uri" in b:
            data = self.uri_bytes(b["uri"], f"buffer {i}")
        elif i == 0 and self.bin is not None:
            data = self.bin
        else:
            raise ValueError(f"buffer {i} has no data (no uri, no binary chunk)")
        if not isinstance(length, int) or len(data) < length:
            raise ValueError(f"buffer {i} holds {len(data)} bytes, its byteLength says "
                             f"{length!r} (broken buffer)")
        self.buffers[i] = data
        return data

    def uri_bytes(self, uri, what):
        if not isinstance(uri, str):
            raise ValueError(f"{what}: the uri is not text")
        if uri.startswith("data:"):
            head, _, payload = uri.partition(",")
            if not head.endswith(";base64"):
                raise ValueError(f"{what}: a data URI that is not base64")
            try:
                return base64.b64decode(payload, validate=True)
            except ValueError:
                raise ValueError(f"{what}: broken base64 data") from None
        return self.referenced(uri, what).read_bytes()

    def referenced(self, uri, what):
        """The file a relative URI names, by the texture rule (not outside the scan's folder)."""
        from facecli.formats.mesh import _resolve_referenced

        if "://" in uri or uri.startswith("file:"):
            from facecli.errors import InputError

            raise InputError(f"{self.path}: {what} {uri!r} is not a file beside the scan")
        return _resolve_referenced(self.path, urllib.parse.unquote(uri), self.allow_outside,
                                   what=what)

    def view(self, i):
        """(buffer bytes, first byte, end byte, stride or None) of bufferView i."""
        v = _item(self.doc, "bufferViews", i)
        data = self.buffer(v.get("buffer"))
        start, size = v.get("byteOffset", 0), v.get("byteLength")
        if not isinstance(start, int) or not isinstance(size, int) or start < 0 or size < 0 \
                or start + size > len(data):
            raise ValueError(f"bufferView {i} runs past the end of its buffer (broken buffer)")
        return data, start, start + size, v.get("byteStride")

    def accessor(self, i, k):
        """Accessor i as (count, components) float64 (normalized integers scaled to [0, 1] or
        [−1, 1]); k: the components wanted (None: any)."""
        a = _item(self.doc, "accessors", i)
        if "sparse" in a:
            raise ValueError(f"accessor {i} is sparse, which facecli does not read")
        if a.get("componentType") not in COMPONENTS or a.get("type") not in TYPES:
            raise ValueError(f"accessor {i}: type {a.get('type')!r} of component "
                             f"{a.get('componentType')!r} is not a vector of numbers")
        dt = np.dtype(COMPONENTS[a["componentType"]])
        n, count = TYPES[a["type"]], a.get("count")
        if k is not None and n != k:
            raise ValueError(f"accessor {i} has {n} components, want {k}")
        if not isinstance(count, int) or count < 0:
            raise ValueError(f"accessor {i}: bad count {count!r}")
        if "bufferView" not in a:
            return np.zeros((count, n))
        data, start, end, stride = self.view(a["bufferView"])
        off = start + a.get("byteOffset", 0) if isinstance(a.get("byteOffset", 0), int) else -1
        stride = stride or n * dt.itemsize
        if not isinstance(stride, int) or stride < n * dt.itemsize:
            raise ValueError(f"bufferView {a['bufferView']}: byteStride {stride!r} smaller "
                             "than its elements")
        if count and (off < start or off + stride * (count - 1) + n * dt.itemsize > end):
            raise ValueError(f"accessor {i} runs past the end of its bufferView (broken buffer)")
        if count == 0:
            return np.zeros((0, n))
        arr = np.ndarray((count, n), dt, buffer=data, offset=off, strides=(stride, dt.itemsize))
        out = arr.astype(np.float64)
        if a.get("normalized") and dt.kind in "iu":
            out = np.maximum(out / np.iinfo(dt).max, -1.0)
        return out

    def base_colour(self, material, notes):
        """(texture key or None, its TEXCOORD set) of material index `material`."""
        if material is None:
            return None, 0
        m = _item(self.doc, "materials", material)
        info = m.get("pbrMetallicRoughness", {}).get("baseColorTexture")
        if not isinstance(info, dict):
            return None, 0
        if "KHR_texture_transform" in info.get("extensions", {}):
            note = "KHR_texture_transform of the base-colour texture is ignored"
            if note not in notes:
                notes.append(note)
        tex = _item(self.doc, "textures", info.get("index"))
        if "source" not in tex:
            raise ValueError("the base-colour texture has no image facecli reads (a WebP or "
                             "Basis extension?)")
        _item(self.doc, "images", tex["source"])
        return tex["source"], int(info.get("texCoord", 0))

    def image_file(self, source):
        """The texture image `images[source]` as a file: the file beside the scan it names, or
        its embedded bytes written to a temporary file (removed when the process ends) whose
        suffix tells its format."""
        img = _item(self.doc, "images", source)
        if "uri" in img and not str(img["uri"]).startswith("data:"):
            return self.referenced(img["uri"], "texture")
        if "uri" in img:
            mime = img["uri"][5:].split(";", 1)[0].split(",", 1)[0]
            data = self.uri_bytes(img["uri"], f"image {source}")
        elif "bufferView" in img:
            mime = img.get("mimeType", "")
            buf, start, end, _ = self.view(img["bufferView"])
            data = buf[start:end]
        else:
            raise ValueError(f"image {source} has neither a uri nor a bufferView")
        suffix = MIME_SUFFIX.get(mime) or (".png" if data[:4] == b"\x89PNG" else
                                           ".jpg" if data[:2] == b"\xff\xd8" else None)
        if suffix is None:
            raise ValueError(f"image {source}: {mime or 'an unknown type'} (want PNG or JPEG)")
        return _extract(f"{self.path.name}.image{source}{suffix}", data)


_EXTRACTED = []  # temporary folders of embedded textures, newest last
KEEP_EXTRACTED = 8  # a long-lived process (a Dask worker) keeps this many


def _extract(name, data):
    folder = Path(tempfile.mkdtemp(prefix="facecli-gltf-"))
    _EXTRACTED.append(folder)
    while len(_EXTRACTED) > KEEP_EXTRACTED:
        shutil.rmtree(_EXTRACTED.pop(0), ignore_errors=True)
    tmp_path = folder / name  # a temporary file, removed with its folder
    tmp_path.write_bytes(data)
    return tmp_path


@atexit.register
def _remove_extracted():
    for folder in _EXTRACTED:
        shutil.rmtree(folder, ignore_errors=True)
