"""The facecli command line: a click group whose commands are thin.

Each command parses its options (facecli.cli.options), reads its files, calls one library
function and writes its outputs atomically; facecli.cli.runner gives every command -q, one-line
errors with their exit codes and the signal handling. The commands live by use:
pipeline.py (clean … pca), use.py (synth, project, check-data, simulate), render.py, view.py,
evaluate.py and export.py.
"""

import click

from facecli import __version__
from facecli.cli.auto import landmark_auto, landmark_consensus, landmark_prior
from facecli.cli.build import build
from facecli.cli.evaluate import evaluate
from facecli.cli.export import export
from facecli.cli.pipeline import align, annotate_import, clean, crop, pca_command, prune, register, texwarp
from facecli.cli.render import render
from facecli.cli.use import check_data, project, simulate, synth
from facecli.cli.view import view


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="facecli")
def main():
    """Build a statistical 3-D appearance model of the face from textured scans.

    Stages: clean → annotate-import (or landmark-prior → landmark-auto) → register (a first
    pass, landmark-consensus, then every scan) → prune → crop → texwarp → align → pca → synth;
    `check-data` validates a dataset folder. The Makefile wires them into a pipeline; see
    README.md and docs/ (docs/errors.md: every error and the exit codes).
    """


for _command in (clean, annotate_import, register, prune, crop, texwarp, align, pca_command,
                 synth, project, check_data, simulate, render, view, evaluate, export, build,
                 landmark_prior, landmark_auto, landmark_consensus):
    main.add_command(_command)

