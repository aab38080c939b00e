"""The pipeline as data: every task of a build, written once, and the runners' views of it.

PLAN is the list of stages of `make all`, in order. A stage names its command (argv after
`facecli`), the files it reads and writes by the build layout (facecli.formats.build.Build, the
dataset folder), the option variables it depends on (`REGISTER_OPTS` …) and whether it runs
once per scan (of which scans) or once over all of them. Three runners read it:

- the Makefile includes `plan.mk`, the rules this module writes (`make plan`: make_rules());
- `facecli build` runs tasks() on a Dask cluster (facecli.cluster);
- `make bench` times tasks() of one scan (bench/bench.py).

The edges between tasks follow from their files, as in make: a task waits for the tasks that
write the files it reads. Adding a stage is one Stage here plus its command's module
(docs/architecture.md, "How to add a stage").

A stage's words are tokens that render both as make text and as paths of one build:
File (a file of the build or the dataset, of the task's own scan, of the template scan, fixed,
or of every scan of a set), Source (the scan's own file in DATA/scans or DATA/landmarks, by its
suffix), Each (those files for every scan of a set), Opts (an option string, split into words),
Flag (words when a flag variable is set: LEAVE_OUT), When (words only for a textured build),
Choice and IfTemplate (one of two words).
"""

import shlex
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from facecli.formats.build import Build
from facecli.formats.dataset import LANDMARK_SUFFIXES, SCAN_SUFFIXES

# the scan sets a stage can run for (the Makefile computes the same sets from the dataset):
# NAMES every scan; MARKED those with a landmark file; AUTO_NAMES those without (landmark-auto);
# ANNOTATED the marked ones besides the template; CONSENSUS_NAMES the first CONSENSUS_SCANS of
# ANNOTATED (a first registration pass for the template's consensus landmarks)
SETS = ("NAMES", "MARKED", "AUTO_NAMES", "ANNOTATED", "CONSENSUS_NAMES")

# make's option variables (stage option strings; `facecli build --register-opts` …), in order
OPTION_VARS = ("CLEAN_OPTS", "ANNOTATE_OPTS", "SEGMENT_OPTS", "AUTO_OPTS", "REGISTER_OPTS", "PRUNE_OPTS",
               "TEXWARP_OPTS", "ALIGN_OPTS", "PCA_OPTS", "EVALUATE_OPTS")

CONSENSUS_SCANS = 0  # make's CONSENSUS_SCANS default: the template's manual landmarks

# make's flag variables (empty or 1; `facecli build --leave-out` …): FLAG_VARS[VAR] the words a
# stage's Flag(VAR) gives when set. LEAVE_OUT: a scan that segment, landmark-auto or register
# refuses is left out of the model with a warning (formats.leftout) instead of stopping the build
FLAG_VARS = {"LEAVE_OUT": ("--leave-out",)}

_MAKE_OUT, _MAKE_DATA = Build(Path("$(OUT)")), Path("$(DATA)")


# --- tokens ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class File:
    """A file: at(build, data, NAME) -> Path. of: whose NAME — "scan" (the task's own),
    "template", "" (a fixed file: NAME unused) or a set of SETS (every scan of it, in order)."""

    at: Callable
    of: str = "scan"


@dataclass(frozen=True)
class Source:
    """The scan's own file in DATA/`folder` (scans or landmarks), whichever suffix it has."""

    folder: str


@dataclass(frozen=True)
class Each:
    """`files` (File of "scan") for every scan of the set `of`, scan by scan."""

    of: str
    files: tuple


@dataclass(frozen=True)
class Present:
    """Those of the files of `token` that exist (make's $(wildcard)): inputs nothing writes."""

    token: object


@dataclass(frozen=True)
class Opts:
    """The option string of make variable `var`, split into words as the shell does."""

    var: str


@dataclass(frozen=True)
class Default:
    """`words` unless the option string of `var` names one of `options` itself."""

    var: str
    options: tuple
    words: tuple


@dataclass(frozen=True)
class Flag:
    """FLAG_VARS[`var`]'s words when make's flag variable `var` is set (1), else none."""

    var: str


