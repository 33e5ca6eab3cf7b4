"""Key and value checks shared by every config section: each failure is a QFTInputError naming
the key path (``vehicle.mass``), the value and what is allowed; unknown keys get a did-you-mean
hint (difflib)."""
from __future__ import annotations

import difflib

from qftjax.errors import QFTInputError, finite_number


def join(path: str, key) -> str:
    k = str(key)
    if not k or not k.isprintable() or any(c.isspace() or c in ".[]" for c in k):
        k = repr(k)                      # a quoted TOML key: shown so the path stays one line
    return f"{path}.{k}" if path else k


def table(d, path: str) -> dict:
    """``d`` if it is a TOML table (dict), else QFTInputError."""
    if not isinstance(d, dict):
        raise QFTInputError(path, d, "a table ([section] or {key = value, ...})")
    return d


def check_keys(d, allowed, path: str, moved: dict | None = None) -> dict:
    """Refuse keys of table ``d`` outside ``allowed`` (with a did-you-mean hint) and keys that
    moved elsewhere (``moved = {key: "where it lives now"}``)."""
    table(d, path)
    allowed = sorted(allowed)
    for k in d:
        if moved and k in moved:
            raise QFTInputError(join(path, k), d[k], f"this key moved: {moved[k]}")
        if k not in allowed:
            close = difflib.get_close_matches(str(k), allowed, n=1, cutoff=0.6)
            hint = f"did you mean {close[0]!r}? " if close else ""
            shown = f"[{join(path, k)}] table" if isinstance(d[k], dict) else d[k]
            raise QFTInputError(join(path, k), shown, f"unknown key; {hint}allowed: {allowed}")
    return d


def is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def number(v, path: str, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
           hi_open: bool = False, unit: str = "") -> float:
    """A finite number within [lo, hi] (``lo_open``/``hi_open``: strict), returned as float."""
    rng = []
    if lo is not None:
        rng.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        rng.append(f"{'<' if hi_open else '<='} {hi:g}")
    allowed = "a finite number" + (" " + " and ".join(rng) if rng else "") + (f" ({unit})" if unit else "")
    if not finite_number(v):
        raise QFTInputError(path, v, allowed)
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise QFTInputError(path, v, allowed)
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise QFTInputError(path, v, allowed)
    return float(v)


MAX_INTEGER = 2 ** 53     # largest count or seed accepted (exact as a float; TOML integers are unbounded)


def integer(v, path: str, *, lo: int | None = None, hi: int | None = None) -> int:
    """An integer within [lo, hi] (and of magnitude at most :data:`MAX_INTEGER`)."""
    ok = isinstance(v, int) and not isinstance(v, bool)
    ok = ok and (lo is None or v >= lo) and (hi is None or v <= hi)
    rng = f" {lo}..{hi}" if lo is not None and hi is not None else (f" >= {lo}" if lo is not None else "")
    if not ok:
        raise QFTInputError(path, v, f"an integer{rng}")
    if abs(v) > MAX_INTEGER:
        raise QFTInputError(path, v, f"an integer{rng} of magnitude at most 2**53 = {MAX_INTEGER}")
    return int(v)


def boolean(v, path: str) -> bool:
    if not isinstance(v, bool):
        raise QFTInputError(path, v, "true or false")
    return v


def choice(v, path: str, options) -> str:
    if not isinstance(v, str) or v not in options:
        close = difflib.get_close_matches(str(v), list(options), n=1) if isinstance(v, str) else []
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise QFTInputError(path, v, f"{hint}one of {list(options)}")
    return v


def number_list(v, path: str, *, length: int | None = None, min_length: int = 1, **bounds) -> tuple:
    """A list of finite numbers (each checked like :func:`number`)."""
    if not isinstance(v, (list, tuple)) or len(v) < min_length or (length is not None and len(v) != length):
        n = f"{length}" if length is not None else f"at least {min_length}"
        raise QFTInputError(path, v, f"a list of {n} numbers")
    return tuple(number(x, f"{path}[{i}]", **bounds) for i, x in enumerate(v))


def numeric_leaves(v, path: str) -> None:
    """Every leaf of a nested table/list is a finite number (weights, transfer functions)."""
    if isinstance(v, dict):
        for k, x in v.items():
            numeric_leaves(x, join(path, k))
    elif isinstance(v, (list, tuple)):
        for i, x in enumerate(v):
            numeric_leaves(x, f"{path}[{i}]")
    else:
        number(v, path)
