"""What the commands read and write beyond one call of a formats reader: meshes with their
provenance, landmark JSON with its provenance, and synthesized faces (PLY + textures)."""

import json
from pathlib import Path


def read_scan(path, **kw):
    """A Mesh from a scan file: PLY, OBJ, VRML, glTF or STL (facecli.formats.mesh.read_mesh's options)."""
    from facecli.formats.mesh import read_mesh

    return read_mesh(path, **kw)


def provenance_of(mesh):
    """The provenance record a facecli PLY carries, or None."""
    from facecli.provenance import from_ply_comments

    return from_ply_comments(mesh.comments)


def write_mesh(path, mesh, prov, texture_name=None, units="mm"):
    """Write a PLY with its provenance record (and a TextureFile reference when named);
    units: what the vertices are in (formats.mesh.write_ply)."""
    from facecli.formats.mesh import write_ply
    from facecli.provenance import to_ply_comments

    write_ply(path, mesh, texture_name=texture_name, comments=to_ply_comments(prov), units=units)


def read_landmark_json(path):
    """facecli's canonical landmark JSON: dict points (9, 3) (and triangle, barycentric, uv
    when present) plus provenance (a record or None)."""
    from facecli.formats.landmarks import read_landmarks_json
    from facecli.provenance import as_record

    lm = read_landmarks_json(path)
    lm["provenance"] = None
    if Path(path).name.lower().endswith(".json"):  # read_landmarks_json parsed it already
        doc = json.loads(Path(path).read_text(encoding="utf-8-sig"))
        prov = doc.get("provenance") if isinstance(doc, dict) else None
        lm["provenance"] = as_record(prov)
    return lm


def upstream(arrays):
    """The provenance record an NPZ archive's arrays carry, or None (also when it is damaged:
    provenance.parse_record)."""
    from facecli.provenance import parse_record

    return parse_record(str(arrays["provenance"])) if "provenance" in arrays else None


def model_record(model):
    """The provenance record of an AppearanceModel, or None (also when it is damaged:
    provenance.parse_record)."""
    from facecli.provenance import parse_record

    return parse_record(model.provenance) if model.provenance else None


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


def read_registrations(paths):
    """Registrations in one topology, read one file at a time as align sweeps them
    (facecli.outofcore.Lazy: memory does not grow with the number of scans).

    Returns (the first Mesh, shapes: k × (n, 3) mm, valid: k × (n,) bool, ups: {i: the
    provenance record of registration i}, filled as they are read). Reading one that is not in
    the first's topology raises InputError naming it.
    """
    import functools

    import numpy as np

    from facecli.errors import InputError
    from facecli.outofcore import Lazy

    first = read_scan(paths[0], no_texture=True)
    n, ups = len(first.vertices), {}

    @functools.lru_cache(maxsize=1)
    def mesh(i):
        m = first if i == 0 else read_scan(paths[i], no_texture=True)
        if len(m.vertices) != n or not np.array_equal(m.faces, first.faces):
            raise InputError(f"{paths[i]}: not in the topology of {paths[0]} "
                             f"({len(m.vertices)} vertices, want {n})")
        ups[i] = provenance_of(m)
        return m

    shapes = Lazy(len(paths), lambda i: mesh(i).vertices)
    valid = Lazy(len(paths), lambda i: mesh(i).props.get("valid", np.ones(n)) > 0)
    return first, shapes, valid, ups


def read_textures(paths):
    """texwarp's EXRs, one at a time (Lazy k × (H, W, 4)), and their provenance records.
    Raises InputError for a missing one, or one not RGBA of the first's size."""
    from facecli.errors import InputError
    from facecli.formats.images import read_image, read_metadata
    from facecli.outofcore import Lazy
    from facecli.provenance import EXR_PROVENANCE

    for p in paths:
        if not p.is_file():
            raise InputError(f"{p}: no warped texture for {p.stem} (run texwarp)")
    size = read_image(paths[0]).shape

    def image(i):
        im = read_image(paths[i])
        if im.shape != size or im.shape[2] != 4:
            raise InputError(f"{paths[i]}: the textures must all be RGBA of one size "
                             f"({im.shape[1]}x{im.shape[0]}x{im.shape[2]}, "
                             f"{paths[0].name} is {size[1]}x{size[0]}x{size[2]})")
        return im

    from facecli.provenance import parse_record

    records = [parse_record(r) for r in (read_metadata(p, EXR_PROVENANCE) for p in paths) if r]
    records = [r for r in records if r is not None]
    return Lazy(len(paths), image), records


