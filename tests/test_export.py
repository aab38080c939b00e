"""facecli export: statismo and Basel (BFM) HDF5 files read back with h5py alone, the way
scalismo and scalismo-faces read them, and the PLY/OBJ mode faces opened with trimesh and
pymeshlab; every face compared with what `facecli synth` writes."""

import json
import sys
import time

import numpy as np
import pytest

from conftest import one_line_error, rotation, run_cli, toy_face

K = 6  # faces in the small model


# ------------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A small textured model and a shape-only one, built by `facecli align` + `facecli pca`
    from six registered toy faces (1 200 points) and their 40×32 EXR textures (a corner of
    which no face covers, so the texture mask has an edge inside the image)."""
    from facecli.formats.images import write_image
    from facecli.formats.landmarks import LANDMARK_NAMES
    from facecli.formats.mesh import Mesh, write_ply

    d = tmp_path_factory.mktemp("export_small")
    (d / "registered").mkdir()
    (d / "textures").mkdir()
    V, F, uv, L, _ = toy_face(nx=30, ny=40)
    rng = np.random.default_rng(7)
    c = V.mean(0)
    fields = [np.exp(-((uv[:, 0] - a) ** 2 + (uv[:, 1] - b) ** 2) / 0.05)[:, None] * rng.normal(0, 4, 3)
              for a, b in ((0.5, 0.5), (0.2, 0.7), (0.8, 0.3), (0.5, 0.1))]
    H, W = 32, 40
    jj, ii = np.mgrid[0:H, 0:W]
    for i in range(K):
        shape = V + sum(rng.normal() * f for f in fields) + 0.02 * rng.normal() * (V - c)
        shape = (shape - c) @ rotation(*rng.normal(0, 3, 3)).T + c + rng.normal(0, 5, 3)
        valid = np.ones(len(V))
        valid[rng.choice(len(V), 5, replace=False)] = 0  # a few missing points
        write_ply(d / "registered" / f"face{i}.ply", Mesh(shape, F, uv, props={"valid": valid}))
        # colour patterns that a per-channel gain and offset (align's 1-D Procrustes) leave
        a = rng.normal(0, 0.06, (3, 3))
        rgba = np.zeros((H, W, 4), np.float32)
        for ch, base in enumerate((0.5, 0.3, 0.2)):
            rgba[..., ch] = (base + a[ch, 0] * ii / W + a[ch, 1] * jj / H
                             + a[ch, 2] * np.sin(ii / 5.0 + jj / 7.0))
        rgba[..., :3] = np.clip(rgba[..., :3], 0.01, 1)
        rgba[..., 3] = ~((ii < 8) & (jj < 6))
        write_image(d / "textures" / f"face{i}.exr", rgba)
    # the template's landmarks as prune writes them: on the vertices nearest toy_face's landmarks
    idx = [int(np.argmin(((V - p) ** 2).sum(1))) for p in L]
    tri = [int(np.flatnonzero((F == i).any(1))[0]) for i in idx]
    bary = (F[tri] == np.array(idx)[:, None]).astype(float)
    doc = {"names": list(LANDMARK_NAMES), "points": V[idx].tolist(), "triangle": tri,
           "barycentric": bary.tolist(), "uv": uv[idx].tolist(),
           "provenance": {"facecli": "test", "stages": {"prune": {}}, "inputs": {}}}
    (d / "template.json").write_text(json.dumps(doc))
    doc["provenance"]["stages"] = {"annotate-import": {}}
    (d / "scan_landmarks.json").write_text(json.dumps(doc))
    np.save(d / "landmark_vertices.npy", idx)
    regs = sorted((d / "registered").glob("*.ply"))
    for args, out in ((("--textures", d / "textures"), "model"), ((), "shape_only")):
        res = run_cli("align", *regs, *args, "-o", d / f"{out}_aligned.npz", "-q")
        assert res.returncode == 0, res.stderr
        res = run_cli("pca", d / f"{out}_aligned.npz", "-o", d / f"{out}.npz", "-q")
        assert res.returncode == 0, res.stderr
    return d


def export(model, out, *args):
    res = run_cli("export", model, "-o", out, *args)
    assert res.returncode == 0, res.stderr
    return out


_SYNTH = {}  # (model, args) -> vertices: each synth runs once per session


def synth_points(model, out, *args):
    """The vertices (n, 3) of `facecli synth MODEL --model shape ARGS` (written to out)."""
    from facecli.formats.mesh import read_mesh

    key = (str(model), args)
    if key not in _SYNTH:
        res = run_cli("synth", model, "-o", out, "--model", "shape", *args, "-q")
        assert res.returncode == 0, res.stderr
        _SYNTH[key] = read_mesh(out, no_texture=True).vertices
    return _SYNTH[key]


@pytest.fixture(scope="module")
def ply_faces(small, tmp_path_factory):
    """`export --format ply --modes 2 --sd 2` of the small textured model: the folder."""
    out = tmp_path_factory.mktemp("ply_faces")
    export(small / "model.npz", out / "face.ply", "--format", "ply", "--modes", "2", "--sd", "2")
    return out


# ------------------------------------------------------------ reading as scalismo reads

def strict(node, kind, ndim):
    """A dataset's values as scalismo's jhdf casts demand them: float32 or int32 only, of
    exactly `ndim` dimensions (0: a scalar, as readInt wants)."""
    want = {"f": np.float32, "i": np.int32}[kind]
    assert node.dtype == want, f"{node.name}: {node.dtype}, scalismo reads {np.dtype(want)}"
    assert node.ndim == ndim, f"{node.name}: shape {node.shape}"
    return node[()]


def text(node):
    """A scalar string dataset or attribute value (statismo: fixed length, NUL-terminated)."""
    import h5py

    value = node[()] if isinstance(node, h5py.Dataset) else node
    assert isinstance(value, bytes | np.bytes_), f"not a scalar string: {value!r}"
    return value.decode("utf-8")


def read_point_model(g):
    """What scalismo's StatismoIO.readStatismoPDM (and MoMoIO's readStatisticalModel3D) read
    from group g: points (N, 3), cells (M, 3), mean (3N,), basis (3N, k), variance (k,),
    noise variance; failing where scalismo's reader would."""
    rep = g["representer"]
    assert text(rep.attrs["datasetType"]) == "POLYGON_MESH"
    assert text(rep.attrs["name"])
    points = strict(rep["points"], "f", 2)
    assert points.shape[0] == 3
    cells = strict(rep["cells"], "i", 2)
    assert cells.shape[0] == 3
    mean = strict(g["model/mean"], "f", 1)
    basis = strict(g["model/pcaBasis"], "f", 2)
    variance = strict(g["model/pcaVariance"], "f", 1)
    noise = strict(g["model/noiseVariance"], "f", 1)
    assert noise.shape == (1,)
    assert basis.shape == (len(mean), len(variance))
    return (points.T.astype(np.float64), cells.T, mean.astype(np.float64),
            basis.astype(np.float64), variance.astype(np.float64), float(noise[0]))


