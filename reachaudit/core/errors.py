"""The errors a user can act on.

Everything reachaudit raises for bad usage, a bad config or unreadable input derives from
:class:`ReachauditError`; the command line reports those in one line and exits 2. Any
other exception is a bug: exit 3, with the traceback under ``--debug``. Domain errors keep
their own names (``LogError``, ``SystemFileError``, ...) and derive from :class:`InputError`.
"""

from __future__ import annotations


class ReachauditError(Exception):
    """An expected problem, told to the user as it is (exit code 2)."""


class InputError(ReachauditError, ValueError):
    """A bad value: an option, a setting, a config entry, an input file's content."""


class LimitError(InputError):
    """An input beyond a resource limit (decompressed size, samples, grid nodes); the
    message names the file or option, the limit, and how to raise it where one can."""


class OutputError(ReachauditError):
    """An output folder that cannot be used (locked by another run, not a folder)."""


class UsageError(InputError):
    """A command line that cannot work as written (an option's value, a missing input)."""
