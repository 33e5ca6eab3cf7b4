"""ArduCopter's parameters and the ``[arducopter]`` section as plain values, without JAX.

:class:`ArduCopterParams` has one field per ArduPilot parameter the :mod:`sims.controllers.arducopter`
controllers read, named exactly as ArduPilot spells it and in ArduPilot units (cdeg, cm, cm/s,
cm/s², normalised motor units; conversions to SI happen in the controllers' ``step``); the presets
hold Python floats. ``replace`` updates fields by name; ``from_param_file`` / ``to_param_file``
read and write ArduPilot's ``.param`` text (``NAME,VALUE`` or ``NAME VALUE`` per line, ``#``
comments). :class:`ArduCopterConfig` is the validated ``[arducopter]`` section.
:mod:`sims.controllers.ardu_params` registers :class:`ArduCopterParams` as a JAX pytree (every field
a leaf) and builds the 0-d arrays the controllers fly with (``make_params``); it re-exports these
names.
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, fields
from dataclasses import replace as _dc_replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from qftjax.errors import QFTInputError

if TYPE_CHECKING:
    import jax

    Value = float | jax.Array    # a Python float (presets) or a 0-d array (make_params), or a tracer


@dataclass(frozen=True)
class ArduCopterParams:
    """ArduCopter 4.x parameters (ArduPilot names and units); defaults: the library defaults
    (sims/configs/reconstruction.md, "[arducopter]")."""

    # --- attitude controller (AC_AttitudeControl)
    ATC_INPUT_TC: Value = 0.15           # s, attitude input shaping time constant; default 0.15
    ATC_RATE_FF_ENAB: Value = 1.0        # 0/1, rate feed-forward (input shaping) enabled; default 1
    ATC_ANG_RLL_P: Value = 4.5           # 1/s, roll angle P (rad/s per rad); default 4.5
    ATC_ANG_PIT_P: Value = 4.5           # 1/s, pitch angle P (rad/s per rad); default 4.5
    ATC_ANG_YAW_P: Value = 4.5           # 1/s, yaw angle P (rad/s per rad); default 4.5
    ATC_ACCEL_R_MAX: Value = 110000.0    # cdeg/s², roll acceleration max (0 = off); default 110000
    ATC_ACCEL_P_MAX: Value = 110000.0    # cdeg/s², pitch acceleration max (0 = off); default 110000
    ATC_ACCEL_Y_MAX: Value = 27000.0     # cdeg/s², yaw acceleration max (0 = off); default 27000
    ATC_ANG_LIM_TC: Value = 1.0          # s, althold lean-angle limit filter time constant; default 1
    # --- roll rate PID (AC_PID; output in normalised motor units per rad/s)
    ATC_RAT_RLL_P: Value = 0.135         # 1/(rad/s), roll rate P; default 0.135
    ATC_RAT_RLL_I: Value = 0.135         # 1/rad, roll rate I; default 0.135
    ATC_RAT_RLL_D: Value = 0.0036        # s²/rad, roll rate D; default 0.0036
    ATC_RAT_RLL_IMAX: Value = 0.5        # motor units, roll rate integrator max; default 0.5
    ATC_RAT_RLL_FLTT: Value = 20.0       # Hz, roll rate target filter (0 = off); default 20
    ATC_RAT_RLL_FLTE: Value = 0.0        # Hz, roll rate error filter (0 = off); default 0
    ATC_RAT_RLL_FLTD: Value = 20.0       # Hz, roll rate derivative filter (0 = off); default 20
    ATC_RAT_RLL_FF: Value = 0.0          # 1/(rad/s), roll rate feed-forward; default 0
    # --- pitch rate PID
    ATC_RAT_PIT_P: Value = 0.135         # 1/(rad/s), pitch rate P; default 0.135
    ATC_RAT_PIT_I: Value = 0.135         # 1/rad, pitch rate I; default 0.135
    ATC_RAT_PIT_D: Value = 0.0036        # s²/rad, pitch rate D; default 0.0036
    ATC_RAT_PIT_IMAX: Value = 0.5        # motor units, pitch rate integrator max; default 0.5
    ATC_RAT_PIT_FLTT: Value = 20.0       # Hz, pitch rate target filter (0 = off); default 20
    ATC_RAT_PIT_FLTE: Value = 0.0        # Hz, pitch rate error filter (0 = off); default 0
    ATC_RAT_PIT_FLTD: Value = 20.0       # Hz, pitch rate derivative filter (0 = off); default 20
    ATC_RAT_PIT_FF: Value = 0.0          # 1/(rad/s), pitch rate feed-forward; default 0
    # --- yaw rate PID
    ATC_RAT_YAW_P: Value = 0.18          # 1/(rad/s), yaw rate P; default 0.18
    ATC_RAT_YAW_I: Value = 0.018         # 1/rad, yaw rate I; default 0.018
    ATC_RAT_YAW_D: Value = 0.0           # s²/rad, yaw rate D; default 0
    ATC_RAT_YAW_IMAX: Value = 0.5        # motor units, yaw rate integrator max; default 0.5
    ATC_RAT_YAW_FLTT: Value = 20.0       # Hz, yaw rate target filter (0 = off); default 20
    ATC_RAT_YAW_FLTE: Value = 2.5        # Hz, yaw rate error filter (0 = off); default 2.5
    ATC_RAT_YAW_FLTD: Value = 0.0        # Hz, yaw rate derivative filter (0 = off); default 0
    ATC_RAT_YAW_FF: Value = 0.0          # 1/(rad/s), yaw rate feed-forward; default 0
    # --- lean limit
    ANGLE_MAX: Value = 3000.0            # cdeg, maximum lean angle (> 0, <= 8000); default 3000
    # --- horizontal position controller (AC_PosControl: AC_P_2D, AC_PID_2D)
    PSC_POSXY_P: Value = 1.0             # 1/s, horizontal position P (cm/s per cm); default 1
    PSC_VELXY_P: Value = 2.0             # 1/s, horizontal velocity P (cm/s² per cm/s); default 2
    PSC_VELXY_I: Value = 1.0             # 1/s², horizontal velocity I; default 1
    PSC_VELXY_D: Value = 0.25            # -, horizontal velocity D (cm/s² per cm/s²); default 0.25
    PSC_VELXY_FF: Value = 0.0            # 1/s, horizontal velocity feed-forward; default 0
    PSC_VELXY_IMAX: Value = 1000.0       # cm/s², horizontal velocity integrator max; default 1000
    PSC_VELXY_FLTE: Value = 5.0          # Hz, horizontal velocity error filter; default 5
    PSC_VELXY_FLTD: Value = 5.0          # Hz, horizontal velocity derivative filter; default 5
    # --- vertical position controller (AC_P_1D, AC_PID_Basic: AC_PosControl.cpp POSCONTROL_VEL_Z_*)
    PSC_POSZ_P: Value = 1.0              # 1/s, vertical position P (cm/s per cm); default 1
    PSC_VELZ_P: Value = 5.0              # 1/s, vertical velocity P (cm/s² per cm/s); default 5
    PSC_VELZ_I: Value = 0.0              # 1/s², vertical velocity I; default 0
    PSC_VELZ_D: Value = 0.0              # -, vertical velocity D; default 0
    PSC_VELZ_FF: Value = 0.0             # 1/s, vertical velocity feed-forward; default 0
    PSC_VELZ_IMAX: Value = 1000.0        # cm/s², vertical velocity integrator max; default 1000
    PSC_VELZ_FLTE: Value = 5.0           # Hz, vertical velocity error filter; default 5
    PSC_VELZ_FLTD: Value = 5.0           # Hz, vertical velocity derivative filter; default 5
    # --- vertical acceleration PID (AC_PID; cm/s² in, output ×0.001 → throttle)
    PSC_ACCZ_P: Value = 0.5              # 0.001 throttle per cm/s², vertical accel P; default 0.5
    PSC_ACCZ_I: Value = 1.0              # 0.001 throttle per cm/s, vertical accel I; default 1
    PSC_ACCZ_D: Value = 0.0              # 0.001 throttle per cm/s³, vertical accel D; default 0
    PSC_ACCZ_IMAX: Value = 800.0         # 0.001 throttle, vertical accel integrator max; default 800
    PSC_ACCZ_FLTT: Value = 0.0           # Hz, vertical accel target filter (0 = off); default 0
    PSC_ACCZ_FLTE: Value = 20.0          # Hz, vertical accel error filter; default 20
    PSC_ACCZ_FLTD: Value = 0.0           # Hz, vertical accel derivative filter (0 = off); default 0
    # --- waypoint navigation (AC_WPNav)
    WPNAV_SPEED: Value = 1000.0          # cm/s, horizontal speed (> 0); default 1000
    WPNAV_ACCEL: Value = 250.0           # cm/s², horizontal acceleration (> 0); default 250
    WPNAV_SPEED_UP: Value = 250.0        # cm/s, climb speed (> 0); default 250
    WPNAV_SPEED_DN: Value = 150.0        # cm/s, descent speed (> 0); default 150
    WPNAV_ACCEL_Z: Value = 100.0         # cm/s², vertical acceleration (> 0); default 100
    # m/s³: the S-curve jerk (the square scenario's jerk_m_s3 plans with it) and, with
    # WPNAV_ACCEL, the time constant of the S-curve clock's track_dt_scalar; default 1
    WPNAV_JERK: Value = 1.0

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The ArduPilot names, in declaration order."""
        return NAMES

    def replace(self, **changes) -> ArduCopterParams:
        """A copy with ``changes`` (ArduPilot names → values, stored as given: floats, arrays or
        tracers); an unknown name raises :class:`QFTInputError` naming it."""
        for k, v in changes.items():
            if k not in _NAME_SET:
                raise QFTInputError(k, v, _unknown_name(k))
        return _dc_replace(self, **changes)

    def with_overrides(self, overrides: dict | None, where: str = "arducopter.overrides"
                       ) -> ArduCopterParams:
        """A copy with ``overrides`` (ArduPilot names → numbers) as Python floats: an unknown name,
        a non-number or a non-finite value raises :class:`QFTInputError` (``where.NAME``)."""
        changes = {}
        for k, v in (overrides or {}).items():
            if k not in _NAME_SET:
                raise QFTInputError(f"{where}.{k}", v, "a known ArduPilot parameter "
                                    f"name ({len(NAMES)} supported, e.g. ATC_RAT_PIT_P)")
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise QFTInputError(f"{where}.{k}", v, "a number") from None
            if not math.isfinite(fv):
                raise QFTInputError(f"{where}.{k}", v, "a finite number")
            changes[k] = fv
        return _dc_replace(self, **changes)

    def as_arrays(self) -> ArduCopterParams:
        """Every value as a 0-d array of JAX's default float (``jnp.asarray(v, dtype=float)``)."""
        import jax.numpy as jnp

        import sims.controllers.ardu_params  # noqa: F401  (registers the JAX pytree)
        return ArduCopterParams(**{k: jnp.asarray(getattr(self, k), dtype=float) for k in NAMES})

    @classmethod
    def from_param_file(cls, path, base: ArduCopterParams | None = None
                        ) -> tuple[ArduCopterParams, list[str]]:
        """Read an ArduPilot ``.param`` file over ``base`` (default: the library defaults).

        Returns (params with the file's values as Python floats, the sorted names in the file this
        model does not use: ignored, as the study loader ignores them). A missing or unreadable file,
        a malformed line, a non-numeric or non-finite value (:func:`parse_param_text`) or an
        out-of-range value (:func:`param_value`) raises :class:`QFTInputError` naming the file, the
        parameter and the value.
        """
        p = Path(path)
        if not p.is_file():
            raise QFTInputError("param_file", str(path), "an existing ArduPilot .param file")
        try:
            text = p.read_text()
        except (OSError, UnicodeDecodeError):
            raise QFTInputError("param_file", str(path), "a readable ArduPilot .param text file") from None
        known, unknown = parse_param_text(text, str(p))
        for k, v in known.items():
            param_value(k, v, f"{p}: {k}")
        return (cls() if base is None else base).replace(**known), unknown

    def to_param_file(self, path, header: str | None = None) -> Path:
        """Write the parameters as ArduPilot ``.param`` text: ``header`` lines as ``#`` comments,
        then one ``NAME,VALUE`` line per field, sorted by name, each value the shortest text that
        reads back to the same double. Returns the path. Only one vehicle's parameters (scalar
        values) can be written."""
        lines = [f"# {h}" for h in (header or "").splitlines()]
        for k in sorted(NAMES):
            lines.append(f"{k},{_host_float(getattr(self, k), k)!r}")
        p = Path(path)
        p.write_text("\n".join(lines) + "\n")
        return p