def version(g):
    return (int(strict(g["version/majorVersion"], "i", 0)),
            int(strict(g["version/minorVersion"], "i", 0)))


def every_dataset(f):
    out = []
    f.visititems(lambda name, obj: out.append(obj) if hasattr(obj, "dtype") else None)
    return out


def check_numbers_and_strings(f):
    """Every number float32 or int32, every string a scalar (as statismo writes them)."""
    for ds in every_dataset(f):
        if ds.dtype.kind == "S":
            assert ds.shape == (), ds.name
        else:
            assert ds.dtype in (np.float32, np.int32), f"{ds.name}: {ds.dtype}"


def check_orthonormal(basis):
    assert np.abs(basis.T @ basis - np.eye(basis.shape[1])).max() < 1e-5


def check_modelinfo(g, model):
    """/modelinfo: build-time, scores (k, K) in s.d., modelBuilder-0 with every member a
    string; the provenance record is the model's."""
    from facecli.model import AppearanceModel

    m = AppearanceModel.load(model)
    info = g["modelinfo"]
    assert text(info["build-time"])
    scores = strict(info["scores"], "f", 2)
    assert scores.shape[1] == len(m.names)
    b = info["modelBuilder-0"]
    assert text(b["builderName"]) and text(b["buildTime"])
    assert [text(b["dataInfo"][f"URI_{i}"]) for i in range(len(m.names))] == [str(x) for x in m.names]
    params = {k: text(v) for k, v in b["parameters"].items()}
    assert json.loads(params["provenance"]) == json.loads(m.provenance)
    assert json.loads(params["pca-options"]) == json.loads(m.provenance)["stages"]["pca"]
    return scores


