"""Wind: mean wind (with optional power-law altitude profile), Dryden turbulence, 1-cosine gusts,
user-supplied series. One :class:`WindCases` pytree holds a batch of cases (leading axis).

Dryden (MIL-F-8785C, low altitude, h in ft): L_w = h, L_u = L_v = h/(0.177+0.000823h)^1.2,
sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w/(0.177+0.000823h)^0.4. Forming filters
H_u = sigma_u sqrt(2L_u/(pi V))/(1 + (L_u/V)s), H_v = sigma_v sqrt(L_v/(pi V))(1+sqrt3 (L_v/V)s)/(1+(L_v/V)s)^2
(H_w alike with L_w, sigma_w). Those spectra are one-sided in omega (integral over [0, inf) of
|H|^2 d omega = sigma^2), i.e. the filters expect white noise of intensity pi. We realise them
driven by unit-intensity noise with the gain multiplied by sqrt(pi), discretised *exactly*
(Van Loan: A_d = e^{A dt}, Q_d = int e^{A s} B B^T e^{A^T s} ds), start from the stationary
covariance, so the realised RMS equals sigma for any dt. V is the frozen-field speed, floored.
The turbulence u, v axes are along and across the mean-wind direction, w vertical.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import require
from sims.environment.wind_config import INTENSITY_W20_KT as INTENSITY_W20_KT  # the [wind] section (no JAX)
from sims.environment.wind_config import WindConfig

FT = 0.3048
KT = 0.514444
N_DRYDEN = 5  # states: u (1), v (2), w (2)


def dryden_sigma_length(h_m: float, w20_m_s: float):
    """(sigma_u, sigma_v, sigma_w) m/s and (L_u, L_v, L_w) m at altitude h_m (MIL-F-8785C low alt)."""
    h = max(h_m, 10 * FT) / FT  # ft; the low-altitude forms are for 10 ft < h < 1000 ft
    h = min(h, 1000.0)
    s_w = 0.1 * w20_m_s
    s_uv = s_w / (0.177 + 0.000823 * h) ** 0.4
    L_uv = h / (0.177 + 0.000823 * h) ** 1.2 * FT
    return (s_uv, s_uv, s_w), (L_uv, L_uv, h * FT)


def dryden_tf(sigma: float, L: float, V: float, axis: str):
    """Continuous forming filter (num, den), descending powers, for unit-intensity white noise."""
    a = L / V
    if axis == "u":
        return np.array([sigma * math.sqrt(2 * a)]), np.array([a, 1.0])
    k = sigma * math.sqrt(a)
    return np.array([k * math.sqrt(3) * a, k]), np.array([a * a, 2 * a, 1.0])


def dryden_psd(f_hz, sigma, L, V, axis):
    """Analytic one-sided PSD per Hz ((m/s)^2/Hz) of the Dryden component."""
    num, den = dryden_tf(sigma, L, V, axis)
    s = 2j * np.pi * np.asarray(f_hz)
    return 2 * np.abs(np.polyval(num, s) / np.polyval(den, s)) ** 2


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class WindCases:
    """A batch of wind cases (leading axis on every leaf).

    mean_speed (m/s) and mean_dir (rad, direction the wind blows toward, from +x) at height
    shear_href; profile U(z) = U (max(z, 0.5)/shear_href)^shear_exp. Dryden: exact discrete
    filters ``ad_*`` / noise Cholesky ``ld_*`` / output rows ``c_*``, initial states ``x0``.
    gust_amp (3,) m/s world, 1-cosine from gust_t0 over gust_dur s. series_v (K, 3) m/s world,
    linearly interpolated on series_t (K,) s (held constant outside).
    """

    mean_speed: jax.Array
    mean_dir: jax.Array
    shear_exp: jax.Array
    shear_href: jax.Array
    ad_u: jax.Array
    ld_u: jax.Array
    ad_v: jax.Array    # (2, 2)
    ld_v: jax.Array    # (2, 2)
    c_v: jax.Array     # (2,)
    ad_w: jax.Array
    ld_w: jax.Array
    c_w: jax.Array
    x0: jax.Array      # (5,)
    gust_amp: jax.Array
    gust_t0: jax.Array
    gust_dur: jax.Array
    series_v: jax.Array
    series_t: jax.Array

    @property
    def size(self) -> int:
        return int(np.shape(self.mean_speed)[0])

    def index(self, i):
        return jax.tree_util.tree_map(lambda a: a[i], self)


def _canon_batch(sigma: float, L: float, V, axis: str):
    """Controllable canonical (A (n,m,m), B (n,m,1), C (n,m)) of the forming filters, V (n,)."""
    a = L / np.asarray(V, float)
    n = a.shape[0]
    if axis == "u":
        return (-1 / a)[:, None, None], np.ones((n, 1, 1)), (sigma * np.sqrt(2 * a) / a)[:, None]
    k = sigma * np.sqrt(a)
    A = np.zeros((n, 2, 2))
    A[:, 0, 1] = 1.0
    A[:, 1, 0] = -1 / a ** 2
    A[:, 1, 1] = -2 / a
    B = np.zeros((n, 2, 1))
    B[:, 1, 0] = 1.0
    return A, B, np.stack([k / a ** 2, k * math.sqrt(3) / a], -1)


@jax.jit
def _van_loan(A, B, dt):
    n = A.shape[-1]
    Q = B @ jnp.swapaxes(B, -1, -2)
    top = jnp.concatenate([-A, Q], -1)
    bot = jnp.concatenate([jnp.zeros_like(A), jnp.swapaxes(A, -1, -2)], -1)
    F = jax.scipy.linalg.expm(jnp.concatenate([top, bot], -2) * dt[..., None, None])
    Ad = jnp.swapaxes(F[..., n:, n:], -1, -2)
    Qd = Ad @ F[..., :n, n:]
    Qd = 0.5 * (Qd + jnp.swapaxes(Qd, -1, -2))
    return Ad, jnp.linalg.cholesky(Qd)


def _stationary_cov(A, B):
    """Solve A P + P A^T + B B^T = 0 for a batch (n, m, m)."""
    n, m, _ = A.shape
    eye = np.eye(m)
    K = np.einsum("ij,nkl->nikjl", eye, A).reshape(n, m * m, m * m) + \
        np.einsum("nij,kl->nikjl", A, eye).reshape(n, m * m, m * m)
    rhs = -(B @ np.swapaxes(B, -1, -2)).reshape(n, m * m, 1)
    return np.linalg.solve(K, rhs).reshape(n, m, m)


def make_wind_cases(cfg: WindConfig, n: int, dt: float, seed: int = 0, dtype=jnp.float32,
                    mean_speed_m_s=None, mean_dir_rad=None, series=None) -> WindCases:
    """Draw ``n`` wind cases for control period ``dt`` (s). ``mean_speed_m_s`` / ``mean_dir_rad``
    (arrays (n,)) override the draws; ``series = (t (K,), v (K, 3) or (n, K, 3))`` adds a user wind."""
    require(isinstance(n, int) and n > 0, "n", n, "a positive integer")
    require(dt > 0 and math.isfinite(dt), "dt", dt, "> 0 s")
    cfg.validate()
    rng = np.random.default_rng(seed)
    u0 = cfg.mean_speed_kmh / 3.6
    du = cfg.mean_speed_spread_kmh / 3.6
    spd = rng.uniform(u0 - du, u0 + du, n) if mean_speed_m_s is None else np.broadcast_to(
        np.asarray(mean_speed_m_s, float), (n,)).copy()
    if mean_dir_rad is not None:
        dirn = np.broadcast_to(np.asarray(mean_dir_rad, float), (n,)).copy()
    elif cfg.direction_deg == "uniform":
        dirn = rng.uniform(-np.pi, np.pi, n)
    else:
        dirn = np.full(n, math.radians(cast(float, cfg.direction_deg)))   # validated: a number
    require(bool(np.all(np.isfinite(spd)) and np.all(spd >= 0)), "wind.mean_speed_m_s", spd, ">= 0")
    sig, L = cfg.sigmas_lengths()
    V = np.maximum(spd if cfg.airspeed_m_s is None else np.full(n, cfg.airspeed_m_s), cfg.v_floor_m_s)
    mats = {}
    x0 = np.zeros((n, N_DRYDEN))
    for j, ax in enumerate("uvw"):
        A, B, C = _canon_batch(max(sig[j], 1e-12), L[j], V, ax)
        Ad, Ld = _van_loan(jnp.asarray(A), jnp.asarray(B), jnp.full(n, float(dt)))
        Ad, Ld = np.asarray(Ad), np.asarray(Ld)
        m = A.shape[-1]
        sl = slice(0, 1) if ax == "u" else (slice(1, 3) if ax == "v" else slice(3, 5))
        if sig[j] == 0:
            Ld = np.zeros_like(Ld)
        else:
            Lp = np.linalg.cholesky(_stationary_cov(A, B) + 1e-30 * np.eye(m))
            x0[:, sl] = np.einsum("nij,nj->ni", Lp, rng.standard_normal((n, m)))
        if ax == "u":
            # the u state is kept in output units: x_u' = ad x_u + (C ld) n
            mats["ad_u"], mats["ld_u"] = Ad[:, 0, 0], Ld[:, 0, 0] * C[:, 0]
            x0[:, 0] *= C[:, 0]
        else:
            mats[f"ad_{ax}"], mats[f"ld_{ax}"], mats[f"c_{ax}"] = Ad, Ld, C
    if series is None:
        st, sv = np.array([0.0, 1.0]), np.zeros((n, 2, 3))
    else:
        st, sv = np.asarray(series[0], float), np.asarray(series[1], float)
        sv = np.broadcast_to(sv, (n,) + sv.shape[-2:]).copy()
        require(bool(st.ndim == 1 and st.size >= 2 and np.all(np.diff(st) > 0)), "wind.series.t", st,
                "increasing times (K >= 2)")
        require(bool(sv.shape[1:] == (st.size, 3) and np.all(np.isfinite(sv))), "wind.series.v",
                sv.shape, f"(K, 3) or (n, K, 3) finite values, K = {st.size}")
    out = dict(mean_speed=spd, mean_dir=dirn, shear_exp=np.full(n, cfg.shear_exponent),
               shear_href=np.full(n, cfg.shear_ref_height_m), x0=x0,
               gust_amp=np.tile(np.asarray(cfg.gust_amplitude_m_s, float), (n, 1)),
               gust_t0=np.full(n, cfg.gust_start_s), gust_dur=np.full(n, cfg.gust_duration_s),
               series_v=sv, **mats)
    leaves = {k: jnp.asarray(v, dtype) for k, v in out.items()}
    return WindCases(**leaves, series_t=jnp.asarray(np.tile(st, (n, 1)), dtype))


def dryden_step(c: WindCases, x, noise):
    """Advance the Dryden state (5-tuple) one control tick with standard normals ``noise`` (5)."""
    u = c.ad_u * x[0] + c.ld_u * noise[0]
    v = tuple(c.ad_v[i, 0] * x[1] + c.ad_v[i, 1] * x[2] + c.ld_v[i, 0] * noise[1]
              + c.ld_v[i, 1] * noise[2] for i in range(2))
    w = tuple(c.ad_w[i, 0] * x[3] + c.ad_w[i, 1] * x[4] + c.ld_w[i, 0] * noise[3]
              + c.ld_w[i, 1] * noise[4] for i in range(2))
    return (u, v[0], v[1], w[0], w[1])


def turbulence_uvw(c: WindCases, x):
    """Turbulence (u, v, w) m/s in mean-wind axes from the Dryden state."""
    return (x[0], c.c_v[0] * x[1] + c.c_v[1] * x[2], c.c_w[0] * x[3] + c.c_w[1] * x[4])


def _series_at(ts, vs, t):
    """Linear interpolation of the (K, 3) series ``vs`` on increasing ``ts`` at time t, held constant
    outside (as ``jnp.interp``), with one index search for the three axes."""
    K = ts.shape[-1]
    i = jnp.clip(jnp.searchsorted(ts, t, side="right", method="compare_all" if K <= 64 else "scan")
                 - 1, 0, K - 2)
    t0, t1 = ts[i], ts[i + 1]
    w = jnp.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return tuple(vs[i, a] + w * (vs[i + 1, a] - vs[i, a]) for a in range(3))


@dataclass(frozen=True)
class WindFeatures:
    """Which optional terms of :func:`wind_at` a batch of cases has (static and hashable: a term
    that is off is not traced, so it costs nothing per tick; the result is the same, the term
    being exactly zero). ``WindFeatures()``: all on."""

    shear: bool = True     # power-law altitude profile (some shear_exp > 0)
    gust: bool = True      # 1-cosine gust (some gust_amp != 0)
    series: bool = True    # user wind series (some series_v != 0)

    @staticmethod
    def of(c: WindCases) -> "WindFeatures":
        """The terms the cases ``c`` use, read from their values; all on when they are traced
        (inside ``jit``, where the values are unknown)."""
        try:
            shear, gust, series = (np.asarray(a) for a in (c.shear_exp, c.gust_amp, c.series_v))
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            return WindFeatures()
        return WindFeatures(shear=bool(np.any(shear > 0)), gust=bool(np.any(gust != 0)),
                            series=bool(np.any(series != 0)))


def wind_at(c: WindCases, x, t, z, turbulence: bool = True, dir_cs=None,
            features: WindFeatures | None = None):
    """World wind velocity (3-tuple, m/s) for one case at time t (s) and altitude z (m).

    ``dir_cs``: (cos, sin) of ``c.mean_dir`` when the caller has them (the simulator computes them
    once per rollout instead of once per tick). ``features``: the optional terms to evaluate
    (:class:`WindFeatures`, static; None: all); a term left out must be zero for ``c``.
    """
    f = WindFeatures() if features is None else features
    cs, sn = (jnp.cos(c.mean_dir), jnp.sin(c.mean_dir)) if dir_cs is None else dir_cs
    U = c.mean_speed
    if f.shear:
        U = U * jnp.where(c.shear_exp > 0, (jnp.maximum(z, 0.5) / c.shear_href) ** c.shear_exp, 1.0)
    wx, wy, wz = U * cs, U * sn, jnp.zeros_like(U)
    if turbulence:
        tu, tv, tw = turbulence_uvw(c, x)
        wx, wy, wz = wx + tu * cs - tv * sn, wy + tu * sn + tv * cs, wz + tw
    if f.gust:
        tau = jnp.clip((t - c.gust_t0) / c.gust_dur, 0.0, 1.0)
        shape = 0.5 * (1 - jnp.cos(2 * jnp.pi * tau))
        wx, wy, wz = wx + shape * c.gust_amp[0], wy + shape * c.gust_amp[1], wz + shape * c.gust_amp[2]
    if f.series:
        sv = _series_at(c.series_t, c.series_v, t)
        wx, wy, wz = wx + sv[0], wy + sv[1], wz + sv[2]
    return wx, wy, wz
