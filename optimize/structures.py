"""Controller and prefilter structures with an unconstrained reparameterisation.

A :class:`Structure` fixes *which* factors a transfer function has; a flat parameter vector
``theta`` (unconstrained reals) fixes their values. Every factor is monic, so the gain parameter
*is* the high-frequency gain k_hf = lim s^r·C(s) (r the relative degree):

    C(s) = k · ∏(s + z_i) · ∏(s² + 2ζω s + ω²) · [lead/lag] · [notch] / (s^n_int · ∏(s + p_j) · ...)

Layout of ``theta`` (see :meth:`Structure.layout`):
``log k`` (controllers only), then ``log z_i`` (rad/s), ``log p_j``, complex zero pairs
(``log ω``, ``logit ζ``), complex pole pairs, lead/lag elements (``log ω_zero``, ``log ω_pole``),
notches (``log ω``, ``logit ζ_zero``, ``logit ζ_pole``), then the extra high-frequency poles
(``log p``) that make an otherwise improper structure proper. Real roots are ``-exp(·)`` and
damping ratios ``ζ_min + (ζ_max-ζ_min)·sigmoid(·)``, so every candidate has left-half-plane poles
and zeros. Prefilters are DC-gain normalised (F(0) = 1) and have no gain parameter.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear.kernels import polymul as _polymul
from qftjax.linear.tf import TransferFunction

ZETA_MIN, ZETA_MAX = 0.02, 1.0
# the structure keys of a ``[design.tune]`` / prefilter table and the Structure field each sets
STRUCTURE_KEYS = {"integrators": "n_integrators", "real_zeros": "n_real_zeros", "real_poles": "n_real_poles",
                  "complex_zeros": "n_complex_zeros", "complex_poles": "n_complex_poles", "lead_lag": "n_lead_lag",
                  "notch": "n_notch", "proper": "proper"}


@dataclass(frozen=True)
class Structure:
    """Static description of a controller (``kind="controller"``) or prefilter structure.

    ``proper=True`` appends ``max(0, deg num - deg den)`` tuned real poles; ``proper=False``
    allows an improper controller (its polynomial part is realised through the derivative filter).
    """

    n_integrators: int = 1
    n_real_zeros: int = 2
    n_real_poles: int = 0
    n_complex_zeros: int = 0
    n_complex_poles: int = 0
    n_lead_lag: int = 0
    n_notch: int = 0
    proper: bool = False
    kind: str = "controller"

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name.startswith("n_") and not (isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                                                and 0 <= v <= 8):
                raise QFTInputError(f"design.tune.{f.name[2:]}", v, "an integer from 0 to 8")
        if self.kind not in ("controller", "prefilter"):
            raise QFTInputError("structure.kind", self.kind, "'controller' or 'prefilter'")
        if self.kind == "prefilter":
            if self.n_integrators:
                raise QFTInputError("design.tune.prefilter.integrators", self.n_integrators,
                                    "a prefilter has no integrators")
            if self.n_zeros_raw > self.n_poles_raw:
                raise QFTInputError("design.tune.prefilter", f"{self.n_zeros_raw} zeros > {self.n_poles_raw} poles",
                                    "a prefilter must be proper")

    # ------------------------------------------------------------------ sizes
    @property
    def n_zeros_raw(self) -> int:
        return self.n_real_zeros + 2 * self.n_complex_zeros + self.n_lead_lag + 2 * self.n_notch

    @property
    def n_poles_raw(self) -> int:
        return self.n_integrators + self.n_real_poles + 2 * self.n_complex_poles + self.n_lead_lag + 2 * self.n_notch

    @property
    def n_extra_poles(self) -> int:
        return max(0, self.n_zeros_raw - self.n_poles_raw) if self.proper else 0

    @property
    def relative_degree(self) -> int:
        """deg den - deg num (negative for an improper controller)."""
        return self.n_poles_raw + self.n_extra_poles - self.n_zeros_raw

    @property
    def has_gain(self) -> bool:
        return self.kind == "controller"

    def layout(self) -> list[tuple[str, int, int]]:
        """(block name, count, parameters per element) in ``theta`` order."""
        return [("log_gain", int(self.has_gain), 1), ("real_zeros", self.n_real_zeros, 1),
                ("real_poles", self.n_real_poles, 1), ("complex_zeros", self.n_complex_zeros, 2),
                ("complex_poles", self.n_complex_poles, 2), ("lead_lag", self.n_lead_lag, 2),
                ("notch", self.n_notch, 3), ("hf_poles", self.n_extra_poles, 1)]

    def frequency_mask(self) -> np.ndarray:
        """Bool per theta entry: True where the entry is a log-frequency (a root or natural
        frequency, rad/s), False for the log-gain and the damping logits."""
        per = {"log_gain": [False], "real_zeros": [True], "real_poles": [True], "complex_zeros": [True, False],
               "complex_poles": [True, False], "lead_lag": [True, True], "notch": [True, False, False],
               "hf_poles": [True]}
        out = []
        for name, c, _ in self.layout():
            out += per[name] * c
        return np.asarray(out, bool)

    def bounds(self, min_root_rad_s: float | None, clip: float = 12.0, log_gain_range=None,
               log_frequency_range=None) -> tuple[np.ndarray, np.ndarray]:
        """Box (lo, hi) on theta. Defaults: every entry in [-clip, clip]. ``log_gain_range`` and
        ``log_frequency_range`` ((lo, hi), natural log of the gain and of rad/s) replace that box
        for the log-gain and the log-frequency entries (see :func:`search_box`: scaled from the
        problem); log-frequencies are also >= log(min_root_rad_s) when given (roots far below
        the design band only cancel each other). Damping logits stay in [-clip, clip]."""
        lo, hi = np.full(self.n_params, -clip), np.full(self.n_params, clip)
        fm = self.frequency_mask()
        if log_frequency_range is not None:
            lo[fm], hi[fm] = float(log_frequency_range[0]), float(log_frequency_range[1])
        if log_gain_range is not None and self.has_gain:
            lo[0], hi[0] = float(log_gain_range[0]), float(log_gain_range[1])
        if min_root_rad_s is not None:
            lo[fm] = np.maximum(lo[fm], float(np.log(min_root_rad_s)))
            hi[fm] = np.maximum(hi[fm], lo[fm])
        return lo, hi

    @property
    def n_params(self) -> int:
        return sum(c * m for _, c, m in self.layout())

    def split(self, theta) -> dict:
        """Blocks of ``theta`` (last axis) as arrays of shape batch + (count, per)."""
        out, i = {}, 0
        theta = jnp.asarray(theta)
        for name, c, m in self.layout():
            out[name] = theta[..., i:i + c * m].reshape(theta.shape[:-1] + (c, m))
            i += c * m
        return out

    # ------------------------------------------------------------------ factors
    def factors(self, theta):
        """Monic zero and pole factors: (gain, zero polys list, pole polys list), jnp arrays."""
        b = self.split(theta)
        sig = lambda u: ZETA_MIN + (ZETA_MAX - ZETA_MIN) * jax.nn.sigmoid(u)
        one = jnp.ones(jnp.shape(theta)[:-1])
        zs, ps = [], []
        for i in range(self.n_real_zeros):
            zs.append(jnp.stack([one, jnp.exp(b["real_zeros"][..., i, 0])], -1))
        for i in range(self.n_real_poles):
            ps.append(jnp.stack([one, jnp.exp(b["real_poles"][..., i, 0])], -1))
        for name, lst in (("complex_zeros", zs), ("complex_poles", ps)):
            for i in range(b[name].shape[-2]):
                w, z = jnp.exp(b[name][..., i, 0]), sig(b[name][..., i, 1])
                lst.append(jnp.stack([one, 2 * z * w, w * w], -1))
        for i in range(self.n_lead_lag):
            zs.append(jnp.stack([one, jnp.exp(b["lead_lag"][..., i, 0])], -1))
            ps.append(jnp.stack([one, jnp.exp(b["lead_lag"][..., i, 1])], -1))
        for i in range(self.n_notch):
            w = jnp.exp(b["notch"][..., i, 0])
            zs.append(jnp.stack([one, 2 * sig(b["notch"][..., i, 1]) * w, w * w], -1))
            ps.append(jnp.stack([one, 2 * sig(b["notch"][..., i, 2]) * w, w * w], -1))
        for i in range(self.n_extra_poles):
            ps.append(jnp.stack([one, jnp.exp(b["hf_poles"][..., i, 0])], -1))
        if self.has_gain:
            gain = jnp.exp(b["log_gain"][..., 0, 0])
        else:  # DC-gain normalised prefilter
            gain = one
            for p in ps:
                gain = gain * p[..., -1]
            for z in zs:
                gain = gain / z[..., -1]
        return gain, zs, ps

    def hf_gain(self, theta):
        """k_hf (the gain of the monic factorisation)."""
        return self.factors(theta)[0]

    def freqresp(self, theta, w_rad_s):
        """C(jω) evaluated factor by factor; theta batch + (n,), w (F,) -> batch + (F,)."""
        s = 1j * jnp.asarray(w_rad_s, dtype=float)
        gain, zs, ps = self.factors(theta)
        out = gain[..., None] * jnp.ones_like(s)
        ev = lambda p: sum(p[..., k, None] * s ** (p.shape[-1] - 1 - k) for k in range(p.shape[-1]))
        for z in zs:
            out = out * ev(z)
        for p in ps:
            out = out / ev(p)
        if self.n_integrators:
            out = out / s ** self.n_integrators
        return out

    def coefficients(self, theta):
        """(num, den) in descending powers (jnp, differentiable)."""
        gain, zs, ps = self.factors(theta)
        num = gain[..., None]
        for z in zs:
            num = _polymul(num, z, jnp)
        den = jnp.ones(jnp.shape(theta)[:-1] + (1,))
        for p in ps:
            den = _polymul(den, p, jnp)
        if self.n_integrators:
            den = jnp.concatenate([den, jnp.zeros(den.shape[:-1] + (self.n_integrators,))], -1)
        return num, den

    def to_tf(self, theta) -> TransferFunction:
        num, den = self.coefficients(theta)
        return TransferFunction(num, den)

    # ------------------------------------------------------------------ inverse map
    def from_roots(self, gain, real_zeros=(), real_poles=(), complex_zeros=(), complex_poles=(),
                   lead_lag=(), notch=(), hf_poles=()) -> np.ndarray:
        """theta from physical values: roots as positive frequencies (rad/s), complex pairs as
        (ω, ζ), lead/lag as (ω_zero, ω_pole), notch as (ω, ζ_zero, ζ_pole)."""
        def logit(z):
            u = (np.clip(z, ZETA_MIN + 1e-9, ZETA_MAX - 1e-9) - ZETA_MIN) / (ZETA_MAX - ZETA_MIN)
            return np.log(u / (1 - u))
        parts = []
        if self.has_gain:
            if not gain > 0:
                raise QFTInputError("controller.gain", gain, "the high-frequency gain must be > 0")
            parts.append([np.log(gain)])
        groups = {"real_zeros": (real_zeros, self.n_real_zeros), "real_poles": (real_poles, self.n_real_poles),
                  "complex_zeros": (complex_zeros, self.n_complex_zeros),
                  "complex_poles": (complex_poles, self.n_complex_poles),
                  "lead_lag": (lead_lag, self.n_lead_lag), "notch": (notch, self.n_notch),
                  "hf_poles": (hf_poles, self.n_extra_poles)}
        for name, (vals, n) in groups.items():
            vals = [np.atleast_1d(np.asarray(v, float)) for v in vals]
            if len(vals) != n:
                raise QFTInputError(f"structure.{name}", len(vals), f"this structure has {n}")
            for v in vals:
                if np.any(v[:1] <= 0) or (name != "notch" and name not in ("complex_zeros", "complex_poles")
                                          and np.any(v <= 0)):
                    raise QFTInputError(f"structure.{name}", v.tolist(),
                                        "frequencies must be > 0 (left-half-plane roots)")
                if name in ("complex_zeros", "complex_poles"):
                    parts.append([np.log(v[0]), logit(v[1])])
                elif name == "notch":
                    parts.append([np.log(v[0]), logit(v[1]), logit(v[2])])
                else:
                    parts.append(list(np.log(v)))
        return np.concatenate([np.asarray(p, float) for p in parts]) if parts else np.zeros(0)

    def from_coefficients(self, num, den, tol: float = 1e-6) -> np.ndarray:
        """theta reproducing num/den (only structures of real/complex zeros and poles, no
        lead/lag or notch blocks). Raises QFTInputError if the TF does not fit the structure."""
        if self.n_lead_lag or self.n_notch:
            raise QFTInputError("structure", "lead_lag/notch", "from_coefficients supports real and complex roots only")
        num, den = np.trim_zeros(np.asarray(num, float), "f"), np.trim_zeros(np.asarray(den, float), "f")
        k = num[0] / den[0]
        if self.kind == "prefilter":
            k = 1.0
        zr, pr = np.roots(num), np.roots(den)
        n_int = int(np.sum(np.abs(pr) < 1e-9))
        pr = pr[np.abs(pr) >= 1e-9]

        def classify(r, n_real, n_cplx, field):
            real = np.sort(-r[np.abs(r.imag) <= tol * np.maximum(1, np.abs(r))].real)
            cplx = r[r.imag > tol * np.maximum(1, np.abs(r))]
            if np.any(r.real >= 0):
                raise QFTInputError(field, r.tolist(), "roots must lie in the open left half plane")
            if len(real) != n_real or len(cplx) != n_cplx:
                raise QFTInputError(field, f"{len(real)} real, {len(cplx)} complex pairs",
                                    f"the structure has {n_real} real and {n_cplx} complex")
            return list(real), [(abs(c), -c.real / abs(c)) for c in cplx]
        rz, cz = classify(zr, self.n_real_zeros, self.n_complex_zeros, "controller.num")
        n_rp = self.n_real_poles + self.n_extra_poles
        if n_int != self.n_integrators:
            raise QFTInputError("controller.den", f"{n_int} integrators", f"the structure has {self.n_integrators}")
        rp, cp = classify(pr, n_rp, self.n_complex_poles, "controller.den")
        return self.from_roots(k, rz, rp[:self.n_real_poles], cz, cp, hf_poles=rp[self.n_real_poles:])

    def describe(self, theta) -> dict:
        """Physical values of a single theta (JSON-friendly)."""
        theta = np.asarray(theta, float)
        b = {k: np.asarray(v) for k, v in self.split(theta).items()}
        sig = lambda u: float(ZETA_MIN + (ZETA_MAX - ZETA_MIN) / (1 + np.exp(-u)))
        num, den = (np.asarray(c).tolist() for c in self.coefficients(theta))
        return {"structure": self.to_dict(), "hf_gain": float(np.asarray(self.hf_gain(theta))),
                "real_zeros_rad_s": np.exp(b["real_zeros"][:, 0]).tolist(),
                "real_poles_rad_s": np.exp(b["real_poles"][:, 0]).tolist() + np.exp(b["hf_poles"][:, 0]).tolist(),
                "complex_zeros": [{"wn_rad_s": float(np.exp(r[0])), "zeta": sig(r[1])} for r in b["complex_zeros"]],
                "complex_poles": [{"wn_rad_s": float(np.exp(r[0])), "zeta": sig(r[1])} for r in b["complex_poles"]],
                "lead_lag": [{"zero_rad_s": float(np.exp(r[0])), "pole_rad_s": float(np.exp(r[1]))}
                             for r in b["lead_lag"]],
                "notch": [{"wn_rad_s": float(np.exp(r[0])), "zeta_zero": sig(r[1]), "zeta_pole": sig(r[2])}
                          for r in b["notch"]],
                "num": num, "den": den}

    # ------------------------------------------------------------------ config
    def to_dict(self) -> dict:
        return {k: getattr(self, v) for k, v in STRUCTURE_KEYS.items()
                if not (self.kind == "prefilter" and k == "integrators")}

    @classmethod
    def from_dict(cls, d: dict, field: str = "design.tune", kind: str = "controller") -> "Structure":
        if not isinstance(d, dict):
            raise QFTInputError(field, d, "a table of structure counts")
        unknown = set(d) - set(STRUCTURE_KEYS)
        if unknown:
            raise QFTInputError(f"{field}.{sorted(unknown)[0]}", d[sorted(unknown)[0]],
                                f"allowed keys: {sorted(STRUCTURE_KEYS)}")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if k == "proper":
                if not isinstance(v, bool):
                    raise QFTInputError(f"{field}.proper", v, "true or false")
                kw["proper"] = v
            else:
                if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 8:
                    raise QFTInputError(f"{field}.{k}", v, "an integer from 0 to 8")
                kw[STRUCTURE_KEYS[k]] = v
        if kind == "prefilter":
            kw.setdefault("n_integrators", 0)
            kw.setdefault("n_real_zeros", 0)
            kw.setdefault("n_real_poles", 1)
            kw["proper"] = True
        return cls(kind=kind, **kw)


def search_box(structure: Structure, plant_nominal, design_omegas, decades: float = 6.0,
               max_root_multiple: float | None = None) -> dict:
    """The tuner's search box scaled from the problem (natural-log ranges for
    :meth:`Structure.bounds`): log-frequencies span the design band widened by ``decades`` either
    side, capped above at ``max_root_multiple`` × the highest design frequency when given (the
    root cap that makes k_hf a well-posed objective: a zero far above the band lowers
    k_hf = lim s^r·C(s) without changing the loop where the bounds are); the log-gain is centred
    on the gain that gives |C(jω)·P0(jω)| = 1 for the monic structure with its roots at ω (the
    geometric mean over the design frequencies) and spans ± ``decades`` around it. A plant 1e-3
    times as large moves the gain box up 3 decades."""
    w = np.asarray(design_omegas, float)
    d = float(decades) * np.log(10.0)
    f_hi = float(np.log(w.max())) + d
    if max_root_multiple is not None:
        f_hi = min(f_hi, float(np.log(w.max() * float(max_root_multiple))))
    f_rng = (float(np.log(w.min())) - d, f_hi)
    num, den = (np.asarray(a, float) for a in (plant_nominal.num, plant_nominal.den))
    s = 1j * w
    p0 = np.abs(np.polyval(num, s) / np.polyval(den, s))
    # monic factors at their own frequency: |jω + ω| = √2 ω per zero, per pole; integrators 1/ω
    r = structure.relative_degree
    c_unit = (np.sqrt(2.0) * w) ** (-r) * np.sqrt(2.0) ** structure.n_integrators
    g0 = float(np.mean(-np.log(np.maximum(p0 * c_unit, 1e-300))))
    return {"log_gain_range": (g0 - d, g0 + d), "log_frequency_range": f_rng}


_JITTED: dict = {}


def jitted(structure: Structure, name: str):
    """``jax.jit`` of ``structure.<name>`` (``freqresp``, ``coefficients``, ``hf_gain``), cached
    per structure: concrete evaluations compile once per shape instead of op by op."""
    key = (structure, name)
    if key not in _JITTED:
        _JITTED[key] = jax.jit(getattr(structure, name))
    return _JITTED[key]


PAPER_CONTROLLER = Structure(1, 2, 0)                     # K(s+z1)(s+z2)/s, improper (paper form)
DEFAULT_PREFILTER = Structure(0, 0, 1, kind="prefilter")  # a/(s+a)
