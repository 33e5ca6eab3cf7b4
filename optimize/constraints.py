"""Constraint margins (dB, positive = met) of a controller candidate, for one tuning round.

Per loop (continuous, and the sampled loop when discretisation-aware):

* QFT bounds: the signed distance of the nominal loop L0(jω_k) = C(jω_k)·P_0(jω_k) from every
  spec's bound at every design frequency (``qftjax.bounds.loop_margins_db``), the bounds being
  computed on the template of the round's plant samples (effective plants for the sampled loop);
* dense grid: every per-plant spec (|T|, |S|, |P·S|, |C·S|) for every template plant, and the
  tracking spread max|T_i|/min|T_i| <= |TU|/|TL|, on the verifier's dense frequency grid
  (between design frequencies the bounds alone say nothing);
* nominal closed-loop stability (characteristic roots).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from optimize.loop import closed_loop_poly, effective_plant, realised_freqresp, stability_margin
from optimize.structures import Structure
from qftjax.bounds import compute_bounds, phase_grid
from qftjax.linear import closed_loop
from qftjax.linear import kernels as K
from qftjax.linear.freqresp import freqresp_np
from qftjax.loop import SampledLoop
from qftjax.specs import weight_db
from qftjax.templates import Template
from qftjax.verify import dense_grid, plant_coeffs_np

PER_PLANT = ("stability", "output_disturbance", "input_disturbance", "control_effort")
# a point counts as feasible (kept by the solver, accepted by the tuner) when every margin is at
# least half of this (dB): the dense grid is finite and the verifier's grid is denser
REQUIRED_FRACTION_DB = 0.02


@dataclass(frozen=True)
class LoopData:
    """Arrays of one loop (a pytree: numbers are leaves; disc, grid shape and spec kinds static)."""

    w_design: jnp.ndarray
    Pe0_design: jnp.ndarray          # (K,)
    bounds: tuple                    # 4 × (S, K, P)
    w_dense: jnp.ndarray
    Pe_dense: jnp.ndarray            # (N, F)
    Pdb_dense: jnp.ndarray           # (N, F) dB
    masks: tuple                     # per spec (F,) bool
    weights_db: tuple                # per spec (F,)
    nP: jnp.ndarray
    dP: jnp.ndarray
    disc: SampledLoop | None = field(default=None, metadata=dict(static=True))
    phase_span: tuple = field(default=(-360.0, 0.0, 181), metadata=dict(static=True))
    kinds: tuple = field(default=(), metadata=dict(static=True))


jax.tree_util.register_dataclass(
    LoopData, data_fields=["w_design", "Pe0_design", "bounds", "w_dense", "Pe_dense", "Pdb_dense", "masks",
                           "weights_db", "nP", "dP"], meta_fields=["disc", "phase_span", "kinds"])


def loop_constraints(structure: Structure, theta, lp: LoopData, prefilter: Structure | None = None):
    """Margins of one loop (1-D, dB). With ``prefilter``, ``theta`` = [controller, prefilter]
    and tracking is checked per plant, TL <= |F·T_i| <= TU (joint tuning); otherwise by spread."""
    out = []
    thF = None
    if prefilter is not None:
        theta, thF = theta[:structure.n_params], theta[structure.n_params:]
    C0 = realised_freqresp(structure, theta, lp.w_design, lp.disc)
    m = bound_margins_db(lp.bounds, lp.phase_span, C0 * lp.Pe0_design)
    out.append(jnp.clip(m.ravel(), -200.0, 200.0))
    Cw = realised_freqresp(structure, theta, lp.w_dense, lp.disc)
    L = Cw[None] * lp.Pe_dense
    l1 = closed_loop.db(1.0 + L, jnp)         # 20·log10|1+L|, shared by every kind
    for kind, mask, wdb in zip(lp.kinds, lp.masks, lp.weights_db):
        if kind == "tracking":
            tdb = closed_loop.magnitude_db("tracking", L, xp=jnp, one_plus_l_db=l1)
            if thF is None:
                out.append(jnp.where(mask, wdb[0] - wdb[1] - (jnp.max(tdb, 0) - jnp.min(tdb, 0)), 200.0))
            else:
                assert prefilter is not None  # thF is set only with a prefilter
                wF = lp.w_dense if lp.disc is None else lp.disc.warp(lp.w_dense, jnp)
                Fr = prefilter.freqresp(thF, wF)
                ft = tdb + closed_loop.db(Fr, jnp)[None]
                out.append(jnp.where(mask, jnp.min(jnp.minimum(wdb[0][None] - ft, ft - wdb[1][None]), 0), 200.0))
            continue
        if kind == "input_disturbance":    # |P|² precomputed (dB) on the fixed plant set
            val = lp.Pdb_dense - l1
        else:
            val = closed_loop.magnitude_db(kind, L, G=Cw[None], xp=jnp, one_plus_l_db=l1)
        out.append(jnp.where(mask, jnp.min(wdb[None] - val, 0), 200.0))
    poly = closed_loop_poly(structure, theta, lp.nP, lp.dP, lp.disc)
    out.append(jnp.atleast_1d(stability_margin(poly, lp.disc is not None)))
    return jnp.concatenate(out)


@dataclass
class Problem:
    structure: Structure
    data: list                       # LoopData per loop
    labels: list                     # one label per constraint entry, for diagnosis

    prefilter: Structure | None = None
    required: np.ndarray | None = None  # per entry: margin a kept/accepted point must have (dB)
    empty_bounds: list = field(default_factory=list)  # per loop: frequencies whose composite bound is
                                                      # empty at every phase (a proof of infeasibility)

    def constraint_fn(self):
        """``fn(theta, data) -> margins (M,)``; the same callable for every round (jit cache)."""
        return constraint_fn(self.structure, self.prefilter)

    def constraints(self, theta):
        return self.constraint_fn()(theta, self.data)


_FN_CACHE: dict = {}


def constraint_fn(structure, prefilter=None):
    key = (structure, prefilter)
    if key not in _FN_CACHE:
        _FN_CACHE[key] = lambda theta, data: jnp.concatenate([loop_constraints(structure, theta, lp, prefilter)
                                                              for lp in data])
    return _FN_CACHE[key]


def bound_margins_db(arrays, phases_deg: tuple[float, float, int], L0):
    """Signed distance (dB, > 0 inside) of L0 (K,) from each spec's bound (S, K): the exact
    (unsmoothed) form of ``qftjax.bounds.loop_margins_db``, with a static phase grid so it jits
    (``phases_deg``: (first, last, count), as :attr:`LoopData.phase_span`)."""
    m = gain_db(L0)
    LO, HI, BLO, BHI = bounds_at_phase(arrays, phases_deg, L0)
    band = jnp.maximum(BLO - m, m - BHI)
    return jnp.minimum(jnp.minimum(m - LO, HI - m), band)


def bounds_at_phase(arrays, phases_deg: tuple[float, float, int], L0):
    """Each spec's bound (S, K) at the phase of L0 (K,), linear in phase between grid points:
    (lower edge LO, upper edge HI, forbidden band BLO..BHI), dB. The magnitude of L0 does not
    enter (a gain change moves L0 along its bound's magnitude axis)."""
    lo, hi, blo, bhi = arrays
    p0, p1, n = phases_deg
    step = (p1 - p0) / (n - 1)
    phi = jnp.degrees(jnp.angle(L0))
    if p1 - p0 >= 360.0 - 1e-9:
        phi = p0 + jnp.mod(phi - p0, 360.0)
    x = jnp.clip((phi - p0) / step, 0.0, n - 1.000001)
    i = jnp.floor(x).astype(int)
    t = x - i
    k = jnp.arange(L0.shape[0])
    return tuple(a[:, k, i] * (1 - t) + a[:, k, i + 1] * t for a in (lo, hi, blo, bhi))


def gain_db(x):
    return 10.0 * jnp.log10(jnp.abs(x) ** 2 + 1e-300)


def build_problem(structure: Structure, plant, specs, samples: dict, design_omegas,
                  disc: SampledLoop | None, n_dense: int = 200, phase_step_deg: float = 2.0,
                  prefilter: Structure | None = None, tracking_margin_db: float = 0.5) -> Problem:
    """Precompute templates, bounds and dense responses for the plants in ``samples``
    (nominal first). With ``disc`` both the continuous and the sampled loop are constrained."""
    w_des = np.asarray(design_omegas, float)
    loops, labels, req, empty = [], [], [], []
    r0 = 0.5 * REQUIRED_FRACTION_DB
    phases = phase_grid(phase_step_deg)
    for d in ([None] if disc is None else [None, disc]):
        tag = "continuous" if d is None else f"sampled {d.rate_hz:g} Hz"
        Pd = np.asarray(effective_plant(plant, samples, w_des, d))
        b = compute_bounds(Template(w_des, Pd.T, 0), specs, phases)
        arrs = tuple(jnp.asarray(a) for a in (b.lo_db, b.hi_db, b.band_lo_db, b.band_hi_db))
        empty += [dict(e, loop=tag) for e in b.infeasible() if e["all_phases_empty"]]
        for s in b.spec_names:
            labels += [(tag, "bound", s, float(w)) for w in w_des]
            req += [r0] * len(w_des)
        w_max = None if d is None else 0.999 * np.pi * d.rate_hz
        w_dense = dense_grid(w_des, n_dense, w_max=w_max)
        Pe = jnp.asarray(effective_plant(plant, samples, w_dense, d))
        kinds, masks, wdbs = [], [], []
        for spec in specs:
            mask = spec.applies(w_dense)
            if not np.any(mask):
                continue
            kinds.append(spec.kind)
            masks.append(jnp.asarray(mask))
            if spec.kind == "tracking":
                up, lo = (20 * np.log10(np.abs(freqresp_np(t, w_dense))) for t in (spec.upper, spec.lower))
                dm = np.minimum(tracking_margin_db, np.maximum(up - lo, 0.0) / 4.0)  # the band closes at DC
                wdbs.append(jnp.asarray(np.stack([up - dm, lo + dm])))
                # near DC TU and TL meet: a point can only be inside the band by a fraction of it
                req += list(np.minimum(r0, np.maximum(up - lo - 2 * dm, 0.0) / 8.0))
            else:
                wdbs.append(jnp.asarray(weight_db(spec, w_dense)))
                req += [r0] * len(w_dense)
            labels += [(tag, "dense", spec.name, float(w)) for w in w_dense]
        nom = plant_coeffs_np(plant, {k: np.asarray(v)[:1] for k, v in samples.items()})
        nom_num, nom_den = np.trim_zeros(nom.num[0], "f"), np.trim_zeros(nom.den[0], "f")
        if d is not None:
            nd, dd = K.zoh(nom_num, nom_den, d.dt, np)
            nom_num, nom_den = np.trim_zeros(nd, "f"), dd
        labels.append((tag, "nominal_stability", "closed-loop poles", float("nan")))
        req.append(0.0)
        loops.append(LoopData(jnp.asarray(w_des), jnp.asarray(Pd[0]), arrs, jnp.asarray(w_dense), jnp.asarray(Pe),
                              jnp.asarray(20 * np.log10(np.abs(Pe))), tuple(masks), tuple(wdbs),
                              jnp.asarray(nom_num), jnp.asarray(nom_den), d,
                              (float(phases[0]), float(phases[-1]), int(phases.size)), tuple(kinds)))
    return Problem(structure, loops, labels, prefilter, np.asarray(req, float), empty)


def describe_violation(problem: Problem, margins, top: int = 5) -> list[dict]:
    """The most violated constraints: which bound (or dense spec) at which frequency blocks."""
    m = np.asarray(margins)
    order = np.argsort(m)[:top]
    out: list[dict] = []
    for i in order:
        if m[i] >= 0 and out:
            break
        loop, kind, name, w = problem.labels[i]
        out.append({"loop": loop, "constraint": kind, "spec": name,
                    "frequency_rad_s": None if np.isnan(w) else w, "margin_db": float(m[i])})
    return out
