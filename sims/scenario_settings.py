"""The scenarios' settings, without JAX: the defaults (``DEFAULTS``), one frozen
:class:`ScenarioSettings` subclass per scenario, :func:`scenario_settings` (the validated
``[scenarios.<name>]`` tables), ArduPilot ``.param`` files and each case's flight length
(:func:`case_durations`, what the config check sizes the tuning batches with). :mod:`sims.scenarios`
flies them (and re-exports these names)."""
from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from qftjax.config.schema import MAX_INTEGER
from qftjax.errors import QFTInputError, finite_number, require
from sims.controllers.arducopter_config import parse_param_text
from sims.scurve_plan import square_plan

STACKS = ("qft_fuzzy", "arducopter")
_COMMON = dict(n_plants=4, n_wind=2, seed=0, sampling="uniform", stacks=list(STACKS))
DEFAULTS = {
    "step": dict(_COMMON, n_wind=1, amplitudes_deg=[5.0, 15.0, 25.0], axis="pitch",
                 step_s=3.0, lead_s=1.0, band=0.05),
    "disturbance": dict(_COMMON, n_wind=1, modes=["gimbal", "hover"], mass_kg=0.1,
                        string_m=0.63, rotor=3, release_s=2.0, hang_s=1.0, removal_s=1.0,
                        duration_s=6.0, z_m=5.0, wind=False),
    "square": dict(_COMMON, n_plants=1, n_wind=5, side_m=20.0, z_m=5.0, speed_m_s=1.5,
                   accel_m_s2=2.5, jerk_m_s3=1.0, corner="blend", radius_m=2.0,
                   start_hold_s=3.0, end_hold_s=3.0, mc_flights=1000),
    "hover": dict(_COMMON, duration_s=20.0, z_m=5.0),
}
SCENARIOS = tuple(DEFAULTS)
_INT_KEYS = {"n_plants", "n_wind", "seed", "rotor", "mc_flights"}
_NONNEG_KEYS = {"seed", "mc_flights", "radius_m"}   # may be 0


@dataclass(frozen=True)
class ScenarioSettings:
    """Validated settings of one scenario (``[scenarios.<name>]`` over ``DEFAULTS[name]``), as
    returned by :func:`scenario_settings`: one frozen dataclass per scenario (:class:`StepSettings`,
    :class:`DisturbanceSettings`, :class:`SquareSettings`, :class:`HoverSettings`) whose fields are
    the keys of ``DEFAULTS[name]`` in that order (lists frozen to tuples). Read by attribute
    (``s.n_plants``) or like a mapping (``s["n_plants"]``, ``s.get(k)``, ``k in s``); this base
    holds the keys every scenario has."""

    name: ClassVar[str]        # the scenario (a key of DEFAULTS), set by each subclass
    n_plants: int
    n_wind: int
    seed: int
    sampling: str
    stacks: tuple[str, ...]

    def keys(self) -> tuple[str, ...]:
        """The settings' names, in ``DEFAULTS[name]`` order."""
        return tuple(f.name for f in fields(self))

    def __contains__(self, k) -> bool:
        return k in self.keys()

    def __getitem__(self, k):
        if k not in self.keys():
            raise KeyError(k)
        return getattr(self, k)

    def get(self, k, default=None):
        return getattr(self, k) if k in self.keys() else default

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in ((k, getattr(self, k)) for k in self.keys())}

    def with_overrides(self, **override) -> "ScenarioSettings":
        """Copy with some keys replaced (``None`` = keep), validated again."""
        return scenario_settings(self.name, {**self.to_dict(), **{k: v for k, v in override.items()
                                                                   if v is not None}})


@dataclass(frozen=True)
class StepSettings(ScenarioSettings):
    """``[scenarios.step]``: gimbal attitude steps."""

    name = "step"
    amplitudes_deg: tuple[float, ...]
    axis: str                  # "roll" or "pitch"
    step_s: float
    lead_s: float
    band: float                # settling band, a fraction of the step


@dataclass(frozen=True)
class DisturbanceSettings(ScenarioSettings):
    """``[scenarios.disturbance]``: the hanging mass, on the gimbal and/or in free hover."""

    name = "disturbance"
    modes: tuple[str, ...]     # "gimbal" and/or "hover"
    mass_kg: float
    string_m: float
    rotor: int                 # 1..4
    release_s: float
    hang_s: float
    removal_s: float
    duration_s: float
    z_m: float
    wind: bool


@dataclass(frozen=True)
class SquareSettings(ScenarioSettings):
    """``[scenarios.square]``: the 8-waypoint square mission in wind (and its Monte Carlo)."""

    name = "square"
    side_m: float
    z_m: float
    speed_m_s: float
    accel_m_s2: float
    jerk_m_s3: float
    corner: str                # "blend" or "stop"
    radius_m: float
    start_hold_s: float
    end_hold_s: float
    mc_flights: int


@dataclass(frozen=True)
class HoverSettings(ScenarioSettings):
    """``[scenarios.hover]``: position hold in wind."""

    name = "hover"
    duration_s: float
    z_m: float


