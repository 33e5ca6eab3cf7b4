"""The ``[vehicle]`` section and the vehicle parameters' names, [RECON] defaults and physical
checks, without JAX: :class:`VehicleConfig` parses and validates the section in NumPy, so a
config is checked without JAX. The JAX pytree of the parameters (``VehicleParams``) and
``make_params`` are :mod:`sims.vehicle.params` (which re-exports these names).

Defaults are the reconstruction [RECON] of sims/configs/reconstruction.md (a PX4-SITL-"iris"-like
1.5 kg "+" quadrotor), *not* numbers from the paper.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from qftjax.errors import QFTInputError, require

if TYPE_CHECKING:
    from sims.vehicle.params import VehicleParams

GRAVITY = 9.80665  # m/s^2

# Leaves of VehicleParams, in order, with the physical constraint each must satisfy.
PARAM_NAMES = ("mass", "ixx", "iyy", "izz", "arm", "b", "d", "tau_m", "drag_lin_xy",
               "drag_lin_z", "drag_quad_xy", "drag_quad_z", "rotor_inertia",
               "omega_min", "omega_max")
POSITIVE_PARAMS = frozenset({"mass", "ixx", "iyy", "izz", "arm", "b", "d", "tau_m", "omega_max"})

# [RECON] nominal values and uncertainty ranges (sims/configs/reconstruction.md, [vehicle]);
# range None = fixed.
RECON_VEHICLE = {
    "mass": (1.5, (1.4, 1.6)),            # kg
    "ixx": (0.029, (0.023, 0.035)),       # kg m^2
    "iyy": (0.029, (0.023, 0.035)),       # kg m^2 (Ixx = Iyy is imposed by tie_roll_pitch)
    "izz": (0.055, None),                 # kg m^2
    "arm": (0.25, None),                  # m
    "b": (1.4e-5, (1.19e-5, 1.61e-5)),    # N s^2 (f = b Omega^2), +-15 %
    "d": (2.35e-7, (1.9975e-7, 2.7025e-7)),  # N m s^2 (Q = d Omega^2), +-15 %
    "tau_m": (0.03, (0.02, 0.04)),        # s
    "drag_lin_xy": (0.10, None),          # N s/m, body x/y
    "drag_lin_z": (0.10, None),           # N s/m, body z
    "drag_quad_xy": (0.03, None),         # N s^2/m^2
    "drag_quad_z": (0.05, None),          # N s^2/m^2
    "rotor_inertia": (0.0, None),         # kg m^2 (rotor gyroscopic term; 0 = ideal model)
    "omega_min": (50.0, None),            # rad/s
    "omega_max": (838.0, None),           # rad/s (PX4 iris max_rot_velocity)
}


def rotor_geometry(frame: str):
    """(x_i, y_i) rotor positions per unit arm, and spin signs (+1 = CCW from above)."""
    if frame == "+":
        xy = np.array([[1.0, 0.0], [0.0, -1.0], [-1.0, 0.0], [0.0, 1.0]])
    elif frame == "x":
        c = 1.0 / math.sqrt(2.0)
        xy = np.array([[c, -c], [-c, -c], [-c, c], [c, c]])
    else:
        raise QFTInputError("vehicle.frame", frame, 'use "+" or "x"')
    spin = np.array([1.0, -1.0, 1.0, -1.0])
    return xy, spin


def validate_values(values: dict, frame: str) -> None:
    """Raise QFTInputError on non-physical or non-finite values: ``values`` maps every name of
    PARAM_NAMES to a scalar or a 1-D batch (host-side, concrete arrays)."""
    rotor_geometry(frame)
    for name in PARAM_NAMES:
        v = np.asarray(values[name], dtype=float)
        require(v.ndim <= 1, f"vehicle.{name}", v.shape, "a scalar or a 1-D batch")
        require(bool(np.all(np.isfinite(v))), f"vehicle.{name}", v, "finite numbers (no NaN/inf)")
        if name in POSITIVE_PARAMS:
            require(bool(np.all(v > 0)), f"vehicle.{name}", v, "values > 0")
        else:
            require(bool(np.all(v >= 0)), f"vehicle.{name}", v, "values >= 0")
    require(bool(np.all(np.asarray(values["omega_max"]) > np.asarray(values["omega_min"]))), "vehicle.omega_max",
            values["omega_max"], "omega_max > omega_min")
    hov = np.sqrt(np.asarray(values["mass"]) * GRAVITY / (4 * np.asarray(values["b"])))
    require(bool(np.all(hov < np.asarray(values["omega_max"]))), "vehicle.omega_max", values["omega_max"],
            f"above the hover rotor speed (max needed {float(np.max(hov)):.1f} rad/s)")
    sizes = {np.shape(values[n]) for n in PARAM_NAMES} - {()}
    require(len(sizes) <= 1, "vehicle", sizes, "all batched leaves with the same length")


def param_arrays(values: dict | None = None, validate: bool = True, frame: str = "+") -> dict:
    """The host arrays of every parameter from a (possibly partial) dict of scalars or arrays
    (missing names: the [RECON] nominal; scalars broadcast against batched entries), checked by
    :func:`validate_values` when ``validate``; unknown keys raise QFTInputError."""
    values = dict(values or {})
    for k in values:
        require(k in PARAM_NAMES, f"vehicle.{k}", values[k], f"one of {PARAM_NAMES}")
    arrs = {n: np.asarray(values.get(n, RECON_VEHICLE[n][0]), dtype=float) for n in PARAM_NAMES}
    sizes = {a.shape for a in arrs.values()} - {()}
    require(len(sizes) <= 1, "vehicle", sizes, "all batched entries with the same length")
    if sizes:
        shape = sizes.pop()
        arrs = {n: np.broadcast_to(a, shape).copy() for n, a in arrs.items()}
    if validate:
        validate_values(arrs, frame)
    return arrs


@dataclass(frozen=True)
class VehicleConfig:
    """[vehicle] config section: nominal + range per parameter, frame, tie of Ixx to Iyy.

    ``box`` maps each parameter name to (nominal, (lo, hi) or None). Parse with ``from_dict``:
    a bare number = fixed, ``{nominal = x, range = [lo, hi]}`` = uncertain.
    """

    box: dict = field(default_factory=lambda: dict(RECON_VEHICLE))
    frame: str = "+"
    tie_roll_pitch: bool = True   # Ixx sampled = Iyy sampled (roll and pitch share one design)

    @classmethod
    def from_dict(cls, d: dict | None) -> "VehicleConfig":
        """Parse ``[vehicle]``: every key checked (type, unit range, nominal inside its range)."""
        from qftjax.config.schema import boolean, check_keys, number
        d = dict(check_keys({} if d is None else d, PARAM_NAMES + ("frame", "tie_roll_pitch"), "vehicle"))
        frame = d.pop("frame", "+")
        require(isinstance(frame, str), "vehicle.frame", frame, 'use "+" or "x"')
        rotor_geometry(frame)
        tie = boolean(d.pop("tie_roll_pitch", True), "vehicle.tie_roll_pitch")
        box = dict(RECON_VEHICLE)
        for k, v in d.items():
            lo = 0.0
            strict = k in POSITIVE_PARAMS
            if isinstance(v, dict):
                check_keys(v, ("nominal", "range"), f"vehicle.{k}")
                nom = number(v.get("nominal", RECON_VEHICLE[k][0]), f"vehicle.{k}.nominal", lo=lo,
                             lo_open=strict)
                rng = v.get("range")
                if rng is not None:
                    require(isinstance(rng, list) and len(rng) == 2, f"vehicle.{k}.range", rng,
                            "[lo, hi] (two numbers)")
                    a = number(rng[0], f"vehicle.{k}.range[0]", lo=lo, lo_open=strict)
                    b = number(rng[1], f"vehicle.{k}.range[1]", lo=lo, lo_open=strict)
                    require(a <= nom <= b, f"vehicle.{k}.range", rng,
                            f"[lo, hi] with lo <= nominal ({nom:g}) <= hi")
                    rng = (a, b)
                box[k] = (nom, rng)
            else:
                require(isinstance(v, (int, float)) and not isinstance(v, bool), f"vehicle.{k}",
                        v, "a number or {nominal, range}")
                box[k] = (number(v, f"vehicle.{k}", lo=lo, lo_open=strict), None)
        cfg = cls(box=box, frame=frame, tie_roll_pitch=tie)
        param_arrays(cfg.nominal_dict(), frame=frame)        # the nominal vehicle is physical
        for k, (_nom, rng) in box.items():
            if rng is not None:
                param_arrays({k: np.array(rng)}, frame=frame)  # range ends must be physical too
        return cfg

    def nominal_dict(self) -> dict:
        return {k: v[0] for k, v in self.box.items()}

    def nominal_params(self, dtype=None, validate: bool = True) -> VehicleParams:
        """The nominal vehicle as ``VehicleParams`` (JAX arrays; ``dtype`` None: float64)."""
        import jax.numpy as jnp

        from sims.vehicle.params import make_params
        return make_params(self.nominal_dict(), frame=self.frame, dtype=jnp.float64 if dtype is None else dtype,
                           validate=validate)

    def parameter_box_dict(self) -> dict:
        """Dict for ``qftjax.uncertainty.ParameterBox.from_dict`` (uncertain entries only + fixed)."""
        out = {}
        for k, (nom, rng) in self.box.items():
            if self.tie_roll_pitch and k == "ixx":
                continue
            out[k] = {"nominal": nom, "range": list(rng)} if rng is not None else nom
        return out

    def sample(self, n: int, seed: int = 0, method: str = "uniform") -> dict:
        """Sample the box: uses qftjax.uncertainty.ParameterBox when present, else uniform."""
        try:
            from qftjax.uncertainty import ParameterBox
            s = ParameterBox.from_dict(self.parameter_box_dict()).sample(n, method=method, seed=seed)
            s = {k: np.asarray(v) for k, v in s.items()}
        except ImportError:
            require(method == "uniform", "method", method, "uniform (ParameterBox not available)")
            rng = np.random.default_rng(seed)
            s = {}
            for k, (nom, r) in self.box.items():
                if self.tie_roll_pitch and k == "ixx":
                    continue
                s[k] = rng.uniform(r[0], r[1], n) if r is not None else np.full(n, nom)
        if self.tie_roll_pitch:
            s["ixx"] = np.asarray(s["iyy"]).copy()
        return s

    def sample_params(self, n: int, seed: int = 0, method: str = "uniform", dtype=None) -> VehicleParams:
        """``n`` sampled vehicles as ``VehicleParams`` (``dtype`` None: float32)."""
        import jax.numpy as jnp

        from sims.vehicle.params import make_params
        return make_params(self.sample(n, seed, method), frame=self.frame,
                           dtype=jnp.float32 if dtype is None else dtype)


__all__ = ["GRAVITY", "PARAM_NAMES", "POSITIVE_PARAMS", "RECON_VEHICLE", "VehicleConfig", "param_arrays",
           "rotor_geometry", "validate_values"]