@dataclass(frozen=True)
class When:
    """`words` only when the build is textured (its scans carry colour)."""

    words: tuple


@dataclass(frozen=True)
class Choice:
    """`then` when the scan set `of` is not empty, else `other`."""

    of: str
    then: object
    other: object


@dataclass(frozen=True)
class IfTemplate:
    """`then` for the template scan's task, `other` for every other scan's."""

    then: object
    other: object


@dataclass(frozen=True)
class Stage:
    """One step of the pipeline.

    key: its name (task keys, make comments); command: argv after `facecli` (tokens);
    inputs: the files it reads (make's prerequisites; the edges); outputs: the files it writes;
    scans: the set of SETS it runs once per scan of ("": once over all scans); options: make
    variables whose stamps (OUT/.opts/VAR) are prerequisites; keep: a stamp file, for a step that
    leaves its outputs untouched when their bytes would not change (make then looks at their own
    times); when: "" always, "auto" / "consensus" (only when AUTO_NAMES / CONSENSUS_NAMES is not
    empty), "textured", or "all" (not with `facecli build --until model`); note: a make recipe
    line first (a message of make's own).
    """

    key: str
    command: tuple
    inputs: tuple
    outputs: tuple
    scans: str = ""
    options: tuple = ()
    keep: File | None = None
    when: str = ""
    note: str = ""


def _out(method, *args):
    """File at Build.`method`(NAME or *args)."""
    return lambda b, d, n: getattr(b, method)(*(args or (n,)))


def _prop(name):
    return lambda b, d, n: getattr(b, name)


def scan_file(method):
    return File(_out(method))


def template_file(method):
    return File(_out(method), "template")


def fixed(name):
    return File(_prop(name), "")


CLEAN, LANDMARKS, FULL = scan_file("clean"), scan_file("landmarks"), scan_file("full")
SEGMENT = scan_file("segment")
REGISTERED, TEXTURE = scan_file("registered"), scan_file("texture")
TEMPLATE_SCAN, TEMPLATE_MARKS = template_file("clean"), template_file("landmarks")
PRUNED, PRUNED_MARKS, MODEL, ALIGNED = (fixed(p) for p in ("template", "template_landmarks",
                                                          "model", "aligned"))
PRIOR, CONSENSUS = fixed("landmark_prior"), fixed("consensus_landmarks")
# the template's landmarks every registration warps from: the consensus, or the manual ones
TEMPLATE_LM = Choice("CONSENSUS_NAMES", CONSENSUS, TEMPLATE_MARKS)
OUT_DIR, DATA_DIR = File(lambda b, d, n: b.out, ""), File(lambda b, d, n: d, "")
REFINE = Default("REGISTER_OPTS", ("--refine",), ("--refine", "20"))
LEAVE_OUT = Flag("LEAVE_OUT")  # the stages that may refuse a scan: leave it out instead
FIGURES = tuple(File(_out("figure", f"{k}_{p}.png"), "") for k in ("modes", "variance")
                for p in ("combined", "shape", "texture"))
# the mean face and mode 1 at -3 and +3 s.d. (modes 2 and 3 too, when the model has them)
SYNTH = tuple(File(_out("synth", f), "") for f in ("mean.ply", "face_mode1_-3sd.ply",
                                                     "face_mode1_+3sd.ply"))

