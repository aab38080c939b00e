"""Wavefront OBJ (+ MTL) writer, for Blender, MeshLab and the other tools that read OBJ.

One `vt` per vertex (facecli's meshes have no seams), faces `f a/a b/b c/c`; with a texture,
an MTL beside the OBJ (same stem) whose one material `face` has `map_Kd` = the texture's bare
file name. Texture coordinates follow the OBJ convention (u right, v up).
"""

from pathlib import Path

import numpy as np

from facecli.formats.atomic import atomic_path


def write_obj(path, vertices, faces, uv=None, *, texture_name=None, comments=()):
    """Write vertices (n, 3) mm, faces (m, 3) and uv (n, 2) or None as OBJ at `path`, and with
    `texture_name` (a bare file name beside it) the MTL `path` with suffix .mtl; atomically.
    comments: lines written as `# …` at the top of the OBJ."""
    path = Path(path)
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64) + 1  # OBJ indices start at 1
    head = [f"# {c}" for c in comments]
    if texture_name is not None:
        if uv is None:
            raise ValueError("a texture needs texture coordinates")
        mtl = path.with_suffix(".mtl")
        head += [f"mtllib {mtl.name}", "usemtl face"]
    body = [("v %.6f %.6f %.6f\n" * len(V)) % tuple(V.ravel())]
    if uv is not None:
        T = np.asarray(uv, np.float64)
        body.append(("vt %.8f %.8f\n" * len(T)) % tuple(T.ravel()))
        body.append(("f %d/%d %d/%d %d/%d\n" * len(F)) % tuple(np.repeat(F.ravel(), 2)))
    else:
        body.append(("f %d %d %d\n" * len(F)) % tuple(F.ravel()))
    text = "".join(line + "\n" for line in head) + "".join(body)
    if texture_name is not None:
        material = ("# facecli\nnewmtl face\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nNs 1\nillum 1\n"
                    f"map_Kd {texture_name}\n")
        with atomic_path(mtl) as tmp:
            Path(tmp).write_text(material, encoding="utf-8")
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
