"""OpenBLAS threads for the commands that should not use them.

evaluate makes thousands of small matrix products, which threads slow down (3× on a shared
2-core machine), and its figures then do not depend on the machine's core count. The per-scan
stages (clean, annotate-import, register, prune, crop, texwarp, the registration figure, the
landmark commands) run side by side under `make -j` or on Dask workers: their small products
gain nothing from a second thread, whose busy-waiting cost register 0.5 s of CPU per scan
(3.80 -> 3.29 s, the same wall time; docs/accuracy.md). stats makes hundreds of small SVDs
and r × r products: on the loaded 2-core machine one thread took its 120-face bench from
14.5 s to 4.6 s wall (7.2 -> 2.4 s CPU; docs/statistics.md).
"""

import contextlib
import glob
import os

# the commands (argv after `facecli`) whose stage runs with one OpenBLAS thread (the
# `stage(one_thread=True)` ones; a test holds the two lists equal): as a process of its own,
# such a command starts with OPENBLAS_NUM_THREADS=1 (one_thread_process), because OpenBLAS
# starts its threads when numpy and scipy load it, and their spinning there cost each stage's
# process 0.1 s of CPU before one_blas_thread could stop them (crop 0.42 -> 0.28 s)
ONE_THREAD_COMMANDS = (("clean",), ("annotate-import",), ("register",), ("prune",), ("crop",),
                       ("texwarp",), ("landmark-prior",), ("landmark-auto",),
                       ("landmark-consensus",), ("render", "registration"), ("stats",),
                       ("fit",))


def one_thread_process(argv, environ=os.environ):
    """Before numpy is imported: for a command of ONE_THREAD_COMMANDS (argv: the words after
    the program's name) set OPENBLAS_NUM_THREADS=1 in `environ`, unless the user chose a count
    there; returns whether it did. one_blas_thread then leaves the count as it is."""
    if "OPENBLAS_NUM_THREADS" in environ or not one_thread_command(argv):
        return False
    environ["OPENBLAS_NUM_THREADS"] = "1"
    return True


def one_thread_command(argv):
    """Whether argv (the words after the program's name) runs one of ONE_THREAD_COMMANDS."""
    return any(tuple(argv[:len(c)]) == c for c in ONE_THREAD_COMMANDS)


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
