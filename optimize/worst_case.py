"""Worst-case plant search over the parameter box for a fixed controller (and prefilter).

The per-plant margin g(p) is the smallest spec margin (dB) of plant p over the dense grid, in the
continuous and (optionally) the sampled loop. The search evaluates g on a random draw of the box
in one vectorised call, then runs gradient descent on g (Adam, box mapped through a sigmoid)
from the worst points; plants with g < 0 are returned for template augmentation.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from qftjax.analysis import dense_grid
from optimize.loop import Discretisation, realised_freqresp, zoh_freqresp
from optimize.structures import Structure


def _plant_response(plant, params: dict, w, disc: Discretisation | None):
    t = plant.tf(params)
    if disc is None:
        return t.freqresp(w)
    H = zoh_freqresp(t.num, t.den, w, disc.dt, disc.delay_samples)
    return H * jnp.exp(-1j * w[None, :] * jnp.reshape(jnp.broadcast_to(t.delay, t.num.shape[:-1]), (-1, 1)))


def make_margin_fn(plant, structure: Structure, specs, design_omegas, disc, n_dense: int = 200):
    """``g(params: dict of (n,), theta, F_loops) -> (n,)`` per-plant worst margin (dB), jit-able.
    ``F_loops`` is a tuple of prefilter responses per loop (or None entries: tracking skipped)."""
    loops = []
    for d in ([None] if disc is None else [None, disc]):
        w_max = None if d is None else 0.999 * np.pi * d.rate_hz
        w = dense_grid(design_omegas, n_dense, w_max=w_max)
        rows = []
        for s in specs:
            m = s.applies(w)
            if not np.any(m):
                continue
            if s.kind == "tracking":
                up = 20 * np.log10(np.abs(np.asarray(s.upper.freqresp(w))))
                lo = 20 * np.log10(np.abs(np.asarray(s.lower.freqresp(w))))
                rows.append((s.kind, jnp.asarray(m), jnp.asarray(up), jnp.asarray(lo)))
            else:
                rows.append((s.kind, jnp.asarray(m), jnp.asarray(20 * np.log10(s.weight_at(w))), None))
        loops.append((d, jnp.asarray(w), rows))

    def g(params, theta, F_loops):
        out = []
        for (d, w, rows), Fw in zip(loops, F_loops):
            P = _plant_response(plant, params, w, d)
            C = realised_freqresp(structure, theta, w, d)
            L = C[None] * P
            S = 1.0 / (1.0 + L)
            for kind, m, a, b in rows:
                if kind == "tracking":
                    if Fw is None:
                        continue
                    ft = 20 * jnp.log10(jnp.abs(Fw[None] * L * S))
                    val = jnp.minimum(a[None] - ft, ft - b[None])
                else:
                    v = {"stability": L * S, "output_disturbance": S, "input_disturbance": P * S,
                         "control_effort": C[None] * S}[kind]
                    val = a[None] - 20 * jnp.log10(jnp.abs(v))
                out.append(jnp.min(jnp.where(m[None], val, 1e3), -1))
        return jnp.min(jnp.stack(out), 0)

    return g, [lp[1] for lp in loops]


def worst_case_search(plant, g, theta, F_loops, n_random: int = 256, n_starts: int = 16, steps: int = 25,
                      seed: int = 0, lr: float = 0.3, tol_db: float = 1e-4) -> tuple[dict, np.ndarray, float]:
    """Returns (violating samples dict (possibly empty), their margins, the worst margin found)."""
    box = plant.box
    unc = [i for i, (a, b) in enumerate(zip(box.lower, box.upper)) if b > a]
    lo, hi = box.lower, box.upper
    draw = box.sample(n_random, "uniform", seed=seed + 101)
    draw = {k: np.concatenate([v, box.sample(method="vertices")[k]]) for k, v in draw.items()}
    gj, run = _compiled(g, box, tuple(unc), steps, lr)
    m0 = np.asarray(gj({k: jnp.asarray(v) for k, v in draw.items()}, theta, F_loops))
    order = np.argsort(m0)[:n_starts]
    worst_params = {k: v[order] for k, v in draw.items()}
    if unc:
        names = box.names
        u0 = np.stack([(worst_params[names[i]] - lo[i]) / (hi[i] - lo[i]) for i in unc], -1)
        u0 = np.log(np.clip(u0, 1e-4, 1 - 1e-4) / (1 - np.clip(u0, 1e-4, 1 - 1e-4)))
        to_params = _to_params(box, unc)
        u = run(jnp.asarray(u0), theta, F_loops)
        p = to_params(u)
        m1 = np.asarray(gj(p, theta, F_loops))
        refined = {k: np.asarray(v) for k, v in p.items()}
        better = m1 < m0[order]
        worst_params = {k: np.where(better, refined[k], worst_params[k]) for k in worst_params}
        mw = np.where(better, m1, m0[order])
    else:
        mw = m0[order]
    bad = mw < -tol_db
    out = {k: v[bad] for k, v in worst_params.items()}
    return out, mw[bad], float(np.min(mw)) if mw.size else float("inf")


_CACHE: dict = {}


def _to_params(box, unc):
    names, lo, hi = box.names, box.lower, box.upper

    def to_params(u):
        p = {n: jnp.full(u.shape[0], box.nominal[j]) for j, n in enumerate(names)}
        for c, i in enumerate(unc):
            p[names[i]] = lo[i] + (hi[i] - lo[i]) * jax.nn.sigmoid(u[:, c])
        return p
    return to_params


def _compiled(g, box, unc, steps, lr):
    """Jitted margin and gradient-descent functions, cached per margin function (one compile
    for all rounds)."""
    key = (id(g), unc, steps, lr)
    if key not in _CACHE:
        to_params = _to_params(box, list(unc))
        opt = optax.adam(lr)

        @jax.jit
        def run(u, theta, F_loops):
            obj = lambda u: jnp.sum(g(to_params(u), theta, F_loops))

            def body(c, _):
                u, s = c
                gr = jax.grad(obj)(u)
                upd, s = opt.update(jnp.where(jnp.isfinite(gr), gr, 0.0), s, u)
                return (optax.apply_updates(u, upd), s), None
            (u, _), _ = jax.lax.scan(body, (u, opt.init(u)), None, length=steps)
            return u
        _CACHE[key] = (jax.jit(g), run, g)
    return _CACHE[key][:2]
