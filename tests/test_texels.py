"""The template's texture space, computed once per template (issue 10, throughput): prune keeps
it beside the pruned template (template.texels.npz), texwarp uses it when it is this template's
at this size, and computes it otherwise; a file that is not one (garbage, pickles, wrong shapes)
is never trusted."""

import pickle
import shutil

import numpy as np
import pytest

from facecli.formats.images import read_image, write_image
from facecli.formats.landmarks import LANDMARK_NAMES
from facecli.formats.mesh import Mesh, read_mesh, write_ply
from facecli.stages.texwarp import read_texels, template_texels, texels_bytes, texels_key, texels_path

from conftest import curved_patch, patch_landmarks, run_in_process

SIZE = (96, 64)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A textured patch (the template) and a shifted copy: cleaned, landmarked, registered,
    pruned (texture 96×64) and cropped, through the CLI."""
    d = tmp_path_factory.mktemp("texels")
    V, F, uv = curved_patch()
    yy, xx = np.mgrid[0:SIZE[1], 0:SIZE[0]] / SIZE[1]
    L = patch_landmarks(V, uv)
    for n, shift in (("t", 0.0), ("s", np.array([3.0, -2.0, 1.0]))):
        write_ply(d / f"{n}.ply", Mesh(V + shift, F, uv), texture_name=f"{n}.png")
        write_image(d / f"{n}.png", np.dstack([xx / 2, yy, 0.5 + 0.2 * np.sin(8 * xx) * yy]))
        (d / f"{n}.csv").write_text("name,x,y,z\n" + "\n".join(
            f"{m},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}" for m, p in zip(LANDMARK_NAMES, L + shift)))
        for args in (("clean", d / f"{n}.ply", "-o", d / f"c/{n}.ply", "--smooth-steps", "0"),
                     ("annotate-import", d / f"{n}.csv", "--mesh", d / f"c/{n}.ply",
                      "-o", d / f"c/{n}.json"),
                     ("register", d / "c/t.ply", d / "c/t.json", d / f"c/{n}.ply",
                      d / f"c/{n}.json", "-o", d / f"full/{n}.ply")):
            res = run_in_process(*args, "-q")
            assert res.returncode == 0, res.stderr
    for args in (("prune", d / "full/t.ply", d / "full/s.ply", "--template", d / "c/t.ply",
                  "--template-landmarks", d / "c/t.json", "-o", d / "template/template.ply"),
                 ("crop", d / "full/s.ply", "--template", d / "template/template.ply",
                  "-o", d / "s_reg.ply")):
        res = run_in_process(*args, "-q")
        assert res.returncode == 0, res.stderr
    return d


def texwarp(d, template, out, *extra):
    """Run texwarp of the shifted scan into `out` with `template`; returns (RGBA, message)."""
    res = run_in_process("texwarp", d / "c/s.ply", d / "c/s.json", "--template", template,
                  "--registered", d / "s_reg.ply", "-o", out, *extra)
    assert res.returncode == 0, res.stderr
    return read_image(out, 4096), res.stderr


def copy_template(d, folder):
    """The pruned template (PLY and image) copied into `folder`, without its cache."""
    folder.mkdir(exist_ok=True)
    for suffix in (".ply", ".png"):
        shutil.copy(d / "template" / f"template{suffix}", folder)
    return folder / "template.ply"


def test_prune_keeps_the_texture_space_and_texwarp_uses_it_with_the_same_result(built, tmp_path):
    d = built
    template = d / "template" / "template.ply"
    tmesh = read_mesh(template)
    key = texels_key(template.read_bytes(), SIZE)
    kept = read_texels(texels_path(template), key, SIZE, len(tmesh.faces))
    assert kept is not None
    for a, b in zip(kept, template_texels(tmesh.vertices, tmesh.faces, tmesh.uv, *SIZE)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    with_cache, msg = texwarp(d, template, tmp_path / "a.exr")
    assert "texture space from template.texels.npz" in msg
    without, msg = texwarp(d, copy_template(d, tmp_path / "bare"), tmp_path / "b.exr")
    assert "texture space computed" in msg
    assert with_cache[:, :, 3].sum() > 0.5 * with_cache[:, :, 3].size
    assert np.array_equal(with_cache.view(np.uint32), without.view(np.uint32))


def test_texwarp_takes_the_texture_space_from_a_valid_cache(built, tmp_path):
    """A cache with the template's key is used as it is: one that leaves out the left half of
    the texels leaves them out of the warped texture."""
    d = built
    template = copy_template(d, tmp_path / "t")
    tmesh = read_mesh(template)
    mask, tri, bary = template_texels(tmesh.vertices, tmesh.faces, tmesh.uv, *SIZE)
    keep = np.zeros_like(mask)
    keep[:, SIZE[0] // 2:] = mask[:, SIZE[0] // 2:]
    sel = keep[mask]
    texels_path(template).write_bytes(texels_bytes(texels_key(template.read_bytes(), SIZE),
                                                   keep, tri[sel], bary[sel]))
    half, msg = texwarp(d, template, tmp_path / "a.exr")
    assert "from template.texels.npz" in msg
    full, _ = texwarp(d, d / "template" / "template.ply", tmp_path / "b.exr")
    assert (full[:, : SIZE[0] // 2, 3] > 0).any() and not half[:, : SIZE[0] // 2].any()
    assert np.array_equal(half[:, SIZE[0] // 2:], full[:, SIZE[0] // 2:])


def test_a_changed_template_another_template_or_size_recomputes_it(built, tmp_path):
    d = built
    cache = texels_path(d / "template" / "template.ply")
    # the template changed since prune (its texture coordinates shrunk): the old cache is stale
    changed = copy_template(d, tmp_path / "changed")
    m = read_mesh(changed)
    write_ply(changed, Mesh(m.vertices, m.faces, 0.5 + 0.8 * (m.uv - 0.5), props=m.props),
              texture_name="template.png")
    shutil.copy(cache, texels_path(changed))
    fresh = copy_template(d, tmp_path / "fresh")
    shutil.copy(changed, fresh)
    got, msg = texwarp(d, changed, tmp_path / "a.exr")
    assert "texture space computed" in msg
    want, _ = texwarp(d, fresh, tmp_path / "b.exr")
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    # another template (the same texture coordinates, another shape) with this one's cache
    other = copy_template(d, tmp_path / "other")
    m = read_mesh(other)
    write_ply(other, Mesh(m.vertices[:, [0, 2, 1]], m.faces, m.uv, props=m.props),
              texture_name="template.png")
    shutil.copy(cache, texels_path(other))
    assert "texture space computed" in texwarp(d, other, tmp_path / "c.exr")[1]
    # another size
    assert "texture space computed" in texwarp(d, d / "template" / "template.ply",
                                               tmp_path / "d.exr", "--size", "48x32")[1]


def test_a_file_that_is_not_a_texture_space_is_never_trusted(built, tmp_path):
    """Garbage, a bare .npy, wrong shapes or types, triangles out of range and pickles (which
    would run code when loaded) are all read as no cache."""
    template = d_template = built / "template" / "template.ply"
    n_faces = len(read_mesh(d_template).faces)
    key = texels_key(template.read_bytes(), SIZE)
    mask, tri, bary = read_texels(texels_path(template), key, SIZE, n_faces)
    path = tmp_path / "x.texels.npz"
    ran = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(ran), "w"))

    def npz(**arrays):
        with open(path, "wb") as f:
            np.savez(f, **arrays)
        return path

    def huge():  # a header claiming 10¹² texels, with a few bytes of data
        import io
        import zipfile

        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "|b1", "fortran_order": False,
                                                      "shape": (10 ** 6, 10 ** 6)})
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("key.npy", _npy(np.array(key)))
            z.writestr("mask.npy", header.getvalue() + b"\x01" * 64)
            z.writestr("triangle.npy", _npy(tri.astype(np.int32)))
            z.writestr("barycentric.npy", _npy(bary))
        return path

    cases = {
        "a huge header": huge,
        "garbage": lambda: (path.write_bytes(b"PK\x03\x04 not a zip"), path)[1],
        "npy": lambda: (np.save(path, mask), path)[1],
        "pickle": lambda: (path.write_bytes(pickle.dumps({"key": key, "mask": Payload()})),
                           path)[1],
        "object array": lambda: npz(key=np.array(key), mask=np.array([Payload()], object),
                                    triangle=tri.astype(np.int32), barycentric=bary),
        "wrong mask shape": lambda: npz(key=np.array(key), mask=mask.T,
                                        triangle=tri.astype(np.int32), barycentric=bary),
        "float triangles": lambda: npz(key=np.array(key), mask=mask, triangle=tri * 1.0,
                                       barycentric=bary),
        "triangle out of range": lambda: npz(key=np.array(key), mask=mask,
                                             triangle=np.full(len(tri), n_faces, np.int32),
                                             barycentric=bary),
        "short barycentric": lambda: npz(key=np.array(key), mask=mask,
                                         triangle=tri.astype(np.int32), barycentric=bary[:-1]),
        "an extra array": lambda: npz(key=np.array(key), mask=mask, triangle=tri.astype(np.int32),
                                      barycentric=bary, more=bary),
    }
    for what, write in cases.items():
        assert read_texels(write(), key, SIZE, n_faces) is None, what
        assert not ran.exists(), what
    # the same arrays, well formed, are read (the checks above are not all that is read)
    assert read_texels(npz(key=np.array(key), mask=mask, triangle=tri.astype(np.int32),
                           barycentric=bary), key, SIZE, n_faces) is not None


def _npy(a):
    import io

    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def test_the_texture_space_file_has_the_same_bytes_for_the_same_template(built):
    """So that prune, run again with the same template, leaves it as it is (make)."""
    template = built / "template" / "template.ply"
    m = read_mesh(template)
    key = texels_key(template.read_bytes(), SIZE)
    arrays = template_texels(m.vertices, m.faces, m.uv, *SIZE)
    assert texels_bytes(key, *arrays) == texels_path(template).read_bytes()
