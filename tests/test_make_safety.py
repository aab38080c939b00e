"""A stranger's dataset never runs anything and `make clean` deletes OUT and nothing else.

Names that could run a command in a recipe (a scan or landmark file name, DATA/template.txt)
are refused by check-data, naming the file, before any stage runs; paths make cannot use
(spaces, quotes, brackets, %) in DATA or OUT stop make at once; `make clean` refuses an OUT
that is or holds the root, the repository, $HOME or DATA, or files a build does not write.
Dry runs (`make -n`) test what would otherwise delete real folders if the refusal failed.
"""

import re
import subprocess

import pytest

from facecli.errors import InputError
from facecli.formats.dataset import check_dataset

from make_support import ROOT, facecli_command, make_env

pytestmark = pytest.mark.build

MARKER = "pwned_by_a_dataset"  # what the hostile names try to create (in make's folder)


def _make(*args, env=None):
    return subprocess.run(["make", *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          env={**make_env(), **(env or {})})


def _dataset(folder, names=("face01", "face02"), landmark=".pp", template=None):
    """A dataset of empty files (check-data checks names only; the stages never get to run)."""
    for d in ("scans", "landmarks"):
        (folder / d).mkdir(parents=True, exist_ok=True)
    for n in names:
        (folder / "scans" / f"{n}.ply").write_bytes(b"")
        (folder / "landmarks" / f"{n}{landmark}").write_bytes(b"")
    if template is not None:
        (folder / "template.txt").write_text(template, encoding="utf-8")
    return folder


@pytest.fixture
def no_marker():
    marker = ROOT / MARKER
    marker.unlink(missing_ok=True)
    yield marker
    ran = marker.exists()
    marker.unlink(missing_ok=True)
    assert not ran, f"a dataset's name ran a command: {marker} was created"


HOSTILE = [f"a$(touch${{IFS}}{MARKER})b", f"a`touch${{IFS}}{MARKER}`b", f"a;touch${{IFS}}{MARKER};b",
           f"a'$(touch${{IFS}}{MARKER})'b", f'a"$(touch${{IFS}}{MARKER})"b', "with space",
           "per%cent", "brack[1]"]


@pytest.mark.parametrize("name", HOSTILE)
@pytest.mark.parametrize("where", ["scans", "landmarks"])
def test_a_hostile_file_name_is_refused_by_check_data_and_runs_nothing(tmp_path, no_marker,
                                                                       name, where):
    data = _dataset(tmp_path / "data")
    hostile = data / where / f"{name}{'.ply' if where == 'scans' else '.pp'}"
    hostile.write_bytes(b"")
    if where == "scans":
        (data / "landmarks" / f"{name}.pp").write_bytes(b"")
    out = tmp_path / "out"
    res = _make("-j2", "all", f"DATA={data}", f"OUT={out}")
    assert res.returncode != 0
    errors = [line for line in res.stderr.splitlines() if line.startswith("facecli check-data: error:")]
    assert len(errors) == 1 and f"{hostile}: a file name the Makefile cannot use safely" in errors[0], \
        res.stderr
    assert "Traceback" not in res.stderr and not out.exists(), res.stderr


@pytest.mark.parametrize("text", [f"face02'; touch {MARKER}; echo '\n", f"$(touch {MARKER})\n",
                                  f"face01 ;touch {MARKER}\n", f"`touch {MARKER}`\n",
                                  f'face01"; touch {MARKER}; "\n'])
def test_a_template_txt_holding_a_command_is_refused_and_runs_nothing(tmp_path, no_marker, text):
    data = _dataset(tmp_path / "data", template=text)
    out = tmp_path / "out"
    res = _make("-j2", "all", f"DATA={data}", f"OUT={out}")
    assert res.returncode != 0
    assert re.search(rf"^facecli check-data: error: .*template '.*' \(named in {data}/template.txt\): "
                     r"not a NAME the Makefile can use safely", res.stderr, re.M), res.stderr
    assert "Traceback" not in res.stderr and not out.exists(), res.stderr


def _make_template(data, tmp_path):
    """The template NAME `make all` would register against (dry run), or None when make
    leaves every scan out (a dataset check-data refuses)."""
    res = _make("-n", "all", f"DATA={data}", f"OUT={tmp_path / 'out'}")
    assert res.returncode == 0, res.stderr
    m = re.search(r"facecli register \S+/clean/(\S+)\.ply", res.stdout)
    return m and m.group(1)


@pytest.mark.parametrize("text", [
    "face02\n", "face02", "face02 # the scan with the fewest holes\n", "# template:\n\n  face02\n",
    "face02\r\n", "\ufeffface02\n", "\t face02 \t\n", "#face01\nface02 #face01\nface01\n",
    "", "\n# nothing\n", "face01 face02\n", "face09\n", "face02\u00a0\n", "face 02\n", "fa#ce02\n"])
def test_make_and_check_data_read_template_txt_alike(tmp_path, text):
    """The first non-empty line, '#' to the end of a line a comment, blanks, CR and a BOM
    stripped: the NAME make registers against is the one check-data accepts, and a line
    check-data refuses leaves make nothing to build."""
    data = _dataset(tmp_path / "data", names=("face01", "face02", "fa"), template=text)
    try:
        expected = check_dataset(data)["template"]
    except InputError:
        expected = None
    assert _make_template(data, tmp_path) == expected


def test_a_template_named_on_the_command_line_is_used_and_checked(tmp_path):
    data = _dataset(tmp_path / "data", template="face01\n")
    res = _make("-n", "all", f"DATA={data}", f"OUT={tmp_path / 'out'}", "TEMPLATE=face02")
    assert "check-data" in res.stdout and "--template face02" in res.stdout
    assert re.search(r"facecli register \S+/clean/face02\.ply", res.stdout), res.stdout
    res = _make("-n", "all", f"DATA={data}", f"OUT={tmp_path / 'out'}", "TEMPLATE=a;b")
    assert res.returncode == 2 and "TEMPLATE='a;b'" in res.stderr and "facecli" not in res.stdout


@pytest.mark.parametrize("case", ["no folder", "no scans"])
def test_a_missing_dataset_gets_check_datas_line_and_nothing_runs(tmp_path, case):
    data = tmp_path / "data"
    if case == "no scans":
        (data / "scans").mkdir(parents=True)
    out = tmp_path / "out"
    res = _make("-j2", "all", f"DATA={data}", f"OUT={out}")
    want = "no such dataset folder" if case == "no folder" else "no scans (.ply, .obj, .wrl, .glb, .gltf or .stl)"
    assert res.returncode == 2 and f"facecli check-data: error: {data}" in res.stderr
    assert want in res.stderr and "Missing argument" not in res.stderr, res.stderr
    assert not out.exists()


@pytest.mark.parametrize("var", ["DATA", "OUT"])
@pytest.mark.parametrize("bad", ["face build", "face(1)", "face[1]", "50%", "a'b", "a$$b", "-x",
                                 "build "])
def test_paths_make_cannot_use_are_refused_before_anything_runs(tmp_path, var, bad):
    paths = {"DATA": tmp_path / "data", "OUT": tmp_path / "out"}
    _dataset(paths["DATA"])
    paths[var] = f"{tmp_path}/{bad}" if bad != "-x" else bad
    res = _make("-j2", "all", f"DATA={paths['DATA']}", f"OUT={paths['OUT']}")
    assert res.returncode == 2 and f"{var}='" in res.stderr and "cannot use safely" in res.stderr
    assert "facecli" not in res.stdout + res.stderr, res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


@pytest.mark.parametrize("where", ["command line", "environment"])
@pytest.mark.parametrize("var", ["OUT", "DATA", "TEMPLATE", "CONSENSUS_SCANS", "SYSTEM_DEPS"])
def test_a_variable_holding_make_code_is_refused_before_the_code_runs(tmp_path, no_marker, var,
                                                                      where):
    """make expands a variable's value when it is used: OUT='o$(shell …)' (or TEMPLATE=, …) ran
    its command in the very check that refuses it. The check reads the text ($(value …)), and
    the refusal quotes the text, unexpanded."""
    data = _dataset(tmp_path / "data")
    code = f"$(shell touch {MARKER})"
    values = {"DATA": str(data), "OUT": str(tmp_path / "out")}
    hostile = {"OUT": f"{tmp_path}/o{code}", "DATA": f"{data}{code}", "TEMPLATE": f"face01{code}",
               "CONSENSUS_SCANS": f"0{code}", "SYSTEM_DEPS": f"check {code}"}[var]
    env = {}
    if where == "environment":
        env[var] = hostile
        values.pop(var, None)
    else:
        values[var] = hostile
    res = _make("-n", "all", *[f"{k}={v}" for k, v in values.items()], env=env)
    assert res.returncode == 2 and f"{var}='{hostile}'" in res.stderr, res.stderr
    assert "facecli" not in res.stdout, res.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


@pytest.mark.parametrize("text", [f"COLOUR := textured\n$(shell touch {MARKER})\n",
                                  f"COLOUR := $(shell touch {MARKER})shape\n",
                                  f"COLOUR := shape\nCOLOUR != touch {MARKER}\n",
                                  f"$(eval COLOUR := $$(shell touch {MARKER})textured)\n",
                                  "COLOUR := textured\nCOLOUR := shape\n", "", "COLOUR := grey\n"])
def test_a_colour_file_holding_anything_else_is_refused_and_runs_nothing(tmp_path, no_marker,
                                                                         text):
    """OUT/.colour.mk (a build folder from someone else) is read as text, not as make code:
    make includes it only when it holds one of check-data's two lines exactly."""
    data = _dataset(tmp_path / "data")
    out = tmp_path / "out"
    out.mkdir()
    (out / ".colour.mk").write_bytes(text.encode())  # newer than the scans: not rewritten
    res = _make("-n", "all", f"DATA={data}", f"OUT={out}")
    assert res.returncode == 2, res.stdout + res.stderr
    assert f"{out}/.colour.mk: not the file make writes there" in res.stderr, res.stderr
    assert "facecli" not in res.stdout and "Traceback" not in res.stderr


@pytest.mark.parametrize("colour", ["textured", "shape"])
def test_the_colour_file_check_data_writes_is_read(tmp_path, colour):
    data = _dataset(tmp_path / "data")
    out = tmp_path / "out"
    out.mkdir()
    (out / ".colour.mk").write_text(f"COLOUR := {colour}\n")
    res = _make("-n", "all", f"DATA={data}", f"OUT={out}")
    assert res.returncode == 0, res.stderr
    assert ("facecli texwarp" in res.stdout) == (colour == "textured"), res.stdout


def _build_like(folder):
    """A folder laid out as a build (what clean may delete)."""
    for f in ("clean/face01.ply", "segments/face01.ply", "registered/face01.ply", "model.npz",
              "figures/modes_shape.png", ".opts/REGISTER_OPTS", "template/.pruned"):
        (folder / f).parent.mkdir(parents=True, exist_ok=True)
        (folder / f).write_bytes(b"x")
    return folder


def test_clean_removes_out_and_nothing_beside_it(tmp_path):
    out = _build_like(tmp_path / "out")
    decoys = [_build_like(tmp_path / "out2"), _build_like(tmp_path / "out.old")]
    (tmp_path / "out.txt").write_text("keep")
    res = _make("clean", f"OUT={out}")
    assert res.returncode == 0, res.stderr
    assert not out.exists() and all(d.exists() for d in decoys) and (tmp_path / "out.txt").exists()


def test_clean_with_a_space_in_out_deletes_nothing(tmp_path):
    folders = [_build_like(tmp_path / n) for n in ("face", "build", "face build")]
    res = _make("clean", f"OUT={tmp_path}/face build")
    assert res.returncode == 2 and f"OUT='{tmp_path}/face build'" in res.stderr, res.stderr
    assert all((f / "model.npz").exists() for f in folders)


def test_clean_refuses_an_out_holding_files_a_build_does_not_write(tmp_path):
    out = _build_like(tmp_path / "out")
    (out / "thesis.tex").write_text("keep")
    res = _make("clean", f"OUT={out}")
    assert res.returncode == 2 and f"{out}/thesis.tex" in res.stderr, res.stderr
    assert (out / "thesis.tex").exists() and (out / "model.npz").exists()


def test_clean_refuses_the_home_folder(tmp_path):
    home = _build_like(tmp_path / "home")  # a home that looks like a build: only the name protects it
    res = _make("clean", f"OUT={home}", env={"HOME": str(home)})
    assert res.returncode == 2 and "home folder" in res.stderr and (home / "model.npz").exists()
    res = _make("clean", f"OUT={tmp_path}", env={"HOME": str(home)})
    assert res.returncode == 2 and (home / "model.npz").exists()


def test_clean_and_builds_refuse_an_out_overlapping_data(tmp_path):
    data = _build_like(_dataset(tmp_path / "data"))
    for out in (data, data / "scans", tmp_path):
        for goal in ("clean", "all"):
            res = _make(goal, f"DATA={data}", f"OUT={out}")
            assert res.returncode == 2 and "overlap" in res.stderr, res.stderr
            assert "facecli" not in res.stdout + res.stderr
    assert (data / "scans/face01.ply").exists() and (data / "model.npz").exists()


@pytest.mark.parametrize("out", ["/", ".", "..", str(ROOT), str(ROOT.parent), "//", "./"])
def test_clean_refuses_the_root_and_the_repository(tmp_path, out):
    """Dry runs: were the refusal missing, make -n only prints the `rm -rf`."""
    data = _dataset(tmp_path / "data")
    res = _make("-n", "clean", f"OUT={out}", f"DATA={data}")
    # refused either way; where the checkout itself lies under the temporary folder (a CI
    # clone in /tmp), OUT=.. or OUT=/tmp also holds DATA and the overlap check speaks first
    assert res.returncode == 2, res.stderr
    assert "refusing to delete" in res.stderr or "overlap" in res.stderr, res.stderr
    assert "rm -rf" not in res.stdout


def test_a_failed_stage_stops_make_with_its_line_and_code(tmp_path):
    """make exits 2 whatever the stage's code; the stage's one line says what failed and
    make's `Error N` line carries the stage's exit code."""
    data = _dataset(tmp_path / "data", names=("face01",))
    res = _make("all", f"DATA={data}", f"OUT={tmp_path / 'out'}")
    assert res.returncode == 2
    assert re.search(r"^facecli clean: error: \S+/face01\.ply: malformed PLY file", res.stderr, re.M)
    assert re.search(r"^make: \*\*\* \[.*/clean/face01\.ply\] Error 3$", res.stderr, re.M), res.stderr
    assert not (tmp_path / "out/clean/face01.ply").exists()


def test_slicer_markups_are_a_scans_landmark_file(tmp_path):
    data = _dataset(tmp_path / "data", names=("face01", "face02"), landmark=".mrk.json")
    assert check_dataset(data)["landmarks"]["face01"].name == "face01.mrk.json"
    res = _make("-n", "all", f"DATA={data}", f"OUT={tmp_path / 'out'}")
    assert f"annotate-import {data}/landmarks/face02.mrk.json --mesh" in res.stdout, res.stdout
    (data / "landmarks/face02.json").write_bytes(b"")
    with pytest.raises(InputError, match="two landmark files for face02"):
        check_dataset(data)


def test_register_opts_refine_replaces_the_default_refinement(tmp_path):
    data = _dataset(tmp_path / "data")
    for opts, want in (("", "--refine 20"), ("--refine 0", "--refine 0"),
                       ("--refine=5", "--refine=5")):
        res = _make("-n", "all", f"DATA={data}", f"OUT={tmp_path / 'out'}", f"REGISTER_OPTS={opts}")
        lines = [ln for ln in res.stdout.splitlines() if "--refine" in ln]
        assert lines and all(ln.count("--refine") == 1 and want in ln for ln in lines), lines


def test_make_bench_baseline_is_one_safe_git_name(tmp_path):
    """BASELINE reaches a recipe (bench/chain_ab.py --baseline): one word of safe characters,
    or make stops before anything runs."""
    marker = tmp_path / "ran"
    for bad in (f"main;touch {marker}", "a b", "-rf", "x|y"):
        res = subprocess.run(["make", "-n", "bench", f"BASELINE={bad}"], cwd=ROOT,
                             capture_output=True, text=True)
        assert res.returncode != 0 and "BASELINE=" in res.stderr, (bad, res.stderr)
    assert not marker.exists()
    res = subprocess.run(["make", "-n", "bench", "BASELINE=887d244"], cwd=ROOT,
                         capture_output=True, text=True)
    assert res.returncode == 0 and "chain_ab.py" in res.stdout and "--baseline 887d244" in res.stdout
    res = subprocess.run(["make", "-n", "bench"], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0 and "chain_ab.py" not in res.stdout


# a stand-in for facecli in the recipes (FACECLI=…): check-data --colour F writes F, a command
# with --help prints its help and writes nothing, any other writes its -o file; register first
# runs $RACE (what another make on the same OUT does meanwhile)
FAKE_FACECLI = """#!/bin/sh
cmd=$1 out= colour=
for a in "$@"; do [ "$a" = --help ] && { echo "Usage: facecli $cmd"; exit 0; }; done
while [ $# -gt 0 ]; do
    case $1 in -o) out=$2; shift ;; --colour) colour=$2; shift ;; esac
    shift
done
[ -n "$colour" ] && printf 'COLOUR := shape\\n' > "$colour"
[ "$cmd" = register ] && [ -n "$RACE" ] && sh -c "$RACE"
[ -z "$out" ] || { mkdir -p "${out%/*}" && echo "$cmd" > "$out"; }
"""


def _fake_facecli(tmp_path):
    fake = tmp_path / "facecli"
    fake.write_text(FAKE_FACECLI)
    fake.chmod(0o755)
    return fake


def test_an_option_stamp_rewritten_while_its_stage_runs_leaves_no_output_it_does_not_describe(
        tmp_path):
    """Two makes at once on one OUT, REGISTER_OPTS="--refine 0" and "--refine 1": the second
    rewrites OUT/.opts/REGISTER_OPTS while the first registers. The first's registration,
    newer than the stamp that no longer describes it, was kept, and a later make with the
    stamp's options took it as up to date (exit 0). Now the first make removes it and stops."""
    data = _dataset(tmp_path / "data")
    out = tmp_path / "out"
    stamp = out / ".opts" / "REGISTER_OPTS"
    target = out / "full" / "face02.ply"
    common = (f"DATA={data}", f"OUT={out}", f"FACECLI={_fake_facecli(tmp_path)}")
    res = _make(target, *common, "REGISTER_OPTS=--refine 0",
                env={"RACE": f"printf '%s\\n' '--refine 1' > {stamp}"})
    assert res.returncode == 2, res.stdout + res.stderr
    assert f"make: {target}: {stamp} changed while it was made (another make on this OUT" in \
        res.stderr, res.stderr
    assert not target.exists()
    def registers():  # what a later make with the stamp's options would run
        res = _make("-n", target, *common, "REGISTER_OPTS=--refine 1")
        assert res.returncode == 0, res.stderr
        return " register " in res.stdout

    assert registers(), "a later make takes the registration for up to date"
    res = _make(target, *common, "REGISTER_OPTS=--refine 1")  # no other make: it builds
    assert res.returncode == 0 and target.exists(), res.stderr
    assert not registers()


@pytest.mark.parametrize("var", ["REGISTER_OPTS", "CLEAN_OPTS", "ALIGN_OPTS"])
def test_a_stage_that_wrote_nothing_stops_make_as_itself(tmp_path, var):
    """REGISTER_OPTS=--help: register prints its help and exits 0, writing nothing; make went
    on and the next stage failed on its missing input. Now that stage stops make, naming the
    variable."""
    data = _dataset(tmp_path / "data")
    out = tmp_path / "out"
    res = _make("all", f"DATA={data}", f"OUT={out}", f"FACECLI={_fake_facecli(tmp_path)}",
                f"{var}=--help")
    assert res.returncode == 2, res.stdout + res.stderr
    first = [ln for ln in res.stderr.splitlines() if ln.startswith("make: ")][0]
    assert re.match(rf"make: {out}/\S+: its command wrote nothing \(an option such as --help in "
                    rf"{var}\?\)$", first), res.stderr
    following = {"CLEAN_OPTS": "annotate-import", "REGISTER_OPTS": "prune", "ALIGN_OPTS": "pca"}
    assert f"facecli {following[var]} " not in res.stdout, res.stdout


SECRET = "SECRET-hunter2"  # what a file outside the dataset holds; no message may quote it


@pytest.mark.parametrize("where,suffix", [("landmarks", ".csv"), ("landmarks", ".pp"),
                                          ("scans", ".ply"), ("scans", ".obj")])
def test_a_symlink_out_of_the_dataset_is_refused_and_never_read(tmp_path, where, suffix):
    """Issue 25 §4.4: a landmark or scan file that is a symlink out of DATA is refused by
    check-data (make's first step), as a texture path out of the scan's folder is, naming the
    file and quoting nothing of it; --allow-outside (CLEAN_OPTS) lets it through, and a
    symlink inside the dataset is a file like any."""
    secret = tmp_path / "home" / "notes.txt"
    secret.parent.mkdir()
    secret.write_text(f"{SECRET},{SECRET},{SECRET}\n<{SECRET}/>\nv {SECRET}\n")
    data = _dataset(tmp_path / "data", names=("face01", "face02", "face03"), landmark=".csv")
    link = data / where / f"face02{suffix}"
    for old in (data / where).glob("face02.*"):
        old.unlink()
    link.symlink_to(secret)
    out = tmp_path / "out"
    res = _make("-j2", "all", f"DATA={data}", f"OUT={out}")
    errors = [line for line in res.stderr.splitlines() if line.startswith("facecli check-data: error:")]
    assert res.returncode != 0 and len(errors) == 1, res.stderr
    assert f"{link}: a symlink out of the dataset" in errors[0], res.stderr
    assert 'use CLEAN_OPTS="--allow-outside" if you trust it' in errors[0]  # make's form
    assert SECRET not in res.stderr + res.stdout and "Traceback" not in res.stderr
    assert not (out / "clean").exists()
    res = subprocess.run([*facecli_command(), "check-data", str(data), "--allow-outside"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    link.unlink()  # a symlink that stays inside the dataset is no problem
    (data / "moved").mkdir()
    (data / "moved" / link.name).write_bytes(b"")
    link.symlink_to(data / "moved" / link.name)
    res = subprocess.run([*facecli_command(), "check-data", str(data)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def test_a_template_txt_that_is_a_symlink_out_of_the_dataset_is_not_quoted(tmp_path):
    """template.txt alike (issue 25 §4.4): its first line was quoted in check-data's message
    (a key's first line, if it pointed at one)."""
    secret = tmp_path / "id_key"
    secret.write_text(f"{SECRET} key\n")
    data = _dataset(tmp_path / "data")
    (data / "template.txt").symlink_to(secret)
    res = subprocess.run([*facecli_command(), "check-data", str(data)], capture_output=True,
                         text=True)
    assert res.returncode == 3 and "template.txt: a symlink out of the dataset" in res.stderr
    assert SECRET not in res.stderr + res.stdout and len(res.stderr.strip().splitlines()) == 1
