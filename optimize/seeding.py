"""Classical starting points: a loop-shaping rule per target crossover frequency.

For a crossover ω_c and a spread a: real zeros at ω_c/a (spread over a decade below), real and
extra high-frequency poles at ω_c·a, complex zeros/poles at ω_c/a and ω_c·a with ζ = 0.7 and 0.5,
lead/lag zero ω_c/√a and pole ω_c·√a, notches on the nominal plant's lightly damped poles (or at
ω_c·a), and the gain that makes |C(jω_c)·P_0(jω_c)| = 1. Crossovers are log-spaced over the
design band and spreads over {3, 6, 12, 24}; further starts jitter these.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from optimize.structures import Structure, jitted


def _plant_resonances(P0_num, P0_den) -> list[tuple[float, float]]:
    r = np.roots(np.trim_zeros(np.asarray(P0_den, float), "f"))
    out = []
    for p in r:
        if p.imag > 1e-9:
            wn = abs(p)
            z = -p.real / wn
            if z < 0.5:
                out.append((wn, float(np.clip(z, 0.03, 0.9))))
    return sorted(out)


def classical_seeds(structure: Structure, plant_nominal, design_omegas, n_starts: int, seed: int = 0,
                    spreads=(3.0, 6.0, 12.0, 24.0)) -> np.ndarray:
    """(n_starts, n_params) starting points; the first ``16·len(spreads)`` follow the rule
    exactly (crossover grid × spread grid), the rest jitter them (normal, 0.3 in log units)."""
    w = np.asarray(design_omegas, float)
    wc_grid = np.logspace(np.log10(w.min()) + 0.3, np.log10(w.max()) - 0.3, max(n_starts // len(spreads), 1))
    res = _plant_resonances(plant_nominal.num, plant_nominal.den)
    base_rows, wc_rows = [], []   # one start per (spread, crossover), as arrays below
    for a in spreads:
        for wc in wc_grid:
            zr = [wc / a * (1.0 + 0.5 * i) for i in range(structure.n_real_zeros)]
            pr = [wc * a * (1.0 + 0.5 * i) for i in range(structure.n_real_poles)]
            cz = [(wc / a, 0.7)] * structure.n_complex_zeros
            cp = [(wc * a, 0.5)] * structure.n_complex_poles
            ll = [(wc / np.sqrt(a), wc * np.sqrt(a))] * structure.n_lead_lag
            notch = [(res[i][0], res[i][1], 0.7) if i < len(res) else (wc * a, 0.3, 0.7)
                     for i in range(structure.n_notch)]
            hf = [2 * wc * a * (1.0 + i) for i in range(structure.n_extra_poles)]
            base_rows.append(structure.from_roots(1.0, zr, pr, cz, cp, ll, notch, hf))
            wc_rows.append(wc)
    base, wcs = np.asarray(base_rows), np.asarray(wc_rows)
    if structure.has_gain:
        num, den = (np.asarray(a) for a in jitted(structure, "coefficients")(jnp.asarray(base)))
        s = 1j * wcs
        c = np.array([np.polyval(n_, x) / np.polyval(d_, x) for n_, d_, x in zip(num, den, s)])
        p = np.polyval(np.asarray(plant_nominal.num, float), s) / np.polyval(np.asarray(plant_nominal.den, float), s)
        base[:, 0] = -np.log(np.abs(c * p))
    base = np.asarray(base)
    rng = np.random.default_rng(seed)
    idx = np.arange(n_starts) % len(base)
    out = base[idx].copy()
    extra = np.arange(n_starts) >= len(base)
    out[extra] += 0.3 * rng.standard_normal((int(extra.sum()), structure.n_params))
    return out
