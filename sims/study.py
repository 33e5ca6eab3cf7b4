"""One typed study configuration: the QFT problem plus every simulator section, parsed and
validated once at load (:func:`load_study`), frozen, and handed to the modules as typed objects.

Layering: :mod:`qftjax.config` parses the QFT sections (``[plant]``, ``[template]``, ``[design]``,
``[design.tune]``, ``[[specs]]``, ``[verification]``, ``[loop]``); this module adds ``[vehicle]``,
``[wind]``, ``[sensors]``, ``[sim]``, ``[attitude]``, ``[fuzzy]``, ``[arducopter]`` and
``[scenarios.*]``. The vehicle is described once: without ``[plant]`` the attitude-axis QFT
plant set is derived from ``[vehicle]`` (:func:`sims.vehicle.axis_model.attitude_plant`,
``[design] axis = "pitch"`` or ``"roll"``); a file with both, or with neither, is refused (an
empty ``[vehicle]`` table states the built-in quadrotor). The flown loop is
``[loop]`` (``qftjax.loop.SampledLoop``): the verifier, the tuner, the flown QFT controller and
the simulator's attitude tick all read that one object.

Validation imports no JAX: :func:`check_study` / :func:`validate_study` parse and check every
section into a :class:`StudyRecord` (the QFT problem as a plain
:class:`~qftjax.config.validate.ProblemRecord`, every other section its typed config value);
:func:`load_study` / :func:`parse_study` then build the :class:`StudyConfig` (the JAX transfer
functions of the problem). Both give the same verdicts: the build only constructs.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Any

from qftjax.config.files import parse_toml, read_config_text
from qftjax.config.schema import check_keys, choice, table
from qftjax.config.validate import QFT_SECTIONS, ProblemRecord, parse_loop, validate_config
from qftjax.errors import QFTInputError
from qftjax.loop import SampledLoop
from sims.configs import STUDY_PRESETS, shipped_studies  # the presets (light; re-exported here)
from sims.controllers.arducopter_config import ArduCopterConfig
from sims.controllers.attitude_config import AttitudeConfig
from sims.controllers.fuzzy_config import FuzzyPositionConfig, wind_integral_limit_deg
from sims.environment.wind_config import WindConfig
from sims.montecarlo.config import CertifyConfig, certify_seeds, check_fresh_seed
from sims.navigation_config import NavigationConfig
from sims.scenario_settings import SCENARIOS, ScenarioSettings, load_param_file, scenario_settings
from sims.sensor_config import SensorConfig
from sims.sim_config import SimConfig
from sims.vehicle.axis_model import AXIS_INERTIA, attitude_plant
from sims.vehicle.vehicle_config import VehicleConfig

if TYPE_CHECKING:
    from qftjax.config.problem import ProblemConfig

SIM_SECTIONS = ("vehicle", "wind", "sensors", "sim", "attitude", "fuzzy", "arducopter", "scenarios",
                "certify", "navigation")
# sections read by a tool of their own (optimize.joint.config parses [tuning]); accepted here
TOOL_SECTIONS = ("tuning",)


@dataclass(frozen=True)
class StudyConfig:
    """A whole study. ``loop`` is the flown loop: ``problem.loop`` ([loop]), or the SampledLoop
    defaults when the file has none (then the QFT design is checked in continuous time only);
    ``sim.att_rate_hz`` equals ``loop.rate_hz``. ``fuzzy.mass_kg`` is resolved (the [vehicle]
    nominal mass unless [fuzzy] sets it), and so is each unset x/y ``integral_limit`` (2 × the
    steady lean of the [wind] worst mean wind on the lightest [vehicle]: [RECON],
    ``sims.controllers.fuzzy_config.wind_integral_limit_deg``). ``scenarios``: ((name, settings), ...) for every
    scenario, defaults filled in."""

    problem: ProblemConfig
    loop: SampledLoop
    vehicle: VehicleConfig
    wind: WindConfig
    sensors: SensorConfig
    sim: SimConfig
    attitude: AttitudeConfig
    fuzzy: FuzzyPositionConfig
    arducopter: ArduCopterConfig
    scenarios: tuple
    axis: str = "pitch"
    source: str = ""
    sha256: str = ""
    text: str = ""
    contains_recon: bool = False
    certify: CertifyConfig = CertifyConfig()
    navigation: NavigationConfig = NavigationConfig()   # [navigation] (sims.navigation)

    @property
    def name(self) -> str:
        return self.problem.name

    def scenario(self, name: str) -> ScenarioSettings:
        d = dict(self.scenarios)
        if name not in d:
            return scenario_settings(name)       # raises with the list of scenarios
        return d[name]

    def with_design(self, controller, prefilter=None) -> "StudyConfig":
        """Copy flying another controller/prefilter (``TransferFunction``; None keeps the config's)."""
        p = replace(self.problem, controller=controller,
                    prefilter=self.problem.prefilter if prefilter is None else prefilter)
        return replace(self, problem=p)


@dataclass(frozen=True)
class StudyRecord:
    """A whole study validated, nothing built (no JAX object): :class:`StudyConfig`'s fields, the
    QFT problem a plain :class:`~qftjax.config.validate.ProblemRecord`. :meth:`build` gives the
    StudyConfig."""

    problem: ProblemRecord
    loop: SampledLoop
    vehicle: VehicleConfig
    wind: WindConfig
    sensors: SensorConfig
    sim: SimConfig
    attitude: AttitudeConfig
    fuzzy: FuzzyPositionConfig
    arducopter: ArduCopterConfig
    scenarios: tuple
    axis: str = "pitch"
    source: str = ""
    sha256: str = ""
    text: str = ""
    contains_recon: bool = False
    certify: CertifyConfig = CertifyConfig()
    navigation: NavigationConfig = NavigationConfig()

    @property
    def name(self) -> str:
        return self.problem.name

    def scenario(self, name: str) -> ScenarioSettings:
        d = dict(self.scenarios)
        if name not in d:
            return scenario_settings(name)       # raises with the list of scenarios
        return d[name]

    def build(self) -> StudyConfig:
        """The :class:`StudyConfig` (the problem's JAX objects built)."""
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        kw["problem"] = self.problem.build()
        return StudyConfig(**kw)


def check_study(path_or_name: str = "paper") -> StudyRecord:
    """Read, parse and validate a whole config file (or a shipped preset by name), building
    nothing: every verdict of :func:`load_study`, without JAX."""
    text, source = read_config_text(path_or_name, STUDY_PRESETS)
    try:
        return validate_study(parse_toml(text, source), text=text, source=source)
    except QFTInputError as exc:
        raise exc.in_file(source) from None


def load_study(path_or_name: str = "paper") -> StudyConfig:
    """Read, parse and validate a whole config file (or a shipped preset by name)."""
    record = check_study(path_or_name)
    try:
        return record.build()
    except QFTInputError as exc:
        raise exc.in_file(record.source) from None


def parse_study(raw: dict, text: str = "", source: str = "") -> StudyConfig:
    """Parse and validate a whole study (the TOML tables ``raw``) and build it."""
    return validate_study(raw, text=text, source=source).build()


def validate_study(raw: dict, text: str = "", source: str = "") -> StudyRecord:
    """Parse and validate a whole study into a :class:`StudyRecord` (no JAX)."""
    table(raw, "config")
    check_keys(raw, tuple(_qft_names()) + SIM_SECTIONS + TOOL_SECTIONS, "")
    design = dict(table(raw.get("design", {}), "design"))
    axis = choice(design.pop("axis", "pitch"), "design.axis", sorted(AXIS_INERTIA))
    if "plant" not in raw and "vehicle" not in raw:
        raise QFTInputError("plant", None, "a [plant] section (num, den, [plant.parameters]) for a QFT "
                            "problem, or a [vehicle] section for the quadrotor study (its attitude plant set "
                            "is derived from it; an empty [vehicle] flies the built-in [RECON] quadrotor); "
                            "the file has neither")
    if "plant" in raw and "vehicle" in raw:
        raise QFTInputError("plant", "[plant] and [vehicle]", "describe the vehicle once: drop [plant] "
                            "(the attitude-axis plant set is derived from [vehicle]: I (iyy or ixx) and "
                            "tau_m), or drop [vehicle] for a problem that is not this quadrotor")
    vehicle = VehicleConfig.from_dict(raw.get("vehicle"))
    plant = None if "plant" in raw else attitude_plant(vehicle, axis)
    qft = {k: v for k, v in raw.items() if k not in SIM_SECTIONS + TOOL_SECTIONS}
    if "design" in raw:
        qft["design"] = design
    problem = validate_config(qft, plant=plant, text=text, source=source)
    loop = problem.loop if problem.loop is not None else SampledLoop()
    sec = _simulator_sections(raw, vehicle, loop)
    check_study_limits(loop, sec)
    study = StudyRecord(problem, loop, vehicle, sec["wind"], sec["sensors"], sec["sim"], sec["attitude"],
                        sec["fuzzy"], sec["arducopter"], sec["scenarios"], axis, source, problem.sha256,
                        text, problem.contains_recon,
                        certify=CertifyConfig.from_dict(raw.get("certify")),
                        navigation=sec["navigation"])
    # the certificate's seed against this file's design, scenario and development seeds (the
    # commands add the tuning's seeds, which [tuning]'s own parser reads)
    check_fresh_seed(study.certify.seed, certify_seeds(study))
    return study


def parse_sections(raw: dict, names=SIM_SECTIONS) -> dict:
    """Only some simulator sections of a document (e.g. ``("vehicle", "fuzzy")`` for the fuzzy
    surfaces); every top-level name is still checked, the named sections fully validated."""
    table(raw, "config")
    check_keys(raw, tuple(_qft_names()) + SIM_SECTIONS + TOOL_SECTIONS, "")
    vehicle = VehicleConfig.from_dict(raw.get("vehicle"))
    loop = SampledLoop()
    if "loop" in raw:
        loop = parse_loop(raw["loop"])
    sec = _simulator_sections(raw, vehicle, loop, names)
    sec["vehicle"] = vehicle
    return {k: v for k, v in sec.items() if k in names}


MAX_SUBSTEPS = 1000              # RK4 steps per attitude tick
MAX_SIMULATIONS = 10_000_000     # plants x wind cases of one scenario
MAX_STEPS_PER_SIM = 10 ** 9      # RK4 steps of one simulation (duration x rate x substeps)


def check_study_limits(loop: SampledLoop, sec: dict) -> None:
    """Cross-section checks of the simulator sections (rates against [loop], work bounds),
    before anything is compiled."""
    from qftjax.errors import require
    nyq = 0.5 * loop.rate_hz
    if "sensors" in sec:
        f = sec["sensors"].lowpass_hz
        require(f < nyq, "sensors.lowpass_hz", f, f"a cutoff below the attitude loop's Nyquist frequency "
                f"{nyq:g} Hz ([loop] rate_hz = {loop.rate_hz:g})")
    if "sim" in sec:
        sim = sec["sim"]
        require(sim.substeps <= MAX_SUBSTEPS, "sim.substeps", sim.substeps, f"an integer 1..{MAX_SUBSTEPS}")
        require(0 <= sim.max_sat_fraction <= 1, "sim.max_sat_fraction", sim.max_sat_fraction, "a fraction 0..1")
        per_s = loop.rate_hz * sim.substeps
        durations = [("sim.duration_s", sim.duration_s)]
        for name, st in sec.get("scenarios", ()):
            if "duration_s" in st:
                durations.append((f"scenarios.{name}.duration_s", st["duration_s"]))
        for field, dur in durations:
            n = dur * per_s
            require(n <= MAX_STEPS_PER_SIM, field, dur, f"at most {MAX_STEPS_PER_SIM:.0e} RK4 steps per "
                    f"simulation (duration x [loop] rate_hz x sim.substeps = {n:.3g})")
    for name, st in sec.get("scenarios", ()):
        n = st["n_plants"] * st["n_wind"]
        require(n <= MAX_SIMULATIONS, f"scenarios.{name}.n_plants", st["n_plants"],
                f"n_plants x n_wind <= {MAX_SIMULATIONS:.0e} simulations per scenario (here {n:.3g})")


def _qft_names():
    return QFT_SECTIONS


def _simulator_sections(raw: dict, vehicle: VehicleConfig, loop: SampledLoop, names=SIM_SECTIONS) -> dict:
    out: dict[str, Any] = {}
    if "wind" in names:
        out["wind"] = WindConfig.from_dict(raw.get("wind"))
    if "sensors" in names:
        out["sensors"] = SensorConfig.from_dict(raw.get("sensors"))
    if "sim" in names:
        sim = dict(table(raw.get("sim", {}), "sim"))
        if "att_rate_hz" in sim:
            raise QFTInputError("sim.att_rate_hz", sim["att_rate_hz"], "this key moved: the attitude tick "
                                "is the flown loop's rate, [loop] rate_hz")
        out["sim"] = SimConfig.from_dict({**sim, "att_rate_hz": loop.rate_hz})
    if "navigation" in names:
        nav = NavigationConfig.from_dict(table(raw.get("navigation", {}), "navigation"))
        pos_rate = out["sim"].pos_rate_hz if "sim" in out else SimConfig.pos_rate_hz   # validated first
        if nav.enabled and abs(nav.rate_hz - pos_rate) > 1e-9:
            raise QFTInputError("navigation.rate_hz", nav.rate_hz,
                                f"the position-loop rate sim.pos_rate_hz = {pos_rate:g} Hz")
        out["navigation"] = nav
    if "attitude" in names:
        out["attitude"] = AttitudeConfig.from_dict(raw.get("attitude"))
    if "fuzzy" in names:
        fz = raw.get("fuzzy")
        fuzzy = FuzzyPositionConfig.from_dict(fz)
        if not (isinstance(fz, dict) and "mass_kg" in fz):
            fuzzy = replace(fuzzy, mass_kg=float(vehicle.nominal_dict()["mass"]))
        # x/y integral clamps the config leaves unset: [RECON] 2 × the steady lean of its worst
        # mean wind on its lightest vehicle (sims.controllers.fuzzy_config.wind_integral_limit_deg)
        unset = [a for a in ("x", "y") if not (isinstance(fz, dict) and isinstance(fz.get(a), dict)
                                                and "integral_limit" in fz[a])]
        if unset:
            wind = out["wind"] if "wind" in out else WindConfig.from_dict(raw.get("wind"))
            lim = wind_integral_limit_deg(vehicle, wind)
            fuzzy = replace(fuzzy, **{a: replace(getattr(fuzzy, a), integral_limit=lim) for a in unset})
        out["fuzzy"] = fuzzy
    if "arducopter" in names:
        ac = table(raw.get("arducopter", {}), "arducopter")
        values: dict | None = None
        unknown: tuple[str, ...] | list[str] = ()
        if isinstance(ac.get("param_file"), str):
            values, unknown = load_param_file(ac["param_file"])
        out["arducopter"] = ArduCopterConfig.from_dict(ac, values, unknown)
    if "scenarios" in names:
        sc = check_keys(raw.get("scenarios", {}), SCENARIOS, "scenarios")
        out["scenarios"] = tuple((n, scenario_settings(n, sc.get(n))) for n in SCENARIOS)
    return out


__all__ = ["StudyConfig", "StudyRecord", "check_study", "load_study", "parse_study", "parse_sections",
           "shipped_studies", "validate_study", "SIM_SECTIONS", "STUDY_PRESETS"]
