"""Options are inputs, and a rebuild does what changed and nothing else (design.md, "Options
are inputs"; docs/makefile.md): each *_OPTS, TEMPLATE and CONSENSUS_SCANS change rebuilds its stage and what
follows it and nothing before it; touching one scan re-runs that scan's chain and the steps
over all scans, one texture warp; a finished build runs nothing; the option stamps in
OUT/.opts cannot run what they hold.

One build of the small simulated dataset of make_support, face03 without a landmark file (so
landmark-prior and landmark-auto are in the chain), shared by the tests of this file; each
leaves it up to date again.
"""

import os
import shlex
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import pytest

from make_support import ROOT, build, make_env, small_dataset

pytestmark = pytest.mark.build

NAMES = ("face01", "face02", "face03")  # face01 the template, face03 without landmarks
ALL_SCANS = Counter({("align", None): 1, ("pca", None): 1, ("synth", None): 2,
                     ("render figures", None): 1, ("evaluate", None): 1})


# with CONSENSUS_SCANS: face02's first registration pass and the consensus landmarks from it
FIRST = Counter({("register", "face02"): 1, ("landmark-consensus", None): 1})


def _per_scan(stages, names):
    return Counter({(s, n): 1 for s in stages for n in names})


def _after_prune(names):
    return ALL_SCANS + _per_scan(("crop", "texwarp", "render registration"), names)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(data, out): the dataset without face03's landmark file and its finished `make all`."""
    base = tmp_path_factory.mktemp("make_incremental")
    data = base / "data"
    shutil.copytree(small_dataset(tmp_path_factory), data)
    (data / "landmarks" / "face03.pp").unlink()
    build(data, base / "out")
    return data, base / "out"