def check_shape_model(g, model, tmp):
    """The shape model of group g reconstructs the mean and mode 1 at +2 s.d. as `facecli
    synth --model shape` writes them, to 1e-3 mm; the reference mesh is the mean."""
    from facecli.model import AppearanceModel

    points, cells, mean, basis, variance, noise = read_point_model(g)
    m = AppearanceModel.load(model)
    assert np.array_equal(cells, m.faces)
    assert noise == 0.0
    check_orthonormal(basis)
    np.testing.assert_allclose(variance, m.shape.variance, rtol=1e-6)
    np.testing.assert_allclose(mean, points.ravel(), atol=1e-4)  # scalismo: mean - reference
    np.testing.assert_allclose(mean.reshape(-1, 3), synth_points(model, tmp / "mean.ply"),
                               atol=1e-3)
    face = mean + basis[:, 0] * 2 * np.sqrt(variance[0])
    np.testing.assert_allclose(face.reshape(-1, 3),
                               synth_points(model, tmp / "m1.ply", "--mode", "1", "--sd", "2"),
                               atol=1e-3)
    return basis


# ------------------------------------------------------------------------------ statismo

def test_statismo_file_reads_back_as_scalismo_reads_it_and_reconstructs_synth(small, tmp_path):
    import h5py

    model = small / "model.npz"
    with h5py.File(export(model, tmp_path / "face.h5", "--format", "statismo"), "r") as f:
        check_numbers_and_strings(f)
        assert version(f) == (0, 9)
        assert text(f["representer"].attrs["name"]) == "itkStandardMeshRepresenter"
        check_shape_model(f, model, tmp_path)
        scores = check_modelinfo(f, model)
        from facecli.model import AppearanceModel
        m = AppearanceModel.load(model)
        np.testing.assert_allclose(scores, (m.shape.params / m.shape.sd).T, rtol=1e-5, atol=1e-6)


def test_statismo_export_of_a_shape_only_model_and_byte_identical_repeats(small, tmp_path):
    import h5py

    model = small / "shape_only.npz"
    a = export(model, tmp_path / "a.h5")  # --format statismo is the default
    time.sleep(1.1)  # a time stamp in the file would differ
    b = export(model, tmp_path / "b.h5")
    assert a.read_bytes() == b.read_bytes()
    with h5py.File(a, "r") as f:
        assert version(f) == (0, 9)
        check_shape_model(f, model, tmp_path)


# ------------------------------------------------------------------------------------ BFM

def test_bfm_file_reads_back_as_scalismo_faces_reads_it(small, tmp_path):
    import h5py

    from facecli.geometry.raster import sample_bilinear
    from facecli.model import AppearanceModel
    from facecli.render import fill_outside_mask

    model = small / "model.npz"
    m = AppearanceModel.load(model)
    out = export(model, tmp_path / "face.h5", "--format", "bfm", "--landmarks", small / "template.json")
    with h5py.File(out, "r") as f:
        check_numbers_and_strings(f)
        assert version(f) == (0, 9)
        landmarks = json.loads(text(f["metadata/landmarks/json"]))  # scalismo's landmark JSON
        catalog = {k: (text(v["modelType"]), text(v["modelPath"])) for k, v in f["catalog"].items()}
        assert catalog == {"MorphableModel": ("CUSTOM_MODEL", "/"),
                           "MorphableModel.shape": ("POLYGON_MESH_MODEL", "/shape"),
                           "MorphableModel.color": ("POLYGON_MESH_DATA_MODEL", "/color")}
        for part, name in (("shape", "gravis::MeshShapeRepresenter"),
                           ("color", "gravis::MeshColorRepresenter")):
            assert version(f[part]) == (0, 9)  # MoMoIO reads each model's own version
            assert text(f[part]["representer"].attrs["name"]) == name
            check_modelinfo(f[part], model)
        assert text(f["color/representer/colorspace"]) == "RGB"
        check_shape_model(f["shape"], model, tmp_path)
        points, cells, mean, basis, variance, _ = read_point_model(f["color"])
        assert np.array_equal(points, read_point_model(f["shape"])[0])  # MoMo: one point set
        assert np.array_equal(cells, m.faces)
        check_orthonormal(basis)
        scores = strict(f["color/modelinfo/scores"], "f", 2)
    from facecli.formats.landmarks import LANDMARK_NAMES
    assert [lm["id"] for lm in landmarks] == list(LANDMARK_NAMES)
    mean_face = synth_points(model, tmp_path / "mean_face.ply")
    np.testing.assert_allclose([lm["coordinates"] for lm in landmarks],
                               mean_face[np.load(small / "landmark_vertices.npy")], atol=1e-4)

    # independently of the exporter: the colours of a texture vector t (3q,) are its texture
    # image, filled outside the mask as the renderer fills it, sampled bilinearly at the
    # vertices' texture coordinates (the fill is found on an image of texel numbers, so the
    # sampling runs in float64)
    q = int(m.texture_mask.sum())
    numbers = np.zeros(m.texture_mask.shape + (4,))
    numbers[m.texture_mask, 0], numbers[m.texture_mask, 3] = np.arange(q), 1
    nearest = np.rint(fill_outside_mask(numbers)[..., 0]).astype(int)  # (H, W) -> texel

    def vertex_colours(t):
        return sample_bilinear(t.reshape(3, q).T[nearest], m.uv)[0].ravel()

    np.testing.assert_allclose(mean, vertex_colours(m.texture.mean), atol=1e-6)
    # the colour model's covariance is that of the sampled texture modes
    B = np.stack([vertex_colours(m.texture.basis[:, j]) * s for j, s in enumerate(m.texture.sd)], 1)
    assert np.abs(B).max() > 1e-3  # the textures vary
    np.testing.assert_allclose((basis * variance) @ basis.T, B @ B.T,
                               atol=1e-5 * np.abs(B @ B.T).max())
    # a training face's colour scores give its vertex colours
    i = 2
    face = m.texture.instance(m.texture.params[i])[0]
    np.testing.assert_allclose(mean + basis @ (scores[:, i] * np.sqrt(variance)),
                               vertex_colours(face), atol=1e-4)


