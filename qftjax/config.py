"""TOML configuration of a QFT design problem: validated, frozen, echoed into every output.

Sections read here: ``[plant]`` (+ ``[plant.parameters]``), ``[template]``, ``[design]``,
``[[specs]]``, ``[verification]``. Other sections (``[vehicle]``, ``[wind]``, ``[fuzzy]``, ...)
belong to the simulator and controllers and are kept verbatim in :attr:`ProblemConfig.raw`.
"""
from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from qftjax.errors import QFTInputError
from qftjax.linear.tf import TransferFunction
from qftjax.plants import UncertainPlant
from qftjax.specs import Spec
from qftjax.templates import check_frequencies
from qftjax.uncertainty import SAMPLING_METHODS, ParameterBox

TOP_LEVEL = {"name", "description", "plant", "template", "design", "specs", "verification",
             "vehicle", "wind", "sensors", "sim", "fuzzy", "attitude", "arducopter", "scenarios",
             "disturbance", "run", "certify", "tuning", "study"}


@dataclass(frozen=True)
class TemplateConfig:
    method: str = "grid"
    n: int = 10
    seed: int = 0


@dataclass(frozen=True)
class VerificationConfig:
    n_random: int = 1000
    seed: int = 1
    n_frequencies: int = 400
    step_time_s: float | None = None
    discrete: dict | None = None


@dataclass(frozen=True)
class ProblemConfig:
    name: str
    plant: UncertainPlant
    specs: tuple[Spec, ...]
    frequencies_rad_s: np.ndarray
    phase_step_deg: float
    controller: TransferFunction | None
    prefilter: TransferFunction | None
    tune: dict | None
    template: TemplateConfig
    verification: VerificationConfig
    raw: dict = field(repr=False)
    source: str = ""
    sha256: str = ""
    contains_recon: bool = False  # the file tags values as [RECON] (reconstructions, not the paper's)

    def template_samples(self) -> dict:
        t = self.template
        return self.plant.box.sample(t.n, t.method, t.seed, include_nominal=True)


def shipped_configs() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("qftjax.configs").iterdir() if p.name.endswith(".toml"))


def shipped_config_text(name: str) -> str:
    names = shipped_configs()
    if name not in names:
        raise QFTInputError("config name", name, f"shipped configs: {names}")
    return resources.files("qftjax.configs").joinpath(f"{name}.toml").read_text()


def read_config_text(path_or_name: str) -> tuple[str, str]:
    """(text, source) of a config file path, or of a shipped config by name."""
    p = Path(path_or_name)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise QFTInputError("--config", str(path_or_name), "an existing TOML file or a shipped config name "
                                f"({', '.join(shipped_configs())})")
        return p.read_text(), str(p)
    return shipped_config_text(str(path_or_name)), f"shipped:{path_or_name}"


def load_config(path_or_name: str = "paper") -> ProblemConfig:
    text, source = read_config_text(path_or_name)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise QFTInputError("config", source, f"not valid TOML: {exc}") from None
    cfg = parse_config(raw)
    object.__setattr__(cfg, "source", source)
    object.__setattr__(cfg, "sha256", hashlib.sha256(text.encode()).hexdigest())
    object.__setattr__(cfg, "contains_recon", "[RECON]" in text)
    return cfg


def _tf_field(d, field_name: str, proper: bool = False) -> TransferFunction:
    if not (isinstance(d, dict) and set(d) == {"num", "den"}):
        raise QFTInputError(field_name, d, "a table {num = [...], den = [...]} (descending powers)")
    try:
        num, den = np.asarray(d["num"], float), np.asarray(d["den"], float)
    except (TypeError, ValueError):
        raise QFTInputError(field_name, d, "num and den must be lists of numbers") from None
    if num.ndim != 1 or den.ndim != 1 or num.size == 0 or den.size == 0:
        raise QFTInputError(field_name, d, "num and den must be non-empty lists of numbers")
    t = TransferFunction(num, den)
    if den[np.flatnonzero(den)[0] if np.any(den) else 0] == 0:
        raise QFTInputError(f"{field_name}.den", d["den"], "the denominator must not be zero")
    return t.require_proper(field_name) if proper else t


def _check_keys(d: dict, allowed: set, field_name: str):
    if not isinstance(d, dict):
        raise QFTInputError(field_name, d, "a table")
    unknown = set(d) - allowed
    if unknown:
        raise QFTInputError(field_name, sorted(unknown), f"unknown key(s); allowed: {sorted(allowed)}")


