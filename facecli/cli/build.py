"""facecli build: the plan of `make all` (facecli.plan) on a Dask cluster (facecli.cluster)."""

import contextlib
import logging

import click

from facecli.cli import options as opt
from facecli.cli.runner import run_build_command, say, stage, warn
from facecli.errors import FaceCliError
from facecli.plan import CONSENSUS_SCANS, OPTION_VARS, PLAN


def _option_name(var):
    """--register-opts for make's REGISTER_OPTS."""
    return "--" + var.lower().replace("_", "-")


def _stage_options(func):
    """An option of each of the plan's option variables, for the commands that take it."""
    for var in reversed(OPTION_VARS):
        commands = sorted({s.command[0] for s in PLAN if any(
            getattr(t, "var", None) == var for t in s.command)})
        func = click.option(_option_name(var), var, default="", metavar='"..."',
                            help=f"Options passed to every `facecli {'/'.join(commands)}` "
                                 f"(make's {var}).")(func)
    return func


@click.command("build")
@click.argument("data", type=opt.FolderArg)
@click.argument("out", type=opt.FolderArg)
@click.option("--template", help="The NAME of the template scan (default: DATA/template.txt, "
                                 "else the first scan by name).")
@click.option("--scheduler", metavar="ADDRESS",
              help="A running Dask scheduler (tcp://HOST:8786, or a scheduler JSON file); "
                   "default: a local cluster on this machine.")
@click.option("--workers", type=click.IntRange(1, 1024),
              help="Worker processes of the local cluster (default: the CPU count).")
@click.option("--until", type=click.Choice(["model", "all"]), default="all", show_default=True,
              help="model: stop at model.npz (no synth faces, figures or evaluation).")
@click.option("--consensus-scans", default=CONSENSUS_SCANS, show_default=True, type=click.IntRange(0, None),
              help="How many annotated scans (the first by name) give the template's consensus "
                   "landmarks (make's CONSENSUS_SCANS, e.g. 20; 0: the template's manual ones).")
@click.option("--dry-run", "-n", is_flag=True,
              help="Print the commands the build would run, one per line in an order that "
                   "runs (as `make -n all`), and run nothing.")
@click.option("--leave-out", is_flag=True,
              help="A scan that segment, landmark-auto or register refuses is left out of the "
                   "model with one warning line naming it and why, instead of stopping the "
                   "build (make's LEAVE_OUT=1).")
@click.option("--retries", default=2, show_default=True, type=click.IntRange(0, 100),
              help="Re-run a task this many times when it fails other than by a bad input.")
