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
from qftjax.linear.margins import NpTF
from qftjax.linear.tf import TransferFunction
from qftjax.spec_records import SPEC_KINDS as SPEC_KINDS  # the parser of the tables (no JAX)
from qftjax.spec_records import SpecRecord, check_spec, spec_header, weight_value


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
        return cls.from_value(weight_value(spec, field))

    @classmethod
    def from_value(cls, v: float | NpTF) -> "Weight":
        """From :func:`qftjax.spec_records.weight_value`'s value (a number or coefficients)."""
        return cls(TransferFunction(v.num, v.den) if isinstance(v, NpTF) else float(v))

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
        check_spec(self.kind, self.weight, self.upper, self.lower, self.freq_range_rad_s)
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
    def from_record(cls, r: SpecRecord) -> "Spec":
        """The spec of a :class:`~qftjax.spec_records.SpecRecord` (the JAX-free parse of a table)."""
        def tf(c):
            return None if c is None else TransferFunction(c.num, c.den)
        return cls(r.kind, None if r.weight is None else Weight.from_value(r.weight), tf(r.upper), tf(r.lower),
                   r.freq_range_rad_s, r.name)

    @classmethod
    def from_dict(cls, d: dict, index: int = 0) -> "Spec":
        field, kind, fr, name = spec_header(d, index)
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
