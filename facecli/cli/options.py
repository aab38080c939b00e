"""Options and parameter types the commands share (in the style of rasterio's rio/options.py).

Defaults are the library's own constants, and bad values are click's errors (exit 2, with the
usage line), raised by the parameter types below before a command body runs.
"""

import math
from pathlib import Path

import click

from facecli.limits import (
    COMPLETE_LANDMARK_NOISE_MM,
    COMPLETE_NOISE_MM,
    MAX_DISTANCE_MM,
    MAX_TEXELS,
    MAX_VERTICES,
    UNITS,
)
from facecli.provenance import note_inputs


class InputPath(click.Path):
    """A file the command reads: its mtime is noted (provenance.note_inputs), so that the
    command's outputs are dated no earlier than it (formats.atomic; an input dated in the
    future would otherwise have make rebuild them on every run)."""

    def convert(self, value, param, ctx):
        path = super().convert(value, param, ctx)
        if path.is_file():
            note_inputs([path])
        return path


PathArg = InputPath(dir_okay=False, path_type=Path)
OutputArg = click.Path(dir_okay=False, path_type=Path)  # a file the command writes
FolderArg = click.Path(file_okay=False, path_type=Path)
PARTS = ("combined", "shape", "texture")


class Size(click.ParamType):
    """WxH in pixels (or texels), e.g. 800x400, each side in [lo, hi] -> (width, height)."""

    name = "WxH"

    def __init__(self, lo=1, hi=MAX_TEXELS):
        self.lo, self.hi = lo, hi

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            w, h = (int(x) for x in str(value).lower().split("x"))
        except ValueError:
            self.fail(f"{value!r}: want WxH, e.g. 800x400", param, ctx)
        if not (self.lo <= w <= self.hi and self.lo <= h <= self.hi):
            self.fail(f"{value}: each side must be {self.lo}..{self.hi}", param, ctx)
        return w, h


class Finite(click.ParamType):
    """A finite float (never nan or inf), optionally within [lo, hi] (open ends with *_open)."""

    name = "number"

    def __init__(self, lo=None, hi=None, lo_open=False, hi_open=False):
        self.lo, self.hi, self.lo_open, self.hi_open = lo, hi, lo_open, hi_open

    def convert(self, value, param, ctx):
        try:
            x = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(x):
            self.fail(f"{value!r}: want a finite number", param, ctx)
        low = self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo)
        high = self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi)
        if low or high:
            a = "(" if self.lo_open else "["
            b = ")" if self.hi_open else "]"
            self.fail(f"{value} is not in {a}{self.lo if self.lo is not None else '-inf'}, "
                      f"{self.hi if self.hi is not None else 'inf'}{b}", param, ctx)
        return x


class Numbers(click.ParamType):
    """Comma-separated finite numbers, e.g. 1.5,-2 -> [1.5, -2.0]."""

    name = "X,Y,..."

    def __init__(self, limit=None):
        self.limit = limit

    def convert(self, value, param, ctx):
        if isinstance(value, list):
            return value
        try:
            xs = [float(x) for x in str(value).split(",") if x.strip()]
        except ValueError:
            self.fail(f"{value!r}: want comma-separated numbers", param, ctx)
        if not all(math.isfinite(x) for x in xs):
            self.fail(f"{value!r}: want finite numbers", param, ctx)
        if self.limit is not None and any(abs(x) > self.limit for x in xs):
            self.fail(f"{value!r}: each must be within ±{self.limit:g}", param, ctx)
        return xs


SEED = click.IntRange(0, 2**32 - 1)
MAX_SD = 100.0  # standard deviations: beyond this a synthesized face is not a face


def output(help):
    """The -o/--output option (a file)."""
    return click.option("-o", "--output", required=True, type=OutputArg, help=help)


def leave_out():
    """--leave-out: a scan this stage refuses gets a left-out marker (formats.leftout) and a
    warning instead of an error (make's LEAVE_OUT=1, facecli build --leave-out)."""
    return click.option("--leave-out", is_flag=True,
                        help="When the scan is refused, leave it out of the build with one "
                             "warning line: write a left-out marker in place of the output "
                             "(the later stages pass it on, prune and align leave the scan "
                             "out) instead of stopping with the error.")


def max_vertices():
    return click.option("--max-vertices", default=MAX_VERTICES, show_default=True,
                        type=click.IntRange(1, None), help="Refuse scans with more vertices.")


def max_texels():
    return click.option("--max-texels", default=MAX_TEXELS, show_default=True,
                        type=click.IntRange(1, None),
                        help="Refuse texture images with a longer side.")


def max_distance():
    return click.option("--max-distance", default=MAX_DISTANCE_MM, show_default=True,
                        type=Finite(0), help="Refuse landmarks farther than this from the mesh "
                                             "surface (mm).")


def units(default, help):
    return click.option("--units", type=click.Choice(list(UNITS)), default=default,
                        show_default=default is not None, help=help)


def noise(help):
    """--noise: the posterior's noise of an observed point (complete, fit)."""
    return click.option("--noise", default=COMPLETE_NOISE_MM, show_default=True,
                        type=Finite(0, 100, lo_open=True), help=help)


def landmark_noise(help):
    """--landmark-noise: the placement error of --landmarks in the posterior (complete, fit)."""
    return click.option("--landmark-noise", default=COMPLETE_LANDMARK_NOISE_MM,
                        show_default=True, type=Finite(0, 100, lo_open=True), help=help)


def allow_outside(help="Allow texture paths that leave the scan's folder."):
    return click.option("--allow-outside", is_flag=True, help=help)


def model_part(help="Which model (default: combined when present, else shape)."):
    return click.option("--model", "part", type=click.Choice(PARTS), help=help)
