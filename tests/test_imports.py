"""Every make step is a process of its own, so what a stage imports is paid once per scan: the
command line and each per-scan stage import only the heavy libraries they use (issue 10,
throughput). On a small textured patch, one process per command."""

import subprocess
import sys

import numpy as np
import pytest

from facecli.formats.images import write_image
from facecli.formats.landmarks import LANDMARK_NAMES
from facecli.formats.mesh import Mesh, read_mesh, write_ply

from conftest import curved_patch, patch_landmarks, run_cli

HEAVY = ("numpy", "scipy", "scipy.sparse.csgraph", "scipy.sparse.linalg", "scipy.optimize",
         "scipy.ndimage", "igl", "pymeshlab", "OpenImageIO", "matplotlib", "moderngl", "h5py",
         "dask", "numpy.f2py", "numpy.testing", "scipy.spatial", "scipy.spatial._ckdtree",
         "facecli.stages.segment")
# the command line's modules: each command's module is imported only when it runs
COMMAND_MODULES = tuple(f"facecli.cli.{m}" for m in ("pipeline", "use", "render", "view", "evaluate",
                                                        "export", "build", "auto",
                                                        "complete"))
# run facecli with argv, then print which of HEAVY and COMMAND_MODULES the process had imported
# (a per-scan stage's process ends in facecli._process.exit_now: the probe stays to look)
PROBE = ("import sys\nsys.argv = ['facecli'] + sys.argv[1:]\nimport facecli._process as p\n"
         "def stay(code):\n    raise SystemExit(code)\np.exit_now = stay\nfrom facecli.__main__ import run\n"
         "try:\n    run()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
         f"print('imported:', *(m for m in {HEAVY + COMMAND_MODULES!r} if m in sys.modules))\n")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A textured patch and a shifted copy, cleaned, landmarked, registered, pruned, cropped."""
    d = tmp_path_factory.mktemp("imports")
    V, F, uv = curved_patch()
    yy, xx = np.mgrid[0:64, 0:128] / 64.0
    L = patch_landmarks(V, uv)
    for n, shift in (("scan", 0.0), ("shifted", np.array([4.0, -2.0, 1.0]))):
        write_ply(d / f"{n}.ply", Mesh(V + shift, F, uv), texture_name=f"{n}.png")
        write_image(d / f"{n}.png", np.dstack([xx / 2, yy, 0.5 + 0.2 * np.sin(8 * xx) * yy]))
        (d / f"{n}.csv").write_text("name,x,y,z\n" + "\n".join(
            f"{m},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}" for m, p in zip(LANDMARK_NAMES, L + shift)) + "\n")
    # a scan with texture coordinates missing (clean fills them over the mesh)
    gappy = uv.copy()
    gappy[::7] = np.nan
    write_ply(d / "gappy.ply", Mesh(V, F, gappy), texture_name="scan.png")
    steps = []
    for n in ("scan", "shifted"):
        steps += [("clean", d / f"{n}.ply", "-o", d / f"clean/{n}.ply", "--smooth-steps", "0"),
                  ("annotate-import", d / f"{n}.csv", "--mesh", d / f"clean/{n}.ply",
                   "-o", d / f"lm/{n}.json"),
                  ("register", d / "clean/scan.ply", d / "lm/scan.json", d / f"clean/{n}.ply",
                   d / f"lm/{n}.json", "-o", d / f"full/{n}.ply", "--refine", "2")]
    steps += [("prune", d / "full/scan.ply", d / "full/shifted.ply", "--template",
               d / "clean/scan.ply", "--template-landmarks", d / "lm/scan.json",
               "-o", d / "template/template.ply"),
              ("crop", d / "full/shifted.ply", "--template", d / "template/template.ply",
               "-o", d / "registered/shifted.ply")]
    for args in steps:
        res = run_cli(*args, "-q")
        assert res.returncode == 0, (args[0], res.stderr)
    cleaned = read_mesh(d / "clean/shifted.ply", no_texture=True)
    write_ply(d / "segments/shifted.ply", Mesh(cleaned.vertices, cleaned.faces,
                                               props={"label": np.zeros(len(cleaned.vertices), np.uint8)}))
    return d


def imported(*args):
    """The HEAVY and COMMAND_MODULES modules a `facecli ARGS` process imports."""
    res = subprocess.run([sys.executable, "-c", PROBE, *map(str, args)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return set(res.stdout.rsplit("imported:", 1)[1].split())


GRAPHICS = {"matplotlib", "moderngl"}
# scipy's array-API shim for numpy imports these when it copies numpy's namespace, unless
# facecli._imports.quiet_numpy_shim runs first (0.1 s of every stage that imports scipy or igl)
SHIM = {"numpy.f2py", "numpy.testing"}
# and the other commands' modules (a per-scan stage's is pipeline.py, the figure's render.py)
OTHERS = set(COMMAND_MODULES) - {"facecli.cli.pipeline"}
NEVER = SHIM | OTHERS | {"h5py", "dask"}  # in no per-scan stage
STAGES = {  # command: what its process must not import
    # scipy.sparse (and libigl, which imports it) cost 0.1-0.2 s: clean's components and
    # texture coordinate fill, and annotate-import's nine closest points, are found without it
    "clean": NEVER | GRAPHICS | {"scipy", "igl", "facecli.stages.segment"},
    "annotate-import": NEVER | GRAPHICS | {"scipy", "igl", "pymeshlab", "OpenImageIO",
                                           "facecli.stages.segment"},
    # the k-d tree of the refinement's backward pulls, without the scipy.spatial package (0.1 s:
    # facecli._imports.kdtree_class); its segment read without the segmentation's own module
    # (stages.cut, 0.13 s)
    "register": NEVER | GRAPHICS | {"pymeshlab", "OpenImageIO", "scipy.optimize", "scipy.ndimage",
                                    "scipy.sparse.csgraph", "scipy.spatial",
                                    "facecli.stages.segment"},
    "crop": NEVER | GRAPHICS | {"scipy", "igl", "pymeshlab", "OpenImageIO"},
    "texwarp": NEVER | GRAPHICS | {"pymeshlab", "scipy.optimize", "scipy.ndimage",
                                   "scipy.sparse.csgraph"},
    # the registration figure: offscreen OpenGL for the faces, Pillow for the rest (matplotlib
    # alone was 0.4 s of its import time)
    "render registration": (NEVER - {"facecli.cli.render"}) | {
        "matplotlib", "pymeshlab", "scipy.optimize", "scipy.ndimage", "scipy.sparse.csgraph",
        "scipy.sparse.linalg"},
}


def test_the_command_line_and_its_help_import_no_heavy_library():
    for args in (("--help",), ("register", "--help"), ("texwarp", "--help")):
        assert imported(*args) - set(COMMAND_MODULES) == set(), args
    # a command imports its own module only (`--help` lists them all, so imports them all)
    assert imported("texwarp", "--help") == {"facecli.cli.pipeline"}


@pytest.mark.parametrize("command", list(STAGES))
def test_each_per_scan_stage_imports_only_what_it_uses(files, tmp_path, command, request):
    d = files
    if command.startswith("render"):
        request.getfixturevalue("gl")  # skips without offscreen OpenGL
    args = {
        "clean": (d / "gappy.ply", "-o", tmp_path / "c.ply", "--smooth-steps", "1"),
        "annotate-import": (d / "scan.csv", "--mesh", d / "clean/scan.ply", "-o", tmp_path / "l.json"),
        "register": (d / "clean/scan.ply", d / "lm/scan.json", d / "clean/shifted.ply",
                     d / "lm/shifted.json", "--segment", d / "segments/shifted.ply",
                     "-o", tmp_path / "r.ply", "--refine", "2"),
        "crop": (d / "full/shifted.ply", "--template", d / "template/template.ply",
                 "-o", tmp_path / "c.ply"),
        "texwarp": (d / "clean/shifted.ply", d / "lm/shifted.json", "--template",
                    d / "template/template.ply", "--registered", d / "registered/shifted.ply",
                    "-o", tmp_path / "t.exr"),
        "render registration": (d / "registered/shifted.ply", d / "clean/shifted.ply",
                                "--landmarks", d / "lm/shifted.json", "--template-landmarks",
                                d / "template/template.json", "-o", tmp_path / "r.png"),
    }[command]
    got = imported(*command.split(), *args, "-q")
    assert "numpy" in got  # the probe sees the stage's imports
    if command == "register":
        assert "scipy.spatial._ckdtree" in got  # the probe sees the backward pulls' k-d tree
    assert not got & STAGES[command], sorted(got & STAGES[command])


SHIM_PROBE = """import sys
{setup}
import numpy
import scipy._lib.array_api_compat.numpy as c
names = sorted(n for n in dir(numpy) if not n.startswith("_"))
same = {{n: hasattr(c, n) and getattr(c, n) is getattr(numpy, n) for n in names}}
print(repr(sorted(n for n, v in same.items() if v)))
"""


def test_the_quiet_numpy_shim_is_the_same_namespace():
    """With quiet_numpy_shim, scipy's numpy shim gives every numpy name it gave without (the
    submodules it did not import on first use), and does not import numpy.f2py or numpy.testing
    while it copies."""
    def run(setup):
        res = subprocess.run([sys.executable, "-c", SHIM_PROBE.format(setup=setup)],
                             capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        return res.stdout
    plain = run("")
    quiet = run("from facecli._imports import quiet_numpy_shim\nquiet_numpy_shim()")
    assert quiet == plain
    assert "'testing'" in quiet and "'f2py'" in quiet
    res = subprocess.run([sys.executable, "-c", "from facecli._imports import quiet_numpy_shim\n"
                          "quiet_numpy_shim()\nimport sys, scipy.sparse\n"
                          "print(*sorted(m for m in ('numpy.f2py', 'numpy.testing') if m in sys.modules))"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == []


def test_the_kdtree_class_without_the_spatial_package_is_scipys():
    """kdtree_class loads the compiled k-d tree alone; a later `import scipy.spatial` gives the
    same class, and it finds what scipy.spatial's does."""
    code = ("import sys\nfrom facecli._imports import kdtree_class\nK = kdtree_class()\n"
            "alone = 'scipy.spatial' not in sys.modules\nimport numpy as np, scipy.spatial\n"
            "P = np.random.default_rng(0).random((500, 3))\n"
            "print(alone, K is scipy.spatial.cKDTree, (K(P).query(P[::7] + 0.01)[1] == "
            "scipy.spatial.KDTree(P).query(P[::7] + 0.01)[1]).all())")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["True", "True", "True"]
