"""The tuned parameters θ of the joint problem and their maps to controllers and config values.

θ is a pytree (nested dicts of float arrays, all unconstrained reals):

* ``fuzzy.<axis>`` (x, y, z): ``err_bp``, ``rate_bp``, ``out_bp`` (5,) free breakpoints
  (:func:`qftjax.fuzzy.breakpoints_from_free`: p0 + cumsum(softplus), so always strictly
  increasing), ``log_err_gain`` = −log(error universe, m), ``log_rate_gain`` = −log(rate universe,
  m/s), ``log_out_gain`` = log(half output range, internal units). Output offsets (0 rad, hover
  thrust) and the rule tables (the paper's) are fixed.
* ``qft.controller`` (3,): log K, log z1, log z2 of IC(s) = K(s+z1)(s+z2)/s
  (``optimize.structures.PAPER_CONTROLLER``); ``qft.prefilter``: the prefilter structure's θ
  (DC gain 1, log roots).
* ``integral.log_ki`` (3,) (only with ``[tuning] position_integral = true``): log of the x/y/z
  integral gains (rad/(m·s), rad/(m·s), N/(m·s)). The clamps ``i_limit`` are fixed at the
  config's ``integral_limit`` (x/y default [RECON]: 2 × the worst mean wind's lean,
  ``sims.controllers.fuzzy_config.wind_integral_limit_deg``) unless ``[tuning]
  tune_integral_limit = true``: then ``integral.log_i_limit`` (3,) = log of the clamps (rad, rad,
  N) is tuned too, starting from those values.
* ``feedforward.u`` (3,) (only with ``[tuning] acceleration_feedforward = true``): the x/y/z
  reference-acceleration feedforward gains ff = 2·sigmoid(u) ∈ (0, 2) (1 = exact lean/thrust for
  the reference acceleration, u = 0) [RECON structure, not the paper's].
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from optimize.structures import PAPER_CONTROLLER, Structure
from qftjax.fuzzy import breakpoints_from_free, from_free, to_free
from qftjax.linear.tf import TransferFunction
from sims.controllers.fuzzy_position import FuzzyAxisConfig, FuzzyPositionController
from sims.controllers.qft_attitude import QFTAttitudeController
from sims.rollout import ControllerStack

AXES = ("x", "y", "z")
FUZZY_KEYS = ("err_bp", "rate_bp", "out_bp", "log_err_gain", "log_rate_gain", "log_out_gain")
# integral gains when the option is switched on from a config without them (output units per m·s:
# deg/(m·s) for x/y, fraction of m·g per (m·s) for z) [RECON]
DEFAULT_INTEGRAL_GAIN = {"x": 1.0, "y": 1.0, "z": 0.02}
# feedforward gain when the option is switched on from a config without one [RECON]
DEFAULT_FEEDFORWARD = 1.0
FF_MAX = 2.0       # ff = FF_MAX·sigmoid(u): the config's allowed range (0, 2]


def ff_of(u):
    """Feedforward gains of their free parameters (see module doc)."""
    return FF_MAX * jax.nn.sigmoid(u)


def ff_free(ff):
    """Inverse of :func:`ff_of` (gains clipped into the open interval)."""
    r = np.clip(np.asarray(ff, float) / FF_MAX, 1e-6, 1 - 1e-6)
    return np.log(r / (1.0 - r))


@dataclass(frozen=True)
class JointTemplate:
    """What θ does not carry: the untuned controllers (static structure, fixed leaves), the QFT
    structures and the mass used for the thrust universe."""

    position: FuzzyPositionController
    attitude: QFTAttitudeController
    controller_structure: Structure
    prefilter_structure: Structure
    mass_kg: float
    integral: bool
    feedforward: bool = False
    tune_i_limit: bool = False      # the integral clamps are in θ (integral.log_i_limit)

    def stack(self, theta) -> ControllerStack:
        """The flown qft_fuzzy stack of θ (differentiable in θ)."""
        return ControllerStack(self.position_controller(theta), self.attitude_controller(theta))

    def position_controller(self, theta) -> FuzzyPositionController:
        f = theta["fuzzy"]
        # keyword arguments of replace() for the fields x, y, z (each a FuzzyController)
        axes: dict[str, Any] = {a: from_free({**f[a], "out_offset": getattr(self.position, a).out_offset},
                                             getattr(self.position, a)) for a in AXES}
        pos = replace(self.position, **axes)
        if self.integral:
            pos = replace(pos, ki=jnp.exp(theta["integral"]["log_ki"]))
            if self.tune_i_limit:
                pos = replace(pos, i_limit=jnp.exp(theta["integral"]["log_i_limit"]))
        if self.feedforward:
            pos = replace(pos, ff=ff_of(theta["feedforward"]["u"]))
        return pos

    def attitude_controller(self, theta) -> QFTAttitudeController:
        kp, ki, kd = pid_gains(self.controller_structure, theta["qft"]["controller"])
        num, den = prefilter_coefficients(self.prefilter_structure, theta["qft"]["prefilter"],
                                          self.attitude.pf_den.shape[0])
        return replace(self.attitude, kp=kp, ki=ki, kd=kd, pf_num=num, pf_den=den)

    def qft_theta(self, theta):
        """[controller θ, prefilter θ] as one vector (the QFT constraint function's input)."""
        return jnp.concatenate([theta["qft"]["controller"], theta["qft"]["prefilter"]])


def pid_gains(structure: Structure, th):
    """(Kp, Ki, Kd) of K(s+z1)(s+z2)/s = Kd s + Kp + Ki/s from the structure's θ."""
    num, den = structure.coefficients(th)
    a = num / den[0]
    return a[1], a[2], a[0]


def prefilter_coefficients(structure: Structure, th, n_den: int):
    """(num, den) of the prefilter, monic den padded (leading zeros) to ``n_den`` coefficients."""
    num, den = structure.coefficients(th)
    num, den = num / den[0], den / den[0]
    pad = lambda c: jnp.concatenate([jnp.zeros(n_den - c.shape[0], c.dtype), c])  # noqa: E731
    return pad(num), pad(den)


def prefilter_structure_for(tf, tol: float = 1e-6) -> Structure:
    """The prefilter structure of a (num, den) prefilter: its real roots and complex pairs, as
    many zeros and poles (the classification of ``Structure.from_coefficients``)."""
    def count(c):
        r = np.roots(np.trim_zeros(np.asarray(c, float), "f"))
        cplx = int(np.sum(r.imag > tol * np.maximum(1.0, np.abs(r))))
        return r.size - 2 * cplx, cplx
    (nz, cz), (npl, cp) = count(tf.num), count(tf.den)
    return Structure(0, nz, npl, n_complex_zeros=cz, n_complex_poles=cp, kind="prefilter", proper=True)


def initial_theta(position: FuzzyPositionController, controller: TransferFunction,
                  prefilter: TransferFunction, integral: bool, integral_gains=None,
                  feedforward_gains=None, integral_limits=None):
    """θ of given controllers (the starting point) and the prefilter structure used;
    ``integral_limits`` (3,) (internal units) puts the integral clamps into θ."""
    pf = prefilter_structure_for(prefilter)
    th = {"fuzzy": {a: {k: v for k, v in to_free(getattr(position, a)).items() if k in FUZZY_KEYS}
                    for a in AXES},
          "qft": {"controller": jnp.asarray(PAPER_CONTROLLER.from_coefficients(
                      np.asarray(controller.num, float), np.asarray(controller.den, float))),
                  "prefilter": jnp.asarray(pf.from_coefficients(np.asarray(prefilter.num, float),
                                                                np.asarray(prefilter.den, float)))}}
    if integral:
        integ = {"log_ki": jnp.log(jnp.asarray(integral_gains, jnp.float64))}
        if integral_limits is not None:
            integ["log_i_limit"] = jnp.log(jnp.asarray(integral_limits, jnp.float64))
        th["integral"] = integ
    if feedforward_gains is not None:
        th["feedforward"] = {"u": jnp.asarray(ff_free(feedforward_gains), jnp.float64)}
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), th), pf