NAMES = tuple(f.name for f in fields(ArduCopterParams))
_NAME_SET = frozenset(NAMES)


def _unknown_name(k: str) -> str:
    close = difflib.get_close_matches(str(k), NAMES, n=1, cutoff=0.6)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return f"{hint}a known ArduPilot parameter name ({len(NAMES)} supported, e.g. ATC_RAT_PIT_P)"


def _host_float(v, name: str) -> float:
    if np.ndim(v) != 0:
        raise QFTInputError(name, v, "a scalar value (one vehicle's parameters)")
    return float(v)


# ArduCopter 4.x library defaults (sims/configs/reconstruction.md, "[arducopter]").
ARDUCOPTER_DEFAULT = ArduCopterParams()
# 3DR Iris+ frame-file values (sims/configs/reconstruction.md); everything else as the library
# defaults (the frame file's VEL_Z_P 5 is the default; its PSC_VELZ filters are 4.x defaults).
IRIS_PLUS = ARDUCOPTER_DEFAULT.replace(
    ATC_ANG_RLL_P=11.25, ATC_ANG_PIT_P=11.25,
    ATC_RAT_RLL_P=0.18225, ATC_RAT_RLL_I=0.18225, ATC_RAT_RLL_D=0.01125,
    ATC_RAT_PIT_P=0.126, ATC_RAT_PIT_I=0.126, ATC_RAT_PIT_D=0.008325,
    PSC_VELXY_P=1.0, PSC_VELXY_I=0.5)