def test_vertex_sampling_is_the_filled_texture_sampled_bilinearly():
    from facecli.export import vertex_sampling
    from facecli.geometry.raster import sample_bilinear
    from facecli.render import fill_outside_mask

    rng = np.random.default_rng(3)
    H, W = 24, 36
    jj, ii = np.mgrid[0:H, 0:W]
    mask = (ii - 18) ** 2 / 15 ** 2 + (jj - 12) ** 2 / 10 ** 2 < 1
    uv = np.r_[rng.uniform(0, 1, (300, 2)), [[0, 0], [1, 1], [0.5, 0.5]]]  # edges and corners
    values = rng.uniform(0, 1, (int(mask.sum()), 3))
    S = vertex_sampling(uv, mask)
    assert S.shape == (len(uv), int(mask.sum()))
    np.testing.assert_allclose(np.asarray(S.sum(1)).ravel(), 1.0)
    image = np.zeros((H, W, 4))
    image[mask, :3], image[mask, 3] = values, 1
    np.testing.assert_allclose(S @ values, sample_bilinear(fill_outside_mask(image), uv)[0],
                               atol=1e-6)


# ------------------------------------------------------------------------------ PLY / OBJ

def test_ply_export_writes_synths_mode_faces_that_trimesh_opens_textured(small, ply_faces,
                                                                          tmp_path):
    import trimesh

    from facecli.formats.mesh import read_mesh
    from facecli.model import AppearanceModel

    model = small / "model.npz"
    m = AppearanceModel.load(model)
    res = run_cli("synth", model, "-o", tmp_path / "synth" / "face.ply", "--modes", "2",
                  "--sd", "2", "-q")
    assert res.returncode == 0, res.stderr
    res = run_cli("synth", model, "-o", tmp_path / "synth" / "face.ply", "-q")
    assert res.returncode == 0, res.stderr
    stems = ["face", "face_mode1_-2sd", "face_mode1_+2sd", "face_mode2_-2sd", "face_mode2_+2sd"]
    assert sorted(p.name for p in ply_faces.iterdir()) == sorted(
        f"{s}{e}" for s in stems for e in (".ply", ".obj", ".mtl", ".png"))
    for stem in stems:
        want = read_mesh(tmp_path / "synth" / f"{stem}.ply", no_texture=True).vertices
        for suffix in (".ply", ".obj"):
            t = trimesh.load(ply_faces / f"{stem}{suffix}", process=False)
            np.testing.assert_allclose(t.vertices, want, atol=1e-5)
            assert np.array_equal(t.faces, m.faces)
            np.testing.assert_allclose(t.visual.uv, m.uv, atol=1e-6)
            image = t.visual.material.image
            assert image is not None and image.size == m.texture_mask.shape[::-1]


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_exported_faces_open_in_meshlab_with_their_texture(ply_faces, suffix):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(ply_faces / f"face_mode1_+2sd{suffix}"))
    mesh = ms.current_mesh()
    assert mesh.vertex_number() == 1200 and mesh.face_number() > 2000
    assert list(mesh.textures()) == ["face_mode1_+2sd.png"]
    assert mesh.has_wedge_tex_coord() or mesh.has_vertex_tex_coord()


