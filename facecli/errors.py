"""The errors a user can cause, each with its exit code (see docs/errors.md).

Exit codes: 0 success, 1 a bad option value or a failed computation, 2 wrong command-line usage
(click), 3 a bad input file, 4 a bad landmark file, 5 a resource limit, 130 interrupted.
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