PLAN = (
    Stage("clean", ("clean", Source("scans"), "-o", CLEAN, Opts("CLEAN_OPTS")),
          (Source("scans"),), (CLEAN,), "NAMES", ("CLEAN_OPTS",)),
    Stage("annotate-import", ("annotate-import", Source("landmarks"), "--mesh", CLEAN, "-o",
                              LANDMARKS, Opts("ANNOTATE_OPTS")),
          (Source("landmarks"), CLEAN), (LANDMARKS,), "MARKED", ("ANNOTATE_OPTS",)),
    # every scan's face found from the template: each vertex labelled face, hair, other
    # skin or clothing (a scan with a landmark file placed by it, one without by a search)
    Stage("segment", ("segment", CLEAN, "--template", TEMPLATE_SCAN, "--template-landmarks",
                      TEMPLATE_MARKS, "--landmarks", LANDMARKS, "-o", SEGMENT,
                      Opts("SEGMENT_OPTS")),
          (CLEAN, TEMPLATE_SCAN, TEMPLATE_MARKS, LANDMARKS), (SEGMENT,), "MARKED",
          ("SEGMENT_OPTS", "TEMPLATE")),
    Stage("segment-auto", ("segment", CLEAN, "--template", TEMPLATE_SCAN, "--template-landmarks",
                           TEMPLATE_MARKS, "-o", SEGMENT, LEAVE_OUT, Opts("SEGMENT_OPTS")),
          (CLEAN, TEMPLATE_SCAN, TEMPLATE_MARKS), (SEGMENT,), "AUTO_NAMES",
          ("SEGMENT_OPTS", "TEMPLATE", "LEAVE_OUT"), when="auto"),
    # scans without a landmark file: where the template and every annotated scan put the nine
    # landmarks on the template, then each such scan's own from a registration without them
    Stage("landmark-prior", ("landmark-prior", TEMPLATE_SCAN, TEMPLATE_MARKS,
                             Each("ANNOTATED", (CLEAN, LANDMARKS)), "-o", PRIOR),
          (TEMPLATE_SCAN, TEMPLATE_MARKS, Each("ANNOTATED", (CLEAN, LANDMARKS))), (PRIOR,),
          options=("TEMPLATE",), keep=fixed("landmark_prior_ran"), when="auto"),
    Stage("landmark-auto", ("landmark-auto", CLEAN, "--template", TEMPLATE_SCAN, "--prior", PRIOR,
                            "--segment", SEGMENT, "-o", LANDMARKS, LEAVE_OUT, Opts("AUTO_OPTS")),
          (CLEAN, TEMPLATE_SCAN, PRIOR, SEGMENT), (LANDMARKS,), "AUTO_NAMES",
          ("AUTO_OPTS", "TEMPLATE", "LEAVE_OUT")),
    # with CONSENSUS_SCANS: a first pass registers those scans from the template's manual
    # landmarks; landmark-consensus puts the template's where those scans' own lie on it
    Stage("first", ("register", TEMPLATE_SCAN, TEMPLATE_MARKS, CLEAN, LANDMARKS, "-o",
                    scan_file("first"), REFINE, Opts("REGISTER_OPTS")),
          (TEMPLATE_SCAN, TEMPLATE_MARKS, CLEAN, LANDMARKS), (scan_file("first"),),
          "CONSENSUS_NAMES", ("REGISTER_OPTS", "TEMPLATE")),
    Stage("landmark-consensus", ("landmark-consensus", TEMPLATE_SCAN, TEMPLATE_MARKS,
                                 Each("CONSENSUS_NAMES", (scan_file("first"), LANDMARKS)),
                                 "-o", CONSENSUS),
          (TEMPLATE_SCAN, TEMPLATE_MARKS, Each("CONSENSUS_NAMES", (scan_file("first"), LANDMARKS))),
          (CONSENSUS,), options=("CONSENSUS_SCANS",), keep=fixed("consensus_ran"),
          when="consensus"),
    # every scan against the full (cleaned) template, refined unless REGISTER_OPTS sets --refine
    # (the template onto itself from its own landmarks on both sides: the identity)
    # (onto the scan's segment: its face and the other skin near it; a cropped scan is not cut)
    # with LEAVE_OUT a refused scan's outputs from here on are left-out markers: prune and
    # align leave it out (formats.leftout)
    Stage("register", ("register", TEMPLATE_SCAN, TEMPLATE_LM, CLEAN,
                       IfTemplate(TEMPLATE_LM, LANDMARKS), "--segment", SEGMENT, "-o", FULL,
                       REFINE, LEAVE_OUT, Opts("REGISTER_OPTS")),
          (TEMPLATE_SCAN, TEMPLATE_LM, CLEAN, LANDMARKS, SEGMENT), (FULL,), "NAMES",
          ("REGISTER_OPTS", "TEMPLATE", "CONSENSUS_SCANS", "LEAVE_OUT")),
    # the template cut to what every registration covers, and beside it its texture space
    Stage("prune", ("prune", Each("NAMES", (FULL,)), "--template", TEMPLATE_SCAN,
                    "--template-landmarks", TEMPLATE_LM, "-o", PRUNED, Opts("PRUNE_OPTS")),
          (Each("NAMES", (FULL,)),), (PRUNED, PRUNED_MARKS), options=("PRUNE_OPTS", "TEMPLATE"),
          keep=fixed("pruned_ran")),
    Stage("crop", ("crop", FULL, "--template", PRUNED, "-o", REGISTERED),
          (FULL, PRUNED), (REGISTERED,), "NAMES"),
    # texwarp reads the texture space prune wrote beside the template (keyed by its bytes)
    Stage("texwarp", ("texwarp", CLEAN, LANDMARKS, "--template", PRUNED, "--registered",
                      REGISTERED, "-o", TEXTURE, Opts("TEXWARP_OPTS")),
          (CLEAN, LANDMARKS, REGISTERED, PRUNED), (TEXTURE,), "NAMES", ("TEXWARP_OPTS",),
          when="textured"),
    Stage("align", ("align", Each("NAMES", (REGISTERED,)),
                    When(("--textures", fixed("textures_dir"))), "--template", PRUNED, "-o",
                    ALIGNED, Opts("ALIGN_OPTS")),
          (Each("NAMES", (REGISTERED,)), When((Each("NAMES", (TEXTURE,)),)), PRUNED),
          (ALIGNED,), options=("ALIGN_OPTS",),
          note='$(if $(filter textured,$(COLOUR)),,@echo "$(SHAPE_ONLY)")'),
    # the model carries the pruned template's landmarks (facecli fit, complete --landmarks)
    Stage("pca", ("pca", ALIGNED, "--template-landmarks", PRUNED_MARKS, "-o", MODEL,
                  Opts("PCA_OPTS")), (ALIGNED, PRUNED_MARKS), (MODEL,), options=("PCA_OPTS",)),
    Stage("synth-modes", ("synth", MODEL, "--modes", "3", "--sd", "3", "-o",
                          File(_out("synth", "face.ply"), "")),
          (MODEL,), SYNTH[1:], when="all"),
    Stage("synth-mean", ("synth", MODEL, "-o", SYNTH[0]), (MODEL,), SYNTH[:1], when="all"),
    # mode sheets and variance plots, framed by the template's landmarks
    Stage("figures", ("render", "figures", MODEL, "--landmarks", PRUNED_MARKS, "-o",
                      fixed("figures")),
          (MODEL, PRUNED_MARKS), FIGURES, when="all"),
    # each scan's registration check, with each landmark's residual
    Stage("figure", ("render", "registration", REGISTERED, CLEAN, "--landmarks", LANDMARKS,
                     "--template-landmarks", PRUNED_MARKS, "-o", scan_file("registration_figure")),
          (REGISTERED, CLEAN, LANDMARKS, PRUNED_MARKS), (scan_file("registration_figure"),),
          "NAMES", when="all"),
    # model and registration measures (the true error where DATA/gt has ground truth)
    Stage("evaluate", ("evaluate", OUT_DIR, "--data", DATA_DIR, "-o", fixed("evaluation"),
                       Opts("EVALUATE_OPTS")),
          (MODEL, ALIGNED, PRUNED, Each("NAMES", (REGISTERED,)), Each("NAMES", (FULL,)),
           Present(Each("NAMES", (File(lambda b, d, n: d / "gt" / f"{n}_gt.npz"),)))),
          (fixed("evaluation"),), options=("EVALUATE_OPTS",), when="all"),
)