def test_exported_ply_carries_blenders_s_t_and_says_its_units(ply_faces):
    """Blender's PLY importer makes a UV layer from s/t only (not MeshLab's texture_u/texture_v,
    checked with bpy 5.0.1); both pairs, equal, and a `units mm` comment. Bugs caught: the s/t
    pair missing or different, or read back as two stray per-vertex props."""
    from facecli.formats.mesh import read_mesh

    path = ply_faces / "face_mode1_+2sd.ply"
    head = path.read_bytes().split(b"end_header")[0].decode()
    assert "comment units mm (millimetres)" in head
    names = [ln.split()[-1] for ln in head.splitlines() if ln.startswith("property double")]
    assert names[:7] == ["x", "y", "z", "texture_u", "texture_v", "s", "t"]
    m = read_mesh(path, no_texture=True)
    assert set(m.props) == set() and m.uv.shape == (1200, 2)
    body = np.frombuffer(path.read_bytes().split(b"end_header\n", 1)[1][:1200 * 56], "<f8")
    rows = body.reshape(1200, 7)
    assert np.array_equal(rows[:, 3:5], rows[:, 5:7]) and np.allclose(rows[:, 3:5], m.uv)


def test_export_units_m_writes_metres_and_says_so(small, ply_faces, tmp_path):
    """--units m: the same faces ÷ 1000 in the PLY and the OBJ, each saying `units m` (a face
    came into Blender 158 m tall); --units is for --format ply only."""
    import trimesh

    from facecli.formats.mesh import read_mesh

    export(small / "model.npz", tmp_path / "face.ply", "--format", "ply", "--modes", "1",
           "--sd", "2", "--units", "m")
    for suffix in (".ply", ".obj"):
        mm = trimesh.load(ply_faces / f"face_mode1_+2sd{suffix}", process=False).vertices
        m = trimesh.load(tmp_path / f"face_mode1_+2sd{suffix}", process=False).vertices
        np.testing.assert_allclose(m, mm / 1000, atol=2e-6)
        assert b"units m (metres)" in (tmp_path / f"face_mode1_+2sd{suffix}").read_bytes()[:4000]
    assert 0.05 < np.ptp(read_mesh(tmp_path / "face.ply", no_texture=True).vertices, 0).max() < 1
    res = run_cli("export", small / "model.npz", "-o", tmp_path / "s.h5", "--units", "m")
    assert res.returncode == 1 and "--format ply only" in one_line_error(res)


def test_ply_export_of_a_shape_only_model_has_no_texture(small, tmp_path):
    export(small / "shape_only.npz", tmp_path / "face.ply", "--format", "ply", "--modes", "1")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        f"{s}{e}" for s in ("face", "face_mode1_-3sd", "face_mode1_+3sd") for e in (".ply", ".obj"))


# -------------------------------------------------------------------------------- refusals

@pytest.mark.parametrize("args, model, out, exit_code, says", [
    (("--format", "bfm"), "shape_only.npz", "out.h5", 1, "has no texture model"),
    (("--format", "ply"), "model.npz", "out.h5", 1, "writes a .ply file"),
    (("--format", "statismo"), "model.npz", "out.H5", 1, "writes a .h5 file"),  # scalismo: .h5
    (("--format", "statismo", "--modes", "2"), "model.npz", "out.h5", 1, "--format ply only"),
    (("--format", "ply", "--model", "texture"), "shape_only.npz", "out.ply", 1, "has no texture"),
    (("--format", "bfm"), "registered/face0.ply", "out.h5", 3, "face0.ply"),
    (("--format", "bfm", "--landmarks", "scan_landmarks.json"), "model.npz", "out.h5", 4,
     "not the pruned template's landmarks"),
    (("--format", "statismo", "--landmarks", "template.json"), "model.npz", "out.h5", 1,
     "--format bfm only"),
])
def test_export_refuses_in_one_line_and_writes_nothing(small, tmp_path, args, model, out,
                                                       exit_code, says):
    args = [small / a if a.endswith(".json") else a for a in args]
    res = run_cli("export", small / model, "-o", tmp_path / out, *args)
    line = one_line_error(res)
    assert res.returncode == exit_code and says in line, line
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------- the sample_data model

