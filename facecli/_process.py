"""Whether this process is the facecli program, and its quiet signal handling.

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
