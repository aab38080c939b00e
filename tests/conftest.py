"""Shared fixtures: small synthetic meshes and faces for behaviour tests, the offscreen OpenGL
and Xvfb fixtures of the rendering and viewer tests, full pipeline builds for the accuracy
regressions (sample_data and a small dataset of the second population, `simulate --population
sfm`, always; ../shared/data/simpop_dev when it exists), and the `build`
marker: every test that runs make or a whole pipeline build (directly or through a fixture),
and the few measured slow ones listed here, are marked `build`, so that `make test-fast`
(`pytest -m "not build"`) leaves them out.

Under pytest-xdist (`make test` runs on both cores) the whole builds are made once per run, by
whichever worker asks first (`made_once`: a file lock in the folder the workers share), and the
tests of one module run on one worker (`xdist_group`), so that a module's fixtures are made once."""

import contextlib
import fcntl
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

# facecli's messages as a facecli user reads them (make test's environment has make's form;
# the builds the tests run through make or facecli build set their own: facecli/hints.py)
os.environ.pop("FACECLI_HINTS", None)

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
SIMPOP = SHARED / "simpop_dev"
MESHMONK = SHARED / "meshmonk_reference"
SAMPLE = ROOT / "sample_data"


def run_cli(*args, cwd=None, env=None):
    """Run `python -m facecli ARGS`; returns the CompletedProcess (text)."""
    return subprocess.run([sys.executable, "-m", "facecli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True)


def run_in_process(*args):
    """`facecli ARGS` in this process, as `facecli build`'s workers run a command
    (cli.runner.run_command: the same click command, error lines and exit codes): a
    CompletedProcess (text; stderr only). For families of bad inputs to one command, whose
    subprocesses would each pay the command's imports (formulaic, dask: a second): the first
    case of a family goes through run_cli, a real process, the others through this. Python
    warnings are added to stderr as a process would print them (its default filters), so that
    a stray warning still breaks a test's one-line message."""
    import warnings

    from facecli.cli.runner import run_command

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        for quiet in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
            warnings.simplefilter("ignore", quiet)
        res = run_command([str(a) for a in args])
    printed = "".join(warnings.formatwarning(w.message, w.category, w.filename, w.lineno)
                      for w in caught)
    return subprocess.CompletedProcess(res["args"], res["code"], "", res["stderr"] + printed)


def make(target, data, out, *extra, jobs=2):
    """Run the Makefile's `target` on dataset `data` into `out`; fail the test on error."""
    res = subprocess.run(["make", f"-j{jobs}", target, f"DATA={data}", f"OUT={out}", *extra],
                         cwd=ROOT, capture_output=True, text=True)
    if res.returncode != 0:
        pytest.fail(f"make {target} DATA={data} failed:\n{res.stderr[-3000:]}")
    return res


def curved_patch(nx=50, ny=40, hole=None, rng=None):
    """A cylinder-like patch (nx × ny vertices, ~2 mm spacing) with texture coordinates.

    Returns (V (n, 3), F (m, 3), uv (n, 2)); `hole` = (u, v, r) removes faces near (u, v).
    """
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    theta = (u - 0.5) * 2.0
    V = np.c_[80 * np.sin(theta).ravel(), (v.ravel() - 0.5) * 80, 80 * np.cos(theta).ravel() - 60]
    if rng is not None:
        V = V + rng.normal(0, 0.1, V.shape)
    i = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    uv = np.c_[u.ravel(), v.ravel()]
    if hole is not None:
        c0 = uv[F].mean(1)
        F = F[np.hypot(c0[:, 0] - hole[0], c0[:, 1] - hole[1]) > hole[2]]
    return V, F, uv


def cleaned_sample_scans(folder, names):
    """Clean sample_data scans `names` and import their landmarks into `folder` (through the
    CLI, as make does); returns [Mesh, landmark points (9, 3), Mesh, …] in that order."""
    from facecli.formats.landmarks import read_landmarks_json
    from facecli.formats.mesh import read_mesh

    out = []
    for name in names:
        for args in (("clean", SAMPLE / f"scans/{name}.ply", "-o", folder / f"{name}.ply"),
                     ("annotate-import", SAMPLE / f"landmarks/{name}.pp", "--mesh",
                      folder / f"{name}.ply", "-o", folder / f"{name}.json")):
            res = run_cli(*args, "-q")
            assert res.returncode == 0, res.stderr
        out += [read_mesh(folder / f"{name}.ply", no_texture=True),
                read_landmarks_json(folder / f"{name}.json")["points"]]
    return out


def in_a_full_folder(folder, kib, *command):
    """Run `command` with a tmpfs of `kib` KiB mounted on `folder`, in a private mount
    namespace (unshare: nothing to unmount, no root needed where user namespaces are allowed);
    skips the test where that cannot be made."""
    import shlex

    folder.mkdir(parents=True, exist_ok=True)
    if shutil.which("unshare") is None:
        pytest.skip("no unshare to mount a small file system")
    script = (f"mount -t tmpfs -o size={kib}k tmpfs {shlex.quote(str(folder))} || exit 99; "
              "exec " + " ".join(shlex.quote(str(c)) for c in command))
    res = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True)
    if res.returncode == 99 or "unshare:" in res.stderr:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()[:200]}")
    return res


