"""The stages through the command line, on small synthetic scans: outputs and user errors."""

import json

import numpy as np
import pytest

from facecli.formats.mesh import Mesh, read_mesh, write_ply

from conftest import MESHMONK, ROOT, curved_patch, patch_landmarks, run_cli


def assert_user_error(res, code, text, *absent):
    """One line on stderr with `text`, exit code `code`, no traceback, no output files."""
    assert res.returncode == code, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and text in lines[0] and "Traceback" not in res.stderr, res.stderr
    for p in absent:
        assert not p.exists(), p
        assert not list(p.parent.glob(f".{p.stem}.*")), "temporary file left behind"


def test_clean_writes_mesh_and_texture(patch_scan):
    out = patch_scan / "out" / "c.ply"
    res = run_cli("clean", patch_scan / "scan.ply", "-o", out)
    assert res.returncode == 0, res.stderr
    m = read_mesh(out)
    assert m.texture == (patch_scan / "out" / "c.png").resolve()
    assert np.isfinite(m.uv).all() and "boundary" in m.props
    assert "clean: scan.ply: 2000 vertices" in res.stderr
    assert run_cli("clean", patch_scan / "scan.ply", "-o", out, "-q").stderr == ""


def test_clean_fills_missing_texture_coordinates_linearly(tmp_path):
    V, F, uv = curved_patch()
    missing = np.hypot(uv[:, 0] - 0.5, uv[:, 1] - 0.5) < 0.1
    uv2 = uv.copy()
    uv2[missing] = np.nan
    write_ply(tmp_path / "s.ply", Mesh(V, F, uv2))
    assert run_cli("clean", tmp_path / "s.ply", "-o", tmp_path / "c.ply", "--smooth-steps", "0").returncode == 0
    m = read_mesh(tmp_path / "c.ply", no_texture=True)
    assert np.abs(m.uv[missing] - uv[missing]).max() < 1e-6  # uv is linear over this grid


def _distance_to_truth(data, cleaned):
    """(mean, p99) mm of the cleaned face02 of `data` from its true surface, over its face
    (a raw bust: the vertices whose true label is face)."""
    from scipy.spatial import cKDTree

    from facecli.geometry.closest import closest_points
    from facecli.synthetic.groundtruth import load_gt

    gt = load_gt(data / "gt" / "face02_gt.npz", required=())
    m = read_mesh(cleaned, no_texture=True)
    if "raw_true_posed" in gt:
        raw = read_mesh(data / "scans" / "face02.ply", no_texture=True)
        X, T = gt["raw_true_posed"], raw.faces
        keep = gt["raw_label"][cKDTree(raw.vertices).query(m.vertices)[1]] == 0
    else:
        X, T = gt["gt_vertices_posed"], gt["src_triangles"].astype(np.int64)
        keep = np.ones(len(m.vertices), bool)
    d = closest_points(X, T, m.vertices)[0][keep]
    return d.mean(), np.percentile(d, 99)


@pytest.mark.build  # 4-8 s: two cleans and their distances to the true surfaces
def test_clean_smooths_a_coarse_scan_less_so_that_its_features_stay(tmp_path):
    """Ten Taubin steps bring a 1 mm mesh from 0.21 to 0.08 mm off its true surface, but
    flatten a bust of 7 mm edges (sample_data/raw's face02: 0.22 → 0.36 mm, p99 0.72 → 1.77
    mm); clean takes round((10 mm / edge)²) of them there (2: 0.19 mm, p99 0.81) and says so.
    Catches: the steps not scaled by the mesh's edges, or scaled on the fine mesh too."""
    from conftest import SAMPLE

    for data, bound in ((SAMPLE / "raw", (0.26, 1.2)), (SAMPLE, (0.10, 0.35))):
        out = tmp_path / f"{data.name}.ply"
        res = run_cli("clean", data / "scans" / "face02.ply", "-o", out)
        assert res.returncode == 0, res.stderr
        mean, p99 = _distance_to_truth(data, out)
        assert mean <= bound[0] and p99 <= bound[1], (data, mean, p99)
        assert ("smoothed 2 of 10 steps, its edges 7.1 mm" in res.stderr) == (data != SAMPLE)


@pytest.mark.skipif(not MESHMONK.is_dir(), reason="meshmonk_reference not here")
def test_clean_copes_with_real_scanner_junk(tmp_path):
    res = run_cli("clean", MESHMONK / "DemoFace_10K.obj", "-o", tmp_path / "d.ply")
    assert res.returncode == 0, res.stderr
    assert "references no texture" in res.stderr
    V = read_mesh(tmp_path / "d.ply").vertices
    assert np.linalg.norm(V - [-234.0, -179.0, -16.0], axis=1).min() > 1.0  # the stray vertex
    assert len(V) > 9900


