"""Whether this process is the facecli program, its quiet signal handling, and its quick exit.

The entry point (facecli.__main__.run) calls become_facecli() before anything else is imported:
from then on SIGINT, SIGTERM and SIGHUP end the process at once and quietly (no traceback from a
Ctrl-C during imports). A host that imports facecli.cli (pytest, a notebook) never calls it and
keeps its own handlers. facecli.cli.runner takes over while a command runs.
"""

import os
import signal

QUIET_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_DEFAULT_HANDLERS = (signal.SIG_DFL, signal.default_int_handler)
is_facecli = False


def exit_quietly(signum, frame):
    os._exit(128 + signum)


def become_facecli():
    """Mark this process as the facecli program and make the signals end it quietly (a
    handler someone else installed, e.g. nohup's SIG_IGN, is kept)."""
    global is_facecli
    is_facecli = True
    for sig in QUIET_SIGNALS:
        if signal.getsignal(sig) in _DEFAULT_HANDLERS:
            signal.signal(sig, exit_quietly)


def exit_now(code):
    """End the process with SystemExit's `code` (None: 0; an int; else printed, 1) without the
    interpreter's tear-down: stdout and stderr flushed, then os._exit. A per-scan stage (its
    outputs complete and closed by then) spends 0.05-0.2 s of CPU freeing its modules and
    arrays one by one otherwise, six times per scan (facecli.__main__). Not while a profiler
    or tracer (cProfile, coverage) runs: they write their results at exit."""
    import sys

    if sys.getprofile() is not None or sys.gettrace() is not None:
        sys.exit(code)
    if code is None or isinstance(code, int):
        status = code or 0
    else:
        print(code, file=sys.stderr)
        status = 1
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can be said
            pass
    os._exit(status)
