"""How to tell a user to set an option, in the form they run facecli in.

The same option is set three ways: on the command line (`facecli clean --no-texture`), in make
(`CLEAN_OPTS="--no-texture"`) and in `facecli build` (`--clean-opts "--no-texture"`). A message
that names the fix names it the way that reaches the user: the Makefile's recipes run with
FACECLI_HINTS=make in their environment; `facecli build` and its tasks run inside
build_form().
"""

import contextlib
import os

# the command running in this process (its first word after `facecli`), set by the CLI
running = [None]
_build = [0]  # inside build_form (nested: a count)


@contextlib.contextmanager
def build_form():
    """Messages inside the block name options as `facecli build` takes them."""
    _build[0] += 1
    try:
        yield
    finally:
        _build[0] -= 1

# the make variable whose options a command that is not a stage of the plan takes (check-data,
# and facecli build itself, check the scans' colour with CLEAN_OPTS's --allow-outside)
_VARIABLE_OF = {"check-data": "CLEAN_OPTS", "build": "CLEAN_OPTS"}


def option_hint(option, variable=None):
    """`option` (e.g. "--no-texture") as the user sets it: `VARIABLE="--no-texture"` under
    make, `--variable-opts "--no-texture"` under facecli build, else the option itself.
    variable: the make variable of the stage that takes the option (e.g. "CLEAN_OPTS");
    None: the running command's (facecli.plan's stage of that command)."""
    form = "build" if _build[0] else os.environ.get("FACECLI_HINTS")
    if form not in ("make", "build"):
        return option
    variable = variable or _variable(running[0])
    if variable is None:
        return option
    if form == "make":
        return f'{variable}="{option}"'
    return f'--{variable.removesuffix("_OPTS").lower()}-opts "{option}"'


def _variable(command):
    """The make variable of `command`'s options, or None."""
    if command in _VARIABLE_OF:
        return _VARIABLE_OF[command]
    from facecli.plan import PLAN

    for stage in PLAN:
        if stage.command and stage.command[0] == command:
            for variable in stage.options:
                if variable.endswith("_OPTS"):
                    return variable
    return None