@_stage_options
@stage(atomic=False)
def build(data, out, template, scheduler, workers, until, consensus_scans, dry_run, leave_out,
          retries, **stage_opts):
    """Build the model from dataset DATA into OUT on a Dask cluster, as `make all DATA=… OUT=…`
    does on one machine: the same commands, options and OUT layout.

    Each per-scan stage is a task on the workers, prune, align and pca one task each (align and
    pca stream the scans, out of core). Without --scheduler a local cluster starts. Every
    output is written atomically: a worker that dies mid-task loses nothing, its tasks run on
    the others. Workers need DATA and OUT at the same paths (a shared file system) and facecli
    installed; give them one thread each (`dask worker --nthreads 1`).
    """
    import uuid

    from facecli import cluster
    from facecli.formats.dataset import check_dataset

    # the scheduler first, before distributed is imported (a second): a scheduler file that is
    # missing or not a scheduler's, or an address where nothing listens, is one line at once
    address = _scheduler_address(scheduler)
    try:
        from distributed import Client, LocalCluster
    except ModuleNotFoundError:
        raise FaceCliError("facecli build needs dask.distributed: pip install "
                           "'dask[distributed]'") from None
    from facecli import plan

    data, out = data.resolve(), out.resolve()
    if out == data or data in out.parents or out in data.parents:
        raise FaceCliError(f"OUT={out} and DATA={data} overlap: keep the build folder outside "
                           "the dataset and the dataset outside it")
    opts = {var: stage_opts[var] for var in OPTION_VARS}
    opts["LEAVE_OUT"] = "1" if leave_out else ""
    allow_outside = "--allow-outside" in opts["CLEAN_OPTS"].split()  # as make passes it to check-data
    from facecli.formats.mesh import dataset_colour
    from facecli.hints import build_form

    with build_form():  # its messages name --clean-opts
        dataset = check_dataset(data, template, allow_outside)

    # make's rule: every scan carries colour, or none does (a shape-only model); a mix is an error
    no_texture = "--no-texture" in opts["CLEAN_OPTS"].split()
    with build_form():  # its message names --clean-opts
        textured = not no_texture and dataset_colour(dataset["scans"], allow_outside) == "textured"
    if not textured:
        say("facecli build: no scan carries colour" + (" (--clean-opts has --no-texture)"
                                                      if no_texture else "") +
            ": a shape-only model (no textures, no texture or combined model)")
    tasks = plan.tasks(data, out, dataset, opts, until, textured, consensus_scans)
    if dry_run:
        import shlex

        for t in tasks:
            click.echo(shlex.join(["facecli", *t.args]))
        return None
    with _quiet_dask_logs():
        client, local = _connect(address, scheduler, workers, Client, LocalCluster)

        def progress(res, done, total):
            if res["code"] == 0:
                lines = [ln for ln in res["stderr"].splitlines() if ln.strip()]
                for line in lines[:-1]:  # what the command said before its report (clean: glTF's
                    say(line)            # metres converted to mm, a warning), as make shows it
                say(f"build [{done}/{total}] " + (lines[-1] if lines else " ".join(res["args"][:2])))

        try:
            with client:
                failed, done = cluster.run(client, tasks, run_build_command, uuid.uuid4().hex[:8],
                                           retries, progress, say=warn)
        finally:
            if local is not None:
                local.close()
    if failed is not None:  # the failed command's own error line and exit code
        error = FaceCliError(f"{cluster.message(failed)} (task {failed['task']})")
        error.exit_code = failed["code"]
        raise error
    workers_note = f"scheduler {scheduler}" if scheduler else "a local cluster"
    return f"build: {len(dataset['names'])} scans, {done} tasks on {workers_note} into {out}"


@contextlib.contextmanager
def _quiet_dask_logs():
    """distributed's, tornado's and asyncio's loggers silent while the build runs: a scheduler
    that dies mid-build makes distributed's client log a traceback of some 30 lines before
    facecli's own line says what happened (cluster.run); a local cluster's are silenced alike."""
    prefixes = ("distributed", "tornado", "asyncio")
    names = [*prefixes, *(n for n in list(logging.root.manager.loggerDict)
                          if n.split(".")[0] in prefixes)]
    saved = {n: logging.getLogger(n).level for n in names}
    for n in names:
        logging.getLogger(n).setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for n, level in saved.items():
            logging.getLogger(n).setLevel(level)


def _scheduler_address(scheduler):
    """The address of --scheduler (an address, or the JSON file of `dask scheduler
    --scheduler-file`), checked to listen (cluster.probe); None for a local cluster."""
    from facecli import cluster

    if not scheduler:
        return None
    address = cluster.scheduler_address(scheduler) if scheduler.endswith(".json") else scheduler
    try:
        cluster.probe(address, scheduler if address != scheduler else None)
    except (OSError, TimeoutError, ValueError) as e:
        raise FaceCliError(f"cannot reach the Dask scheduler {scheduler}: "
                           f"{' '.join(str(e).split())}") from None
    return address


def _connect(address, scheduler, workers, Client, LocalCluster):
    """(client, local cluster or None) for the scheduler at `address` (_scheduler_address of
    --scheduler `scheduler`) or a local cluster of `workers` processes."""
    import os

    local = None
    try:
        if address:
            client = Client(address, timeout="30s")
        else:
            local = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                                 processes=True, host="127.0.0.1", dashboard_address=None,
                                 silence_logs=logging.ERROR)
            client = Client(local)
    except (OSError, TimeoutError, ValueError) as e:
        raise FaceCliError(f"cannot reach the Dask scheduler {scheduler or '(local)'}: "
                           f"{' '.join(str(e).split())}") from None
    return client, local
