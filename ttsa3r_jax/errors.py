"""Exception classes shared by the library and the command line.

`UserError` marks a failure caused by what the caller asked for or supplied (a bad argument value, a
missing or malformed input file, an option combination that cannot work) as opposed to a defect in
the code. The ``ttsa3r`` command line prints a `UserError` as one line ``ttsa3r: error: ...`` and exits
with status 2; any other exception escaping a command is treated as a bug: traceback, a "this is a
bug" line, status 1.

`UserError` subclasses `ValueError`, so callers that catch ``ValueError`` around library calls keep
working unchanged.
"""

from __future__ import annotations

__all__ = ["UserError"]


class UserError(ValueError):
    """An error in the caller's input or request (not a bug); the CLI reports it as one line."""
