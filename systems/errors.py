"""Exceptions raised while loading and compiling system files."""

from ..core.errors import InputError


class SystemFileError(InputError):
    """A system file is malformed; the message names the file, key and problem."""