def patch_landmarks(V, uv):
    """Nine well-spread landmark points on a curved_patch (the vertices nearest fixed uv)."""
    targets = np.array([[0.5, 0.1], [0.3, 0.3], [0.7, 0.3], [0.5, 0.5], [0.2, 0.7], [0.4, 0.7],
                        [0.5, 0.75], [0.6, 0.7], [0.8, 0.7]])
    idx = [int(np.argmin(((uv - t) ** 2).sum(1))) for t in targets]
    return V[idx]


@pytest.fixture
def patch_scan(tmp_path):
    """A small textured scan on disk: scan.ply (+ scan.png) and scan.csv landmarks."""
    from facecli.formats.images import write_image
    from facecli.formats.mesh import Mesh, write_ply

    V, F, uv = curved_patch()
    write_ply(tmp_path / "scan.ply", Mesh(V, F, uv), texture_name="scan.png")
    yy, xx = np.mgrid[0:64, 0:128] / 64.0
    write_image(tmp_path / "scan.png", np.dstack([xx / 2, yy, 0.5 + 0 * xx]))
    L = patch_landmarks(V, uv)
    (tmp_path / "scan.csv").write_text("\n".join(",".join(f"{c:.6f}" for c in p) for p in L) + "\n")
    return tmp_path


def shared_root(tmp_path_factory):
    """The temporary folder all pytest-xdist workers of this run share (the parent of each
    worker's basetemp), or the basetemp itself when pytest runs alone."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextlib.contextmanager
def file_lock(path):
    """Hold an exclusive lock on `path` (created when missing): other processes wait."""
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def made_once(tmp_path_factory, name, create):
    """shared_root/`name`, made by `create(folder)` once per test run: by the first worker that
    asks, the others waiting for it; a failure fails every test that asks (with its message)
    instead of repeating it."""
    root = shared_root(tmp_path_factory)
    folder, done, failed = root / name, root / f"{name}.done", root / f"{name}.failed"
    with file_lock(root / f"{name}.lock"):
        if failed.exists():
            pytest.fail(f"{name} failed in another test: {failed.read_text()}", pytrace=False)
        if not done.exists():
            try:
                folder.mkdir()
                create(folder)
            except BaseException as e:
                failed.write_text(f"{type(e).__name__}: {e}"[-3000:])
                raise
            done.touch()
    return folder


@pytest.fixture(scope="session")
def raw_busts(tmp_path_factory):
    """(folder, names) of four simulated scans, once per run (shared by the workers): the
    cropped, annotated template and three raw head-and-shoulders busts (`simulate --raw`, seed
    11). Read only: a test that writes beside them copies the folder first."""
    from facecli.synthetic.scans import simulate_dataset

    folder = made_once(tmp_path_factory, "raw_busts", lambda out: simulate_dataset(
        out, n_scans=4, seed=11, n_vertices=12000, tex_size=(200, 100), raw=True))
    return folder, sorted(p.stem for p in (folder / "scans").glob("*.ply"))


@pytest.fixture(scope="session")
def sample_build(tmp_path_factory):
    """`make all` on sample_data into a temporary OUT (once per run, shared by the workers)."""
    if not (SAMPLE / "scans").is_dir():
        pytest.skip("sample_data is missing")
    return made_once(tmp_path_factory, "sample_build", lambda out: make("all", SAMPLE, out))


@pytest.fixture(scope="session")
def simpop_build(tmp_path_factory):
    """The model of ../shared/data/simpop_dev (template simpop01) in a temporary OUT, by make
    (once per run, shared by the workers); no figures: not tested here."""
    if not (SIMPOP / "scans").is_dir():
        pytest.skip("../shared/data/simpop_dev is not here")
    return made_once(tmp_path_factory, "simpop_build",
                     lambda out: make(str(out / "model.npz"), SIMPOP, out, "TEMPLATE=simpop01"))


# the second development population's test dataset (facecli.synthetic.sfm): six Surrey Face
# Model faces, frontal range scans of about 12 000 points, template sfm01
SFM_DATA = {"n_scans": 6, "seed": 24, "n_vertices": 12000, "tex_size": (300, 300)}


@pytest.fixture(scope="session")
def sfm_data(tmp_path_factory):
    """The dataset folder of SFM_DATA, simulated once per run (shared by the workers). Read
    only."""
    from facecli.synthetic.sfm import simulate_dataset

    return made_once(tmp_path_factory, "sfm_data", lambda out: simulate_dataset(out, **SFM_DATA))


@pytest.fixture(scope="session")
def sfm_build(tmp_path_factory, sfm_data):
    """`make all` on sfm_data into a temporary OUT (once per run, shared by the workers): the
    second population built end to end, figures and evaluation.json included."""
    return made_once(tmp_path_factory, "sfm_build", lambda out: make("all", sfm_data, out))


# -------------------------------------------------------------- rendering and the viewer

@pytest.fixture(scope="session")
def gl():
    """Offscreen OpenGL (EGL on Mesa): the renderer's name; skips, naming the Debian packages,
    when there is none (`make venv` installs them through scripts/system-deps.sh; tests never
    install anything)."""
    from facecli import render as R

    try:
        return R.gl_info()
    except R.RenderError as e:
        pytest.skip(f"no offscreen OpenGL ({e}): install Debian's libegl1 libegl-mesa0 libgl1 "
                    "libgl1-mesa-dri (as root: sh scripts/system-deps.sh)")


@pytest.fixture(scope="session")
def display():
    """':N' of an Xvfb server for the session (it picks a free display number itself); skips,
    naming the Debian package, when Xvfb is not installed."""
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.skip("Xvfb is not installed: install Debian's xvfb and xauth (as root: sh "
                    "scripts/system-deps.sh) to run the viewer tests")
    r, w = os.pipe()
    proc = subprocess.Popen([exe, "-displayfd", str(w), "-screen", "0", "1280x1024x24",
                             "-nolisten", "tcp"], pass_fds=(w,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    os.close(w)
    with os.fdopen(r) as f:
        number = f.readline().strip()
    if not number:
        proc.kill()
        err = proc.stderr.read().decode(errors="replace").strip().splitlines()[-1:]
        pytest.fail(f"Xvfb did not start: {err}")
    yield f":{number}"
    proc.terminate()
    proc.wait(timeout=10)


def display_env(display):
    """os.environ pointing at `display` (an X server), without Wayland."""
    env = dict(os.environ, DISPLAY=display)
    env.pop("WAYLAND_DISPLAY", None)
    return env


def rotation(ax, ay, az):
    """(3, 3) rotation by angles (degrees) about x, then y, then z."""
    ax, ay, az = np.radians([ax, ay, az])
    Rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    Ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    Rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def toy_face(nx=48, ny=60, pose=(12, -15, 9), nose=25.0):
    """A face-like patch: a cylinder section (x right, y up, z out) with a nose bump, turned by
    `pose` (degrees) and shifted, so nothing may assume axes.

    Returns (V (n, 3) mm, F (m, 3), uv (n, 2), landmarks (9, 3), pose rotation (3, 3)).
    """
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    theta = (u - 0.5) * 1.8
    x, y = 75 * np.sin(theta), (v - 0.5) * 170
    z = 75 * np.cos(theta) - 75 + nose * np.exp(-(x ** 2 / 200 + (y - 5) ** 2 / 800))
    P = np.c_[x.ravel(), y.ravel(), z.ravel()]
    i = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    uv = np.c_[u.ravel(), v.ravel()]
    # chin, mouth l/r, nose tip, eyes, bridge (observer's left/right)
    targets = np.array([[0, -70], [-25, -40], [25, -40], [0, 5], [-50, 35], [-15, 35],
                        [0, 35], [15, 35], [50, 35]])
    idx = [int(np.argmin(((P[:, :2] - t) ** 2).sum(1))) for t in targets]
    Rp = rotation(*pose)
    V = P @ Rp.T + np.array([20.0, -40.0, 600.0])
    return V, F, uv, V[idx], Rp


def fake_model(textured=True, pose=(12, -15, 9)):
    """A tiny AppearanceModel: 2 shape modes (size, nose), and when `textured` a 2-mode texture
    model on a 48×64 mask with its corners cut off, and a combined model (its .save() writes a
    model.npz)."""
    V, F, uv, _, Rp = toy_face(pose=pose)
    c = V.mean(0)
    scale = (V - c) / np.linalg.norm(V - c)
    nose = np.zeros_like(V)
    du, dv = (uv[:, 0] - 0.5) * 130, (uv[:, 1] - 0.53) * 170
    nose[:, 2] = np.exp(-(du ** 2 / 200 + dv ** 2 / 800))
    nose = nose @ Rp.T
    nose /= np.linalg.norm(nose)
    from facecli.geometry.layout import to_paper_layout
    from facecli.model import AppearanceModel

    basis = to_paper_layout(np.stack([scale, nose]))
    q, r = np.linalg.qr(basis.T)
    model = {
        "shape_mean": to_paper_layout(V[None])[0], "shape_reference": to_paper_layout(V[None])[0],
        "shape_basis": q,
        "shape_variance": np.array([10000.0, 2500.0]),
        "shape_total_variance": np.array(13000.0),
        "shape_params": np.zeros((4, 2)), "faces": F, "uv": uv,
        "names": np.array(["a", "b", "c", "d"]),
    }
    if textured:
        H, W = 48, 64
        jj, ii = np.mgrid[0:H, 0:W]
        mask = ((ii - W / 2 + 0.5) / (W / 2)) ** 2 + ((jj - H / 2 + 0.5) / (H / 2)) ** 2 < 1.15
        qn = int(mask.sum())
        mean = np.r_[np.full(qn, 0.78), np.full(qn, 0.6), np.full(qn, 0.5)]
        left = (ii[mask] < W / 2).astype(float) - 0.5  # mode 1: red left, green right
        t1 = np.r_[left, -left, np.zeros(qn)]
        t2 = np.ones(3 * qn)                             # mode 2: brightness
        tb, _ = np.linalg.qr(np.stack([t1, t2], 1))
        model.update({
            "texture_mean": mean, "texture_reference": mean, "texture_basis": tb,
            "texture_variance": np.array([30.0, 5.0]),
            "texture_total_variance": np.array(36.0), "texture_params": np.zeros((4, 2)),
            "texture_mask": mask,
            "combined_basis": np.linalg.qr(np.random.default_rng(0).normal(size=(4, 3)))[0],
            "combined_variance": np.array([3.0, 1.0, 0.5]),
            "combined_total_variance": np.array(4.6), "combined_params": np.zeros((4, 3)),
            "shape_weight": np.array(0.1),
        })
    return AppearanceModel.from_arrays(model)


def covered(img, background=1.0, tol=0.03):
    """(H, W) bool: pixels that differ from the white background."""
    return (np.abs(img[:, :, :3] - background) > tol).any(2)


def one_line_error(res):
    lines = [x for x in res.stderr.splitlines() if x.strip()]
    assert res.returncode != 0
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    return lines[0]


# ------------------------------------------------------------------------- the build marker

BUILD_FIXTURES = frozenset({"sample_build", "simpop_build", "sfm_build"})
# functions that run make: (module, name) of conftest.make and tests/make_support's builders
MAKE_RUNNERS = frozenset({("conftest", "make"), ("make_support", "build"),
                          ("make_support", "reference_build"), ("make_support", "make_command")})


def _constants(code):
    """Every constant of `code` and of the functions, lambdas and tuples nested in it."""
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            yield from _constants(c)
        elif isinstance(c, (tuple, frozenset)):
            yield from c
        else:
            yield c


def _names(code):
    yield from code.co_names
    yield from code.co_freevars
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            yield from _names(c)


def _unwrap(func):
    func = getattr(func, "__func__", func)
    while hasattr(func, "__wrapped__"):
        func = func.__wrapped__
    return func


def runs_make(func):
    """Whether `func` (a test or a fixture function) runs make: it calls conftest.make or one of
    tests/make_support's builders, spells a "make" command line, or asks for a whole-build
    fixture by name (request.getfixturevalue("sample_build"))."""
    func = _unwrap(func)
    code = getattr(func, "__code__", None)
    if code is None:
        return False
    scope = dict(getattr(func, "__globals__", {}))
    for name, cell in zip(code.co_freevars, func.__closure__ or ()):
        try:
            scope[name] = cell.cell_contents
        except ValueError:  # an empty cell
            pass
    for name in _names(code):
        obj = scope.get(name)
        if (getattr(obj, "__module__", None), getattr(obj, "__name__", None)) in MAKE_RUNNERS:
            return True
    return any(isinstance(c, str) and (c == "make" or c in BUILD_FIXTURES) for c in _constants(code))


def needs_build(item):
    """Whether the collected test `item` runs make or a whole build, itself or through any
    fixture it uses (also a parametrized fixture whose parameter names a build fixture)."""
    if BUILD_FIXTURES & set(getattr(item, "fixturenames", ())):
        return True
    params = getattr(getattr(item, "callspec", None), "params", {})
    if any(isinstance(v, str) and v in BUILD_FIXTURES for v in params.values()):
        return True
    info = getattr(item, "_fixtureinfo", None)
    defs = {n: d[-1] for n, d in info.name2fixturedefs.items() if d} if info is not None else {}
    for name, d in defs.items():
        if runs_make(d.func):
            return True
        # request.getfixturevalue(f"{request.param}_build"): a parameter part of a build's name
        p = params.get(name)
        code = getattr(_unwrap(d.func), "__code__", None)
        if (isinstance(p, str) and p and code is not None and "getfixturevalue" in set(_names(code))
                and any(p in b for b in BUILD_FIXTURES)):
            return True
    return runs_make(getattr(item, "function", None))


# Tests measured slow (--durations on this 2-core machine: several seconds each) that are no
# builds, marked `build` too so that `make test-fast` stays the edit-run loop; `make test` runs
# them. Owners: put @pytest.mark.build on the test (or fixture's tests) and drop the line here.
SLOW_TESTS = frozenset({
    "test_autolandmark.py::test_rigid_start_recovers_the_pose_under_every_axis_rotation_and_mirror_lookalike",
    "test_simulate.py::test_coarse_scans_with_small_textures_are_simulated",
    "test_simulate.py::test_same_seed_writes_identical_files_another_seed_differs",
    "test_hostile_scans.py::test_rgba_texture_alpha_does_not_change_the_colours",
    "test_hostile_scans.py::test_ascii_ply_is_parsed_in_bulk_and_matches_binary",
    "test_hostile_scans.py::test_non_ascii_names_work_in_the_c_locale",
    "test_export.py::test_bfm_file_reads_back_as_scalismo_faces_reads_it",
    "test_figure_framing.py::test_render_figures_with_the_template_landmarks",
    "test_figure_framing.py::test_render_registration_reports_the_landmark_residuals",
    "test_figure_framing.py::test_registration_figure_lists_the_landmark_residuals",
    "test_landmark_files.py::test_slicer_files_with_default_labels_and_title_case_import",
    "test_scale.py::test_streamed_align_and_pca_give_the_in_memory_model_to_float32_precision",
    # measured 8-13 s each (make test-fast took 75 s idle with them)
    "test_scale.py::test_synth_reads_the_bases_by_runs_and_gives_the_faces_of_the_whole_model",
    "test_annotation_checks.py::test_left_right_swap_is_suggested_only_for_a_true_mirror_relabelling",
    "test_scale.py::test_pca_peak_memory_does_not_grow_with_the_number_of_faces",
    "test_evaluate_scale.py::test_memory_does_not_grow_with_the_number_of_examples",
    # measured 2-9 s each (make test-fast took 148 s of CPU with them, 78 s wall)
    "test_hostile_scans.py::test_a_tiny_texture_warps_to_its_colour",
    "test_simulate_raw.py::test_simulate_raw_from_the_command_line",
    "test_fit.py::test_bad_inputs_get_one_line_and_a_non_zero_exit",
    "test_figure_framing.py::test_render_mesh_draws_a_vertex_coloured_scan_in_its_own_colours",
})
# module -> fixtures whose setup takes several seconds: every test using one is slow
SLOW_FIXTURES = {"test_simulate.py": {"dataset"}, "test_simulate_sfm.py": {"dataset"},
                 "test_register_invariance.py": {"pair"},
                 "test_refine.py": {"pair"},
                 "test_export.py": {"small"},
                 # three raw busts simulated, cleaned and segmented: 19 s of setup, 5 s tests
                 "test_segment.py": {"busts"}, "test_simulate_raw.py": {"raw"}}


def is_slow(item):
    """Whether `item` is listed in SLOW_TESTS (any parametrization) or uses a SLOW_FIXTURES."""
    module = Path(str(item.fspath)).name
    name = getattr(item, "originalname", None) or item.name.split("[")[0]
    return (f"{module}::{name}" in SLOW_TESTS
            or bool(SLOW_FIXTURES.get(module, set()) & set(getattr(item, "fixturenames", ()))))


# ------------------------------------------------------------- both cores (pytest-xdist)

# `make test` runs pytest -n 2 --dist loadgroup --no-loadscope-reorder: each xdist_group runs on
# one worker, in the order of the collected tests. A test's group is its module (so that each
# module fixture is made once), but for the long tests named here, which use no module fixture:
# each is a group alone. Under xdist the groups of FIRST start first, in that order (the
# longest first, measured with --durations: what starts last should be short, so that both
# workers finish together); the rest follow in collection order.
SIMPOP_AUTO = "test_autolandmark.py::test_simpop_dev_with_five_annotated_scans_gets_landmarks_and_correspondence_right"
ALONE = frozenset({SIMPOP_AUTO})
FIRST = ("test_cluster", SIMPOP_AUTO, "test_model", "test_colour", "test_make_incremental")


def xdist_group(item):
    """The pytest-xdist group of a collected test: its own xdist_group mark's, else
    `module.py::name` for the ALONE tests, else the module's name without .py."""
    mark = item.get_closest_marker("xdist_group")
    if mark is not None:
        return str(mark.args[0] if mark.args else mark.kwargs.get("name", "default"))
    module = Path(str(item.fspath)).name
    name = f"{module}::{getattr(item, 'originalname', None) or item.name.split('[')[0]}"
    return name if name in ALONE else module.removesuffix(".py")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if (needs_build(item) or is_slow(item)) and not item.get_closest_marker("build"):
            item.add_marker(pytest.mark.build)
        if not item.get_closest_marker("xdist_group"):
            item.add_marker(pytest.mark.xdist_group(xdist_group(item)))
    if os.environ.get("PYTEST_XDIST_WORKER"):
        rank = {g: i for i, g in enumerate(FIRST)}
        items.sort(key=lambda item: rank.get(xdist_group(item), len(rank)))