def _run(data, out, *variables, dry=False, goal="all"):
    """The facecli stages make ran (or, dry, would run) as a Counter of (stage, scan NAME or
    None), check-data left out."""
    res = subprocess.run(["make", "-j2", *(["-n"] if dry else []), goal, f"DATA={data}",
                          f"OUT={out}", *variables], cwd=ROOT, env=make_env(),
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    ran = Counter()
    for line in res.stdout.replace("\\\n", " ").splitlines():
        words = shlex.split(line)
        if not words or not words[0].endswith("/facecli") or words[1] == "check-data":
            continue
        stage = " ".join(words[1:3]) if words[1] == "render" else words[1]
        name = Path(words[words.index("-o") + 1]).stem.removeprefix("registration_")
        ran[(stage, name if name in NAMES else None)] += 1
    return ran


def _assert_up_to_date(data, out):
    """make -n all would run nothing, and make all runs nothing."""
    assert _run(data, out, dry=True) == Counter(), "make -n all would run something"
    assert _run(data, out) == Counter(), "the build was not finished"


@pytest.mark.parametrize("variable, stages", [
    ("CLEAN_OPTS=--smooth-steps 3",
     _per_scan(("clean", "segment", "register"), NAMES) + _per_scan(("annotate-import",), NAMES[:2])
     + _per_scan(("landmark-auto",), NAMES[2:]) + Counter({("landmark-prior", None): 1,
                                                           ("prune", None): 1}) + _after_prune(NAMES)),
    # (make -n cannot know whether landmark-prior and prune change their files, and shows
    # nothing that follows from them alone: a real run follows their bytes, below)
    ("ANNOTATE_OPTS=--max-distance 9",  # segment too: every scan's reads the template's marks
     _per_scan(("segment", "register"), NAMES) + _per_scan(("annotate-import",), NAMES[:2])
     + _per_scan(("landmark-auto",), NAMES[2:])
     + Counter({("landmark-prior", None): 1, ("prune", None): 1}) + _after_prune(NAMES)),
    ("AUTO_OPTS=--max-rms 9",  # the scan without landmarks alone, then the steps over all
     _per_scan(("landmark-auto", "register"), NAMES[2:]) + Counter({("prune", None): 1})
     + _after_prune(NAMES[2:])),
    ("REGISTER_OPTS=--refine 5",
     _per_scan(("register",), NAMES) + Counter({("prune", None): 1}) + _after_prune(NAMES)),
    ("CONSENSUS_SCANS=1",  # face02's first pass, the consensus, every scan from it
     _per_scan(("register",), NAMES) + FIRST + Counter({("prune", None): 1}) + _after_prune(NAMES)),
    ("TEMPLATE=face02",  # no clean or landmark import: they do not depend on the template
     _per_scan(("segment", "register"), NAMES) + _per_scan(("landmark-auto",), NAMES[2:])
     + Counter({("landmark-prior", None): 1, ("prune", None): 1}) + _after_prune(NAMES)),
    # (test_a_prune_that_writes_the_same_bytes_rebuilds_nothing_after_it)
    ("PRUNE_OPTS=--texture-size 64x32", Counter({("prune", None): 1})),
    ("SEGMENT_OPTS=--skin-sigma 5",  # landmark-auto and register work on the segment
     _per_scan(("segment", "register"), NAMES) + _per_scan(("landmark-auto",), NAMES[2:])
     + Counter({("prune", None): 1}) + _after_prune(NAMES)),
    ("LEAVE_OUT=1",  # the stages that may refuse a scan: segment, landmark-auto, register
     _per_scan(("register",), NAMES) + _per_scan(("segment", "landmark-auto"), NAMES[2:])
     + Counter({("prune", None): 1}) + _after_prune(NAMES)),
    ("TEXWARP_OPTS=--method tps", _per_scan(("texwarp",), NAMES) + ALL_SCANS),
    ("ALIGN_OPTS=--scale", ALL_SCANS),
    ("PCA_OPTS=--variance 0.9", ALL_SCANS - Counter({("align", None): 1})),
    ("EVALUATE_OPTS=--samples 50", Counter({("evaluate", None): 1})),
])
def test_an_option_change_rebuilds_its_stage_and_what_follows_it_and_nothing_before(
        built, variable, stages):
    data, out = built
    _assert_up_to_date(data, out)
    assert _run(data, out, variable, dry=True) == stages
    name, value = variable.split("=", 1)
    # the default's text given explicitly is no change
    default = {"TEMPLATE": "face01", "CONSENSUS_SCANS": "0"}.get(name, "")
    assert _run(data, out, f"{name}={default}", dry=True) == Counter()


def test_touching_one_scan_reruns_its_chain_and_the_steps_over_all_scans(built):
    """Its clean, landmark import, registration, crop, texture warp and figure; the prior and
    prune (over all scans), which write the same bytes and so leave the other scans' chains
    alone; align and what follows. A second make all runs nothing."""
    data, out = built
    _assert_up_to_date(data, out)
    template = out / "template" / "template.ply"
    before = template.stat().st_mtime_ns
    (data / "scans" / "face02.ply").touch()
    ran = _run(data, out)
    assert ran == (_per_scan(("clean", "annotate-import", "segment", "register"), ["face02"])
                   + Counter({("landmark-prior", None): 1, ("prune", None): 1})
                   + _after_prune(["face02"])), ran
    assert ran[("texwarp", "face02")] == 1 and template.stat().st_mtime_ns == before
    _assert_up_to_date(data, out)


def test_a_prune_that_writes_the_same_bytes_rebuilds_nothing_after_it(built):
    """The template has its own texture image, so --texture-size changes nothing: prune runs
    (its option changed), leaves template.ply and .json as they were, and nothing follows; the
    option text, quotes and all, is kept in OUT/.opts so that the same again runs nothing."""
    data, out = built
    _assert_up_to_date(data, out)
    files = [out / "template" / f for f in ("template.ply", "template.json",
                                            "template.texels.npz")]
    before = [f.stat().st_mtime_ns for f in files]
    opts = "PRUNE_OPTS=--texture-size '64x32'"
    assert _run(data, out, opts) == Counter({("prune", None): 1})
    assert [f.stat().st_mtime_ns for f in files] == before
    assert (out / ".opts" / "PRUNE_OPTS").read_text() == "--texture-size '64x32'\n"
    assert _run(data, out, opts) == Counter()
    assert _run(data, out) == Counter({("prune", None): 1})
    _assert_up_to_date(data, out)


def test_a_build_made_before_a_flag_variable_existed_is_not_rebuilt_for_it(built):
    """A build whose OUT/.opts has no LEAVE_OUT stamp (made before the flag existed) runs
    nothing on the next make all (the stamp is written dated 1970), and LEAVE_OUT=1 then still
    re-runs the stages that take it."""
    data, out = built
    _assert_up_to_date(data, out)
    (out / ".opts" / "LEAVE_OUT").unlink()
    assert _run(data, out) == Counter()
    assert (out / ".opts" / "LEAVE_OUT").stat().st_mtime < 86400
    assert _run(data, out, "LEAVE_OUT=1", dry=True)[("register", "face01")] == 1


def test_an_option_stamp_holds_its_text_and_runs_nothing_in_it(built, tmp_path):
    data, _ = built
    out = tmp_path / "out"
    marker = tmp_path / "ran"
    stamp = out / ".opts" / "PCA_OPTS"
    for text in (f"x'; touch {marker}; '", f"a\ntouch {marker}", f"`touch {marker}`",
                 f"$$(touch {marker})", f"$(touch {marker})", "^n back\\slash %s"):
        _run(data, out, f"PCA_OPTS={text}", goal=str(stamp))
        assert not marker.exists(), text
        assert stamp.read_text() == text.replace("^", "^c").replace("\n", "^n") + "\n"
        os.utime(stamp, ns=(10**18, 10**18))
        _run(data, out, f"PCA_OPTS={text}", goal=str(stamp))
        assert stamp.stat().st_mtime_ns == 10**18, f"{text!r}: the same text rewrote the stamp"
    assert sorted(p.name for p in out.iterdir()) == [".colour.mk", ".opts"]


def test_with_consensus_touching_a_consensus_scan_reruns_only_its_chain(built):
    """CONSENSUS_SCANS=1: touching face02 (the consensus scan) re-runs its first pass and its
    registration, and the consensus, which writes the same bytes: the other scans' chains stay
    as they are. The default (no consensus) is rebuilt afterwards."""
    data, out = built
    _assert_up_to_date(data, out)
    on = "CONSENSUS_SCANS=1"
    assert _run(data, out, on)[("landmark-consensus", None)] == 1
    consensus = out / "template" / "consensus_landmarks.json"
    before = consensus.stat().st_mtime_ns
    (data / "scans" / "face02.ply").touch()
    ran = _run(data, out, on)
    assert ran == (_per_scan(("clean", "annotate-import", "segment", "register"), ["face02"])
                   + FIRST
                   + Counter({("landmark-prior", None): 1, ("prune", None): 1})
                   + _after_prune(["face02"])), ran
    assert consensus.stat().st_mtime_ns == before
    assert _run(data, out, on) == Counter()
    _run(data, out)
    _assert_up_to_date(data, out)
