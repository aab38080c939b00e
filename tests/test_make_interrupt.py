"""Interrupted builds: `make all` killed mid-stage (SIGTERM, then SIGINT, to the whole process
group, as a terminal or a CI runner does) leaves no temporary or partial file behind, and
re-running make finishes with every output byte-identical to an uninterrupted build's."""

import os
import signal
import subprocess
import time

from make_support import ROOT, assert_same_build, make_command, make_env, reference_out, small_dataset, tree


def _terminal_signals():
    """In make's process before it starts: SIGINT and SIGTERM at their defaults, as under a
    terminal. A shell that starts `make test` in the background without job control (`cmd &` in
    a script) hands every process below it SIGINT ignored, and make keeps a signal ignored that
    was ignored when it started: it would finish the build whenever no facecli process happened
    to be running when the signal came."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _run_until(data, out, trigger, sig, timeout=300):
    """Start `make -j2 all`; when a file matching glob `trigger` appears under OUT (the build
    is then in the middle of the next stages), send `sig` to make's process group. Returns
    make's exit code and whether the signal was sent before make finished."""
    proc = subprocess.Popen(make_command(data, out, 2), cwd=ROOT, env=make_env(),
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_terminal_signals)
    start, sent = time.monotonic(), False
    while proc.poll() is None and time.monotonic() - start < timeout:
        if list(out.glob(trigger)):
            time.sleep(0.3)  # let the next stage's processes start their work
            os.killpg(proc.pid, sig)
            sent = True
            break
        time.sleep(0.05)
    try:
        proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return proc.returncode, sent


def test_killed_make_resumes_to_identical_results(tmp_path_factory):
    data = small_dataset(tmp_path_factory)
    with reference_out(tmp_path_factory) as (reference, out):
        # SIGTERM while the first registrations run, SIGINT while textures are warped
        for trigger, sig in (("landmarks/*.json", signal.SIGTERM),
                             ("textures/*.exr", signal.SIGINT)):
            code, sent = _run_until(data, out, trigger, sig)
            assert sent and code != 0, f"make was not interrupted by {sig.name} (exit {code})"
            # hidden files are temporary ones, but for the Makefile's own .colour.mk (an output)
            # and its stamps of the steps that keep unchanged files (docs/makefile.md)
            leftovers = [p for p in tree(out) if os.path.basename(p).startswith(".")
                         and os.path.basename(p) not in (".colour.mk", ".pruned", ".landmark_prior",
                                                         ".consensus")]
            assert not leftovers, f"temporary files left after {sig.name}: {leftovers}"
        res = subprocess.run(make_command(data, out, 2), cwd=ROOT, env=make_env(),
                             capture_output=True, text=True)
        assert res.returncode == 0, res.stderr[-3000:]
        assert_same_build(reference, out)
