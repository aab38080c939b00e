"""The facecli command line: a click group whose commands are thin.

Each command parses its options (facecli.cli.options), reads its files, calls one library
function and writes its outputs atomically; facecli.cli.runner gives every command -q, one-line
errors with their exit codes and the signal handling. The commands live by use:
pipeline.py (clean … pca), use.py (synth, project, check-data, simulate), render.py, view.py,
evaluate.py, export.py, stats.py, complete.py and fit.py.
"""

import importlib

import click

from facecli import __version__

# every command: (its module in facecli.cli, the click command's name there, where it runs with
# one OpenBLAS thread: True, False, or the names of those of its subcommands that do). A
# command's module is imported when the command runs (or `--help` lists them all), so that a
# per-scan stage's process does not import (nor, without bytecode caches, compile) the other
# commands' modules. One thread: the per-scan stages run side by side under `make -j` or on
# Dask workers, and their small matrix products gain nothing from a second thread, which only
# spins (facecli.blas); stats makes hundreds of small SVDs.
COMMANDS = {
    "clean": ("pipeline", "clean", True),
    "annotate-import": ("pipeline", "annotate_import", True),
    "register": ("pipeline", "register", True), "prune": ("pipeline", "prune", True),
    "crop": ("pipeline", "crop", True), "texwarp": ("pipeline", "texwarp", True),
    "align": ("pipeline", "align", False), "pca": ("pipeline", "pca_command", False),
    "synth": ("use", "synth", False), "project": ("use", "project", False),
    "complete": ("complete", "complete", False), "fit": ("fit", "fit", True),
    "check-data": ("use", "check_data", False), "simulate": ("use", "simulate", False),
    "render": ("render", "render", ("registration",)), "view": ("view", "view", False),
    "evaluate": ("evaluate", "evaluate", False), "export": ("export", "export", False),
    "build": ("build", "build", False),
    "segment": ("auto", "segment", True),
    "landmark-prior": ("auto", "landmark_prior", True),
    "landmark-auto": ("auto", "landmark_auto", True),
    "landmark-consensus": ("auto", "landmark_consensus", True),
    "stats": ("stats", "stats", True),
}
# the same as argv prefixes (the words after `facecli`), for facecli.blas
ONE_THREAD_COMMANDS = tuple((name,) if one is True else (name, sub)
                            for name, (_, _, one) in COMMANDS.items() if one
                            for sub in ((None,) if one is True else one))


class _Commands(click.Group):
    """A click group whose commands are imported by name, on first use."""

    def list_commands(self, ctx):
        return sorted(set(self.commands) | set(COMMANDS))

    def get_command(self, ctx, name):
        if name not in self.commands and name in COMMANDS:
            module, attr, _ = COMMANDS[name]
            self.add_command(getattr(importlib.import_module(f"facecli.cli.{module}"), attr), name)
        return super().get_command(ctx, name)


def all_commands():
    """{name: click command} of every command, imported."""
    return {name: main.get_command(None, name) for name in main.list_commands(None)}


@click.group(cls=_Commands, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="facecli")
def main():
    """Build a statistical 3-D appearance model of the face from textured scans.

    Stages: clean → annotate-import → segment (the face, hair, other skin, clothing) →
    landmark-prior → landmark-auto (scans without landmarks) → register (a first pass,
    landmark-consensus, then every scan) → prune → crop → texwarp → align → pca → synth;
    `check-data` validates a dataset folder; `stats` tests covariates on the aligned faces
    (docs/statistics.md); `complete` and `fit` use the model on new faces
    (docs/using-the-model.md). The Makefile wires them into a pipeline; see
    README.md and docs/ (docs/errors.md: every error and the exit codes).
    """