def test_annotate_import_snaps_landmarks_onto_the_surface(patch_scan):
    out = patch_scan / "lm.json"
    run_cli("clean", patch_scan / "scan.ply", "-o", patch_scan / "c.ply")
    res = run_cli("annotate-import", patch_scan / "scan.csv", "--mesh", patch_scan / "c.ply", "-o", out)
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    assert doc["names"][0] == "chin" and len(doc["points"]) == 9
    assert len(doc["triangle"]) == 9 and np.allclose(np.sum(doc["barycentric"], 1), 1)
    assert all(0 <= c <= 1 for uv in doc["uv"] for c in uv)


def test_annotate_import_names_far_landmarks(patch_scan):
    lines = (patch_scan / "scan.csv").read_text().splitlines()
    x, y, z = map(float, lines[3].split(","))
    lines[3] = f"{x},{y},{z + 25}"
    (patch_scan / "far.csv").write_text("\n".join(lines))
    out = patch_scan / "lm.json"
    res = run_cli("annotate-import", patch_scan / "far.csv", "--mesh", patch_scan / "scan.ply", "-o", out)
    assert_user_error(res, 4, "nose_tip (", out)


def test_register_onto_itself_is_the_identity_and_flags_nothing(patch_scan):
    d = patch_scan
    run_cli("clean", d / "scan.ply", "-o", d / "c.ply", "--smooth-steps", "0")
    run_cli("annotate-import", d / "scan.csv", "--mesh", d / "c.ply", "-o", d / "c.json")
    res = run_cli("register", d / "c.ply", d / "c.json", d / "c.ply", d / "c.json", "-o", d / "r.ply")
    assert res.returncode == 0, res.stderr
    r, c = read_mesh(d / "r.ply", no_texture=True), read_mesh(d / "c.ply")
    assert np.abs(r.vertices - c.vertices).max() < 1e-6
    assert r.props["valid"].all() and not r.props["border"].any()
    assert "moved them mean 0.00 mm" in res.stderr


@pytest.mark.build  # slow (several seconds): make test runs it, make test-fast not
def test_register_onto_a_smaller_scan_with_a_hole_flags_border_and_hole(tmp_path):
    V, F, uv = curved_patch()
    L = patch_landmarks(V, uv)
    # the target: the same surface shifted, cropped at the sides and with a hole
    keep = (uv[:, 0] > 0.1) & (uv[:, 0] < 0.9)
    Ft = F[keep[F].all(1)]
    c0 = uv[Ft].mean(1)
    Ft = Ft[np.hypot(c0[:, 0] - 0.5, c0[:, 1] - 0.35) > 0.06]
    shift = np.array([5.0, -3.0, 2.0])
    write_ply(tmp_path / "t.ply", Mesh(V, F, uv))
    write_ply(tmp_path / "s.ply", Mesh(V + shift, Ft, uv))
    (tmp_path / "t.csv").write_text("\n".join(",".join(map(str, p)) for p in L))
    (tmp_path / "s.csv").write_text("\n".join(",".join(map(str, p + shift)) for p in L))
    for n in "ts":
        assert run_cli("clean", tmp_path / f"{n}.ply", "-o", tmp_path / f"{n}c.ply", "--smooth-steps", "0").returncode == 0
        assert run_cli("annotate-import", tmp_path / f"{n}.csv", "--mesh", tmp_path / f"{n}c.ply",
                       "-o", tmp_path / f"{n}.json").returncode == 0
    res = run_cli("register", tmp_path / "tc.ply", tmp_path / "t.json", tmp_path / "sc.ply",
                  tmp_path / "s.json", "-o", tmp_path / "r.ply")
    assert res.returncode == 0, res.stderr
    r = read_mesh(tmp_path / "r.ply", no_texture=True)
    outside = (uv[:, 0] < 0.09) | (uv[:, 0] > 0.91)
    in_hole = np.hypot(uv[:, 0] - 0.5, uv[:, 1] - 0.35) < 0.03
    assert r.props["border"][outside].all() and not r.props["border"][in_hole].any()
    assert not r.props["valid"][in_hole].any()
    assert np.isfinite(r.vertices).all()
    # over the hole the estimate continues the surface: within 0.5 mm of the true position
    assert np.abs(r.vertices[in_hole] - (V + shift)[in_hole]).max() < 0.5
    inside = ~outside & ~in_hole & r.props["valid"].astype(bool)
    assert np.abs(r.vertices[inside] - (V + shift)[inside]).max() < 1e-6


def test_broken_scan_is_one_line_exit_3_and_no_output(tmp_path):
    (tmp_path / "s.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nend_header\n")
    res = run_cli("clean", tmp_path / "s.ply", "-o", tmp_path / "o.ply")
    assert_user_error(res, 3, "s.ply", tmp_path / "o.ply")