def read_borders(paths, template, n):
    """The `border` flags (k, n) bool of registrations against `template` (n vertices), where
    they put each vertex over a hole ((k, n) bool: not `valid`, not on the border), and their
    provenance records; InputError names a file that is not such a registration."""
    import numpy as np

    from facecli.errors import InputError

    borders, holes, ups = [], [], []
    for p in paths:
        reg = read_scan(p, no_texture=True)
        if len(reg.vertices) != n or "border" not in reg.props:
            why = ("no per-vertex 'border' property: not an output of `facecli register`"
                   if "border" not in reg.props else
                   f"{len(reg.vertices)} vertices, the template has {n}")
            raise InputError(f"{p}: not a registration of {template} ({why})")
        borders.append(reg.props["border"] > 0)
        valid = reg.props.get("valid")
        holes.append(np.zeros(n, bool) if valid is None else (valid == 0) & ~borders[-1])
        ups.append(provenance_of(reg))
    return np.stack(borders), np.stack(holes), ups


def cut_by_segment(scan_path, target, segment_path):
    """The part of `target` (the cleaned scan read from scan_path) that its segment
    (segment_path, `facecli segment`'s PLY) keeps for the later stages: (Mesh, kept face
    indices or None when nothing is cut; stages.cut.cut_to_face). A segment of another
    scan is an InputError naming it."""
    import numpy as np

    from facecli.errors import InputError
    from facecli.stages.cut import cut_to_face

    seg = read_scan(segment_path, no_texture=True)
    label = seg.props.get("label")
    if label is None:
        raise InputError(f"{segment_path}: no per-vertex label (not a segment: facecli segment)")
    if len(seg.vertices) != len(target.vertices) or not np.array_equal(seg.vertices,
                                                                        target.vertices):
        raise InputError(f"{segment_path}: not a segment of {scan_path} (its vertices differ)")
    try:
        return cut_to_face(target, label.astype(np.uint8))
    except ValueError as e:
        raise InputError(f"{segment_path}: {e}") from None


def left_out(*paths):
    """The record (formats.leftout.read_left_out) of the first of `paths` (None: skipped) that
    is a left-out marker, else None: a scan an earlier stage left out of the build."""
    from facecli.formats.leftout import read_left_out

    for p in paths:
        if p is not None and (record := read_left_out(p)) is not None:
            return record
    return None


def pass_left_out(record, outputs, stage):
    """Write the left-out marker of `record` (left_out's) at each of `outputs` and return the
    stage's report line: the scan's chain runs on, writing markers, to the steps over all scans
    that leave it out."""
    from facecli.formats.leftout import write_left_out

    for path in outputs:
        write_left_out(path, record["name"], record["stage"], record["reason"])
    return f"{stage}: {record['name']}: left out of the build (by {record['stage']})"


def refuse(error, leave_out, outputs, name, stage):
    """A stage's refusal of scan `name`: raise `error` (a FaceCliError), or with `leave_out`
    (--leave-out) write a left-out marker at each of `outputs` instead and say so in one
    warning line naming the scan and why; returns None (the command's report line)."""
    from facecli.cli.runner import warn

    if not leave_out:
        raise error
    reason = " ".join(str(error).split())
    pass_left_out({"name": name, "stage": stage, "reason": reason}, outputs, stage)
    warn(f"facecli {stage}: warning: {name} left out of the build (--leave-out): {reason}")
    return None


def kept_scans(paths):
    """(the paths of `paths` that are not left-out markers, a note naming those that are, '' when
    none is), for the report line of a step over all scans."""
    out, gone = [], []
    for p in paths:
        record = left_out(p)
        if record is None:
            out.append(p)
        else:
            gone.append(f"{record['name']} (by {record['stage']})")
    note = f"; {len(gone)} left out: {', '.join(gone)}" if gone else ""
    return out, note
