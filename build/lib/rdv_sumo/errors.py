"""The one family of errors a user can fix: each message names the problem and the fix.

The command line turns any `UserError` into one line on stderr and exit code 2; anything else
is a bug and keeps its traceback.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input (a scenario, a network, a route, a file, a flag): the message says the fix."""
