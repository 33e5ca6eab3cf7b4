"""Differentiable Mamdani fuzzy inference with exact (closed-form) defuzzification.

Every variable has five labels NB NS ZR PS PB forming a strong fuzzy partition on five strictly
increasing breakpoints ``p0 < p1 < p2 < p3 < p4`` (normalised units): NB is a left shoulder
trapezoid (1 for x <= p0, falling to 0 at p1), NS/ZR/PS are triangles (p_{i-1}, p_i, p_{i+1}) and
PB is a right shoulder (0 up to p3, 1 from p4 on). Inputs beyond the outermost breakpoints saturate
on the shoulders, so some rule always fires. The breakpoints may be anywhere (uneven spacing).

Inference is Mamdani: min for AND and for implication, max for aggregation. The output set lives on
the bounded universe ``[min(lo, p0), max(hi, p4)]``: the configured range ``[lo, hi]``
(normalised, default [-1, 1]) widened to contain every output breakpoint, so every label keeps a
support of positive width, the output set is never empty and the output is continuous in the
breakpoints (tuning may move them past ±1). Defuzzification:

- ``"centroid"`` ("mean-area"): centroid of the aggregated set, computed exactly. The aggregated
  set is the upper envelope of clipped trapezoids; it is piecewise linear with kinks only at the
  MF vertices, the intersections of MF edges with the clip levels and the intersections of MF
  edges with each other, plus the universe ends. Between consecutive such points it is linear,
  so area and first moment are integrated exactly. No sampling grid. :func:`envelope` builds
  these points interval by interval of the partition (7 per interval, already ordered: no global
  sort); :func:`envelope_candidates` is the generic all-candidates construction (cross-check).
- ``"centre_of_sums"``: sum over rules of each rule's clipped consequent (overlaps counted once
  per rule), centroid of that sum, exact.
- ``"bisector"``: the point splitting the aggregated area in half, exact (the cumulative area is
  piecewise quadratic); on a zero-area stretch the midpoint of the stretch.

All functions are pure jnp, jit/vmap/grad friendly; they follow the dtype of their inputs.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import QFTInputError, require
from qftjax.fuzzy_rules import (
    DEFUZZ_METHODS,
    N_LABELS,
    recon_rules,
    validate_breakpoints,
    validate_rules,
)
from qftjax.fuzzy_rules import LABELS as LABELS  # the tables and their checks (no JAX), re-exported


# ----------------------------------------------------------------------------- memberships
def memberships(bp, x):
    """Membership degrees (..., 5) of ``x`` (any shape) in the five labels on breakpoints ``bp`` (5,)."""
    x = jnp.asarray(x)[..., None]
    d = bp[1:] - bp[:-1]                       # (4,) interval widths, > 0
    up = (x - bp[:-1]) / d                     # rising edge of label i+1 on interval i
    down = (bp[1:] - x) / d                    # falling edge of label i on interval i
    nb = down[..., :1]
    inner = jnp.minimum(up[..., :-1], down[..., 1:])
    pb = up[..., -1:]
    return jnp.clip(jnp.concatenate([nb, inner, pb], axis=-1), 0.0, 1.0)


def mf_vertices(bp, lo=None, hi=None):
    """Vertices (a, b, c, d) of each label as a trapezoid, shoulders open (±inf) unless lo/hi given."""
    bp = np.asarray(bp, dtype=float)
    left = -np.inf if lo is None else min(lo, bp[0])
    right = np.inf if hi is None else max(hi, bp[4])
    out = [(left, left, bp[0], bp[1])]
    out += [(bp[i - 1], bp[i], bp[i], bp[i + 1]) for i in range(1, 4)]
    out.append((bp[3], bp[4], right, right))
    return out


def _edge_lines(bp):
    """The 8 MF edge lines as y = P + t·Q, t = membership in [0, 1]."""
    d = bp[1:] - bp[:-1]
    P = jnp.concatenate([bp[:-1], bp[1:]])     # rising edges start at p_i, falling at p_{i+1}
    Q = jnp.concatenate([d, -d])
    return P, Q


def _safe_div(num, den, fallback):
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), fallback)


def _integrate_pl(x, mu):
    """Exact area and first moment of the piecewise-linear function through sorted (x, mu)
    (last axis)."""
    x0, x1, m0, m1 = x[..., :-1], x[..., 1:], mu[..., :-1], mu[..., 1:]
    h = x1 - x0
    area = jnp.sum(h * (m0 + m1), axis=-1) / 2.0
    moment = jnp.sum(h * (x0 * (2.0 * m0 + m1) + x1 * (m0 + 2.0 * m1)), axis=-1) / 6.0
    return area, moment


# ----------------------------------------------------------------------------- output set
def universe(bp, lo=-1.0, hi=1.0):
    """Effective output universe [min(lo, p0), max(hi, p4)]."""
    return jnp.minimum(lo, bp[0]), jnp.maximum(hi, bp[-1])


def _sort_rows(t):
    """Sort along the last (short) axis with a select network; tangents follow the permutation."""
    cols = [t[..., i] for i in range(t.shape[-1])]
    n = len(cols)
    for r in range(n):
        for i in range(r % 2, n - 1, 2):
            a, b = cols[i], cols[i + 1]
            le = a <= b
            cols[i], cols[i + 1] = jnp.where(le, a, b), jnp.where(le, b, a)
    return jnp.stack(cols, axis=-1)


def envelope(bp, levels, lo=-1.0, hi=1.0):
    """Exact vertices (x, mu) of the aggregated set ``max_k min(levels_k, MF_k)`` on the universe.

    ``levels`` (5,) are the clip levels per output label. In interval [p_i, p_{i+1}] only labels
    i (falling edge 1−t) and i+1 (rising edge t) are non-zero, t = (y − p_i)/(p_{i+1} − p_i),
    so the set there is max(min(A, 1−t), min(B, t)) with A, B their clip levels. Its vertices are
    the MF vertices t ∈ {0, 1}, the edge/clip-level intersections t ∈ {1−A, B, A, 1−B} and the
    edge/edge intersection t = 1/2. Outside [p0, p4] the set is flat (shoulders). Returns ``x``
    (30,), sorted, and ``mu``; the set is linear between consecutive points.
    """
    lo, hi = universe(bp, lo, hi)
    A, B = levels[:-1, None], levels[1:, None]
    zero, one = jnp.zeros_like(A), jnp.ones_like(A)
    t = _sort_rows(jnp.concatenate([zero, 1.0 - A, B, 0.5 * one, A, 1.0 - B, one], axis=1))
    mu = jnp.maximum(jnp.minimum(A, 1.0 - t), jnp.minimum(B, t))
    y = bp[:-1, None] * (1.0 - t) + bp[1:, None] * t          # exact at t = 0 and t = 1
    x = jnp.concatenate([jnp.reshape(lo, (1,)).astype(bp.dtype), y.ravel(),
                         jnp.reshape(hi, (1,)).astype(bp.dtype)])
    x = jax.lax.cummax(x)                                     # guard against rounding
    return x, jnp.concatenate([levels[:1], mu.ravel(), levels[-1:]])


def envelope_candidates(bp, levels, lo=-1.0, hi=1.0):
    """Generic construction of the same set (reference for :func:`envelope`; any MF layout).

    Candidates: all MF vertices, every MF edge line intersected with every clip level and with
    every other edge line, and the universe ends; globally sorted; the set is evaluated there.
    """
    P, Q = _edge_lines(bp)
    clip_pts = (P[:, None] + levels[None, :] * Q[:, None]).ravel()       # edges ∩ clip levels
    i, j = np.triu_indices(P.shape[0], k=1)
    t = _safe_div(P[j] - P[i], Q[i] - Q[j], 0.0)                           # edges ∩ edges
    cross = P[i] + t * Q[i]
    lo, hi = universe(bp, lo, hi)
    lo_hi = jnp.stack([lo, hi]).astype(bp.dtype)
    x = jnp.sort(jnp.clip(jnp.concatenate([bp, lo_hi, clip_pts, cross]), lo, hi))
    mu = jnp.max(jnp.minimum(levels, memberships(bp, x)), axis=-1)
    return x, mu


def centroid(bp, levels, lo=-1.0, hi=1.0):
    """Exact centroid of the aggregated output set; (lo+hi)/2 if the set is empty."""
    area, moment = _integrate_pl(*envelope(bp, levels, lo, hi))
    return _safe_div(moment, area, (lo + hi) / 2.0)


def _first_halving_point(x, mu, target, tol):
    """Smallest y with cumulative area A(y) >= target - tol (exact within its linear piece)."""
    h = x[1:] - x[:-1]
    seg = h * (mu[:-1] + mu[1:]) / 2.0
    cum = jnp.concatenate([jnp.zeros(1, x.dtype), jnp.cumsum(seg)])
    k = jnp.clip(jnp.searchsorted(cum, target - tol, side="left") - 1, 0, h.shape[0] - 1)
    rest = jnp.maximum(target - cum[k], 0.0)
    m0, hk = mu[k], h[k]
    slope = _safe_div(mu[k + 1] - m0, hk, 0.0)
    disc = jnp.maximum(m0 * m0 + 2.0 * slope * rest, 0.0)
    root = jnp.where(disc > 0, jnp.sqrt(jnp.where(disc > 0, disc, 1.0)), 0.0)
    step = _safe_div(2.0 * rest, m0 + root, 0.0)                           # stable quadratic root
    return x[k] + jnp.clip(step, 0.0, hk), cum[-1]


def bisector(bp, levels, lo=-1.0, hi=1.0):
    """Exact bisector (area-halving point) of the aggregated output set; (lo+hi)/2 if empty.

    Where the set is zero on a stretch around the halving point every point of the stretch
    halves the area; the midpoint of the stretch is returned (the first halving point from the
    left and the first from the right, averaged; areas equal within a few ulps of the total count
    as equal), so a symmetric controller gives an odd-symmetric surface."""
    x, mu = envelope(bp, levels, lo, hi)
    total = jnp.sum((x[1:] - x[:-1]) * (mu[:-1] + mu[1:]) / 2.0)
    tol = 64.0 * jnp.finfo(x.dtype).eps * total
    left, _ = _first_halving_point(x, mu, total / 2.0, tol)
    right, _ = _first_halving_point(-x[::-1], mu[::-1], total / 2.0, tol)
    return jnp.where(total > 0, 0.5 * (left - right), (lo + hi) / 2.0)


def clipped_label_vertices(bp, levels, label: int, lo=-1.0, hi=1.0):
    """Ordered vertices (x, mu), shape (n, 5 or 6), of min(level, MF_label) for each level (n,)."""
    lo, hi = universe(bp, lo, hi)
    w = jnp.asarray(levels)[:, None]
    z = jnp.zeros_like(w)
    lo_, hi_ = z + lo, z + hi
    if label == 0:
        x = [lo_, z + bp[0], bp[1] - w * (bp[1] - bp[0]), z + bp[1], hi_]
        mu = [w, w, w, z, z]
    elif label == N_LABELS - 1:
        x = [lo_, z + bp[3], bp[3] + w * (bp[4] - bp[3]), z + bp[4], hi_]
        mu = [z, z, w, w, w]
    else:
        a, b, c = bp[label - 1], bp[label], bp[label + 1]
        x = [lo_, z + a, a + w * (b - a), c - w * (c - b), z + c, hi_]
        mu = [z, z, w, w, z, z]
    return jnp.concatenate(x, axis=1), jnp.concatenate(mu, axis=1)


def centre_of_sums(bp, rule_levels, rule_labels, lo=-1.0, hi=1.0):
    """Exact centre of sums: ``rule_levels`` (R,) firing strengths, ``rule_labels`` (R,) static
    output label indices (0..4). Each rule's clipped consequent counts separately."""
    labels = np.asarray(rule_labels, dtype=int)
    area, moment = 0.0, 0.0
    for k in np.unique(labels):
        a, m = _integrate_pl(*clipped_label_vertices(bp, rule_levels[labels == k], int(k), lo, hi))
        area, moment = area + jnp.sum(a), moment + jnp.sum(m)
    return _safe_div(moment, area, (lo + hi) / 2.0)


