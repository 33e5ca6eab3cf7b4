"""Local polish of the best tuner points: SLSQP (scipy) on the exact margins with JAX Jacobians.

The batched augmented-Lagrangian solve (:mod:`optimize.solver`) finds the basins; it ends near,
not on, the active constraints. ``polish`` takes the best few of its points and solves
min f(θ) s.t. c(θ) >= ``margin_db`` (the solver's target margin; entries whose requirement is
reduced, as the tracking band near DC, keep at least half their starting margin) inside the box
by SLSQP, with f, c and their
Jacobians (``jax.jacfwd``, one jitted call per point) on the constraints that are within
``active_db`` of active at the start (the others cannot become active in a local step; a point is
accepted only if *every* margin meets its requirement). A polished point replaces its start only
when it is feasible and no worse, or when the start lacks the target margin that the polished
point has; an end point a hair short of feasibility (SLSQP stops on the
active set's edge) is first restored by raising the gain in small steps.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import minimize

_FNS: dict = {}


def _fns(objective, constraints, key):
    if key not in _FNS:
        def fc(th, data, req):
            return objective(th), constraints(th, data) - req
        _FNS[key] = (jax.jit(fc), jax.jit(jax.jacfwd(fc)))
    return _FNS[key]


def polish(objective, constraints, key, theta0: np.ndarray, data, required, bounds, margin_db: float = 0.05,
           active_db: float = 6.0, maxiter: int = 60, gain_index: int | None = 0
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """SLSQP from each row of ``theta0``; returns (theta, f, worst margin - required, per-row
    records). Rows whose polish fails keep their start. An end point short of feasibility by
    less than 0.05 dB is restored by raising the log-gain entry ``gain_index`` in small steps."""
    fc, jac = _fns(objective, constraints, key)
    req = jnp.asarray(np.asarray(required, np.float64))
    lo, hi = (np.asarray(b, float) for b in bounds)
    out_th, out_f, out_c, recs = [], [], [], []
    for th0 in np.asarray(theta0, np.float64):
        f0, c0 = (np.asarray(a) for a in fc(jnp.asarray(th0), data, req))
        act = np.flatnonzero(np.isfinite(c0) & (c0 < active_db))
        fcache: dict = {}
        jcache: dict = {}

        def fval(x):                 # line-search points need values only
            k = x.tobytes()
            if k not in fcache:
                fcache.clear()
                f, c = fc(jnp.asarray(x), data, req)
                fcache[k] = (float(f), np.asarray(c)[act])
            return fcache[k]

        def jval(x):
            k = x.tobytes()
            if k not in jcache:
                jcache.clear()
                gf, gc = jac(jnp.asarray(x), data, req)
                jcache[k] = (np.asarray(gf), np.asarray(gc)[act])
            return jcache[k]
        # every entry is asked for the solver's margin (its requirement + slack = margin_db: the
        # verifier's grid is denser than the tuner's), except entries with a reduced requirement
        # (near DC the tracking band closes: no point has more than ~1e-7 dB there), which are
        # asked for half the margin they start with (1e-9 dB if violated at the start)
        rq = np.asarray(required, np.float64)[act]
        full = rq >= np.max(np.asarray(required, np.float64)) - 1e-12
        slack = np.where(full, np.maximum(margin_db - rq, 1e-9),
                         np.where(c0[act] > 0, np.minimum(margin_db - rq, 0.5 * c0[act]), 1e-9))
        rec: dict[str, Any] = {"start_db": float(f0), "start_margin_db": float(np.min(c0))}
        x, f1, c1, sl = np.clip(th0, lo, hi), f0, c0, slack.copy()
        for attempt in range(2):     # a second pass from the end point, asking more of what fell short
            cons = {"type": "ineq", "fun": lambda z, sl=sl: fval(z)[1] - sl, "jac": lambda z: jval(z)[1]}
            try:
                r = minimize(lambda z: fval(z)[0], x, jac=lambda z: jval(z)[0], method="SLSQP",
                             bounds=list(zip(lo, hi)), constraints=[cons], options={"maxiter": maxiter, "ftol": 1e-10})
            except (ValueError, np.linalg.LinAlgError) as exc:     # a failed QP: keep what we have
                rec["message"] = f"{type(exc).__name__}: {exc}"
                break
            x = np.clip(r.x, lo, hi)
            f1, c1 = (np.asarray(a) for a in fc(jnp.asarray(x), data, req))
            rec.update({"iterations": rec.get("iterations", 0) + int(r.nit), "message": str(r.message),
                        "passes": attempt + 1})
            short = c1[act] < 0
            if np.min(c1) >= 0 or not short.any() or np.min(c1) < -0.05:
                break
            sl = np.where(short, sl - 2.0 * c1[act] + 1e-9, sl)
        if not np.min(c1) >= 0 and np.min(c1) > -0.05 and gain_index is not None:
            x, f1, c1 = _restore_by_gain(fc, x, f1, c1, data, req, gain_index, hi[gain_index])
        ok1, ok0 = np.min(c1) >= 0 and np.isfinite(f1), np.min(c0) >= 0
        # a start that lacks the target margin somewhere (it sits on a constraint of the tuner's
        # grid: the verifier's denser grid may find it violated) gives way to a polished point
        # that has it, even at a higher objective
        short0 = np.min(c0[act] - slack) < -1e-6 if act.size else False
        if ok1 and (not ok0 or f1 <= f0 or (short0 and np.min(c1[act] - slack) >= -1e-6)):
            out_th.append(x)
            out_f.append(float(f1))
            out_c.append(float(np.min(c1)))
            rec.update({"end_db": float(f1), "end_margin_db": float(np.min(c1)), "accepted": True})
        else:
            out_th.append(th0)
            out_f.append(float(f0))
            out_c.append(float(np.min(c0)))
            rec.update({"end_db": float(f1), "end_margin_db": float(np.min(c1)), "accepted": False})
        recs.append(rec)
    return np.asarray(out_th), np.asarray(out_f), np.asarray(out_c), recs


def _restore_by_gain(fc, x, f, c, data, req, i: int, hi: float):
    """Raise x[i] (the log-gain) by 1e-5 ... 3e-2 (natural-log units) until every margin is met;
    returns the first feasible point, else the input."""
    for d in (1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2):
        y = x.copy()
        y[i] = min(y[i] + d, hi)
        f1, c1 = (np.asarray(a) for a in fc(jnp.asarray(y), data, req))
        if np.min(c1) >= 0:
            return y, f1, c1
    return x, f, c
