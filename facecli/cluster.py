"""The pipeline of `make all` as a Dask task graph (`facecli build`).

Each per-scan stage (clean, annotate-import, register and its first pass, crop, texwarp, and
the registration figure) is one task per scan; landmark-consensus, prune, align, pca (and
synth, figures, evaluate) are one task each, depending on the tasks whose outputs they read.
A task runs the facecli command itself, in the worker's process (run_command): the same code,
options and outputs as the Makefile's recipes, the same OUT layout (facecli.formats.build.Build),
the imports paid once per worker instead of once per command. align and pca stream their
inputs (docs/scale.md), so the steps over all scans run out of core on one worker.

Every output is written atomically by its command (facecli.formats.atomic), so a worker that
dies mid-task leaves at most a hidden temporary file, never a half-written output; the
scheduler gives its tasks to the other workers (and `retries` re-runs a task that raised).
Workers must see DATA and OUT at the same paths (a shared file system).
"""

import contextlib
import io
import shlex
import threading
from dataclasses import dataclass, field

from facecli.formats.build import Build

_LOCK = threading.Lock()  # one command at a time per process: commands keep process state


@dataclass(frozen=True)
class Task:
    """One command of the pipeline: key (unique in the graph), argv after `facecli`, the keys
    of the tasks it waits for, and the outputs it writes."""

    key: str
    args: tuple
    deps: tuple = ()
    outputs: tuple = field(default=(), compare=False)


def run_command(args, *upstream):
    """Run `facecli ARGS…` in this process and return {"args", "code", "stderr"}.

    upstream: the results of the tasks this one waits for; if one of them failed, this one
    does not run (code None). A command's own failure (a bad input: exit code ≠ 0) is a result,
    not an exception, so that the scheduler does not retry it; anything else raises.
    """
    import click

    if any(u is not None and u.get("code") != 0 for u in upstream):
        return {"args": list(args), "code": None, "stderr": ""}
    from facecli.cli import main

    err = io.StringIO()
    with _LOCK, contextlib.redirect_stderr(err):
        try:
            main.main(args=[str(a) for a in args], prog_name="facecli", standalone_mode=False)
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except click.ClickException as e:  # a usage error in an option string
            e.show(file=err)
            code = e.exit_code
    return {"args": [str(a) for a in args], "code": code, "stderr": err.getvalue()}


def refine_default(register_opts):
    """make's REFINE: `--refine 20` unless the register options choose --refine themselves."""
    return [] if any(o == "--refine" or o.startswith("--refine=") for o in register_opts) \
        else ["--refine", "20"]


CONSENSUS_SCANS = 0  # make's CONSENSUS_SCANS default (tests/test_cluster.py checks they agree)