PRESETS = {"arducopter_default": ARDUCOPTER_DEFAULT, "iris_plus": IRIS_PLUS}


def parse_param_text(text: str, source: str = "param file") -> tuple[dict, list[str]]:
    """Parse an ArduPilot ``.param`` file's text (``NAME,VALUE`` or ``NAME VALUE``, ``#`` comments).

    Returns (known values, sorted unknown names). Malformed lines or non-numeric values raise
    QFTInputError naming the line.
    """
    known, unknown = {}, set()
    for i, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [p for p in line.replace(",", " ").replace("\t", " ").split(" ") if p]
        if len(parts) != 2:
            raise QFTInputError(f"{source}:{i}", raw, "a line 'NAME,VALUE' or 'NAME VALUE'")
        name, sval = parts
        try:
            val = float(sval)
        except ValueError:
            raise QFTInputError(f"{source}:{i}.{name}", sval, "a number") from None
        if not math.isfinite(val):
            raise QFTInputError(f"{source}:{i}.{name}", sval, "a finite number")
        if name in _NAME_SET:
            known[name] = val
        else:
            unknown.add(name)
    return known, sorted(unknown)


_POSITIVE_PARAMS = ("ANGLE_MAX", "WPNAV_SPEED", "WPNAV_ACCEL", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN",
                    "WPNAV_ACCEL_Z")


