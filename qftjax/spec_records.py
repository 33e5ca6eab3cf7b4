"""Spec tables and weights read into plain values, without JAX: the one parser behind
:meth:`qftjax.specs.Weight.parse` and :meth:`qftjax.specs.Spec.from_dict` (which build the JAX
transfer functions from these values) and the JAX-free config check (:mod:`qftjax.config.validate`,
which keeps the plain :class:`SpecRecord`). A transfer function is its NumPy coefficients
(:class:`qftjax.linear.margins.NpTF`, continuous, no delay)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear.kernels import require_proper
from qftjax.linear.margins import NpTF

SPEC_KINDS = ("stability", "output_disturbance", "input_disturbance", "control_effort", "tracking")


def coefficients(num, den) -> NpTF:
    """A continuous transfer function num/den (descending powers) as NumPy coefficients."""
    return NpTF(np.atleast_1d(np.asarray(num, float)), np.atleast_1d(np.asarray(den, float)),
                np.zeros(()), None)


def require_normalisable(num, den, field: str, shown) -> None:
    """Refuse coefficients that overflow when divided by their leading nonzero coefficient (a
    leading coefficient far below the others, e.g. 1e-320: roots and the monic form need it)."""
    for name, c in (("den", np.asarray(den, float)), ("num", np.asarray(num, float))):
        nz = np.flatnonzero(c)
        if not nz.size:
            continue
        with np.errstate(all="ignore"):
            ok = bool(np.all(np.isfinite(c / c[nz[0]])))
        if not ok:
            got = shown[name] if isinstance(shown, dict) and name in shown else c.tolist()
            raise QFTInputError(f"{field}.{name}", got,
                                "coefficients that stay finite divided by the leading nonzero one (this leading "
                                "coefficient is too small against the others: rescale)")


def weight_value(spec, field: str) -> float | NpTF:
    """A weight's value from its table: ``1.2`` (abs), ``{db = 1.6}``, ``{abs = 1.2}`` (a number
    > 0) or ``{num = [...], den = [...]}`` (coefficients, finite, neither all zero)."""
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        v = float(spec)
    elif isinstance(spec, dict):
        keys = set(spec)
        if keys == {"db"}:
            v = 10.0 ** (float(spec["db"]) / 20.0)
        elif keys == {"abs"}:
            v = float(spec["abs"])
        elif keys == {"num", "den"}:
            try:
                num, den = np.asarray(spec["num"], float), np.asarray(spec["den"], float)
            except (TypeError, ValueError):
                raise QFTInputError(field, spec, "num and den must be lists of numbers") from None
            if num.ndim != 1 or den.ndim != 1 or num.size == 0 or den.size == 0:
                raise QFTInputError(field, spec, "num and den must be non-empty flat lists of numbers")
            if not (np.all(np.isfinite(num)) and np.all(np.isfinite(den))):
                raise QFTInputError(field, spec, "num and den must be finite numbers")
            if not np.any(num != 0) or not np.any(den != 0):
                raise QFTInputError(field, spec, "a weight's num and den must not be all zero "
                                    "(a zero weight allows nothing)")
            require_normalisable(num, den, field, spec)
            return coefficients(num, den)     # passes TransferFunction's own checks
        else:
            raise QFTInputError(field, spec, "a number, {db = x}, {abs = x} or {num = [...], den = [...]}")
    else:
        raise QFTInputError(field, spec, "a number, {db = x}, {abs = x} or {num = [...], den = [...]}")
    if not (np.isfinite(v) and v > 0):
        raise QFTInputError(field, spec, "a weight must be a finite number > 0")
    return v


def spec_header(d, index: int = 0) -> tuple[str, str, tuple[float, float], str]:
    """(field, kind, frequency range, name) of a spec table, its keys checked."""
    field = f"specs[{index}]"
    if not isinstance(d, dict):
        raise QFTInputError(field, d, "a table with 'type' and a weight")
    kind = d.get("type")
    if kind not in SPEC_KINDS:
        raise QFTInputError(f"{field}.type", kind, f"allowed: {list(SPEC_KINDS)}")
    allowed = {"type", "name", "freq_range"} | ({"upper", "lower"} if kind == "tracking" else {"weight"})
    unknown = set(d) - allowed
    if unknown:
        raise QFTInputError(f"{field}", sorted(unknown), f"allowed keys for {kind}: {sorted(allowed)}")
    fr = d.get("freq_range", [0.0, float("inf")])
    if not (isinstance(fr, (list, tuple)) and len(fr) == 2):
        raise QFTInputError(f"{field}.freq_range", fr, "[low, high] in rad/s")
    return field, kind, (float(fr[0]), float(fr[1])), str(d.get("name", kind))


def check_spec(kind: str, weight, upper, lower, freq_range_rad_s) -> None:
    """The fields of one spec agree: a known kind, TU and TL for tracking, else a weight, and
    ``0 <= low < high`` rad/s."""
    if kind not in SPEC_KINDS:
        raise QFTInputError("specs.type", kind, f"allowed: {list(SPEC_KINDS)}")
    if kind == "tracking":
        if upper is None or lower is None:
            raise QFTInputError("specs.tracking", None,
                                "tracking needs 'upper' (TU) and 'lower' (TL) transfer functions")
    elif weight is None:
        raise QFTInputError(f"specs.{kind}.weight", None, "a weight is required")
    lo, hi = freq_range_rad_s
    if not (lo >= 0 and hi > lo):
        raise QFTInputError(f"specs.{kind}.freq_range", list(freq_range_rad_s),
                            "[low, high] in rad/s with 0 <= low < high")


@dataclass(frozen=True)
class SpecRecord:
    """One spec table, parsed and checked (``Spec.from_dict``'s verdicts), its weight a number
    or coefficients; :meth:`qftjax.specs.Spec.from_record` builds the spec."""

    kind: str
    weight: float | NpTF | None
    upper: NpTF | None
    lower: NpTF | None
    freq_range_rad_s: tuple[float, float]
    name: str


def parse_spec(d, index: int = 0) -> SpecRecord:
    """A ``[[specs]]`` table (TOML values) → :class:`SpecRecord`, with the errors of
    :meth:`qftjax.specs.Spec.from_dict`."""
    field, kind, fr, name = spec_header(d, index)
    if kind == "tracking":
        tfs = []
        for key in ("upper", "lower"):
            if key not in d:
                raise QFTInputError(f"{field}.{key}", None, "tracking needs upper and lower {num, den}")
            v = weight_value(d[key], f"{field}.{key}")
            if not isinstance(v, NpTF):
                raise QFTInputError(f"{field}.{key}", d[key], "a transfer function {num = [...], den = [...]}")
            require_proper(v.num, v.den, f"{field}.{key}")
            tfs.append(v)
        rec = SpecRecord(kind, None, tfs[0], tfs[1], fr, name)
    else:
        if "weight" not in d:
            raise QFTInputError(f"{field}.weight", None, "a weight is required")
        rec = SpecRecord(kind, weight_value(d["weight"], f"{field}.weight"), None, None, fr, name)
    check_spec(rec.kind, rec.weight, rec.upper, rec.lower, rec.freq_range_rad_s)
    return rec if rec.name else SpecRecord(rec.kind, rec.weight, rec.upper, rec.lower, fr, kind)


__all__ = ["SPEC_KINDS", "SpecRecord", "check_spec", "coefficients", "parse_spec", "spec_header", "weight_value"]