def fuzzy_axis_values(theta, template: JointTemplate, axis: str, base: FuzzyAxisConfig | None) -> dict:
    """``[fuzzy.<axis>]`` values of θ (config units: m, m/s, deg or fraction of m·g)."""
    f = jax.tree_util.tree_map(np.asarray, theta["fuzzy"][axis])
    scale = FuzzyAxisConfig.output_scale(axis, template.mass_kg)
    off = float(getattr(template.position, axis).out_offset)
    g = float(np.exp(f["log_out_gain"]))
    out_key = "output_range_hover" if axis == "z" else "output_range_deg"
    vals = {"error_range_m": float(np.exp(-f["log_err_gain"])),
            "rate_range_m_s": float(np.exp(-f["log_rate_gain"])),
            out_key: [(off - g) / scale, (off + g) / scale],
            "error_breakpoints": np.asarray(breakpoints_from_free(f["err_bp"])).tolist(),
            "rate_breakpoints": np.asarray(breakpoints_from_free(f["rate_bp"])).tolist(),
            "output_breakpoints": np.asarray(breakpoints_from_free(f["out_bp"])).tolist()}
    if template.integral:
        i = AXES.index(axis)
        ki = float(np.exp(np.asarray(theta["integral"]["log_ki"])[i]))
        lim = float(np.exp(np.asarray(theta["integral"]["log_i_limit"])[i])) if template.tune_i_limit \
            else float(np.asarray(template.position.i_limit)[i])
        vals["integral_gain"] = ki / scale
        vals["integral_limit"] = lim / scale
    if template.feedforward:
        vals["acceleration_feedforward"] = float(np.asarray(ff_of(theta["feedforward"]["u"]))[AXES.index(axis)])
    return vals


