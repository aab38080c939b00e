"""`facecli build`'s runner: the tasks of the plan (facecli.plan) on a Dask cluster.

Each per-scan stage is one task per scan; the steps over all scans are one task each, waiting
for the tasks whose outputs they read (the plan's edges). A task runs the facecli command in the
worker's process (the `runner` that cli/build.py passes: facecli.cli.runner.run_command): the
same code, options and outputs as the Makefile's recipes, the same OUT layout, the imports paid
once per worker instead of once per command. align and pca stream their inputs
(docs/scale.md), so the steps over all scans run out of core on one worker.

Every output is written atomically by its command (facecli.formats.atomic), so a worker that
dies mid-task leaves at most a hidden temporary file, never a half-written output; the
scheduler gives its tasks to the other workers (and `retries` re-runs a task that raised).
Workers must see DATA and OUT at the same paths (a shared file system).
"""


SCHEDULER_FILE_MAX_BYTES = 1 << 20  # `dask scheduler --scheduler-file` writes a few hundred bytes
_SCHEMES = ("tcp://", "tls://", "inproc://", "ucx://", "ws://", "wss://")


def scheduler_address(path):
    """The address in the JSON file of `dask scheduler --scheduler-file PATH`, read once.

    distributed's own reader waits for a missing file forever (it polls for the scheduler to
    write it) and fails late, with a traceback of its own, on one that is not JSON: facecli
    reads it itself and says at once what is wrong (InputError)."""
    import json
    from pathlib import Path

    from facecli.errors import InputError

    what = "want the JSON file that dask scheduler --scheduler-file FILE writes"
    p = Path(path)
    if not p.exists():
        raise InputError(f"{path}: no such scheduler file (start the scheduler first: dask "
                         f"scheduler --scheduler-file {path}; or give tcp://HOST:PORT)")
    if not p.is_file():
        raise InputError(f"{path}: not a file ({what})")
    with open(p, "rb") as f:
        raw = f.read(SCHEDULER_FILE_MAX_BYTES + 1)
    if len(raw) > SCHEDULER_FILE_MAX_BYTES:
        raise InputError(f"{path}: not a scheduler file (larger than 1 MiB; {what})")
    try:
        info = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise InputError(f"{path}: not a scheduler file (not JSON; {what})") from None
    address = info.get("address") if isinstance(info, dict) else None
    if not isinstance(address, str) or not address.startswith(_SCHEMES) or \
            len(address.split()) != 1:
        raise InputError(f"{path}: not a scheduler file (no \"address\": \"tcp://HOST:PORT\"; "
                         f"{what})")
    return address


def probe(address, source=None):
    """Fail at once (FaceCliError) when nothing listens at a tcp:// `address` (refused, or an
    unknown host): distributed would retry for its whole connect timeout (30 s) first. A
    scheduler file left behind by a scheduler that has stopped names such an address. Other
    schemes, and a host that does not answer, are left to distributed."""
    import socket

    from facecli.errors import FaceCliError

    if not address.startswith("tcp://"):
        return
    host, _, port = address[len("tcp://"):].rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit():
        return
    where = f" (named in {source})" if source else ""
    try:
        with socket.create_connection((host, int(port)), timeout=5):
            return
    except ConnectionRefusedError:
        raise FaceCliError(f"cannot reach the Dask scheduler {address}{where}: nothing listens "
                           "there (is the scheduler running?)") from None
    except socket.gaierror:
        raise FaceCliError(f"cannot reach the Dask scheduler {address}{where}: unknown host "
                           f"{host!r}") from None
    except OSError:  # a timeout, no route: distributed says what it finds
        return


WORKER_CHECK_S = 1.0  # how often run() looks at the cluster's workers while it waits


def _workers(client):
    """The addresses of the cluster's workers (a set; None when the scheduler cannot say)."""
    try:
        return set(client.scheduler_info().get("workers", {}))
    except Exception:  # noqa: BLE001 - a scheduler going away: run() finds out from the futures
        return None