def param_value(name: str, v, field: str) -> float:
    """An ArduCopter parameter value: finite, >= 0 (gains, limits, filter cut-offs), > 0 for the
    navigation speeds/accelerations and ANGLE_MAX (<= 8000 cdeg), ATC_RATE_FF_ENAB 0 or 1."""
    from qftjax.config.schema import number
    if name in _POSITIVE_PARAMS:
        x = number(v, field, lo=0.0, lo_open=True, hi=8000.0 if name == "ANGLE_MAX" else None)
    else:
        x = number(v, field, lo=0.0)
    if name == "ATC_RATE_FF_ENAB" and x not in (0.0, 1.0):
        raise QFTInputError(field, v, "0 or 1")
    return x


@dataclass(frozen=True)
class ArduCopterConfig:
    """``[arducopter]``: ``preset`` (arducopter_default | iris_plus), ``param_file`` (an ArduPilot
    .param file, read by the study loader: ``param_values`` / ``param_file_unknown``) applied over
    the preset, then ``overrides`` (ArduPilot names → values)."""

    preset: str = "arducopter_default"
    overrides: tuple = ()            # ((NAME, value), ...)
    param_file: str | None = None
    param_values: tuple = ()         # ((NAME, value), ...) read from param_file
    param_file_unknown: tuple = ()   # names in param_file this model does not use

    @classmethod
    def from_dict(cls, d: dict | None, param_values: dict | None = None,
                  param_file_unknown=()) -> "ArduCopterConfig":
        from qftjax.config.schema import check_keys, choice, table
        d = check_keys({} if d is None else d, ("preset", "overrides", "param_file"), "arducopter")
        preset = choice(d.get("preset", "arducopter_default"), "arducopter.preset", sorted(PRESETS))
        ov = table(d.get("overrides", {}), "arducopter.overrides")
        check_keys(ov, NAMES, "arducopter.overrides")
        overrides = tuple((k, param_value(k, v, f"arducopter.overrides.{k}")) for k, v in ov.items())
        pf = d.get("param_file")
        if pf is not None and not isinstance(pf, str):
            raise QFTInputError("arducopter.param_file", pf, "a path to an ArduPilot .param file")
        for k, v in (param_values or {}).items():
            param_value(k, v, f"arducopter.param_file ({pf}): {k}")
        return cls(preset, overrides, pf, tuple((param_values or {}).items()), tuple(param_file_unknown))

    def params(self) -> ArduCopterParams:
        """The parameters the controllers fly with (0-d JAX arrays: ``ardu_params.make_params``)."""
        from sims.controllers.ardu_params import make_params
        return make_params(self.preset, {**dict(self.param_values), **dict(self.overrides)})


__all__ = ["ARDUCOPTER_DEFAULT", "IRIS_PLUS", "NAMES", "PRESETS", "ArduCopterConfig", "ArduCopterParams",
           "param_value", "parse_param_text"]
