"""The `build` marker conftest.py puts on every test that runs make or a whole pipeline build,
so that `make test-fast` (`pytest -m "not build"`) leaves exactly those out."""

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

from conftest import runs_make

HERE = Path(__file__).resolve().parent

SUITE = textwrap.dedent('''
    import subprocess
    import pytest
    from conftest import make, run_cli

    @pytest.fixture(scope="module")
    def small_build(tmp_path_factory):
        make("all", "data", tmp_path_factory.mktemp("b"))

    @pytest.fixture(params=["sample", "plain"])
    def either(request):
        return request.getfixturevalue(f"{request.param}_build") if request.param == "sample" else 1

    @pytest.fixture
    def plain_build():
        return 1

    def test_plain():
        assert run_cli("--help").returncode == 0

    def test_uses_sample_build(sample_build):
        pass

    def test_uses_a_fixture_that_calls_make(small_build):
        pass

    def test_calls_make(tmp_path):
        make("all", "data", tmp_path)

    def test_runs_make_itself(tmp_path):
        subprocess.run(["make", "-C", str(tmp_path), "all"])

    def test_parametrized_by_fixture_name(either):
        pass

    @pytest.mark.parametrize("out", ["simpop_build"])
    def test_getfixturevalue(request, out):
        request.getfixturevalue(out)

    def test_unrelated_strings():
        assert "makefile" != "make it"
''')


def test_collection_marks_exactly_the_tests_that_run_make(tmp_path):
    shutil.copy(HERE / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_suite.py").write_text(SUITE)
    res = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-m", "not build",
                          "-p", "no:cacheprovider", str(tmp_path)], capture_output=True, text=True,
                         cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    fast = sorted(line.split("::", 1)[1] for line in res.stdout.splitlines() if "::" in line)
    assert fast == ["test_parametrized_by_fixture_name[plain]", "test_plain",
                    "test_unrelated_strings"], res.stdout


# what runs_make looks at (at module level: a test that held them would be a `build` test)

def _calls(tmp_path):
    from conftest import make

    make("all", "d", tmp_path)


def _nested():
    return [lambda: ["make", "all"]]


def _by_name(request):
    return request.getfixturevalue("sample_build")


def _neither(tmp_path):
    return ["pytest", "-m", "not build", "maker", "make_build"]


def test_runs_make_sees_calls_commands_and_fixture_names():
    assert runs_make(_calls) and runs_make(_nested) and runs_make(_by_name)
    assert not runs_make(_neither) and not runs_make(len)


class _Item:
    """What is_slow reads of a collected test."""

    def __init__(self, module, name, fixtures=()):
        self.fspath, self.name, self.originalname = f"/x/tests/{module}", name, name.split("[")[0]
        self.fixturenames = list(fixtures)


def test_listed_slow_tests_and_tests_of_slow_fixtures_are_slow():
    from conftest import SLOW_FIXTURES, SLOW_TESTS, is_slow

    module, name = sorted(SLOW_TESTS)[0].split("::")
    assert is_slow(_Item(module, name)) and is_slow(_Item(module, f"{name}[a-b]"))
    assert not is_slow(_Item(module, name + "_too")) and not is_slow(_Item("test_other.py", name))
    module, fixtures = sorted(SLOW_FIXTURES.items())[0]
    assert is_slow(_Item(module, "test_any", ["tmp_path", *fixtures]))
    assert not is_slow(_Item("test_other.py", "test_any", fixtures))


def test_every_mark_decorates_a_test():
    """A `@pytest.mark.…` on a helper instead of the test below it (a helper inserted between
    them) marks nothing: the test loses its `build` mark and `make test-fast` runs it."""
    import ast

    misplaced = []
    for path in sorted(HERE.glob("test_*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and not node.name.startswith("test"):
                misplaced += [f"{path.name}::{node.name}" for d in node.decorator_list
                              if ast.unparse(d).startswith("pytest.mark.")]
    assert not misplaced, misplaced
