"""Every PLY facecli writes opens in MeshLab: provenance in header lines of at most 500
characters, a header bounded whatever the number of scans, records that round-trip what they
keep (and the one-line records of earlier versions still read)."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from facecli import provenance as pv
from facecli.formats.mesh import Mesh, read_mesh, write_ply

from conftest import curved_patch

HEADER_BOUND = 10_000  # characters of provenance in a PLY header, whatever the record


def _big_record(tmp_path, n_upstream=2000, n_direct=10, long_option=None):
    """A record of n_direct input files on disk (registrations, say) merged with an upstream
    record of n_upstream inputs."""
    (tmp_path / "full").mkdir(exist_ok=True)
    direct = []
    for i in range(n_direct):
        direct.append(tmp_path / "full" / f"face{i:04d}.ply")
        direct[-1].write_bytes(str(i).encode())
    up = {"facecli": "0.0", "stages": {"clean": {"units": "mm"}, "register": {"refine": 20}},
          "inputs": {f"clean/scan{i:05d}.ply": hashlib.sha256(str(i).encode()).hexdigest()
                     for i in range(n_upstream)}}
    options = {"note": long_option} if long_option else {}
    return pv.record("prune", options, direct, [up])


def _header_lines(comments):
    return ["comment " + c for c in comments]


@pytest.mark.parametrize("n_direct", [10, 2000])
def test_a_record_of_2000_inputs_gives_short_lines_and_a_bounded_header(tmp_path, n_direct):
    rec = _big_record(tmp_path, n_direct=n_direct)
    lines = _header_lines(pv.to_ply_comments(rec))
    assert max(map(len, lines)) <= 500 and len(lines) >= 1 + (n_direct == 10)
    assert sum(len(line) + 1 for line in lines) < HEADER_BOUND
    assert len(pv.to_json(rec)) > 10 * HEADER_BOUND  # the full record would not fit


def test_a_bounded_record_keeps_options_version_direct_inputs_and_a_digest_of_the_rest(tmp_path):
    rec = _big_record(tmp_path)
    back = pv.from_ply_comments(pv.to_ply_comments(rec))
    assert back == pv.for_ply(rec)
    assert back["facecli"] == rec["facecli"] and back["stages"] == rec["stages"]
    assert back["inputs"] == {f"full/face{i:04d}.ply": rec["inputs"][f"full/face{i:04d}.ply"]
                              for i in range(10)}
    rest = {k: v for k, v in rec["inputs"].items() if k not in back["inputs"]}
    digest = hashlib.sha256(pv.to_json({"inputs": rest, "condensed": {}}).encode()).hexdigest()
    assert back["condensed"] == {digest: 2000}


def test_no_header_line_exceeds_500_characters_at_any_record_size():
    for n in range(0, 2000, 3):
        rec = {"facecli": "0.1.0", "stages": {"clean": {"note": "x" * n}}, "inputs": {}}
        lines = _header_lines(pv.to_ply_comments(rec))
        assert max(map(len, lines)) <= 500, (n, max(map(len, lines)))
        assert pv.from_ply_comments(pv.to_ply_comments(rec)) == rec


def test_a_small_record_is_kept_whole_on_one_line_as_before(tmp_path):
    (tmp_path / "scans").mkdir()
    (tmp_path / "scans/a.ply").write_bytes(b"x")
    rec = pv.record("clean", {"units": "mm", "path": "my scans/a b.ply"}, [tmp_path / "scans/a.ply"])
    lines = pv.to_ply_comments(rec)
    assert len(lines) == 1 and " " not in lines[0][len(pv.PLY_TAG):]
    assert pv.from_ply_comments(lines) == rec


def test_condensed_entries_merge_downstream_and_fold_into_one(tmp_path):
    rec = _big_record(tmp_path)
    kept = pv.from_ply_comments(pv.to_ply_comments(rec))
    other = {"stages": {}, "inputs": {}, "condensed": {"ab" * 32: 7}}
    merged = pv.record("align", {}, [], [kept, other])  # an NPZ keeps every entry
    assert merged["condensed"] == {**kept["condensed"], "ab" * 32: 7}
    folded = pv.for_ply(merged)  # a PLY folds them into one
    assert len(folded["condensed"]) == 1 and list(folded["condensed"].values()) == [2017]


def test_long_options_and_foreign_records_stay_bounded(tmp_path):
    rec = _big_record(tmp_path, n_upstream=4, n_direct=2, long_option="1," * 20_000)
    lines = _header_lines(pv.to_ply_comments(rec))
    assert max(map(len, lines)) <= 500 and sum(map(len, lines)) < HEADER_BOUND
    stages = pv.from_ply_comments(pv.to_ply_comments(rec))["stages"]
    assert set(stages["prune"]) == {"sha256"} and stages["register"] == {"refine": 20}
    huge = {"facecli": "x", "stages": {f"s{i}": {} for i in range(5000)}, "inputs": {}}
    lines = _header_lines(pv.to_ply_comments(huge))
    assert max(map(len, lines)) <= 500 and sum(map(len, lines)) < HEADER_BOUND


def test_old_one_line_records_are_still_read():
    old = {"facecli": "0.1.0", "stages": {"clean": {"units": "mm"}},
           "inputs": {"scans/a.ply": "0" * 64, **{f"clean/{i}.ply": "1" * 64 for i in range(100)}}}
    line = pv.PLY_TAG + json.dumps(old, sort_keys=True, separators=(",", ":"))
    assert len(line) > 5000 and pv.from_ply_comments(["TextureFile a.png", line]) == old


def test_damaged_multi_line_records_read_as_none(tmp_path):
    lines = pv.to_ply_comments(_big_record(tmp_path))
    assert pv.from_ply_comments(lines[::-1]) is not None  # order of lines does not matter
    assert pv.from_ply_comments(lines[:-1]) is None
    assert pv.from_ply_comments(lines[:1] + lines[2:]) is None
    assert pv.from_ply_comments([lines[0].replace("1/", "1/99", 1), *lines[1:]]) is None
    assert pv.from_ply_comments([*lines[:-1], lines[-1][:-1]]) is None  # a cut JSON
    assert pv.from_ply_comments([pv.PLY_TAG + "garbage"]) is None


def _meshlab_vertices(path):
    pymeshlab = pytest.importorskip("pymeshlab")
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))
    return ms.current_mesh().vertex_number()


def test_a_ply_with_a_big_record_opens_in_meshlab_and_in_facecli(tmp_path):
    rec = _big_record(tmp_path)
    V, F, uv = curved_patch(12, 10)
    out = tmp_path / "big.ply"
    write_ply(out, Mesh(V, F, uv, props={"valid": np.ones(len(V))}), texture_name="big.png",
              comments=pv.to_ply_comments(rec))
    (tmp_path / "big.png").write_bytes(b"")
    assert pv.from_ply_comments(read_mesh(out).comments) == pv.for_ply(rec)
    assert _meshlab_vertices(out) == len(V)


def _header(path):
    data = Path(path).read_bytes()
    return data[:data.index(b"end_header\n")].decode("utf-8").splitlines()


@pytest.mark.build
def test_every_ply_of_a_make_all_build_opens_in_meshlab(sample_build):
    plys = sorted(Path(sample_build).rglob("*.ply"))
    folders = {p.parent.name for p in plys}
    assert {"clean", "full", "registered", "template", "synth"} <= folders, folders
    for p in plys:
        header = _header(p)
        assert max(map(len, header)) <= 500, f"{p}: a header line of {max(map(len, header))} chars"
        mesh = read_mesh(p)
        assert pv.from_ply_comments(mesh.comments), f"{p}: no provenance record"
        assert _meshlab_vertices(p) == len(mesh.vertices), p
        # texture coordinates come with the texture they index, beside the file
        names = [line.split(" ", 2)[2] for line in header if line.startswith("comment TextureFile ")]
        if any(line.startswith("property") and line.endswith(" texture_u") for line in header):
            assert names and (p.parent / names[0]).is_file(), f"{p}: texture_u without a TextureFile"