def test_sample_model_exports_reconstruct_synth(sample_build, tmp_path):
    import h5py

    model = sample_build / "model.npz"
    with h5py.File(export(model, tmp_path / "s.h5", "--format", "statismo"), "r") as f:
        check_numbers_and_strings(f)
        assert version(f) == (0, 9)
        check_shape_model(f, model, tmp_path)
    template = model.parent / "template" / "template.json"
    out = export(model, tmp_path / "b.h5", "--format", "bfm", "--landmarks", template)
    with h5py.File(out, "r") as f:
        check_numbers_and_strings(f)
        check_shape_model(f["shape"], model, tmp_path)
        points, faces = read_point_model(f["color"])[:2]
        check_orthonormal(read_point_model(f["color"])[3])
        landmarks = json.loads(text(f["metadata/landmarks/json"]))
    # the template's landmarks, placed on the mean shape by their triangles and barycentrics
    lm = json.loads(template.read_text())
    on_mean = (points[faces[lm["triangle"]]] * np.array(lm["barycentric"])[:, :, None]).sum(1)
    assert [x["id"] for x in landmarks] == lm["names"]
    np.testing.assert_allclose([x["coordinates"] for x in landmarks], on_mean, atol=1e-4)


# ----------------------------------------------------------------- edited or broken models

