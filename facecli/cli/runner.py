"""The machinery every facecli command shares: -q, one-line errors with their exit codes,
all-or-nothing outputs, and signal handling.

Signals (in a facecli process, see facecli._process): before a command starts and after it has finished, SIGINT,
SIGTERM and SIGHUP end the process at once, quietly (nothing is being written); while it runs,
they raise (KeyboardInterrupt, facecli.errors.Interrupted), so its temporary and partial
outputs are removed, and it exits with 128 + the signal number.
"""


import contextlib
import functools
import os
import signal
import sys
import threading
import time

import click

from facecli import _process
from facecli._process import QUIET_SIGNALS, exit_quietly
from facecli.errors import INTERNAL_ERROR, FaceCliError, Interrupted, LimitError, OutputError
from facecli.provenance import forget_inputs

_quiet = [False]  # -q of the command running
_ran = [False]  # whether run_command's command got to its work (not click's --help, --version)


def say(message, stdout=False):
    """Print a command's report line on stderr (a result, e.g. a table: stdout=True, on
    stdout), unless the command runs with -q."""
    if not _quiet[0]:
        click.echo(message, err=not stdout)


def warn(message):
    """Print a warning line on stderr (also with -q: a warning is not a report)."""
    click.echo(message, err=True)


def stage(func=None, *, atomic=True):
    """Decorate a command: -q option, one-line errors with their exit codes, timing.

    With atomic (the default) the command runs inside facecli.formats.atomic.all_or_nothing():
    when it fails or is interrupted, the outputs it had written are removed again (the viewer,
    which saves files on request while it runs, is not atomic). A command that
    facecli.cli.COMMANDS marks for one thread (the per-scan stages) runs with one OpenBLAS
    thread (facecli.blas.one_blas_thread). The command
    returns its report line (or None). Exit codes: facecli.errors.
    """
    if func is None:
        return functools.partial(stage, atomic=atomic)

    @click.option("-q", "--quiet", is_flag=True, help="Print nothing but errors.")
    @functools.wraps(func)
    def wrapper(*args, quiet=False, **kwargs):
        from facecli.formats.atomic import all_or_nothing

        start = time.perf_counter()
        words = _command_words(click.get_current_context(silent=True))
        name = " ".join(["facecli", *words]) if words else \
            f"facecli {func.__name__.replace('_', '-')}"
        from facecli import hints

        hints.running[0] = name.split()[1] if len(name.split()) > 1 else None
        _quiet[0] = quiet
        _ran[0] = True
        group = all_or_nothing() if atomic else contextlib.nullcontext()
        if _one_thread(words):
            from facecli.blas import one_blas_thread

            group = _both(group, one_blas_thread())
        previous = _install_signal_handlers(name, atomic)
        try:
            try:
                with group:
                    message = func(*args, **kwargs)
                    _quiet_signals()  # outputs complete: a signal now just ends the process
            except click.ClickException:
                _quiet_signals()  # a usage error found in a command body: click's own line, exit 2
                raise
            except FaceCliError as e:
                _quiet_signals()
                click.echo(f"{name}: error: {_one_line(e)}", err=True)
                sys.exit(e.exit_code)
            except KeyboardInterrupt as e:
                _quiet_signals()
                signum = getattr(e, "signum", signal.SIGINT)
                click.echo(f"{name}: interrupted ({signal.Signals(signum).name}); "
                           + _kept(atomic), err=True)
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
            say(f"{message} [{time.perf_counter() - start:.2f} s]")

    return wrapper


def _one_thread(words):
    """Whether the command of `words` (_command_words; () when not run by click) is one of
    facecli.cli.ONE_THREAD_COMMANDS."""
    from facecli.blas import one_thread_command
    from facecli.cli import ONE_THREAD_COMMANDS

    return bool(words) and one_thread_command(words, ONE_THREAD_COMMANDS)


@contextlib.contextmanager
def _both(first, second):
    with first, second:
        yield


def _command_words(ctx):
    """The command of click context `ctx` as the user typed it after `facecli`: ('STAGE',) or
    ('GROUP', 'STAGE'); () without a context (None) or at the group itself. Error lines name
    it, and it says whether the command runs with one thread."""
    names = []
    while ctx is not None and ctx.parent is not None:
        names.append(ctx.info_name)
        ctx = ctx.parent
    return tuple(reversed(names))


def _one_line(e):
    return " ".join(str(e).split()) or type(e).__name__


_running = ["facecli", True]  # the command running and whether it is atomic, for the signal
# handler's message


def _kept(atomic):
    """What an interrupted command leaves: nothing (atomic), or the files it saved (the viewer's
    Save PLY, facecli build's finished tasks)."""
    return "no output written" if atomic else "the files it had saved stay"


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
                        f"{_kept(_running[1])}\n".encode())
            os._exit(128 + signum)
        f = f.f_back
    raise Interrupted(signum)


def _install_signal_handlers(name, atomic=True):
    """While a command runs: SIGTERM and SIGHUP (and in a facecli process SIGINT) go to
    _interrupt. Returns the handlers it replaced ({} in a facecli process: no restoring)."""
    _running[:] = [name, atomic]
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {} if _process.is_facecli else {s: signal.getsignal(s) for s in QUIET_SIGNALS}
    for sig in (signal.SIGTERM, signal.SIGHUP):
        # keep nohup's SIG_IGN and a host's own handler
        if signal.getsignal(sig) in (signal.SIG_DFL, exit_quietly):
            signal.signal(sig, _interrupt)
    if signal.getsignal(signal.SIGINT) is exit_quietly:  # only in a facecli process
        signal.signal(signal.SIGINT, _interrupt)
    return previous


def _restore_signal_handlers(previous):
    """Give a host process (pytest, a notebook running a command) its handlers back."""
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def _quiet_signals():
    """After a command (in a facecli process only): signals end the process quietly."""
    if _process.is_facecli and threading.current_thread() is threading.main_thread():
        for sig in QUIET_SIGNALS:
            if signal.getsignal(sig) in (_interrupt, signal.default_int_handler, signal.SIG_IGN):
                signal.signal(sig, exit_quietly)


_ONE_AT_A_TIME = threading.Lock()  # one command at a time per process: commands keep process state


def run_build_command(args, *upstream):
    """run_command for a task of `facecli build`: its messages name options as build takes
    them (--clean-opts "…": facecli.hints)."""
    from facecli.hints import build_form

    with build_form():
        return run_command(args, *upstream)


def run_command(args, *upstream):
    """Run `facecli ARGS…` in this process and return {"args", "code", "stderr"} (a Dask
    worker's task of `facecli build`, bench's warm process).

    upstream: the results of the tasks this one waits for; if one of them failed, this one
    does not run (code None). "ran": False when the command never got to its work (click
    answered --help or --version itself). A command's own failure (a bad input: exit code ≠ 0) is a result,
    not an exception, so that the scheduler does not retry it; anything else raises.
    """
    import io

    if any(u is not None and u.get("code") != 0 for u in upstream):
        return {"args": [str(a) for a in args], "code": None, "stderr": ""}
    from facecli.cli import main

    err = io.StringIO()
    with _ONE_AT_A_TIME, contextlib.redirect_stderr(err):
        forget_inputs()  # the inputs of the command before this one are not its own
        _ran[0] = False
        try:
            main.main(args=[str(a) for a in args], prog_name="facecli", standalone_mode=False)
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except click.ClickException as e:  # a usage error in an option string
            e.show(file=err)
            code = e.exit_code
        ran = _ran[0]
    return {"args": [str(a) for a in args], "code": code, "stderr": err.getvalue(), "ran": ran}