# --- tasks: the plan for one dataset -----------------------------------------------------------

@dataclass(frozen=True)
class Task:
    """One command of a build: key (unique), stage, scan (NAME or None), args (argv after
    `facecli`, strings), inputs and outputs (paths, strings), deps (keys of the tasks that write
    its inputs, before it in tasks()'s order), options (the option variables its command
    takes: REGISTER_OPTS …), keeps (a step that leaves unchanged outputs untouched)."""

    key: str
    stage: str
    scan: str | None
    args: tuple
    inputs: tuple = field(default=(), compare=False)
    outputs: tuple = field(default=(), compare=False)
    deps: tuple = ()
    options: tuple = field(default=(), compare=False)
    keeps: bool = field(default=False, compare=False)


@dataclass
class _Build:
    """What the tokens of one build render to."""

    b: Build
    data: Path
    sets: dict
    template: str
    sources: dict  # folder -> {NAME: Path}
    opts: dict  # var -> words
    textured: bool

    def words(self, token, name):
        """The words of `token` for the task of scan `name` (None: a step over all scans)."""
        if isinstance(token, str):
            return [token]
        if isinstance(token, File):
            names = {"scan": [name], "template": [self.template], "": [None]}.get(token.of)
            return [str(token.at(self.b, self.data, n)) for n in (names or self.sets[token.of])]
        if isinstance(token, Source):
            return [str(self.sources[token.folder][name])]
        if isinstance(token, Each):
            return [w for n in self.sets[token.of] for f in token.files for w in self.words(f, n)]
        if isinstance(token, Present):
            return [w for w in self.words(token.token, name) if Path(w).exists()]
        if isinstance(token, Opts):
            return list(self.opts.get(token.var, []))
        if isinstance(token, Flag):
            return list(FLAG_VARS[token.var]) if self.opts.get(token.var) else []
        if isinstance(token, Default):
            given = any(o == p or o.startswith(p + "=") for o in self.opts.get(token.var, [])
                        for p in token.options)
            return [] if given else list(token.words)
        if isinstance(token, When):
            return [w for t in token.words for w in self.words(t, name)] if self.textured else []
        if isinstance(token, Choice):
            return self.words(token.then if self.sets[token.of] else token.other, name)
        if isinstance(token, IfTemplate):
            return self.words(token.then if name == self.template else token.other, name)
        raise TypeError(f"not a plan token: {token!r}")

    def all_words(self, tokens, name):
        return tuple(w for t in tokens for w in self.words(t, name))


