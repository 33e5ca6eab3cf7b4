"""Worst-case plant search over the parameter box for a fixed controller (and prefilter).

The per-plant margin g(p) is the smallest spec margin (dB) of plant p over the dense grid, in the
continuous and (optionally) the sampled loop. The search evaluates g on a random draw of the box
in one vectorised call, then runs gradient descent on g (Adam, box mapped through a sigmoid)
from the worst points; plants with g < 0 are returned for template augmentation.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from optimize.loop import realised_freqresp
from optimize.structures import Structure
from qftjax.linear import closed_loop
from qftjax.linear.freqresp import freqresp_np
from qftjax.linear.kernels import zoh_freqresp
from qftjax.loop import SampledLoop
from qftjax.specs import weight_db
from qftjax.verify import dense_grid


def _plant_response(plant, params: dict, w, disc: SampledLoop | None):
    t = plant.tf(params)
    if disc is None:
        return t.freqresp(w)
    H = zoh_freqresp(t.num, t.den, w, disc.dt, disc.computation_delay_samples, jnp)
    return H * jnp.exp(-1j * w[None, :] * jnp.reshape(jnp.broadcast_to(t.delay, t.num.shape[:-1]), (-1, 1)))


@dataclass(frozen=True)
class MarginFn:
    """The per-plant worst margin of a problem: ``g(params, theta, F_loops, data)`` (pure: the
    problem's grids and spec weights are the ``data`` argument), what it depends on besides
    ``data`` (``key``: the plant's evaluation key, the structure, the sampled loops and the spec
    kinds; problems of equal key share one compiled search) and ``data`` (per loop: the dense
    grid and the spec rows)."""

    key: tuple
    g: Any
    data: tuple

    @property
    def grids(self) -> list:
        """The dense grid (rad/s) of each loop."""
        return [w for w, _ in self.data]

    def __call__(self, params, theta, F_loops):
        return self.g(params, theta, F_loops, self.data)


_KERNELS: dict = {}


def make_margin_fn(plant, structure: Structure, specs, design_omegas, disc, n_dense: int = 200) -> MarginFn:
    """The :class:`MarginFn` of a problem: ``g(params: dict of (n,), theta, F_loops) -> (n,)``
    per-plant worst margin (dB), jit-able. ``F_loops`` is a tuple of prefilter responses per loop
    (or None entries: tracking skipped)."""
    layout, data = [], []
    for d in ([None] if disc is None else [None, disc]):
        w_max = None if d is None else 0.999 * np.pi * d.rate_hz
        w = dense_grid(design_omegas, n_dense, w_max=w_max)
        kinds = []
        rows: list[tuple[jax.Array, jax.Array, jax.Array | None]] = []   # (mask, upper dB, lower dB | None)
        for s in specs:
            m = s.applies(w)
            if not np.any(m):
                continue
            kinds.append(s.kind)
            if s.kind == "tracking":
                up = 20 * np.log10(np.abs(freqresp_np(s.upper, w)))
                lo = 20 * np.log10(np.abs(freqresp_np(s.lower, w)))
                rows.append((jnp.asarray(m), jnp.asarray(up), jnp.asarray(lo)))
            else:
                rows.append((jnp.asarray(m), jnp.asarray(weight_db(s, w)), None))
        layout.append((d, tuple(kinds)))
        data.append((jnp.asarray(w), tuple(rows)))
    key = (plant.evaluation_key(), structure, tuple(layout))
    if key not in _KERNELS:
        _KERNELS[key] = _margin_kernel(plant, structure, tuple(layout))
    return MarginFn(key, _KERNELS[key], tuple(data))


def _margin_kernel(plant, structure: Structure, layout):
    """``g(params, theta, F_loops, data)`` for the loops ``layout`` ((sampled loop, spec kinds) each)."""
    def g(params, theta, F_loops, data):
        out = []
        for (d, kinds), (w, rows), Fw in zip(layout, data, F_loops):
            P = _plant_response(plant, params, w, d)
            C = realised_freqresp(structure, theta, w, d)
            L = C[None] * P
            l1 = closed_loop.db(1.0 + L, jnp)
            for kind, (m, a, b) in zip(kinds, rows):
                if kind == "tracking":
                    if Fw is None:
                        continue
                    ft = closed_loop.magnitude_db("tracking", L, F=Fw[None], xp=jnp, one_plus_l_db=l1)
                    val = jnp.minimum(a[None] - ft, ft - b[None])
                else:
                    val = a[None] - closed_loop.magnitude_db(kind, L, P, C[None], xp=jnp, one_plus_l_db=l1)
                out.append(jnp.min(jnp.where(m[None], val, 1e3), -1))
        return jnp.min(jnp.stack(out), 0)
    return g


def worst_case_search(plant, g: MarginFn, theta, F_loops, n_random: int = 256, n_starts: int = 16, steps: int = 25,
                      seed: int = 0, lr: float = 0.3, tol_db: float = 1e-4) -> tuple[dict, np.ndarray, float]:
    """Returns (violating samples dict (possibly empty), their margins, the worst margin found).
    The random draw, the choice of the ``n_starts`` worst plants, the Adam descent and the final
    evaluation run in one jitted call (one compilation for all rounds, and for every problem of
    the same :attr:`MarginFn.key`: the box and the margin data are arguments)."""
    box = plant.box
    unc = tuple(i for i, (a, b) in enumerate(zip(box.lower, box.upper)) if b > a)
    names = box.names
    draw = box.sample(n_random, "uniform", seed=seed + 101)
    draw = {k: np.concatenate([v, box.sample(method="vertices")[k]]) for k, v in draw.items()}
    n_starts = min(n_starts, len(next(iter(draw.values()))))
    run = _compiled(g, names, unc, steps, lr, n_starts)
    bx = tuple(jnp.asarray(np.asarray(a, np.float64)) for a in (box.lower, box.upper, box.nominal))
    m0, idx, p1, m1 = run({k: jnp.asarray(np.asarray(v, np.float64)) for k, v in draw.items()}, theta, F_loops,
                          g.data, bx)
    m0, idx, m1 = np.asarray(m0), np.asarray(idx), np.asarray(m1)
    worst_params = {k: np.asarray(v)[idx] for k, v in draw.items()}
    if unc:
        refined = {k: np.asarray(p1[k]) for k in names}
        better = m1 < m0
        worst_params = {k: np.where(better, refined[k], worst_params[k]) for k in worst_params}
        mw = np.where(better, m1, m0)
    else:
        mw = m0
    bad = mw < -tol_db
    out = {k: v[bad] for k, v in worst_params.items()}
    return out, mw[bad], float(np.min(mw)) if mw.size else float("inf")


_CACHE: dict = {}
# run once per round: XLA's backend optimisation costs more compile time than it saves at run time
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def _to_params(names, unc):
    def to_params(u, bx):
        lo, hi, nom = bx
        p = {n: jnp.full(u.shape[0], nom[j]) for j, n in enumerate(names)}
        for c, i in enumerate(unc):
            p[names[i]] = lo[i] + (hi[i] - lo[i]) * jax.nn.sigmoid(u[:, c])
        return p
    return to_params


def _compiled(margin: MarginFn, names, unc, steps, lr, n_starts):
    """One jitted search, cached per margin key: margins of the draw, the ``n_starts`` worst,
    Adam descent on the margin in the box's logit coordinates, final margins. The box
    ``bx`` = (lower, upper, nominal) and the margin data are arguments."""
    key = (margin.key, tuple(names), unc, steps, lr, n_starts)
    if key not in _CACHE:
        to_params = _to_params(tuple(names), list(unc))
        opt = optax.adam(lr)
        g = margin.g

        @partial(jax.jit, compiler_options=FAST_COMPILE)
        def run(draw, theta, F_loops, data, bx):
            lo, hi, _ = bx
            m0 = g(draw, theta, F_loops, data)
            neg, idx = jax.lax.top_k(-m0, n_starts)
            if not unc:
                return -neg, idx, {k: v[idx] for k, v in draw.items()}, -neg
            u0 = jnp.stack([(draw[names[i]][idx] - lo[i]) / (hi[i] - lo[i]) for i in unc], -1)
            u0 = jnp.clip(u0, 1e-4, 1 - 1e-4)
            u0 = jnp.log(u0 / (1 - u0))
            obj = lambda u: jnp.sum(g(to_params(u, bx), theta, F_loops, data))

            def body(c, _):
                u, s = c
                gr = jax.grad(obj)(u)
                upd, s = opt.update(jnp.where(jnp.isfinite(gr), gr, 0.0), s, u)
                return (optax.apply_updates(u, upd), s), None
            (u, _), _ = jax.lax.scan(body, (u0, opt.init(u0)), None, length=steps)
            p1 = to_params(u, bx)
            return -neg, idx, p1, g(p1, theta, F_loops, data)
        _CACHE[key] = run
    return _CACHE[key]