def design_values(theta, template: JointTemplate) -> tuple[TransferFunction, TransferFunction]:
    """(controller, prefilter) transfer functions of θ (numpy coefficients)."""
    thC = np.asarray(theta["qft"]["controller"], float)
    thF = np.asarray(theta["qft"]["prefilter"], float)
    cn, cd = (np.asarray(c, float) for c in template.controller_structure.coefficients(thC))
    fn, fd = (np.asarray(c, float) for c in template.prefilter_structure.coefficients(thF))
    return TransferFunction(cn, cd), TransferFunction(fn / fd[0], fd / fd[0])


def describe(theta, template: JointTemplate) -> dict:
    """JSON-friendly physical values of θ."""
    C, F = design_values(theta, template)
    th = np.asarray(theta["qft"]["controller"], float)
    out = {"qft": {"controller": {"num": C.num.tolist(), "den": C.den.tolist(),
                                  "K": math.exp(th[0]), "zeros_rad_s": np.exp(th[1:]).tolist()},
                   "prefilter": {"num": F.num.tolist(), "den": F.den.tolist()}},
           "fuzzy": {a: fuzzy_axis_values(theta, template, a, None) for a in AXES}}
    return out


def flat(theta) -> np.ndarray:
    """θ as one float64 vector (leaf order of the pytree)."""
    return np.concatenate([np.ravel(np.asarray(a, np.float64))
                           for a in jax.tree_util.tree_leaves(theta)])


def unflat(vec, like):
    """Inverse of :func:`flat`."""
    leaves, tree = jax.tree_util.tree_flatten(like)
    out, i = [], 0
    for a in leaves:
        n = int(np.size(a))
        out.append(jnp.asarray(np.reshape(vec[i:i + n], np.shape(a)), jnp.float64))
        i += n
    return jax.tree_util.tree_unflatten(tree, out)