def test_too_small_mesh_is_refused(tmp_path):
    V, F, uv = curved_patch(10, 10)
    write_ply(tmp_path / "s.ply", Mesh(V, F))
    res = run_cli("clean", tmp_path / "s.ply", "-o", tmp_path / "o.ply", "--no-texture")
    assert_user_error(res, 3, "at least 1000", tmp_path / "o.ply")


def test_missing_texture_is_refused_unless_no_texture(tmp_path):
    V, F, uv = curved_patch()
    write_ply(tmp_path / "s.ply", Mesh(V, F, uv), texture_name="gone.png")
    res = run_cli("clean", tmp_path / "s.ply", "-o", tmp_path / "o.ply")
    assert_user_error(res, 3, "gone.png", tmp_path / "o.ply")
    assert run_cli("clean", tmp_path / "s.ply", "-o", tmp_path / "o.ply", "--no-texture").returncode == 0


def test_synth_refuses_a_plain_numpy_archive(tmp_path):
    np.savez(tmp_path / "m.npz", x=np.arange(3))
    res = run_cli("synth", tmp_path / "m.npz", "-o", tmp_path / "o.ply")
    assert_user_error(res, 3, "not a facecli archive", tmp_path / "o.ply")


def _commands(group, path=()):
    """(command line words, click command) of every command and subcommand of `group`."""
    import click

    for name in group.list_commands(None):
        cmd = group.get_command(None, name)
        yield (*path, name), cmd
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, (*path, name))


def test_help_documents_every_command_and_option():
    """`facecli CMD --help` works for every command of the click group (and every subcommand),
    shows the command's description and documents every option."""
    import click
    from click.testing import CliRunner

    from facecli.cli import all_commands, main

    commands = list(_commands(main))
    assert len(commands) >= 15
    for words, cmd in commands:
        res = CliRunner().invoke(main, [*words, "--help"], prog_name="facecli")
        assert res.exit_code == 0, (words, res.output)
        assert f"Usage: facecli {' '.join(words)}" in res.output, res.output
        summary = (cmd.help or "").strip().split("\n")[0]
        assert summary and " ".join(summary.split()[:4]) in " ".join(res.output.split()), words
        for opt in cmd.params:
            if isinstance(opt, click.Option) and not opt.hidden:
                assert opt.help, f"facecli {' '.join(words)} {opt.opts[0]} has no help"
    res = run_cli("--help")  # the real entry point lists them all
    assert res.returncode == 0
    listed = {line.split()[0] for line in res.stdout.split("Commands:")[1].splitlines() if line.strip()}
    top = all_commands()
    assert listed == set(top), listed ^ set(top)
    assert all(cmd.name == name for name, cmd in top.items()), top
    docs = "\n".join(p.read_text() for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))])
    for name in top:  # the user documentation names every command
        assert f"facecli {name}" in docs or f"`{name}`" in docs, f"{name} is in no README/docs page"


def test_a_hint_names_the_option_as_the_user_sets_it(monkeypatch):
    """facecli.hints: the command line's option, make's variable (the Makefile exports
    FACECLI_HINTS=make) or build's option; the variable of the running command's stage when not
    given. Bugs caught: a make user told `--no-texture`, a build user told `CLEAN_OPTS=…`."""
    from facecli import hints

    monkeypatch.delenv("FACECLI_HINTS", raising=False)
    monkeypatch.setattr(hints, "running", ["register"])
    assert hints.option_hint("--no-texture", "CLEAN_OPTS") == "--no-texture"
    monkeypatch.setenv("FACECLI_HINTS", "make")
    assert hints.option_hint("--no-texture", "CLEAN_OPTS") == 'CLEAN_OPTS="--no-texture"'
    assert hints.option_hint("--max-vertices N") == 'REGISTER_OPTS="--max-vertices N"'
    with hints.build_form():
        assert hints.option_hint("--no-texture", "CLEAN_OPTS") == '--clean-opts "--no-texture"'
        assert hints.option_hint("--units m", "ANNOTATE_OPTS") == '--annotate-opts "--units m"'
    monkeypatch.setattr(hints, "running", ["render"])  # no stage option variable: the option
    assert hints.option_hint("--max-vertices N") == "--max-vertices N"


@pytest.mark.parametrize("atomic, says", [(True, "no output written"),
                                          (False, "the files it had saved stay")])
def test_an_interrupted_command_says_what_it_leaves(atomic, says):
    """The viewer (not atomic: Save PLY writes while it runs) said "no output written" on
    SIGTERM after it had saved a file."""
    import click
    from click.testing import CliRunner

    from facecli.cli.runner import stage

    @click.command("probe")
    @stage(atomic=atomic)
    def probe():
        raise KeyboardInterrupt

    res = CliRunner().invoke(probe, [])
    assert res.exit_code == 130 and f"interrupted (SIGINT); {says}" in res.output, res.output
