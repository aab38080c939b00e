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

# every command: (its module in facecli.cli, the click command's name there). A command's
# module is imported when the command runs (or `--help` lists them all), so that a per-scan
# stage's process does not import (nor, without bytecode caches, compile) the other commands'
# modules (issue 10, throughput).
COMMANDS = {
    "clean": ("pipeline", "clean"), "annotate-import": ("pipeline", "annotate_import"),
    "register": ("pipeline", "register"), "prune": ("pipeline", "prune"),
    "crop": ("pipeline", "crop"), "texwarp": ("pipeline", "texwarp"),
    "align": ("pipeline", "align"), "pca": ("pipeline", "pca_command"),
    "synth": ("use", "synth"), "project": ("use", "project"), "complete": ("complete", "complete"),
    "fit": ("fit", "fit"),
    "check-data": ("use", "check_data"), "simulate": ("use", "simulate"),
    "render": ("render", "render"), "view": ("view", "view"), "evaluate": ("evaluate", "evaluate"),
    "export": ("export", "export"), "build": ("build", "build"),
    "landmark-prior": ("auto", "landmark_prior"), "landmark-auto": ("auto", "landmark_auto"),
    "landmark-consensus": ("auto", "landmark_consensus"), "stats": ("stats", "stats"),
}


class _Commands(click.Group):
    """A click group whose commands are imported by name, on first use."""

    def list_commands(self, ctx):
        return sorted(set(self.commands) | set(COMMANDS))

    def get_command(self, ctx, name):
        if name not in self.commands and name in COMMANDS:
            module, attr = COMMANDS[name]
            self.add_command(getattr(importlib.import_module(f"facecli.cli.{module}"), attr), name)
        return super().get_command(ctx, name)


def all_commands():
    """{name: click command} of every command, imported."""
    return {name: main.get_command(None, name) for name in main.list_commands(None)}


@click.group(cls=_Commands, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="facecli")
def main():
    """Build a statistical 3-D appearance model of the face from textured scans.

    Stages: clean → annotate-import (or landmark-prior → landmark-auto) → register (a first
    pass, landmark-consensus, then every scan) → prune → crop → texwarp → align → pca → synth;
    `check-data` validates a dataset folder; `stats` tests covariates on the aligned faces
    (docs/statistics.md); `complete` and `fit` use the model on new faces
    (docs/using-the-model.md). The Makefile wires them into a pipeline; see
    README.md and docs/ (docs/errors.md: every error and the exit codes).
    """