def scan_sets(dataset, consensus_scans=CONSENSUS_SCANS):
    """{set: [NAME…]} of SETS for a checked dataset (formats.dataset.check_dataset's dict)."""
    names, template, marked = dataset["names"], dataset["template"], dataset["landmarks"]
    annotated = [n for n in names if n in marked and n != template]
    return {"NAMES": list(names), "MARKED": [n for n in names if n in marked],
            "AUTO_NAMES": [n for n in names if n not in marked], "ANNOTATED": annotated,
            "CONSENSUS_NAMES": annotated[:consensus_scans]}


def tasks(data, out, dataset, opts=None, until="all", textured=True,
          consensus_scans=CONSENSUS_SCANS, stages=None):
    """The tasks of `make all` for a checked dataset (formats.dataset.check_dataset's dict).

    data, out: Paths (absolute, as the workers see them); opts: {make option variable: option
    string} (missing: empty; a flag variable of FLAG_VARS: set when not empty); until: "model" stops at model.npz (no synth, figures or
    evaluation); textured: False for a shape-only build; consensus_scans: make's
    CONSENSUS_SCANS; stages: the plan (default PLAN). Returns the tasks in an order where each
    comes after those it waits for.
    """
    sets = scan_sets(dataset, consensus_scans)
    ctx = _Build(Build(out), Path(data), sets, dataset["template"],
                 {"scans": dataset["scans"], "landmarks": dataset["landmarks"]},
                 {k: shlex.split(v or "") for k, v in (opts or {}).items()}, textured)
    active = {"": True, "auto": bool(sets["AUTO_NAMES"]), "consensus": bool(sets["CONSENSUS_NAMES"]),
              "textured": textured, "all": until == "all"}
    result, writer = [], {}
    for stage in PLAN if stages is None else stages:
        if not active[stage.when]:
            continue
        for name in sets[stage.scans] if stage.scans else [None]:
            inputs = ctx.all_words(stage.inputs, name)
            outputs = ctx.all_words(stage.outputs, name)
            deps = tuple(dict.fromkeys(writer[p] for p in inputs if p in writer))
            key = f"{stage.key}-{name}" if name else stage.key
            result.append(Task(key, stage.key, name, ctx.all_words(stage.command, name), inputs,
                               outputs, deps, _option_vars(stage), stage.keep is not None))
            writer.update(dict.fromkeys(outputs, key))
    return result


