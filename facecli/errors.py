"""The errors a user can cause, each with its exit code (see docs/errors.md).

Exit codes (every command; the Makefile passes them on):

====  ==========================================================================================
0     success
1     a bad option value or a failed computation (FaceCliError)
2     wrong command-line usage: unknown option, missing argument (click)
3     a bad input file: missing, unreadable or malformed mesh, image, NPZ or dataset folder
      (InputError)
4     a bad landmark file: malformed, wrong names or count, wrong units, left/right swapped, too
      far from the mesh (LandmarkError, a kind of InputError)
5     a resource limit: too many vertices, too large an image (LimitError), or out of memory
6     a file could not be read or written for a reason outside facecli: permission denied, disk
      full, a folder where a file should be (OSError)
70    an internal error: a bug in facecli (please report it; FACECLI_DEBUG=1 shows the traceback)
130   interrupted by Ctrl-C (SIGINT); 128 + N for signal N, e.g. 143 for SIGTERM, 129 SIGHUP
====  ==========================================================================================

A failing or interrupted command leaves none of its outputs behind (facecli.formats.atomic).
"""


class FaceCliError(Exception):
    """A problem with the user's input or options; printed as one line, never a traceback."""

    exit_code = 1


class InputError(FaceCliError):
    """An input file is missing, unreadable or malformed (exit code 3)."""

    exit_code = 3


class LandmarkError(InputError):
    """A landmark file is malformed or its landmarks do not fit the mesh (exit code 4)."""

    exit_code = 4


class LimitError(FaceCliError):
    """An input exceeds a resource limit (exit code 5); the message names the option to raise it."""

    exit_code = 5


class OutputError(FaceCliError):
    """A file cannot be read or written for a reason outside facecli (exit code 6)."""

    exit_code = 6


INTERNAL_ERROR = 70


class Interrupted(KeyboardInterrupt):
    """Raised by facecli's handler of SIGTERM/SIGHUP (and stands for SIGINT): unwinds the
    command like Ctrl-C, so temporary files are removed; exit code 128 + signal number."""

    def __init__(self, signum=2):
        super().__init__(signum)
        self.signum = signum
