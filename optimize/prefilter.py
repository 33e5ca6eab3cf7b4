"""Prefilter tuning: TL <= |F·T_i| <= TU for every plant on the dense grid, in every loop.

With the controller fixed, each tracking spec turns into a band on the prefilter magnitude,
max_i(TL - |T_i|) <= |F| <= min_i(TU - |T_i|) (dB), per loop (the sampled loop sees the Tustin
prefilter, i.e. F at the warped frequency). The prefilter structure (DC gain 1) is fitted by
maximising the smallest band margin with Adam from many starts in one vmapped batch.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from optimize.loop import controller_tf, effective_plant, realised_freqresp_np
from optimize.structures import Structure
from qftjax.linear import closed_loop
from qftjax.linear.freqresp import freqresp_np
from qftjax.linear.kernels import bilinear, tustin_constant
from qftjax.linear.tf import TransferFunction
from qftjax.verify import dense_grid


def prefilter_bands(plant, structure: Structure, theta, specs, samples: dict, design_omegas, disc,
                    n_dense: int = 300) -> list[dict]:
    """Allowed |F| band (dB) per loop and tracking spec, at the frequencies where it applies."""
    out = []
    for d in ([None] if disc is None else [None, disc]):
        w_max = None if d is None else 0.999 * np.pi * d.rate_hz
        w = dense_grid(design_omegas, n_dense, w_max=w_max)
        P = effective_plant(plant, samples, w, d)
        C = realised_freqresp_np(structure, controller_tf(structure, theta), theta, w, d)
        L = C[None] * P
        tdb = 20 * np.log10(closed_loop.magnitude("tracking", L, xp=np))
        for s in specs:
            if s.kind != "tracking":
                continue
            m = s.applies(w)
            up = 20 * np.log10(np.abs(freqresp_np(s.upper, w)))
            lo = 20 * np.log10(np.abs(freqresp_np(s.lower, w)))
            out.append({"w": w[m], "w_eval": (w if d is None else np.asarray(d.warp(w, np)))[m],
                        "lo_db": np.max(lo[None] - tdb, 0)[m], "hi_db": np.min(up[None] - tdb, 0)[m],
                        "loop": "continuous" if d is None else f"sampled {d.rate_hz:g} Hz", "spec": s.name})
    return out


def prefilter_tf(structure: Structure, theta) -> TransferFunction:
    return controller_tf(structure, theta)


# ----------------------------------------------------------------------------- step envelope
def _lfilter(b, a, x):
    """Direct-form filter of x (B, T) by b/a (descending powers of z, same length), in JAX."""
    b, a = b / a[0], a / a[0]
    n = a.shape[0] - 1

    def step(carry, xk):
        xs, ys = carry                                  # past inputs/outputs (B, n)
        y = b[0] * xk + jnp.sum(b[1:] * xs, -1) - jnp.sum(a[1:] * ys, -1)
        return (jnp.concatenate([xk[:, None], xs[:, :-1]], -1), jnp.concatenate([y[:, None], ys[:, :-1]], -1)), y
    z = jnp.zeros((x.shape[0], n))
    _, y = jax.lax.scan(step, (z, z), x.T)
    return y.T


def step_data(plant, controller: TransferFunction, specs, samples: dict, disc, n_step: int = 1201) -> list[dict]:
    """Unfiltered closed-loop steps y_T (plants × time) and the TU/TL step envelope, per loop,
    as the verifier computes them (continuous: exact ZOH-sampled steps; sampled loop: the
    discrete loop's own steps)."""
    from qftjax.linear.freqresp import series, unity_feedback
    from qftjax.linear.margins import NpTF, as_np
    from qftjax.linear.realisation import sampled_loop_parts
    from qftjax.linear.timeresp import loop_step_response, settle_horizon, step_response
    from qftjax.verify import plant_coeffs_np
    tr = [s for s in specs if s.kind == "tracking"]
    if not tr:
        return []
    tr = tr[0]
    horizon = settle_horizon(tr.lower)
    P = plant_coeffs_np(plant, samples)
    out = []
    t, yu = step_response(tr.upper, horizon, n_step)
    _, yl = step_response(tr.lower, horizon, n_step)
    _, y = step_response(unity_feedback(series(as_np(controller), P)), horizon, n_step)
    dt = float(t[1] - t[0])
    out.append({"dt": dt, "c": 2.0 / dt, "yT": np.asarray(y), "yu": np.asarray(yu), "yl": np.asarray(yl), "disc": None})
    if disc is not None:
        Gd, Pd, _ = sampled_loop_parts(controller, P, disc)
        n = int(round(horizon * disc.rate_hz)) + 1
        t, yu = step_response(tr.upper, (n - 1) / disc.rate_hz, n)
        _, yl = step_response(tr.lower, (n - 1) / disc.rate_hz, n)
        one = NpTF(np.array([1.0, 0.0]), np.array([1.0, 0.0]), np.zeros(()), disc.dt)  # z/z = 1, order 1
        _, y, _ = loop_step_response(one, Gd, Pd, n, disc.computation_delay_samples)
        out.append({"dt": disc.dt, "c": tustin_constant(disc.dt, disc.prewarp_rad_s), "yT": np.asarray(y),
                    "yu": np.asarray(yu), "yl": np.asarray(yl), "disc": disc})
    return out


def refine_prefilter(structure: Structure, theta0, bands: list[dict], steps_data: list[dict],
                     n_iter: int = 200, tau: float = 0.05, step_scale: float = 100.0):
    """Maximise min(band margins dB, step margins × ``step_scale``) over the prefilter from
    ``theta0``. The step margin of F·T_i is computed by filtering the unfiltered step y_T with
    the Tustin image of F at the sample time of each step record (exact for the sampled loop;
    second order in dt for the continuous one). Returns (theta, band margin dB, step margin)."""
    ws = [jnp.asarray(b["w_eval"]) for b in bands]
    los = [jnp.asarray(b["lo_db"]) for b in bands]
    # the loss sees band margins relative to the band's half-width where it is narrower than
    # 1 dB: near DC TU and TL both tend to 1 and the band is ~1e-8 dB wide, far below the loss
    # temperature, so unscaled margins there carry no gradient and the verifier fails by 1e-8 dB
    his = [jnp.stack([jnp.asarray(b["hi_db"]), jnp.asarray(1.0 / np.clip((b["hi_db"] - b["lo_db"]) / 2, 1e-12, 1.0))])
           for b in bands]
    # each record's prefilter is the Tustin image with that record's constant c (2/dt, or the
    # flown loop's prewarped constant: the verifier flies the prefilter through the loop's map)
    recs = [(float(r["c"]), jnp.asarray(r["yT"]), jnp.asarray(r["yu"]), jnp.asarray(r["yl"])) for r in steps_data]

    key = (structure, tuple(r[0] for r in recs), n_iter, tau, step_scale, len(ws))
    if key not in _REFINE:
        opt = optax.adam(0.02)

        def run(th, ws, los, his, ys):
            nonlocal_data = (ws, los, his, ys)

            def lossd(t):
                return _refine_loss(structure, t, nonlocal_data, key[1], tau, step_scale)

            def body(c, _):
                t, s, best, lbest = c
                v, g = jax.value_and_grad(lossd)(t)
                better = v < lbest
                best, lbest = jnp.where(better, t, best), jnp.where(better, v, lbest)
                upd, s = opt.update(jnp.where(jnp.isfinite(g), g, 0.0), s, t)
                return (jnp.clip(optax.apply_updates(t, upd), -12, 12), s, best, lbest), None
            (t, _, best, lbest), _ = jax.lax.scan(body, (th, opt.init(th), th, jnp.inf), None, length=n_iter)
            out = jnp.where(lossd(t) < lbest, t, best)
            band, stepm = _refine_parts(structure, out, nonlocal_data, key[1])
            return out, jnp.min(band), jnp.min(stepm)
        _REFINE[key] = jax.jit(run)
    ys = [(r[1], r[2], r[3]) for r in recs]
    th, bm, sm = _REFINE[key](jnp.asarray(np.asarray(theta0, np.float64)), ws, los, his, ys)
    return np.asarray(th), float(bm), float(sm)


def _refine_parts(structure, th, data, cs):
    """(band margins dB, step margins) of prefilter ``th`` (traced inside the refine jit)."""
    ws, los, his, ys = data
    ms = []
    for w, lo, hi in zip(ws, los, his):
        f = 20 * jnp.log10(jnp.abs(structure.freqresp(th, w)))
        ms.append(jnp.minimum(f - lo, hi[0] - f))
    band = jnp.concatenate(ms) if ms else jnp.full(1, 100.0)
    num, den = structure.coefficients(th)
    sm = []
    for c, (yT, yu, yl) in zip(cs, ys):
        b, a = bilinear(num, den, c, False, jnp)
        y = _lfilter(b, a, yT)
        sm.append(jnp.min(jnp.minimum(yu[None] - y, y - yl[None]), 0))
    stepm = jnp.concatenate(sm) if sm else jnp.full(1, 1.0)
    return band, stepm


_REFINE: dict = {}


def _refine_loss(structure, th, data, cs, tau, step_scale):
    ws, los, his, ys = data
    ms = []
    for w, lo, hi in zip(ws, los, his):
        f = 20 * jnp.log10(jnp.abs(structure.freqresp(th, w)))
        ms.append(jnp.minimum(f - lo, hi[0] - f) * hi[1])
    num, den = structure.coefficients(th)
    for c, (yT, yu, yl) in zip(cs, ys):
        b, a = bilinear(num, den, c, False, jnp)
        y = _lfilter(b, a, yT)
        ms.append(step_scale * jnp.min(jnp.minimum(yu[None] - y, y - yl[None]), 0))
    allm = jnp.concatenate(ms)
    return tau * jax.nn.logsumexp(-allm / tau)