def parse_config(raw: dict) -> ProblemConfig:
    _check_keys(raw, TOP_LEVEL, "config")
    plant_d = raw.get("plant")
    if plant_d is None:
        raise QFTInputError("plant", None, "a [plant] section with num, den and [plant.parameters] is required")
    _check_keys(plant_d, {"num", "den", "delay", "uncertainty_radius", "parameters"}, "plant")
    box = ParameterBox.from_dict(plant_d.get("parameters"), "plant.parameters")
    radius = plant_d.get("uncertainty_radius", 0.0)
    if isinstance(radius, dict):
        radius = _tf_field(radius, "plant.uncertainty_radius")
    elif not isinstance(radius, (int, float)) or isinstance(radius, bool):
        raise QFTInputError("plant.uncertainty_radius", radius, "a number >= 0 or {num, den}")
    plant = UncertainPlant.from_expressions(plant_d.get("num"), plant_d.get("den"), box,
                                            plant_d.get("delay", 0.0), radius, "plant")

    t_d = raw.get("template", {})
    _check_keys(t_d, {"method", "n", "seed"}, "template")
    tcfg = TemplateConfig(**t_d)
    if tcfg.method not in SAMPLING_METHODS:
        raise QFTInputError("template.method", tcfg.method, f"allowed: {list(SAMPLING_METHODS)}")
    if not (isinstance(tcfg.n, int) and tcfg.n >= 1):
        raise QFTInputError("template.n", tcfg.n, "a positive integer")

    specs_d = raw.get("specs")
    if not isinstance(specs_d, list) or not specs_d:
        raise QFTInputError("specs", specs_d, "at least one [[specs]] table")
    specs = tuple(Spec.from_dict(d, i) for i, d in enumerate(specs_d))
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise QFTInputError("specs.name", names, "spec names must be unique (set name = ... on repeats)")

    d = raw.get("design")
    if d is None:
        raise QFTInputError("design", None, "a [design] section with frequencies_rad_s is required")
    _check_keys(d, {"frequencies_rad_s", "phase_step_deg", "controller", "prefilter", "tune"}, "design")
    if "frequencies_rad_s" not in d:
        raise QFTInputError("design.frequencies_rad_s", None, "a list of design frequencies in rad/s")
    try:
        freqs = np.asarray(d["frequencies_rad_s"], float)
    except (TypeError, ValueError):
        raise QFTInputError("design.frequencies_rad_s", d["frequencies_rad_s"], "a list of numbers (rad/s)") from None
    freqs = check_frequencies(freqs, "design.frequencies_rad_s")
    step = d.get("phase_step_deg", 1.0)
    if not (isinstance(step, (int, float)) and 0 < step <= 30):
        raise QFTInputError("design.phase_step_deg", step, "a number in (0, 30] degrees")
    ctrl = _tf_field(d["controller"], "design.controller") if "controller" in d else None
    pre = _tf_field(d["prefilter"], "design.prefilter", proper=True) if "prefilter" in d else None
    tune = d.get("tune")
    if tune is not None and not isinstance(tune, dict):
        raise QFTInputError("design.tune", tune, "a table describing the controller structure")
    if ctrl is None and tune is None:
        raise QFTInputError("design.controller", None, "give a controller {num, den} or a [design.tune] table")

    v = raw.get("verification", {})
    _check_keys(v, {"n_random", "seed", "n_frequencies", "step_time_s", "discrete"}, "verification")
    vcfg = VerificationConfig(**v)
    if not (isinstance(vcfg.n_random, int) and vcfg.n_random >= 0):
        raise QFTInputError("verification.n_random", vcfg.n_random, "an integer >= 0")
    if not (isinstance(vcfg.n_frequencies, int) and vcfg.n_frequencies >= 10):
        raise QFTInputError("verification.n_frequencies", vcfg.n_frequencies, "an integer >= 10")
    if vcfg.discrete is not None:
        _check_keys(vcfg.discrete, {"rate_hz", "derivative_filter_hz", "computation_delay_samples", "prewarp_rad_s"},
                    "verification.discrete")
        r = vcfg.discrete.get("rate_hz", 400.0)
        if not (isinstance(r, (int, float)) and r > 0):
            raise QFTInputError("verification.discrete.rate_hz", r, "a sample rate > 0 Hz")
    return ProblemConfig(str(raw.get("name", "unnamed")), plant, specs, freqs, float(step), ctrl, pre, tune,
                         tcfg, vcfg, raw)
