"""conftest.made_once: what the pytest-xdist workers share (the whole builds) is made once per
run, by the first that asks; a failed making fails every later asker without a second try."""

import os
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import pytest

from conftest import made_once


def _factory(base):
    return types.SimpleNamespace(getbasetemp=lambda: base)


def test_made_once_makes_the_folder_once_and_a_failure_is_every_askers(tmp_path, monkeypatch):
    monkeypatch.delenv("PYTEST_XDIST_WORKER", raising=False)
    made = []

    def create(folder):
        made.append(folder)
        (folder / "f").write_text("x")

    first = made_once(_factory(tmp_path), "b", create)
    assert made_once(_factory(tmp_path), "b", create) == first == tmp_path / "b"
    assert made == [first] and (first / "f").read_text() == "x"

    def broken(folder):
        made.append(folder)
        raise RuntimeError("make failed: no scans")

    with pytest.raises(RuntimeError, match="no scans"):
        made_once(_factory(tmp_path), "c", broken)
    with pytest.raises(pytest.fail.Exception, match="c failed in another test: RuntimeError: make failed: no scans"):
        made_once(_factory(tmp_path), "c", broken)
    assert made == [first, tmp_path / "c"]


def test_two_workers_asking_at_once_make_it_once_in_their_shared_folder(tmp_path):
    """Two processes as two xdist workers (basetemps gw0, gw1 in one folder): one makes it
    (slowly), the other waits and finds it made."""
    script = textwrap.dedent(f"""
        import sys, time, types
        from pathlib import Path
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from conftest import made_once

        def create(folder):
            with open(Path({str(tmp_path)!r}) / "log", "a") as f:
                f.write(sys.argv[1] + "\\n")
            time.sleep(1.0)
            (folder / "done").write_text(sys.argv[1])

        base = Path({str(tmp_path)!r}) / sys.argv[1]
        base.mkdir()
        print(made_once(types.SimpleNamespace(getbasetemp=lambda: base), "b", create))
    """)
    env = dict(os.environ, PYTEST_XDIST_WORKER="gw")
    procs = [subprocess.Popen([sys.executable, "-c", script, w], stdout=subprocess.PIPE, text=True,
                              env=env) for w in ("gw0", "gw1")]
    outs = [p.communicate(timeout=60)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    assert outs == [str(tmp_path / "b")] * 2
    assert len((tmp_path / "log").read_text().split()) == 1  # made once
