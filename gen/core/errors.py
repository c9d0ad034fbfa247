"""One error type for bad input: the CLI prints it on one line and exits with code 2."""
from __future__ import annotations


class ProcamError(Exception):
    """Bad user input. ``field`` names what is wrong (a config key, a flag, a file)."""

    def __init__(self, field: str, message: str, value=None, hint: str | None = None):
        self.field = field
        self.value = value
        self.hint = hint
        text = f"{field}: {message}"
        if value is not None:
            text += f" (got {value!r})"
        if hint:
            text += f"; {hint}"
        super().__init__(text)
