"""One OpenBLAS thread for the commands that gain nothing from more.

Which commands those are is facecli.cli.COMMANDS's to say (ONE_THREAD_COMMANDS there);
here: setting the count for a whole process before numpy loads OpenBLAS (one_thread_process),
and for a block of code in a running one (one_blas_thread). The measurements behind the
choice are in docs/accuracy.md and docs/statistics.md.
"""

import contextlib
import glob
import os


def one_thread_process(argv, commands, environ=os.environ):
    """Before numpy is imported: for a command of `commands` (argv prefixes, tuples of the
    words after the program's name; argv: those words) set OPENBLAS_NUM_THREADS=1 in
    `environ`, unless the user chose a count there; returns whether it did. OpenBLAS starts
    its threads when numpy and scipy load it, and their spinning cost each stage's process
    0.1 s of CPU before one_blas_thread could stop them. one_blas_thread then leaves the count
    as it is."""
    if "OPENBLAS_NUM_THREADS" in environ or not one_thread_command(argv, commands):
        return False
    environ["OPENBLAS_NUM_THREADS"] = "1"
    return True


def one_thread_command(argv, commands):
    """Whether argv (words) starts with one of `commands` (tuples of words)."""
    return any(tuple(argv[:len(c)]) == tuple(c) for c in commands)


def _openblas_setters():
    """(set, get) thread-count functions of every OpenBLAS bundled with numpy and scipy (their
    wheels carry one each, scipy's sparse solvers and linalg use their own)."""
    import ctypes
    import importlib.util

    found = []
    for package in ("numpy", "scipy"):
        spec = importlib.util.find_spec(package)
        if spec is None or not spec.origin:
            continue
        root = os.path.dirname(os.path.dirname(spec.origin))
        for path in (glob.glob(os.path.join(root, f"{package}.libs", "*openblas*"))
                     + glob.glob(os.path.join(root, package, ".dylibs", "*openblas*"))):
            lib = ctypes.CDLL(path)
            for prefix in ("scipy_", ""):
                for suffix in ("64_", ""):
                    a, b = f"{prefix}openblas_set_num_threads{suffix}", f"{prefix}openblas_get_num_threads{suffix}"
                    if hasattr(lib, a) and hasattr(lib, b):
                        found.append((getattr(lib, a), getattr(lib, b)))
    return found


@contextlib.contextmanager
def one_blas_thread():
    """One OpenBLAS thread inside the block, unless the user chose (OPENBLAS_NUM_THREADS):
    through the setters of the OpenBLAS libraries bundled with numpy and scipy (without them,
    nothing changes); the previous counts come back afterwards (a host process, e.g. a Dask
    worker running commands in-process, keeps its own)."""
    setters = [] if "OPENBLAS_NUM_THREADS" in os.environ else _openblas_setters()
    before = [get() for _, get in setters]
    for set_threads, _ in setters:
        set_threads(1)
    try:
        yield
    finally:
        for (set_threads, _), count in zip(setters, before):
            set_threads(count)