SETTINGS_TYPES: dict[str, type[ScenarioSettings]] = {
    "step": StepSettings, "disturbance": DisturbanceSettings, "square": SquareSettings,
    "hover": HoverSettings}


def scenario_settings(name: str, table: dict | None = None, **override) -> ScenarioSettings:
    """Validated settings of scenario ``name``: defaults < ``table`` (the ``[scenarios.<name>]``
    table) < overrides (``None`` = not given)."""
    from qftjax.config.schema import check_keys
    if name not in DEFAULTS:
        import difflib
        close = difflib.get_close_matches(str(name), SCENARIOS, n=1)
        raise QFTInputError("scenario", name, (f"did you mean {close[0]!r}? " if close else "")
                            + f"one of {list(SCENARIOS)}")
    sec = dict(check_keys({} if table is None else table, DEFAULTS[name], f"scenarios.{name}"))
    out: dict[str, Any] = dict(DEFAULTS[name])    # heterogeneous settings, checked one by one below
    for k, v in {**sec, **{k: v for k, v in override.items() if v is not None}}.items():
        f = f"scenarios.{name}.{k}"
        if k not in out:
            raise QFTInputError(f, v, f"one of {sorted(out)}")
        d = out[k]
        if isinstance(d, bool):
            require(isinstance(v, bool), f, v, "true or false")
        elif k in _INT_KEYS:
            nonneg = k in _NONNEG_KEYS
            require(isinstance(v, int) and not isinstance(v, bool) and v >= (0 if nonneg else 1),
                    f, v, "a positive integer" if not nonneg else "an integer >= 0")
            require(v <= MAX_INTEGER, f, v, f"an integer of at most 2**53 = {MAX_INTEGER}")
        elif isinstance(d, float):
            nonneg = k in _NONNEG_KEYS
            require(finite_number(v)
                    and (v >= 0 if nonneg else v > 0), f, v,
                    "a finite number >= 0" if nonneg else "a finite number > 0")
            v = float(v)
        elif isinstance(d, list):
            require(isinstance(v, (list, tuple)) and len(v) > 0, f, v, "a non-empty list")
            v = list(v)
        elif isinstance(d, str):
            require(isinstance(v, str), f, v, "a string")
        out[k] = v
    for s in out["stacks"]:
        require(s in STACKS, f"scenarios.{name}.stacks", s, f"entries from {list(STACKS)}")
    if name == "step":
        require(out["axis"] in ("roll", "pitch"), "scenarios.step.axis", out["axis"], "roll or pitch")
        for a in out["amplitudes_deg"]:
            require(finite_number(a)
                    and 0 < abs(a) < 45, "scenarios.step.amplitudes_deg",
                    a, "angles with 0 < |a| < 45 deg (the gimbal's range)")
        require(0 < out["band"] < 1, "scenarios.step.band", out["band"], "a fraction in (0, 1)")
    if name == "square":
        require(out["corner"] in ("blend", "stop"), "scenarios.square.corner", out["corner"],
                '"blend" (ArduPilot fast waypoints) or "stop"')
    if name == "disturbance":
        for m in out["modes"]:
            require(m in ("gimbal", "hover"), "scenarios.disturbance.modes", m, "gimbal and/or hover")
        require(out["rotor"] in (1, 2, 3, 4), "scenarios.disturbance.rotor", out["rotor"], "1..4")
    require(out["sampling"] in ("uniform", "sobol", "grid", "vertices", "edges"),
            f"scenarios.{name}.sampling", out["sampling"], "uniform, sobol, grid, vertices or edges")
    kwargs: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in out.items()}
    return SETTINGS_TYPES[name](**kwargs)


def load_param_file(path) -> tuple[dict, list[str]]:
    """Read an ArduPilot ``.param`` file: (known values, unknown names)."""
    p = Path(path)
    require(p.is_file(), "arducopter.param_file", str(path), "an existing .param file")
    return parse_param_text(p.read_text(), str(p))


def case_durations(name: str, settings) -> dict[str, float]:
    """Flight length (s, before rounding to the position rate) of each case of scenario ``name``
    with ``settings`` (its :class:`ScenarioSettings` or their dict): the ``duration_s`` of
    :func:`sims.scenarios.scenario_cases`' cases, without building them. The square mission's is
    its S-curve plan's end as the float32 reference table holds it."""
    s = settings
    if name == "step":
        t = s["lead_s"]
        for _ in s["amplitudes_deg"]:
            t += 2 * s["step_s"]
        return {"gimbal": t}
    if name == "disturbance":
        return {m: s["duration_s"] for m in s["modes"]}
    if name == "square":
        _, end = square_plan(s, jerk=s["jerk_m_s3"], radius=s["radius_m"], corner=s["corner"])
        return {"square": float(np.float32(end))}
    return {"hover": s["duration_s"]}


__all__ = ["DEFAULTS", "SCENARIOS", "SETTINGS_TYPES", "STACKS", "DisturbanceSettings", "HoverSettings",
           "ScenarioSettings", "SquareSettings", "StepSettings", "case_durations", "load_param_file",
           "scenario_settings"]