def _option_vars(stage):
    """The option variables (OPTION_VARS) whose words reach `stage`'s command."""
    found = []

    def visit(token):
        if isinstance(token, (Opts, Default)) and token.var not in found:
            found.append(token.var)
        for t in getattr(token, "words", ()) if isinstance(token, When) else ():
            visit(t)

    for t in stage.command:
        visit(t)
    return tuple(v for v in found if v in OPTION_VARS)


# --- the Makefile's rules ------------------------------------------------------------------------

_SUFFIXES = {"scans": SCAN_SUFFIXES, "landmarks": LANDMARK_SUFFIXES}


def _make_word(token, name, suffix=None):
    """Make text of `token` in a rule for scan `name` (a make word: %, $*, $n, $(TEMPLATE))."""
    if isinstance(token, str):
        return token
    if isinstance(token, File):
        if token.of in ("scan", "template", ""):
            n = {"scan": name, "template": "$(TEMPLATE)", "": "NAME"}[token.of]
            return str(token.at(_MAKE_OUT, _MAKE_DATA, n))
        return f"$(foreach n,$({token.of}),{token.at(_MAKE_OUT, _MAKE_DATA, '$n')})"
    if isinstance(token, Source):
        return str(_MAKE_DATA / token.folder / f"{name}{suffix}")
    if isinstance(token, Each):
        return f"$(foreach n,$({token.of})," + " ".join(_make_word(f, "$n") for f in token.files) + ")"
    if isinstance(token, Present):
        return f"$(wildcard {_make_word(token.token, name, suffix)})"
    if isinstance(token, Opts):
        return f"$({token.var})"
    if isinstance(token, Flag):
        return f"$(if $({token.var}),{' '.join(FLAG_VARS[token.var])})"
    if isinstance(token, Default):
        given = " ".join(f"{p} {p}=%" for p in token.options)
        return f"$(if $(filter {given},$({token.var})),,{' '.join(token.words)})"
    if isinstance(token, When):
        return "$(if $(filter textured,$(COLOUR)),{})".format(
            " ".join(_make_word(t, name, suffix) for t in token.words))
    if isinstance(token, Choice):
        return f"$(if $({token.of}),{_make_word(token.then, name)},{_make_word(token.other, name)})"
    if isinstance(token, IfTemplate):
        return (f"$(if $(filter {name},$(TEMPLATE)),{_make_word(token.then, name)},"
                f"{_make_word(token.other, name)})")
    raise TypeError(f"not a plan token: {token!r}")


def _make_words(tokens, name, suffix=None):
    return " ".join(w for w in (_make_word(t, name, suffix) for t in tokens) if w)


def _outputs_of(stage):
    """Make text naming every output of `stage` for its whole scan set."""
    if not stage.scans:
        return _make_words(stage.outputs, None)
    text = _make_words(stage.outputs, "%")
    return f"$({stage.scans}:%={text})"


def _held(stage, files):
    """The recipe's last line for a stage with option stamps (the Makefile's opts_held): it
    fails, removing `files`, when a stamp no longer holds this make's text (another make on
    this OUT with other options rewrote it while the command ran), or when the command wrote no
    target (an option string holding --help; not for a step that keeps unchanged outputs)."""
    if not stage.options:
        return []
    ran = "" if stage.keep is not None else " ".join(_option_vars(stage) or stage.options)
    return [f"\t@$(call opts_held,$(filter $(OPTS)/%,$^),{files},{ran})"]


