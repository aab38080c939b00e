"""Tests of the scan simulator (facecli.synthetic.scans), on small fast cases, and of the test
bench's boundary: the pipeline never imports facecli.synthetic."""

import ast
import json

import igl
import numpy as np
import pytest

from facecli.formats.images import read_image
from facecli.formats.landmarks import LANDMARK_NAMES, read_landmarks
from facecli.formats.mesh import read_mesh
from facecli.geometry.closest import interpolate
from facecli.synthetic.scans import BACKGROUND, simulate_dataset

from conftest import ROOT, run_cli

SMALL = {"n_vertices": 4000, "tex_size": (200, 100)}
# key: (dtype kind + itemsize, shape with None = scan-dependent), as in the simpop sidecars
GT_LAYOUT = {"R": ("f8", (3, 3)), "t": ("f8", (3,)), "source_id": ("U", ()),
             "gt_vertices_posed": ("f8", (None, 3)), "src_triangles": ("i4", (None, 3)),
             "src_uv": ("f4", (None, 2)), "src_tri_uv": ("i4", (None, 3)),
             "scan_src_tri": ("i4", (None,)), "scan_src_bary": ("f4", (None, 3)),
             "landmark_src_vertex": ("i4", (9,)), "landmark_names": ("U", (9,)),
             "landmarks_gt_posed": ("f8", (9, 3)), "landmarks_manual_posed": ("f8", (9, 3)),
             "missing_uv": ("b1", (None,)), "canon_R": ("f8", (3, 3)), "canon_t": ("f8", (3,)),
             "id_weights": ("f8", (None,)), "cyl_axis_xz": ("f8", (2,)),
             "cyl_theta_range": ("f8", (2,)), "cyl_height_range": ("f8", (2,)),
             "colour_gain": ("f8", (3,)), "colour_offset": ("f8", (3,)), "blur_px": ("f8", ()),
             "noise_sigma_mm": ("f8", ()), "meta_json": ("U", ())}


