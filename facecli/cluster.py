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


def run(client, tasks, runner, token, retries=2, progress=None):
    """Submit `tasks` (facecli.plan.Task) to the Dask `client` and wait for them.

    runner(args, *upstream) runs one command in a worker and returns its result
    ({"args", "code", "stderr"}; code None: not run, as an upstream task failed). token: a
    string that makes this build's task keys unique on the scheduler. progress:
    called with (result, done, total) as each task finishes. Returns (the first failed
    result, or None; the number of tasks done). Tasks that depend on a failed one do not run.
    """
    from distributed import as_completed

    futures, args = {}, {}
    for t in tasks:
        futures[t.key] = client.submit(runner, list(t.args), *[futures[d] for d in t.deps],
                                       key=f"facecli-{t.key}-{token}", retries=retries,
                                       pure=False)
        args[futures[t.key].key] = (t.key, list(t.args))
    done, failed = 0, None
    for fut in as_completed(list(futures.values())):
        try:
            res = fut.result()
        except Exception as e:  # noqa: BLE001 - the cluster gave up on the task (e.g. KilledWorker)
            res = {"args": args[fut.key][1], "code": 1,
                   "stderr": f"facecli build: the cluster gave up on the task: "
                             f"{type(e).__name__}: {' '.join(str(e).split())}"}
        done += 1
        if res["code"] not in (0, None) and failed is None:
            failed = {**res, "task": args[fut.key][0]}
            client.cancel(list(futures.values()))
            break
        if progress is not None:
            progress(res, done, len(futures))
    return failed, done


def message(result):
    """The last line a failed command printed (its one-line error), or a summary."""
    lines = [ln for ln in result["stderr"].splitlines() if ln.strip()]
    return lines[-1] if lines else f"facecli {result['args'][0]}: exit {result['code']}"