def edited_model(small, tmp_path, name="model.npz", **changes):
    """A copy of the small model's archive with arrays changed: {key: function(array)}."""
    with np.load(small / name, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    for key, change in changes.items():
        arrays[key] = change(arrays[key].copy())
    path = tmp_path / "edited.npz"
    np.savez(path, **arrays)
    return path


def _zero_last(a):
    a[..., -1] = 0.0
    return a


@pytest.mark.parametrize("fmt", ["statismo", "bfm"])
def test_a_mode_of_zero_variance_exports_finite_scores(small, tmp_path, fmt):
    """Issue 25 §4.6: a mode whose training faces do not vary (variance 0, coefficients 0)
    has scores 0 in s.d., not 0/0 = NaN; every number of the file is finite."""
    import h5py

    path = edited_model(small, tmp_path, shape_variance=_zero_last, shape_params=_zero_last,
                        texture_variance=_zero_last, texture_params=_zero_last)
    out = export(path, tmp_path / "m.h5", "--format", fmt)
    with h5py.File(out) as f:
        for node in every_dataset(f):
            if node.dtype.kind == "f":
                assert np.isfinite(node[()]).all(), node.name
        scores = f["modelinfo/scores" if fmt == "statismo" else "shape/modelinfo/scores"][()]
    assert (scores[-1] == 0).all() and (scores[:-1] != 0).any()


@pytest.mark.parametrize("change, says", [
    ({"shape_variance": _zero_last}, "shape mode"),  # variance 0, coefficients not: inf
    ({"texture_variance": _zero_last}, "texture mode"),
    ({"shape_variance": lambda a: a * 0 + 1e-300}, "shape mode"),  # scores beyond float32
    ({"shape_variance": lambda a: a * 0 + 1e300}, "would hold numbers"),  # variance beyond float32
])
@pytest.mark.parametrize("fmt", ["statismo", "bfm"])
def test_an_export_that_would_hold_inf_or_nan_is_refused(small, tmp_path, change, says, fmt):
    """Issue 25 §4.6: coefficients that cannot be given in s.d., or numbers beyond float32,
    are refused in one line (exit 3), nothing written, where the file held inf or NaN."""
    if fmt == "statismo" and "texture_variance" in change:
        return  # the statismo file holds the shape model only
    path = edited_model(small, tmp_path, **change)
    (tmp_path / "out").mkdir()
    res = run_cli("export", path, "-o", tmp_path / "out" / "m.h5", "--format", fmt)
    line = one_line_error(res)
    assert res.returncode == 3 and "cannot be exported" in line and says in line, line
    assert list((tmp_path / "out").iterdir()) == []


BAD_PROVENANCE = {
    "not_json": "facecli 1.0, built on Tuesday",
    "bomb": "[" * 200_000 + "]" * 200_000,
    "deep": '{"stages": ' + '{"a": ' * 60 + "1" + "}" * 60 + ', "inputs": {}}',
    "a_list": '[{"stages": {}}]',
    "stages_not_object": '{"facecli": "1", "stages": [1, 2], "inputs": {}}',
    "too_long": '{"facecli": "' + "x" * (17 << 20) + '", "stages": {}, "inputs": {}}',
}


@pytest.mark.parametrize("kind", sorted(BAD_PROVENANCE))
@pytest.mark.parametrize("fmt", ["statismo", "ply"])  # bfm's modelinfo is statismo's
def test_a_damaged_provenance_is_left_out_not_an_internal_error(small, tmp_path, kind, fmt):
    """Issue 25 §4.7: a provenance record in model.npz that is not JSON, a JSON bomb, or not a
    record gave exit 70. A record is metadata: the export is written without it, and says so."""
    import h5py

    path = edited_model(small, tmp_path, provenance=lambda a: np.array(BAD_PROVENANCE[kind]))
    out = tmp_path / ("m.ply" if fmt == "ply" else "m.h5")
    res = run_cli("export", path, "-o", out, "--format", fmt)
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr[-2000:]
    if fmt != "ply":
        assert "its provenance record is not one facecli reads" in res.stderr
        with h5py.File(out) as f:
            g = f["modelinfo" if fmt == "statismo" else "shape/modelinfo"]
            assert "provenance" not in g["modelBuilder-0/parameters"]
    else:  # synth records the model's provenance in its faces too
        res = run_cli("synth", path, "-o", tmp_path / "s.ply", "-q")
        assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr[-2000:]


@pytest.mark.parametrize("fmt, out", [("statismo", "m.h5"), ("ply", "m.ply")])
def test_an_export_on_a_full_disk_says_no_space_left_in_one_line(small, tmp_path, fmt, out):
    """Like an image (issue 25 §4.17): h5py's message on a full disk ran over two lines and
    named the temporary file; a PLY's named no file. Every output says it in one line."""
    from conftest import in_a_full_folder

    full = tmp_path / "full"
    res = in_a_full_folder(full, 16, sys.executable, "-m", "facecli", "export",
                           small / "model.npz", "-o", full / out, "--format", fmt)
    line = one_line_error(res)
    assert res.returncode == 6 and line.endswith(": No space left on device"), line
    assert str(full) in line and ".tmp" not in line, line


def test_project_and_complete_with_a_mode_of_zero_variance(small, tmp_path):
    """The same kind of model (issue 25 §4.6) for the commands that divide by a mode's variance:
    project gives null (no s.d. to count in) where it wrote Infinity (not JSON), complete leaves
    the mode out (its coefficient is 0 for certain) where numpy warned of 1/0 on stderr."""
    from facecli.formats.mesh import read_mesh

    path = edited_model(small, tmp_path, shape_variance=_zero_last, shape_params=_zero_last)
    res = run_cli("project", path, small / "registered" / "face0.ply", "--json",
                  tmp_path / "p.json")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "p.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    assert doc["bs"][-1] is None and all(isinstance(v, float) for v in doc["bs"][:-1])
    assert np.isfinite(doc["mahalanobis"])
    res = run_cli("complete", path, small / "registered" / "face0.ply", "-o", tmp_path / "c.ply")
    assert res.returncode == 0 and "Warning" not in res.stderr, res.stderr  # numpy's 1/0
    done = read_mesh(tmp_path / "c.ply", no_texture=True)
    assert np.isfinite(done.vertices).all() and np.isfinite(done.props["sd"]).all()


@pytest.mark.parametrize("kind", ["not_json", "bomb"])
def test_pca_of_an_aligned_stack_with_a_damaged_provenance(small, tmp_path, kind):
    """pca reads aligned.npz's provenance into the model's (issue 25 §4.7's kind): a damaged
    one is left out, the model is built."""
    path = edited_model(small, tmp_path, name="model_aligned.npz",
                        provenance=lambda a: np.array(BAD_PROVENANCE[kind]))
    res = run_cli("pca", path, "-o", tmp_path / "m.npz", "-q")
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert (tmp_path / "m.npz").is_file()
