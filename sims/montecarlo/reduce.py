"""The certificate's figures reduced from its chunk store one chunk at a time, so the memory of
the report does not grow with the sample count (138,149 samples for ε = 1e-4, β = 1e-6).

:func:`reduce_samples` (one pass, in sample order): the failure counts (overall and per
requirement), each float metric's mean / min / max / count of non-finite values, the range of
every float column (the histogram bins: the same edges ``numpy.histogram(v, bins)`` takes from
the whole column) and the ``top_k`` samples of largest ``top_key``. :class:`Histogram` counts a
column into fixed bins chunk by chunk (the counts of the whole column). :class:`Thinned` keeps
every k-th row of a selection (at most ``limit`` rows; all of them when there are fewer).

A chunk found invalid while reading raises :class:`~sims.montecarlo.store.IncompleteStore`
(the caller computes it again: :func:`sims.montecarlo.certify.run_certificate`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sims.montecarlo import requirements as R


@dataclass
class ColumnStats:
    """Streaming mean / min / max of a float column's finite values, and its non-finite count;
    ``lo``/``hi``: min/max of every value (NaN when one is NaN), as ``numpy.ptp`` sees them."""
    count: int = 0
    n_nonfinite: int = 0
    sums: list = field(default_factory=list)     # per-chunk math.fsum of the finite values
    min: float = math.inf
    max: float = -math.inf
    lo: float = math.inf
    hi: float = -math.inf

    def add(self, v: np.ndarray) -> None:
        v = np.asarray(v, float)
        if not v.size:
            return
        fin = v[np.isfinite(v)]
        self.n_nonfinite += int(v.size - fin.size)
        if fin.size:
            self.count += int(fin.size)
            self.sums.append(math.fsum(fin.tolist()))
            self.min = min(self.min, float(fin.min()))
            self.max = max(self.max, float(fin.max()))
        self.lo = float(np.min([self.lo, v.min()]))
        self.hi = float(np.max([self.hi, v.max()]))

    def summary(self) -> dict:
        ok = self.count > 0
        return {"mean": math.fsum(self.sums) / self.count if ok else None, "min": self.min if ok else None,
                "max": self.max if ok else None, "n_nonfinite": self.n_nonfinite}

    def edges(self, bins: int) -> np.ndarray:
        """The bin edges ``numpy.histogram(finite values, bins)`` uses (``[0, 1]`` when none)."""
        data = np.array([self.min, self.max]) if self.count else np.zeros(0)
        return np.histogram_bin_edges(data, bins)


@dataclass
class SampleReduction:
    """What :func:`reduce_samples` read: ``n`` samples, ``n_failures``, ``failures`` per
    requirement name, ``stats`` per 1-D float column, ``top`` (sample index, value) of the
    ``top_k`` largest ``top_key`` (NaN last, ties by sample index), ``columns`` {name: (dtype
    str, ndim)} in store order."""
    n: int = 0
    n_failures: int = 0
    failures: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    top: list = field(default_factory=list)
    columns: dict = field(default_factory=dict)

    def summary(self, exclude_prefix: tuple = ("param_",)) -> dict:
        """``metrics_summary`` of the certificate: every float column but the vehicle's."""
        return {k: s.summary() for k, s in self.stats.items() if not k.startswith(exclude_prefix)}


def reduce_samples(store, n: int, classes, top_key: str | None = "hanging_peak_deg",
                   top_k: int = 3) -> SampleReduction:
    """One pass over the store's samples [0, n) (see the module docstring)."""
    names = [nm for c in classes for nm in R.REQUIREMENTS[c]]
    red = SampleReduction()
    top: list = []       # (nan?, -value, sample) of the best candidates so far
    for a, b, cols in store.iter_chunks(n):
        if not red.columns:
            red.columns = {k: (np.asarray(v).dtype.str, np.asarray(v).ndim) for k, v in cols.items()}
        red.n += b - a
        red.n_failures += int(np.sum(~np.asarray(cols["passed"], bool)))
        for nm in names:
            if nm in cols:
                red.failures[nm] = red.failures.get(nm, 0) + int(np.sum(~np.asarray(cols[nm], bool)))
        for k, v in cols.items():
            v = np.asarray(v)
            if v.ndim == 1 and v.dtype.kind == "f":
                red.stats.setdefault(k, ColumnStats()).add(v)
        if top_key is not None and top_key in cols and top_k > 0:
            v = np.asarray(cols[top_key], float)
            s = np.asarray(cols["sample"], int)
            top += [(bool(np.isnan(x)), -float(x) if not np.isnan(x) else 0.0, int(i)) for x, i in zip(v, s)]
            top = sorted(top)[:top_k]
    red.top = [(i, math.nan if isnan else -neg) for isnan, neg, i in top]
    return red


class Histogram:
    """Counts of a column's finite values in the fixed bins ``edges``, added chunk by chunk."""

    def __init__(self, edges: np.ndarray):
        self.edges = np.asarray(edges, float)
        self.counts = np.zeros(self.edges.size - 1, np.int64)

    def add(self, v) -> None:
        v = np.asarray(v, float)
        v = v[np.isfinite(v)]
        if v.size:
            self.counts += np.histogram(v, bins=self.edges)[0]


class Thinned:
    """Every ``stride``-th row of a selection (``stride = ceil(total / limit)``, so at most
    ``limit`` rows, all of them when ``total <= limit``), of the given columns, added chunk by
    chunk in sample order."""

    def __init__(self, total: int, limit: int, columns):
        self.stride = max(1, -(-int(total) // max(1, int(limit))))
        self.seen = 0
        self.parts: dict = {c: [] for c in columns}

    def add(self, cols: dict, mask) -> None:
        mask = np.asarray(mask, bool)
        k = int(mask.sum())
        if not k:
            return
        keep = (self.seen + np.arange(k)) % self.stride == 0
        self.seen += k
        for c, parts in self.parts.items():
            parts.append(np.asarray(cols[c], float)[mask][keep])

    def column(self, c) -> np.ndarray:
        return np.concatenate(self.parts[c]) if self.parts[c] else np.zeros(0)