def _gt(out, name):
    with np.load(out / "gt" / f"{name}_gt.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _dtype(a):
    return a.dtype.kind if a.dtype.kind == "U" else f"{a.dtype.kind}{a.dtype.itemsize}"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    return out, simulate_dataset(out, n_scans=10, seed=7, prefix="sim", template_index=2, **SMALL)


def test_dataset_has_every_file_and_the_simpop_sidecar_layout(dataset):
    out, names = dataset
    assert names == [f"sim{i:02d}" for i in range(1, 11)]
    assert (out / "template.txt").read_text().strip() == "sim03"
    assert "facecli simulate" in (out / "README.md").read_text()
    for name in names[:3]:
        mesh = read_mesh(out / "scans" / f"{name}.ply")
        assert mesh.texture.name == f"{name}.png"
        assert abs(len(mesh.vertices) - 4000) <= 0.07 * 4000
        assert read_image(mesh.texture).shape == (100, 200, 3)
        assert read_image(out / "gt" / f"{name}_gt_texture.png").shape == (512, 512, 3)
        assert len(read_landmarks(out / "landmarks" / f"{name}.pp")) == 9
        gt = _gt(out, name)
        assert set(gt) == set(GT_LAYOUT)
        for key, (dtype, shape) in GT_LAYOUT.items():
            assert _dtype(gt[key]) == dtype, key
            assert len(gt[key].shape) == len(shape), key
            assert all(s is None or s == d for s, d in zip(shape, gt[key].shape)), key
        assert len(gt["scan_src_tri"]) == len(mesh.vertices)
        assert list(gt["landmark_names"]) == list(LANDMARK_NAMES)
        assert json.loads(str(gt["meta_json"]))["name"] == name


def test_same_seed_writes_identical_files_another_seed_differs(tmp_path):
    a = simulate_dataset(tmp_path / "a", n_scans=2, seed=3, **SMALL)
    simulate_dataset(tmp_path / "b", n_scans=2, seed=3, **SMALL)
    simulate_dataset(tmp_path / "c", n_scans=2, seed=4, **SMALL)
    for name in a:
        for rel in (f"scans/{name}.ply", f"landmarks/{name}.pp", f"gt/{name}_gt.npz"):
            assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
            assert (tmp_path / "a" / rel).read_bytes() != (tmp_path / "c" / rel).read_bytes(), rel
        for rel in (f"scans/{name}.png", f"gt/{name}_gt_texture.png"):
            assert np.array_equal(read_image(tmp_path / "a" / rel),
                                  read_image(tmp_path / "b" / rel)), rel
    assert (tmp_path / "a/README.md").read_bytes() == (tmp_path / "b/README.md").read_bytes()


def test_ground_truth_matches_the_scans_and_their_landmarks(dataset):
    out, names = dataset
    lm_vertex = None
    for name in names:
        gt = _gt(out, name)
        mesh = read_mesh(out / "scans" / f"{name}.ply")
        R, t = gt["R"], gt["t"]
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        truth = interpolate(gt["gt_vertices_posed"], gt["src_triangles"].astype(np.int64),
                            gt["scan_src_tri"].astype(np.int64),
                            gt["scan_src_bary"].astype(np.float64))
        d = np.linalg.norm(mesh.vertices - truth, axis=1)
        sigma = float(gt["noise_sigma_mm"])
        assert d.max() < 6 * sigma
        assert 0.6 * sigma < d.mean() < 1.0 * sigma  # |N(0, sigma)| has mean 0.8 sigma
        lm_gt = gt["landmarks_gt_posed"]
        assert np.allclose(lm_gt, gt["gt_vertices_posed"][gt["landmark_src_vertex"]])
        manual = read_landmarks(out / "landmarks" / f"{name}.pp")
        assert np.linalg.norm(manual - lm_gt, axis=1).max() < 5.0
        assert np.allclose(manual, gt["landmarks_manual_posed"], atol=1e-5)
        # canonical frame: nose tip in front, observer-left eye at x < 0, chin at the bottom
        canon = (lm_gt - t) @ R
        k = {n: i for i, n in enumerate(LANDMARK_NAMES)}
        assert np.argmax(canon[:, 2]) == k["nose_tip"]
        assert canon[k["left_eye_left"], 0] < canon[k["left_eye_right"], 0] < 0
        assert 0 < canon[k["right_eye_left"], 0] < canon[k["right_eye_right"], 0]
        assert canon[k["mouth_left"], 0] < 0 < canon[k["mouth_right"], 0]
        assert np.argmin(canon[:, 1]) == k["chin"]
        # the same source vertex is the same anatomical landmark on every face
        lm_vertex = gt["landmark_src_vertex"] if lm_vertex is None else lm_vertex
        assert np.array_equal(gt["landmark_src_vertex"], lm_vertex)


def test_faces_have_adult_proportions_that_vary(dataset):
    out, names = dataset
    k = {n: i for i, n in enumerate(LANDMARK_NAMES)}
    measured = []
    for name in names:
        lm = _gt(out, name)["landmarks_gt_posed"]
        dist = lambda a, b, lm=lm: np.linalg.norm(lm[k[a]] - lm[k[b]])
        measured.append([dist("nose_bridge", "chin"), dist("left_eye_right", "right_eye_left"),
                         dist("mouth_left", "mouth_right")])
    measured = np.array(measured)
    for col, (lo, hi) in enumerate([(105, 135), (28, 38), (45, 60)]):
        assert lo <= measured[:, col].min() and measured[:, col].max() <= hi
        assert measured[:, col].std() > 1.0  # subjects differ


def test_missing_texture_coordinates_holes_and_skin_under_every_uv(dataset):
    out, names = dataset
    for name in names:
        gt = _gt(out, name)
        mesh = read_mesh(out / "scans" / f"{name}.ply")
        missing = np.isnan(mesh.uv).any(1)
        assert np.array_equal(missing, gt["missing_uv"])
        assert 0.04 <= missing.mean() <= 0.06
        uv = mesh.uv[~missing]
        assert uv.min() >= 0 and uv.max() <= 1
        assert len(igl.boundary_loop_all(mesh.faces)) > 1
        # the texture shows skin, not the background, where the vertices map
        img = read_image(mesh.texture)
        h, w = img.shape[:2]
        px = img[np.clip(((1 - uv[:, 1]) * h).astype(int), 0, h - 1),
                 np.clip((uv[:, 0] * w).astype(int), 0, w - 1)]
        assert (px.mean(1) > BACKGROUND + 0.1).mean() > 0.97


def test_coarse_scans_with_small_textures_are_simulated(tmp_path):
    """At 1 000 vertices the scanner grid is ~4.5 mm: a landmark may sit nearer the mesh border
    than the crop's margin by about one grid spacing, which the simulator once refused."""
    res = run_cli("simulate", tmp_path / "d", "--vertices", 1000, "--texture-size", "64x32")
    assert res.returncode == 0, res.stderr
    names = sorted(p.stem for p in (tmp_path / "d" / "scans").glob("*.ply"))
    assert names == [f"face{i:02d}" for i in range(1, 16)]
    for name in names:
        mesh = read_mesh(tmp_path / "d" / "scans" / f"{name}.ply")
        assert abs(len(mesh.vertices) - 1000) <= 0.07 * 1000
        assert read_image(mesh.texture).shape == (32, 64, 3)
        assert len(read_landmarks(tmp_path / "d" / "landmarks" / f"{name}.pp")) == 9
    assert run_cli("check-data", tmp_path / "d", "-q").returncode == 0


# ------------------------------------------------------------------- the test bench's boundary

PIPELINE = ("stages", "geometry", "formats")  # the packages that must not use the test bench


def _imported(path, package):
    """Every module name a Python file imports (relative imports resolved; `from a import b`
    yields both a and a.b)."""
    for node in ast.walk(ast.parse(path.read_bytes(), str(path))):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([node.module] if node.module else []))
            yield base
            yield from (f"{base}.{a.name}" for a in node.names)


