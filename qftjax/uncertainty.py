"""Parameter boxes: named uncertain parameters with ranges and nominal values, and sampling.

Samples are returned as ``dict[name, np.ndarray (n,)]`` so the same draw can feed QFT templates
(through :mod:`qftjax.plants`) and the simulator's vehicle parameters.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from qftjax.errors import QFTInputError

SAMPLING_METHODS = ("grid", "vertices", "edges", "uniform", "sobol")


@dataclass(frozen=True)
class ParameterBox:
    """Axis-aligned box of parameters; a parameter with lower == upper is fixed."""

    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    nominal: np.ndarray

    def __post_init__(self):
        names = tuple(self.names)
        lo = np.asarray(self.lower, float).reshape(-1)
        hi = np.asarray(self.upper, float).reshape(-1)
        nom = np.asarray(self.nominal, float).reshape(-1)
        if not (len(names) == lo.size == hi.size == nom.size):
            raise QFTInputError("parameters", len(names), "names, lower, upper and nominal need equal lengths")
        if len(set(names)) != len(names):
            raise QFTInputError("parameters", names, "parameter names must be unique")
        for i, n in enumerate(names):
            if not n.isidentifier():
                raise QFTInputError(f"parameters.{n}", n, "a parameter name must be an identifier")
            if not (np.isfinite(lo[i]) and np.isfinite(hi[i]) and np.isfinite(nom[i])):
                raise QFTInputError(f"parameters.{n}", (lo[i], hi[i], nom[i]), "range and nominal must be finite")
            if lo[i] > hi[i]:
                raise QFTInputError(f"parameters.{n}.range", [lo[i], hi[i]],
                                    "the range is inverted: write [lower, upper] with lower <= upper")
            if not lo[i] <= nom[i] <= hi[i]:
                raise QFTInputError(f"parameters.{n}.nominal", nom[i], f"must lie in the range [{lo[i]}, {hi[i]}]")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        object.__setattr__(self, "nominal", nom)

    @classmethod
    def from_dict(cls, spec: dict, field: str = "parameters") -> "ParameterBox":
        """Build from ``{"k": {"nominal": 1, "range": [0.5, 2]}, "a": 3.0, ...}``.

        A bare number is a fixed parameter; ``nominal`` defaults to the range midpoint.
        """
        if not isinstance(spec, dict) or not spec:
            raise QFTInputError(field, spec, "a non-empty table of parameters is required")
        names, lo, hi, nom = [], [], [], []
        for name, v in spec.items():
            f = f"{field}.{name}"
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                a = b = c = float(v)
            elif isinstance(v, dict):
                unknown = set(v) - {"nominal", "range"}
                if unknown:
                    raise QFTInputError(f, sorted(unknown), "allowed keys: 'nominal', 'range'")
                if "range" in v:
                    r = v["range"]
                    if not (isinstance(r, (list, tuple)) and len(r) == 2):
                        raise QFTInputError(f"{f}.range", r, "a range is [lower, upper]")
                    a, b = float(r[0]), float(r[1])
                    if a > b:
                        raise QFTInputError(f"{f}.range", list(r), "the range is inverted: write [lower, upper]")
                    c = float(v.get("nominal", 0.5 * (a + b)))
                elif "nominal" in v:
                    a = b = c = float(v["nominal"])
                else:
                    raise QFTInputError(f, v, "give 'nominal' and/or 'range'")
            else:
                raise QFTInputError(f, v, "a number (fixed) or a table {nominal = ..., range = [lo, hi]}")
            names.append(name)
            lo.append(a)
            hi.append(b)
            nom.append(c)
        return cls(tuple(names), np.array(lo), np.array(hi), np.array(nom))

    # ------------------------------------------------------------------ queries
    @property
    def uncertain(self) -> tuple[str, ...]:
        return tuple(n for n, a, b in zip(self.names, self.lower, self.upper) if b > a)

    def nominal_dict(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.nominal)}

    def to_dict(self) -> dict:
        return {n: {"nominal": float(c), "range": [float(a), float(b)]}
                for n, a, b, c in zip(self.names, self.lower, self.upper, self.nominal)}

    def contains(self, samples: dict[str, np.ndarray], rtol: float = 1e-12) -> np.ndarray | None:
        """Boolean mask of the samples inside the box (None for a box without parameters)."""
        ok: np.ndarray | None = None
        for n, a, b in zip(self.names, self.lower, self.upper):
            x = np.asarray(samples[n])
            tol = rtol * max(abs(a), abs(b), 1.0)
            m = (x >= a - tol) & (x <= b + tol)
            ok = m if ok is None else ok & m
        return ok

    def replace(self, **ranges) -> "ParameterBox":
        """Copy with some ranges changed: ``box.replace(k=(1.0, 12.0))``."""
        lo, hi, nom = self.lower.copy(), self.upper.copy(), self.nominal.copy()
        for n, (a, b) in ranges.items():
            if n not in self.names:
                raise QFTInputError("parameter", n, f"known parameters: {list(self.names)}")
            i = self.names.index(n)
            lo[i], hi[i] = a, b
            nom[i] = np.clip(nom[i], a, b)
        return ParameterBox(self.names, lo, hi, nom)

    # ------------------------------------------------------------------ sampling
    def sample(self, n: int = 100, method: str = "uniform", seed: int = 0,
               include_nominal: bool = False) -> dict[str, np.ndarray]:
        """Draw parameter sets.

        ``grid``: ``n`` points per uncertain axis (n**d total); ``vertices``: the 2**d corners;
        ``edges``: ``n`` points along each of the box's edges; ``uniform``: ``n`` i.i.d. draws;
        ``sobol``: ``n`` scrambled Sobol points. Fixed parameters are repeated.
        """
        if method not in SAMPLING_METHODS:
            raise QFTInputError("sampling.method", method, f"allowed: {list(SAMPLING_METHODS)}")
        if not (isinstance(n, (int, np.integer)) and n >= 1):
            raise QFTInputError("sampling.n", n, "a positive integer")
        unc = [i for i, (a, b) in enumerate(zip(self.lower, self.upper)) if b > a]
        d = len(unc)
        if d == 0:
            unit = np.zeros((1, 0))
        elif method == "grid":
            axes = [np.linspace(0.0, 1.0, n)] * d if n > 1 else [np.array([0.5])] * d
            unit = np.array(list(itertools.product(*axes)))
        elif method == "vertices":
            unit = np.array(list(itertools.product([0.0, 1.0], repeat=d)))
        elif method == "edges":
            verts = np.array(list(itertools.product([0.0, 1.0], repeat=d)))
            t = np.linspace(0.0, 1.0, max(n, 2))
            pts = []
            for v in verts:
                for j in range(d):
                    if v[j] == 0.0:
                        seg = np.repeat(v[None], t.size, axis=0)
                        seg[:, j] = t
                        pts.append(seg)
            unit = np.unique(np.concatenate(pts), axis=0)
        elif method == "uniform":
            unit = np.random.default_rng(seed).random((n, d))
        else:
            from scipy.stats import qmc  # lazy: scipy.stats takes ~0.4 s to import
            unit = qmc.Sobol(d, scramble=True, seed=seed).random(n)
        full = np.repeat(self.nominal[None], unit.shape[0], axis=0)
        for j, i in enumerate(unc):
            full[:, i] = self.lower[i] + unit[:, j] * (self.upper[i] - self.lower[i])
        if include_nominal:
            full = np.concatenate([self.nominal[None], full])
        return {name: full[:, i].copy() for i, name in enumerate(self.names)}


def n_samples(samples: dict[str, np.ndarray]) -> int:
    return int(np.asarray(next(iter(samples.values()))).shape[0])


def concat_samples(*parts: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    keys = parts[0].keys()
    return {k: np.concatenate([np.asarray(p[k]).reshape(-1) for p in parts]) for k in keys}


def bucket_size(n: int) -> int:
    """Batch sizes are padded to 16, 32, 64, ... so one compiled plant evaluation serves many calls."""
    return max(16, 1 << int(np.ceil(np.log2(max(n, 1)))))


def pad_samples(s: dict, n: int) -> dict:
    """Repeat the nominal (first) sample up to ``n`` samples: fixed shapes, one compilation."""
    k = n - n_samples(s)
    return s if k <= 0 else {name: np.concatenate([np.asarray(v), np.repeat(np.asarray(v)[:1], k)])
                             for name, v in s.items()}
