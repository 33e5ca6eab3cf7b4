"""Error types raised on bad input; the CLI maps them to exit code 2."""
from __future__ import annotations

import math

_MAX_VALUE_CHARS = 200


def _short(value) -> str:
    try:
        text = repr(value)
    except Exception:  # noqa: BLE001 - a value whose repr fails is still reported
        text = f"<{type(value).__name__}>"
    text = " ".join(text.split())
    return text if len(text) <= _MAX_VALUE_CHARS else text[:_MAX_VALUE_CHARS - 3] + "..."


class QFTInputError(ValueError):
    """Bad user input: names the field, the value received and what is allowed (``source``: the
    config file, when the error was found while loading one)."""

    def __init__(self, field: str, value, allowed: str):
        self.field = field
        self.value = value
        self.allowed = allowed
        self.source: str | None = None
        super().__init__(f"{field}: got {_short(value)}; {allowed}")

    def in_file(self, source: str) -> "QFTInputError":
        """This error, tagged with the config file it came from (kept if already set)."""
        if self.source is None:
            self.source = source
        return self

    def one_line(self) -> str:
        """``file: key: got value; allowed`` on one line (the CLI's last line of stderr)."""
        text = " ".join(str(self).split())
        return f"{self.source}: {text}" if self.source else text


def finite_number(v) -> bool:
    """``v`` is a real number (int or float, not bool) whose float value is finite; an integer
    beyond the float range (TOML integers are unbounded) is not."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def require(cond: bool, field: str, value, allowed: str) -> None:
    """Raise :class:`QFTInputError` unless ``cond`` holds."""
    if not cond:
        raise QFTInputError(field, value, allowed)


class NumericalError(RuntimeError):
    """A non-finite value where a result must be finite: names the stage and the sample, so it is
    reported (the CLI exits 3 with one line), never averaged away."""

    def __init__(self, stage: str, sample, detail: str):
        self.stage = stage
        self.sample = sample
        self.detail = detail
        super().__init__(f"{stage}: non-finite value at sample {sample}: {detail}")


def require_finite(values, stage: str, what: str, ok=None) -> None:
    """Raise :class:`NumericalError` naming the first sample (leading axis) of ``values`` with a
    non-finite entry, among the samples where ``ok`` is true (all when None)."""
    import numpy as np
    v = np.asarray(values, float)
    if v.ndim == 0:
        v = v[None]
    flat = v.reshape(v.shape[0], -1)
    bad = ~np.all(np.isfinite(flat), axis=1)
    if ok is not None:
        bad &= np.asarray(ok, bool).reshape(-1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise NumericalError(stage, i, f"{what} is {flat[i][~np.isfinite(flat[i])][0]} "
                             f"({int(bad.sum())} of {bad.size} samples affected)")