def pipeline(data, out, dataset, opts, until="all", textured=True,
             consensus_scans=CONSENSUS_SCANS):
    """The tasks of `make all` for a checked dataset (formats.dataset.check_dataset's dict).

    data, out: Paths (absolute, as the workers see them); opts: dict stage -> option string
    (clean, annotate, auto, register, texwarp, align, pca, evaluate: the Makefile's *_OPTS;
    scans without a landmark file get make's landmark-prior / landmark-auto tasks);
    until: "model" stops at model.npz (no synth, figures or evaluation); textured: False for a
    dataset whose scans carry no colour (make's shape-only model: no texwarp, align without
    --textures); consensus_scans: make's CONSENSUS_SCANS (0: the template's manual landmarks).
    Returns the tasks in an order where each comes after those it waits for.
    """
    b = Build(out)
    o = {k: shlex.split(v or "") for k, v in opts.items()}
    names, template = dataset["names"], dataset["template"]
    tasks = []

    def add(key, args, deps=(), outputs=()):
        tasks.append(Task(key, tuple(str(a) for a in args), tuple(deps),
                          tuple(str(p) for p in outputs)))
        return key

    marked = dataset["landmarks"]
    for n in names:
        add(f"clean-{n}", ["clean", dataset["scans"][n], "-o", b.clean(n), *o.get("clean", [])],
            outputs=[b.clean(n)])
    for n in names:
        if n in marked:
            add(f"landmarks-{n}", ["annotate-import", marked[n], "--mesh", b.clean(n),
                                   "-o", b.landmarks(n), *o.get("annotate", [])],
                [f"clean-{n}"], [b.landmarks(n)])
    auto = [n for n in names if n not in marked]
    if auto:  # make's landmark-prior over the annotated scans, then landmark-auto per scan
        prior = b.landmark_prior
        annotated = [n for n in names if n in marked and n != template]
        add("landmark-prior", ["landmark-prior", b.clean(template), b.landmarks(template),
                               *[p for n in annotated for p in (b.clean(n), b.landmarks(n))],
                               "-o", prior],
            [f"{s}-{n}" for n in [template, *annotated] for s in ("clean", "landmarks")],
            [prior])
        for n in auto:
            add(f"landmarks-{n}", ["landmark-auto", b.clean(n), "--template", b.clean(template),
                                   "--prior", prior, "-o", b.landmarks(n), *o.get("auto", [])],
                [f"clean-{n}", f"clean-{template}", "landmark-prior"], [b.landmarks(n)])
    reg_opts = o.get("register", [])
    refine = [*refine_default(reg_opts), *reg_opts]
    # make's consensus: a first pass over the first consensus_scans annotated scans, then the
    # template's landmarks where those scans' own lie on it
    first = [n for n in names if n in marked and n != template][:consensus_scans]
    template_lm, template_lm_task = b.landmarks(template), f"landmarks-{template}"
    for n in first:
        add(f"first-{n}", ["register", b.clean(template), b.landmarks(template), b.clean(n),
                           b.landmarks(n), "-o", b.first(n), *refine],
            sorted({f"clean-{template}", f"landmarks-{template}", f"clean-{n}",
                    f"landmarks-{n}"}), [b.first(n)])
    if first:
        template_lm, template_lm_task = b.consensus_landmarks, "consensus"
        add("consensus", ["landmark-consensus", b.clean(template), b.landmarks(template),
                          *[p for n in first for p in (b.first(n), b.landmarks(n))],
                          "-o", template_lm],
            [f"clean-{template}", f"landmarks-{template}", *[f"first-{n}" for n in first],
             *[f"landmarks-{n}" for n in first]], [template_lm])
    for n in names:
        lm, lm_task = (template_lm, template_lm_task) if n == template else \
            (b.landmarks(n), f"landmarks-{n}")
        add(f"register-{n}", ["register", b.clean(template), template_lm, b.clean(n), lm,
                              "-o", b.full(n), *refine],
            sorted({f"clean-{template}", template_lm_task, f"clean-{n}", lm_task}), [b.full(n)])
    add("prune", ["prune", *[b.full(n) for n in names], "--template", b.clean(template),
                  "--template-landmarks", template_lm, "-o", b.template],
        [f"register-{n}" for n in names] + [template_lm_task],
        [b.template, b.template_landmarks, b.template.with_suffix(".texels.npz")])  # texels_path
    for n in names:
        add(f"crop-{n}", ["crop", b.full(n), "--template", b.template, "-o", b.registered(n)],
            [f"register-{n}", "prune"], [b.registered(n)])
        if not textured:
            continue
        add(f"texwarp-{n}", ["texwarp", b.clean(n), b.landmarks(n), "--template", b.template,
                             "--registered", b.registered(n), "-o", b.texture(n),
                             *o.get("texwarp", [])],
            [f"clean-{n}", f"landmarks-{n}", f"crop-{n}", "prune"], [b.texture(n)])
    textures = ["--textures", b.out / "textures"] if textured else []
    add("align", ["align", *[b.registered(n) for n in names], *textures, "--template",
                  b.template, "-o", b.aligned, *o.get("align", [])],
        [f"crop-{n}" for n in names] + [f"texwarp-{n}" for n in names if textured] + ["prune"],
        [b.aligned])
    add("pca", ["pca", b.aligned, "-o", b.model, *o.get("pca", [])], ["align"],
        [b.model, b.out / "model.csv"])
    if until == "model":
        return tasks
    add("synth", ["synth", b.model, "--modes", "3", "--sd", "3", "-o", b.out / "synth" /
                  "face.ply"], ["pca"])
    add("synth-mean", ["synth", b.model, "-o", b.out / "synth" / "mean.ply"], ["pca"])
    add("figures", ["render", "figures", b.model, "--landmarks", b.template_landmarks, "-o",
                    b.figures], ["pca", "prune"])
    for n in names:
        add(f"figure-{n}", ["render", "registration", b.registered(n), b.clean(n),
                            "--landmarks", b.landmarks(n), "--template-landmarks",
                            b.template_landmarks, "-o", b.figures / f"registration_{n}.png"],
            [f"crop-{n}", f"clean-{n}", f"landmarks-{n}", "prune"])
    add("evaluate", ["evaluate", b.out, "--data", data, "-o", b.evaluation,
                     *o.get("evaluate", [])],
        ["pca", "align", "prune", *[f"crop-{n}" for n in names]], [b.evaluation])
    return tasks


def run(client, tasks, token, retries=2, progress=None):
    """Submit `tasks` to the Dask `client` and wait for them.

    token: a string that makes this build's task keys unique on the scheduler. progress:
    called with (result, done, total) as each task finishes. Returns (the first failed
    result, or None; the number of tasks done). Tasks that depend on a failed one do not run.
    """
    from distributed import as_completed

    futures, args = {}, {}
    for t in tasks:
        futures[t.key] = client.submit(run_command, list(t.args), *[futures[d] for d in t.deps],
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