def run(client, tasks, runner, token, retries=2, progress=None, say=None):
    """Submit `tasks` (facecli.plan.Task) to the Dask `client` and wait for them.

    runner(args, *upstream) runs one command in a worker and returns its result
    ({"args", "code", "stderr"}; code None: not run, as an upstream task failed). token: a
    string that makes this build's task keys unique on the scheduler. progress:
    called with (result, done, total) as each task finishes. say: called with a line when a
    worker leaves the cluster (its tasks run again on the others). Returns (the first failed
    result, or None; the number of tasks done). Tasks that depend on a failed one do not run.
    """
    import time

    from distributed import as_completed

    futures, args = {}, {}
    for t in tasks:
        futures[t.key] = client.submit(run_task, runner, list(t.args), list(t.outputs),
                                       list(t.options), t.keeps,
                                       *[futures[d] for d in t.deps],
                                       key=f"facecli-{t.key}-{token}", retries=retries,
                                       pure=False)
        args[futures[t.key].key] = (t.key, list(t.args))
    done, failed = 0, None
    workers, checked = _workers(client), time.monotonic()
    for fut in _finished(as_completed(list(futures.values()))):
        if fut is None:  # nothing finished for a while: has a worker gone?
            if say is not None and time.monotonic() - checked >= WORKER_CHECK_S:
                now, checked = _workers(client), time.monotonic()
                if workers is not None and now is not None and workers - now:
                    say(f"facecli build: {len(workers - now)} worker(s) left the cluster "
                        f"({', '.join(sorted(workers - now))}; {len(now)} remain): their "
                        "tasks run again on the others")
                workers = now if now is not None else workers
            continue
        try:
            res = fut.result()
        except Exception as e:  # noqa: BLE001 - the cluster gave up on the task (e.g. KilledWorker)
            text = " ".join(str(e).split())
            # CommClosedError (an OSError) while gathering a result, or the futures cancelled as
            # the client lost the scheduler: the cluster is gone, not the task
            if isinstance(e, OSError) or "scheduler-connection-lost" in text or \
                    client.status not in ("running", "connecting"):
                text = ("lost the connection to the Dask scheduler (it stopped, or the network "
                        "failed): nothing written is lost, run the build again")
            else:
                text = f"the cluster gave up on the task: {type(e).__name__}: {text}"
            res = {"args": args[fut.key][1], "code": 1, "stderr": text}
        done += 1
        if res["code"] not in (0, None) and failed is None:
            failed = {**res, "task": args[fut.key][0]}
            client.cancel(list(futures.values()))
            break
        if progress is not None:
            progress(res, done, len(futures))
    return failed, done


def _finished(completed, poll=0.2):
    """The futures of a distributed as_completed as they finish, and None after each `poll`
    seconds in which none did."""
    import time

    while not completed.is_empty():
        batch = completed.next_batch(block=False)
        if not batch:
            yield None
            time.sleep(poll)
        yield from batch


def _stat(path):
    import os

    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns, st.st_size


def run_task(runner, args, outputs, options, keeps, *upstream):
    """runner(args, *upstream) in a worker, and a failure of the task itself when it exited 0
    but wrote none of its `outputs` (an option string holding --help, say): the task that ran
    nothing fails as itself, not the next one as the one missing its input. keeps: a step that
    leaves unchanged outputs as they are (then they need only exist)."""
    before = {p: _stat(p) for p in outputs}
    res = runner(args, *upstream)
    if res.get("code") != 0 or not outputs:
        return res
    after = {p: _stat(p) for p in outputs}
    written = [p for p in outputs if after[p] is not None and (keeps or after[p] != before[p])]
    if written and res.get("ran", True):
        return res
    given = [f"--{v.lower().replace('_', '-')}" for v in options]
    where = f" in {' or '.join(given)}" if given else ""
    missing = f"wrote none of its outputs ({outputs[0]}{' …' if len(outputs) > 1 else ''})"
    if not res.get("ran", True):  # click answered --help or --version: a usage error, exit 2
        line, code = f"facecli {args[0]}: ran nothing (an option such as --help{where}?): {missing}", 2
    else:
        line, code = f"facecli {args[0]}: exited 0 but {missing}", 1
    return {**res, "code": code, "stderr": res.get("stderr", "") + line + "\n"}


def message(result):
    """The last line a failed command printed (its one-line error), or a summary."""
    lines = [ln for ln in result["stderr"].splitlines() if ln.strip()]
    return lines[-1] if lines else f"facecli {result['args'][0]}: exit {result['code']}"
