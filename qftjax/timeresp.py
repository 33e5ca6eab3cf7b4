"""Step responses of batched transfer functions and of sampled feedback loops."""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.lti import TransferFunction, companion_ss, polyadd


def _scan_ss(Ad, Bd, C, D, u):
    """Run x+ = Ad x + Bd u, y = C x + D u for batched systems and one input sequence (T,)."""
    def step(x, uk):
        y = (C @ x)[..., 0, 0] + D * uk
        return Ad @ x + Bd * uk, y
    x0 = jnp.zeros(Ad.shape[:-1] + (1,))
    _, ys = jax.lax.scan(step, x0, u)
    return jnp.moveaxis(ys, 0, -1)


@jax.jit
def _step_zoh(num, den, dt, n_steps):
    n = den.shape[-1] - 1
    A, B, C, D = companion_ss(num, den)
    batch = A.shape[:-2]
    M = jnp.zeros(batch + (n + 1, n + 1))
    M = M.at[..., :n, :n].set(A * dt).at[..., :n, n:].set(B * dt)
    E = jax.vmap(jax.scipy.linalg.expm)(M.reshape((-1, n + 1, n + 1))).reshape(M.shape)
    u = jnp.ones(n_steps.shape[0])
    return _scan_ss(E[..., :n, :n], E[..., :n, n:], C, D, u)


def step_response(sys: TransferFunction, t_final_s: float, n_points: int = 1001):
    """Exact (ZOH-sampled) unit-step response of continuous rational TFs, batched.

    Returns ``(t, y)`` with ``y`` of shape batch + (n_points,). Delays shift the response by
    ``round(delay/dt)`` samples.
    """
    t = np.linspace(0.0, t_final_s, n_points)
    dt = t[1] - t[0]
    s = sys.trimmed()
    if s.dt is not None:
        y = discrete_step(s, n_points)
        return np.arange(n_points) * s.dt, y
    s.require_proper("step response system")
    num = polyadd(jnp.zeros(s.den.shape[-1]), s.num)
    if s.den.shape[-1] == 1:
        y = np.broadcast_to(np.asarray(num[..., -1] / s.den[..., -1])[..., None], s.batch_shape + (n_points,))
    else:
        batch = s.batch_shape
        nb = jnp.broadcast_to(num, batch + num.shape[-1:]).reshape((-1, num.shape[-1]))
        db = jnp.broadcast_to(s.den, batch + s.den.shape[-1:]).reshape((-1, s.den.shape[-1]))
        y = np.asarray(_step_zoh(nb, db, dt, jnp.zeros(n_points))).reshape(batch + (n_points,))
    d = np.round(np.asarray(s.delay) / dt).astype(int)
    if np.any(d > 0):
        y = _delay_rows(y, d)
    return t, y


def _delay_rows(y, d):
    y = np.array(y, copy=True)
    d = np.broadcast_to(d, y.shape[:-1])
    flat, dflat = y.reshape(-1, y.shape[-1]), d.reshape(-1)
    for i, k in enumerate(dflat):
        if k > 0:
            flat[i, k:] = flat[i, :-k].copy()
            flat[i, :k] = 0.0
    return flat.reshape(y.shape)


def _lfilter_batched(num, den, u):
    """Direct-form difference equation for batched discrete TFs (proper), input u (T,)."""
    n = den.shape[-1] - 1
    num = polyadd(jnp.zeros(n + 1), num)
    lead = den[..., :1]
    num, den = num / lead, den / lead
    A, B, C, D = companion_ss(num, den)
    return _scan_ss(A, B, C, D, u)


def discrete_step(sys: TransferFunction, n_points: int) -> np.ndarray:
    s = sys.trimmed()
    s.require_proper("discrete step system")
    y = np.asarray(jax.jit(_lfilter_batched)(s.num, s.den, jnp.ones(n_points)))
    k = np.round(np.asarray(s.delay) / s.dt).astype(int)
    return _delay_rows(y, k) if np.any(k > 0) else y


@partial(jax.jit, static_argnames=("n_points",))
def _loop_scan(Fd, Gd, Pd, delay_onehot, n_points: int):
    """Closed loop r -> F -> (+) -> G -> z^-d -> P -> y (unity negative feedback), unit step r.

    Fd, Gd, Pd are batched discrete state spaces (A, B, C, D); the delay is a shift register
    selected by a one-hot vector over its length."""
    (Af, Bf, Cf, Df), (Ag, Bg, Cg, Dg), (Ap, Bp, Cp, _) = Fd, Gd, Pd
    nd = delay_onehot.shape[0]
    batch = jnp.broadcast_shapes(Af.shape[:-2], Ag.shape[:-2], Ap.shape[:-2])

    def step(carry, _):
        xf, xg, xp, buf = carry
        y = (Cp @ xp)[..., 0, 0]  # ZOH plant with the loop delay: no direct feed-through
        rf = (Cf @ xf)[..., 0, 0] + Df
        e = rf - y
        u = (Cg @ xg)[..., 0, 0] + Dg * e
        buf = jnp.concatenate([u[..., None], buf[..., :-1]], axis=-1)
        u_applied = jnp.sum(buf * delay_onehot, axis=-1)
        xf = Af @ xf + Bf
        xg = Ag @ xg + Bg * e[..., None, None]
        xp = Ap @ xp + Bp * u_applied[..., None, None]
        return (xf, xg, xp, buf), (y, u)

    z = lambda A: jnp.zeros(batch + A.shape[-1:] + (1,))
    carry = (z(Af), z(Ag), z(Ap), jnp.zeros(batch + (nd,)))
    _, (y, u) = jax.lax.scan(step, carry, None, length=n_points)
    return y, u


def loop_step_response(F: TransferFunction, G: TransferFunction, P: TransferFunction,
                       n_points: int, extra_delay_samples: int = 0):
    """Step response of a sampled loop: all three systems discrete with the same ``dt``.

    ``P`` (batched over plants) must be strictly proper (a ZOH plant is) unless the total delay
    is at least one sample; ``extra_delay_samples`` adds a computation delay between controller
    and plant, plus ``round(P.delay/dt)`` samples of plant delay (the largest in the batch).
    Returns (t, y, u), y and u of shape P.batch_shape + (n_points,).
    """
    dt = P.dt
    ss = lambda s: companion_ss(*_proper_pair(s.trimmed()))
    d = int(extra_delay_samples + np.max(np.round(np.asarray(P.delay) / dt)))
    onehot = np.zeros(d + 1)
    onehot[d] = 1.0
    y, u = _loop_scan(ss(F), ss(G), ss(P), jnp.asarray(onehot), int(n_points))
    y, u = np.moveaxis(np.asarray(y), 0, -1), np.moveaxis(np.asarray(u), 0, -1)
    return np.arange(n_points) * dt, y, u


def _proper_pair(s: TransferFunction):
    num, den = s.num, s.den
    n = den.shape[-1] - 1
    num = polyadd(jnp.zeros(n + 1), num)
    lead = den[..., :1]
    return num / lead, den / lead
