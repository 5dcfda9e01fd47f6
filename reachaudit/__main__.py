"""``python -m reachaudit``: the same as the ``reachaudit`` command."""

from .cli import app

app(prog_name="reachaudit")
