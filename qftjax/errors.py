"""Error types raised on bad input; the CLI maps them to exit code 2."""
from __future__ import annotations


class QFTInputError(ValueError):
    """Bad user input: names the field, the value received and what is allowed."""

    def __init__(self, field: str, value, allowed: str):
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field}: got {value!r}; {allowed}")


def require(cond: bool, field: str, value, allowed: str) -> None:
    """Raise :class:`QFTInputError` unless ``cond`` holds."""
    if not cond:
        raise QFTInputError(field, value, allowed)
