"""What the commands read and write beyond one call of a formats reader: meshes with their
provenance, landmark JSON with its provenance, and synthesized faces (PLY + textures)."""

import json
from pathlib import Path


def read_scan(path, **kw):
    """A Mesh from a PLY or OBJ (facecli.formats.mesh.read_mesh's options)."""
    from facecli.formats.mesh import read_mesh

    return read_mesh(path, **kw)


def provenance_of(mesh):
    """The provenance record a facecli PLY carries, or None."""
    from facecli.provenance import from_ply_comments

    return from_ply_comments(mesh.comments)


def write_mesh(path, mesh, prov, texture_name=None):
    """Write a PLY with its provenance record (and a TextureFile reference when named)."""
    from facecli.formats.mesh import write_ply
    from facecli.provenance import to_ply_comments

    write_ply(path, mesh, texture_name=texture_name, comments=to_ply_comments(prov))


def read_landmark_json(path):
    """facecli's canonical landmark JSON: dict points (9, 3) (and triangle, barycentric, uv
    when present) plus provenance (a record or None)."""
    from facecli.formats.landmarks import read_landmarks_json

    lm = read_landmarks_json(path)
    try:
        lm["provenance"] = json.loads(Path(path).read_text()).get("provenance")
    except (ValueError, AttributeError):
        lm["provenance"] = None
    return lm


def upstream(arrays):
    """The provenance record an NPZ archive's arrays carry, or None."""
    return json.loads(str(arrays["provenance"])) if "provenance" in arrays else None


def model_record(model):
    """The provenance record of an AppearanceModel, or None."""
    return json.loads(model.provenance) if model.provenance else None


def write_faces(model, outputs, shapes, textures, prov):
    """Write synthesized faces: PLY (template topology and texture coordinates) and, with a
    texture model, each face's texture as EXR (linear) and PNG (sRGB) beside it, referenced
    by the PLY.

    model: AppearanceModel; outputs: p paths; shapes (p, 3n) paper layout; textures (p, 3q)
    sRGB or None.
    """
    from facecli.formats.images import srgb_to_linear, write_image
    from facecli.formats.mesh import Mesh
    from facecli.geometry.layout import from_paper_layout

    points = from_paper_layout(shapes)
    images = model.texture_image(textures) if textures is not None else [None] * len(points)
    for path, pts, img in zip(outputs, points, images):
        name = None
        if img is not None:
            linear = img.copy()
            linear[..., :3] = srgb_to_linear(img[..., :3])
            write_image(path.with_suffix(".exr"), linear)
            write_image(path.with_suffix(".png"), img)
            name = path.with_suffix(".png").name
        write_mesh(path, Mesh(pts, model.faces, model.uv), prov, name)