def _synthetic_imports(root):
    """[(file, module)] of the imports of facecli.synthetic in root's pipeline packages."""
    found = []
    for sub in PIPELINE:
        for path in sorted((root / "facecli" / sub).rglob("*.py")):
            package = ".".join(path.relative_to(root).parent.parts)
            found += [(str(path.relative_to(root)), m) for m in _imported(path, package)
                      if m == "facecli.synthetic" or m.startswith("facecli.synthetic.")]
    return found


def test_stages_geometry_and_formats_never_import_the_test_bench():
    assert (ROOT / "facecli" / "synthetic" / "scans.py").is_file()
    assert _synthetic_imports(ROOT) == []


@pytest.mark.parametrize("where, line", [
    ("stages/clean.py", "from facecli.synthetic.groundtruth import load_gt"),
    ("geometry/tps.py", "import facecli.synthetic.scans as s"),
    ("formats/mesh.py", "from facecli import synthetic"),
    ("stages/clean.py", "from ..synthetic import groundtruth"),
    ("formats/sub/deep.py", "def f():\n    from ...synthetic.scans import simulate_dataset"),
])
def test_the_boundary_check_sees_every_form_of_import(tmp_path, where, line):
    for sub in PIPELINE:
        (tmp_path / "facecli" / sub).mkdir(parents=True)
    (tmp_path / "facecli" / where).parent.mkdir(exist_ok=True)
    (tmp_path / "facecli" / where).write_text(f"import numpy as np\n{line}\n")
    (tmp_path / "facecli" / "stages" / "align.py").write_text("from facecli.geometry import tps\n")
    assert sorted({f for f, _ in _synthetic_imports(tmp_path)}) == [f"facecli/{where}"]
