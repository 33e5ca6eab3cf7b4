"""QFT closed-loop specifications and their weights.

Spec kinds (``L = G·P``, ``T = L/(1+L)``, ``S = 1/(1+L)``):

==================  =================================  ==============
kind                requirement                         weight
==================  =================================  ==============
stability           |T| <= W_s                          W_s
output_disturbance  |S| <= W_o                          W_o
input_disturbance   |P·S| <= W_i                        W_i
control_effort      |G·S| <= W_u                        W_u
tracking            TL <= |F·T| <= TU                   TU, TL (TFs)
==================  =================================  ==============
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear.freqresp import freqresp_np
from qftjax.linear.tf import TransferFunction

SPEC_KINDS = ("stability", "output_disturbance", "input_disturbance", "control_effort", "tracking")


@dataclass(frozen=True)
class Weight:
    """A magnitude weight: a constant (absolute) or a transfer function's magnitude."""

    value: float | TransferFunction

    @classmethod
    def parse(cls, spec, field: str) -> "Weight":
        """``1.2`` (abs), ``{db = 1.6}``, ``{abs = 1.2}`` or ``{num = [...], den = [...]}``."""
        if isinstance(spec, Weight):
            return spec
        if isinstance(spec, TransferFunction):
            return cls(spec)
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
                try:
                    t = TransferFunction(num, den)
                except (TypeError, ValueError) as exc:
                    if isinstance(exc, QFTInputError):
                        raise QFTInputError(field, spec, exc.allowed) from None
                    raise QFTInputError(field, spec, "num and den must be lists of numbers") from None
                return cls(t)
            else:
                raise QFTInputError(field, spec, "a number, {db = x}, {abs = x} or {num = [...], den = [...]}")
        else:
            raise QFTInputError(field, spec, "a number, {db = x}, {abs = x} or {num = [...], den = [...]}")
        if not (np.isfinite(v) and v > 0):
            raise QFTInputError(field, spec, "a weight must be a finite number > 0")
        return cls(v)

    def magnitude(self, w_rad_s) -> np.ndarray:
        w = np.asarray(w_rad_s, float)
        if isinstance(self.value, TransferFunction):
            return np.abs(np.asarray(self.value.freqresp(w)))
        return np.full(w.shape, float(self.value))

    def to_json(self):
        if isinstance(self.value, TransferFunction):
            return {"num": np.asarray(self.value.num).tolist(), "den": np.asarray(self.value.den).tolist()}
        return {"abs": float(self.value)}


@dataclass(frozen=True)
class Spec:
    """One closed-loop specification; ``freq_range_rad_s`` limits where it applies."""

    kind: str
    weight: Weight | None = None          # every kind except tracking
    upper: TransferFunction | None = None  # tracking: TU
    lower: TransferFunction | None = None  # tracking: TL
    freq_range_rad_s: tuple[float, float] = (0.0, np.inf)
    name: str = ""

    def __post_init__(self):
        if self.kind not in SPEC_KINDS:
            raise QFTInputError("specs.type", self.kind, f"allowed: {list(SPEC_KINDS)}")
        if self.kind == "tracking":
            if self.upper is None or self.lower is None:
                raise QFTInputError("specs.tracking", None,
                                    "tracking needs 'upper' (TU) and 'lower' (TL) transfer functions")
        elif self.weight is None:
            raise QFTInputError(f"specs.{self.kind}.weight", None, "a weight is required")
        lo, hi = self.freq_range_rad_s
        if not (lo >= 0 and hi > lo):
            raise QFTInputError(f"specs.{self.kind}.freq_range", list(self.freq_range_rad_s),
                                "[low, high] in rad/s with 0 <= low < high")
        if not self.name:
            object.__setattr__(self, "name", self.kind)

    def applies(self, w_rad_s) -> np.ndarray:
        w = np.asarray(w_rad_s, float)
        lo, hi = self.freq_range_rad_s
        return (w >= lo) & (w <= hi)

    def weight_at(self, w_rad_s) -> np.ndarray:
        """|W(jω)|; for tracking the allowed spread |TU|/|TL| (absolute)."""
        if self.kind == "tracking":
            assert self.upper is not None and self.lower is not None  # tracking: checked in __post_init__
            w = np.asarray(w_rad_s, float)
            return np.abs(np.asarray(self.upper.freqresp(w))) / np.abs(np.asarray(self.lower.freqresp(w)))
        assert self.weight is not None  # non-tracking: checked in __post_init__
        return self.weight.magnitude(w_rad_s)

    @classmethod
    def from_dict(cls, d: dict, index: int = 0) -> "Spec":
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
        fr = (float(fr[0]), float(fr[1]))
        name = str(d.get("name", kind))
        if kind == "tracking":
            tfs = []
            for key in ("upper", "lower"):
                if key not in d:
                    raise QFTInputError(f"{field}.{key}", None, "tracking needs upper and lower {num, den}")
                w = Weight.parse(d[key], f"{field}.{key}")
                if not isinstance(w.value, TransferFunction):
                    raise QFTInputError(f"{field}.{key}", d[key], "a transfer function {num = [...], den = [...]}")
                tfs.append(w.value.require_proper(f"{field}.{key}"))
            return cls(kind, None, tfs[0], tfs[1], fr, name)
        if "weight" not in d:
            raise QFTInputError(f"{field}.weight", None, "a weight is required")
        return cls(kind, Weight.parse(d["weight"], f"{field}.weight"), None, None, fr, name)

    def to_json(self) -> dict:
        out = {"name": self.name, "type": self.kind, "freq_range_rad_s": list(self.freq_range_rad_s)}
        if self.kind == "tracking":
            assert self.upper is not None and self.lower is not None  # tracking: checked in __post_init__
            out["upper"] = Weight(self.upper).to_json()
            out["lower"] = Weight(self.lower).to_json()
        else:
            assert self.weight is not None  # non-tracking: checked in __post_init__
            out["weight"] = self.weight.to_json()
        return out


def weight_db(spec: Spec, w) -> np.ndarray:
    """20·log10 |W(jω)| of a non-tracking spec at ``w`` rad/s (NumPy)."""
    v = cast(Weight, spec.weight).value  # a non-tracking spec has a weight (__post_init__)
    if isinstance(v, TransferFunction):
        return 20 * np.log10(np.abs(freqresp_np(v, w)))
    return np.full(np.shape(w), 20 * np.log10(float(v)))