# ----------------------------------------------------------------------------- rules
def rule_mask(rules):
    """(5, 5, 5) boolean: mask[i, j, k] = rule (error i, rate j) has output label k."""
    idx = np.asarray(rules, dtype=int) + 2
    return np.arange(N_LABELS)[None, None, :] == idx[:, :, None]


def label_strengths(firing, rules):
    """Clip level per output label (5,): max firing strength over the rules with that consequent."""
    mask = rule_mask(rules)
    return jnp.max(jnp.where(mask, firing[:, :, None], 0.0), axis=(0, 1))


# ----------------------------------------------------------------------------- controller
@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class FuzzyController:
    """Two-input Mamdani controller: output = out_offset + out_gain · defuzz(rules(e_n, r_n)).

    Normalised inputs: ``e_n = err_gain · error``, ``r_n = rate_gain · rate``. Breakpoints are
    normalised (5,) arrays, strictly increasing; the output universe is ``out_range`` (normalised).
    ``rules[i][j]`` (−2..2 = NB..PB) is the output label for error label i and rate label j.
    """

    err_bp: jax.Array
    rate_bp: jax.Array
    out_bp: jax.Array
    err_gain: jax.Array      # 1/(error unit)
    rate_gain: jax.Array     # 1/(rate unit)
    out_gain: jax.Array      # output unit per normalised unit
    out_offset: jax.Array    # output unit
    rules: tuple = field(default_factory=recon_rules, metadata=dict(static=True))
    defuzz: str = field(default="centroid", metadata=dict(static=True))
    out_range: tuple = field(default=(-1.0, 1.0), metadata=dict(static=True))

    def firing(self, error, rate):
        """Rule firing strengths (5, 5) (min AND) for scalar physical inputs."""
        mu_e = memberships(self.err_bp, self.err_gain * error)
        mu_r = memberships(self.rate_bp, self.rate_gain * rate)
        return jnp.minimum(mu_e[:, None], mu_r[None, :])

    def normalised(self, error, rate):
        """Defuzzified output in normalised units (scalar inputs; vmap for batches)."""
        f = self.firing(error, rate)
        lo, hi = self.out_range
        if self.defuzz == "centroid":
            return centroid(self.out_bp, label_strengths(f, self.rules), lo, hi)
        if self.defuzz == "bisector":
            return bisector(self.out_bp, label_strengths(f, self.rules), lo, hi)
        if self.defuzz == "centre_of_sums":
            labels = (np.asarray(self.rules, dtype=int) + 2).ravel()
            return centre_of_sums(self.out_bp, f.ravel(), labels, lo, hi)
        raise QFTInputError("fuzzy.defuzz", self.defuzz, f"one of {DEFUZZ_METHODS}")

    def __call__(self, error, rate):
        """Physical output for scalar physical inputs."""
        return self.out_offset + self.out_gain * self.normalised(error, rate)


