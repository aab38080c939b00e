"""The machinery every facecli command shares: -q, one-line errors with their exit codes,
all-or-nothing outputs, and signal handling.

Signals (in a facecli process): before a command starts and after it has finished, SIGINT,
SIGTERM and SIGHUP end the process at once, quietly (nothing is being written); while it runs,
they raise (KeyboardInterrupt, facecli.errors.Interrupted), so its temporary and partial
outputs are removed, and it exits with 128 + the signal number.
"""


import os
import signal
import sys


def _exit_quietly(signum, frame):
    os._exit(128 + signum)


def _is_facecli_process():
    """True when this process is the facecli program (its console script or `python -m
    facecli`), not a host that imports facecli.cli (pytest, a notebook)."""
    arg0 = sys.argv[0] if sys.argv and sys.argv[0] else ""
    name, parent = os.path.basename(arg0), os.path.basename(os.path.dirname(arg0))
    return name == "facecli" or (name == "__main__.py" and parent == "facecli")


_QUIET_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_DEFAULT_HANDLERS = (signal.SIG_DFL, signal.default_int_handler)
if _is_facecli_process():  # first thing: a Ctrl-C while Python imports gives no traceback
    for _sig in _QUIET_SIGNALS:
        if signal.getsignal(_sig) in _DEFAULT_HANDLERS:
            signal.signal(_sig, _exit_quietly)

import contextlib  # noqa: E402
import functools  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import click

from facecli.errors import (INTERNAL_ERROR, FaceCliError, Interrupted, LimitError,
                            OutputError)


def _say(ctx_quiet, message):
    if not ctx_quiet:
        click.echo(message, err=True)


def stage(func):
    """Decorate a command: -q option, one-line errors with their exit codes, timing.

    The command runs inside facecli.formats.atomic.all_or_nothing(): when it fails or is
    interrupted, the outputs it had written are removed again. Exit codes: facecli.errors.
    """

    @click.option("-q", "--quiet", is_flag=True, help="Print nothing but errors.")
    @functools.wraps(func)
    def wrapper(*args, quiet=False, **kwargs):
        from facecli.formats.atomic import all_or_nothing

        start = time.perf_counter()
        name = _command_name(func)
        # the interactive viewer saves files on request while it runs: those stay
        group = contextlib.nullcontext() if func.__name__ == "view" else all_or_nothing()
        previous = _install_signal_handlers(name)
        try:
            try:
                with group:
                    message = func(*args, **kwargs)
                    _quiet_signals()  # outputs complete: a signal now just ends the process
            except FaceCliError as e:
                _quiet_signals()
                click.echo(f"{name}: error: {_one_line(e)}", err=True)
                sys.exit(e.exit_code)
            except KeyboardInterrupt as e:
                _quiet_signals()
                signum = getattr(e, "signum", signal.SIGINT)
                click.echo(f"{name}: interrupted ({signal.Signals(signum).name}); "
                           "no output written", err=True)
                sys.exit(128 + signum)
            except MemoryError:
                _quiet_signals()
                click.echo(f"{name}: error: out of memory (inputs too large for this machine; "
                           "see the --max-vertices and --max-texels limits)", err=True)
                sys.exit(LimitError.exit_code)
            except OSError as e:
                _quiet_signals()
                where = f"{e.filename}: " if e.filename else ""
                click.echo(f"{name}: error: {where}{e.strerror or e}", err=True)
                sys.exit(OutputError.exit_code)
            except Exception as e:  # noqa: BLE001 - a bug: still one line, never a traceback
                _quiet_signals()
                if os.environ.get("FACECLI_DEBUG"):
                    raise
                click.echo(f"{name}: internal error: {type(e).__name__}: {_one_line(e)} "
                           "(a bug in facecli; FACECLI_DEBUG=1 shows the traceback)", err=True)
                sys.exit(INTERNAL_ERROR)
        finally:
            _restore_signal_handlers(previous)
        if message:
            _say(quiet, f"{message} [{time.perf_counter() - start:.2f} s]")

    return wrapper


def _command_name(func):
    """'facecli STAGE' (or 'facecli GROUP STAGE') as the user typed it, for error lines."""
    ctx = click.get_current_context(silent=True)
    names = []
    while ctx is not None and ctx.parent is not None:
        names.append(ctx.info_name)
        ctx = ctx.parent
    return " ".join(["facecli", *reversed(names)]) if names else \
        f"facecli {func.__name__.replace('_', '-')}"


def _one_line(e):
    return " ".join(str(e).split()) or type(e).__name__


_running = ["facecli"]  # the name of the command running, for the signal handler's message


def _interrupt(signum, frame):
    """Signal handler while a command runs: unwind like Ctrl-C (Interrupted, a
    KeyboardInterrupt), so temporary and partial outputs go. Inside an import, where an
    exception would break a compiled module's initialization (pybind11 aborts), remove them
    here and end the process at once instead."""
    signal.signal(signum, signal.SIG_IGN)  # a second signal must not interrupt the cleanup
    f = frame
    while f is not None:
        if f.f_code.co_filename.startswith("<frozen importlib"):
            from facecli.formats.atomic import abandon

            abandon()
            os.write(2, f"{_running[0]}: interrupted ({signal.Signals(signum).name}); "
                        "no output written\n".encode())
            os._exit(128 + signum)
        f = f.f_back
    raise Interrupted(signum)


def _install_signal_handlers(name):
    """While a command runs: SIGTERM and SIGHUP (and in a facecli process SIGINT) go to
    _interrupt. Returns the handlers it replaced ({} in a facecli process: no restoring)."""
    _running[0] = name
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {} if _is_facecli_process() else {s: signal.getsignal(s) for s in _QUIET_SIGNALS}
    for sig in (signal.SIGTERM, signal.SIGHUP):
        # keep nohup's SIG_IGN and a host's own handler
        if signal.getsignal(sig) in (signal.SIG_DFL, _exit_quietly):
            signal.signal(sig, _interrupt)
    if signal.getsignal(signal.SIGINT) is _exit_quietly:  # only in a facecli process
        signal.signal(signal.SIGINT, _interrupt)
    return previous


def _restore_signal_handlers(previous):
    """Give a host process (pytest, a notebook running a command) its handlers back."""
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def _quiet_signals():
    """After a command (in a facecli process only): signals end the process quietly."""
    if _is_facecli_process() and threading.current_thread() is threading.main_thread():
        for sig in _QUIET_SIGNALS:
            if signal.getsignal(sig) in (_interrupt, signal.default_int_handler, signal.SIG_IGN):
                signal.signal(sig, _exit_quietly)
