"""Exceptions raised while loading and compiling system files."""


class SystemFileError(ValueError):
    """A system file is malformed; the message names the file, key and problem."""