def make_controller(err_bp=None, rate_bp=None, out_bp=None, err_gain=1.0, rate_gain=1.0,
                    out_gain=1.0, out_offset=0.0, rules=None, defuzz="centroid",
                    out_range=(-1.0, 1.0), field_prefix="fuzzy"):
    """Validated :class:`FuzzyController` (float64 leaves); breakpoints default to even spacing on [-1, 1]."""
    even = np.linspace(-1.0, 1.0, N_LABELS)
    bps = {}
    for name, v in (("error_breakpoints", err_bp), ("rate_breakpoints", rate_bp),
                    ("output_breakpoints", out_bp)):
        a = even if v is None else np.asarray(v, dtype=float)
        validate_breakpoints(a, f"{field_prefix}.{name}")
        bps[name] = jnp.asarray(a)
    for name, g in (("err_gain", err_gain), ("rate_gain", rate_gain), ("out_gain", out_gain)):
        require(np.ndim(g) == 0 and np.isfinite(g) and g > 0, f"{field_prefix}.{name}", g,
                "a finite number > 0")
    require(np.ndim(out_offset) == 0 and np.isfinite(out_offset), f"{field_prefix}.out_offset",
            out_offset, "a finite number")
    rules = recon_rules() if rules is None else validate_rules(rules, f"{field_prefix}.rules")
    require(defuzz in DEFUZZ_METHODS, f"{field_prefix}.defuzz", defuzz, f"one of {DEFUZZ_METHODS}")
    lo, hi = (float(v) for v in out_range)
    require(lo < hi, f"{field_prefix}.out_range", out_range, "lo < hi")
    f64 = lambda v: jnp.asarray(float(v), jnp.float64)  # noqa: E731
    return FuzzyController(bps["error_breakpoints"], bps["rate_breakpoints"],
                           bps["output_breakpoints"], f64(err_gain), f64(rate_gain),
                           f64(out_gain), f64(out_offset), rules, defuzz, (lo, hi))