def _rules(stage):
    """The make rules of one stage."""
    source = next((t.folder for t in stage.inputs if isinstance(t, Source)), None)
    options = " ".join(f"$(OPTS)/{v}" for v in stage.options)
    note = [f"\t{stage.note}"] if stage.note else []
    if stage.scans:
        # NAMES and MARKED: pattern rules (MARKED: the landmark file exists); the others: static
        # pattern rules for just their scans
        target = _make_words(stage.outputs, "%")
        if stage.scans not in ("NAMES", "MARKED"):
            target = f"$({stage.scans}:%={target}): {target}"
        rules = []
        for suffix in _SUFFIXES[source] if source else (None,):
            prereqs = " ".join(filter(None, (_make_words(stage.inputs, "%", suffix), options)))
            recipe = [*note, f"\t$(FACECLI) {_make_words(stage.command, '$*', suffix)}",
                      *_held(stage, _make_words(stage.outputs, "$*"))]
            rules.append(f"{target}: {prereqs} | check-data\n" + "\n".join(recipe))
        return rules
    outputs = _make_words(stage.outputs, None)
    prereqs = " ".join(filter(None, (_make_words(stage.inputs, None), options)))
    recipe = [*note, f"\t$(FACECLI) {_make_words(stage.command, None)}"]
    if stage.keep is None:
        grouped = "&:" if len(stage.outputs) > 1 else ":"
        return [f"{outputs} {grouped} {prereqs} | check-data\n"
                + "\n".join([*recipe, *_held(stage, outputs)])]
    # the stamp records that the step ran (dated no earlier than its newest prerequisite, which
    # may be dated in the future); make looks at the outputs' own times after their empty
    # recipe (`$(if ,$(MAKE))` expands to nothing and makes make -n, which cannot know whether
    # the step would change them, look at their times too); a missing output re-runs it
    stamp = _make_word(stage.keep, None)
    n = len(stage.outputs)
    touch = '@touch $@ && for f in $^; do if [ "$$f" -nt $@ ]; then touch -r "$$f" $@; fi; done'
    return [f"{stamp}: {prereqs} $(if $(filter {n},$(words $(wildcard {outputs}))),,FORCE) | check-data\n"
            + "\n".join([*recipe, f"\t{touch}", *_held(stage, "$@")]),
            f"{outputs} &: {stamp} ;$(if ,$(MAKE))"]


def make_rules(stages=None):
    """The text of plan.mk: the Makefile's rules and target lists, from the plan."""
    lines = ["# Generated from facecli/plan.py by `make plan` (python -m facecli.plan): do not edit.",
             "# The Makefile includes it; tests/test_plan.py checks that it is current.",
             "",
             f"SCAN_SUFFIXES := {' '.join(SCAN_SUFFIXES)}",
             f"LANDMARK_SUFFIXES := {' '.join(LANDMARK_SUFFIXES)}",
             f"PLAN_OPTION_VARS := {' '.join(OPTION_VARS)}",
             f"PLAN_FLAG_VARS := {' '.join(FLAG_VARS)}",
             "",
             "# every output of the plan (naming every per-scan file keeps make from treating them",
             "# as intermediate, and deleting them); those of a conditional step only when it runs",
             "define PLAN_TARGETS_"]
    cond = {"": "{}", "auto": "$(if $(AUTO_NAMES),{})", "consensus": "$(if $(CONSENSUS_NAMES),{})",
            "textured": "$(if $(filter textured,$(COLOUR)),{})", "all": "{}"}
    stages = PLAN if stages is None else stages
    lines += [cond[s.when].format(_outputs_of(s)) for s in stages]
    lines += ["endef", "", "define PLAN_RULES_"]
    for stage in stages:
        lines += [f"# {stage.key}", *_rules(stage), ""]
    lines += ["endef"]
    return "\n".join(lines) + "\n"


def with_stage(stage, before=None, stages=None):
    """A copy of the plan `stages` (default PLAN) with `stage` added (before the stage keyed
    `before`, else last)."""
    stages = PLAN if stages is None else stages
    i = [s.key for s in stages].index(before) if before else len(stages)
    return (*stages[:i], stage, *stages[i:])


if __name__ == "__main__":
    import sys

    sys.stdout.write(make_rules())