# ----------------------------------------------------------------------------- reparameterisation
def _softplus_inv(d):
    return d + jnp.log(-jnp.expm1(-d))


def breakpoints_to_free(bp):
    """Unconstrained vector z (5,) with bp = z0 + cumsum(softplus(z1..z4)); bp strictly increasing."""
    bp = jnp.asarray(bp)
    return jnp.concatenate([bp[:1], _softplus_inv(bp[1:] - bp[:-1])])


def breakpoints_from_free(z):
    """Strictly increasing breakpoints from any real vector z (inverse of :func:`breakpoints_to_free`)."""
    z = jnp.asarray(z)
    return jnp.concatenate([z[:1], z[:1] + jnp.cumsum(jax.nn.softplus(z[1:]))])


def to_free(ctrl: FuzzyController) -> dict:
    """Unconstrained parameters of a controller: free breakpoints, log gains, raw offset."""
    return {"err_bp": breakpoints_to_free(ctrl.err_bp), "rate_bp": breakpoints_to_free(ctrl.rate_bp),
            "out_bp": breakpoints_to_free(ctrl.out_bp), "log_err_gain": jnp.log(ctrl.err_gain),
            "log_rate_gain": jnp.log(ctrl.rate_gain), "log_out_gain": jnp.log(ctrl.out_gain),
            "out_offset": ctrl.out_offset}


def from_free(free: dict, like: FuzzyController) -> FuzzyController:
    """Controller from unconstrained parameters; static structure (rules, method, range) from ``like``."""
    return FuzzyController(breakpoints_from_free(free["err_bp"]),
                           breakpoints_from_free(free["rate_bp"]),
                           breakpoints_from_free(free["out_bp"]), jnp.exp(free["log_err_gain"]),
                           jnp.exp(free["log_rate_gain"]), jnp.exp(free["log_out_gain"]),
                           free["out_offset"], like.rules, like.defuzz, like.out_range)
