"""The QFT sections of a config, parsed into a frozen :class:`ProblemConfig`.

Parsing and validation are :func:`qftjax.config.validate.validate_config` (no JAX: every verdict,
into a plain :class:`~qftjax.config.validate.ProblemRecord`); this module builds the JAX objects
from that record (:func:`build_problem`): the plant set, the specs' transfer functions, the
controller and the prefilter.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qftjax.config.files import QFT_PRESETS, parse_toml, read_config_text
from qftjax.config.validate import (  # re-exported: the parser's names (no JAX)
    QFT_SECTIONS,
    TUNE_STRUCTURE_KEYS,
    PlantRecord,
    ProblemRecord,
    TemplateConfig,
    VerificationConfig,
    check_step_envelope,
    parse_loop,
    require_stable,
    validate_config,
)
from qftjax.errors import QFTInputError
from qftjax.linear.tf import TransferFunction
from qftjax.loop import SampledLoop
from qftjax.plants import UncertainPlant
from qftjax.specs import Spec


@dataclass(frozen=True)
class ProblemConfig:
    name: str
    plant: UncertainPlant
    specs: tuple[Spec, ...]
    frequencies_rad_s: np.ndarray
    phase_step_deg: float
    controller: TransferFunction | None
    prefilter: TransferFunction | None
    tune: dict | None                     # [design.tune], key/type-validated (optimize builds it)
    template: TemplateConfig
    verification: VerificationConfig
    loop: SampledLoop | None = None       # [loop]: the flown sampled loop (None: continuous only)
    source: str = ""
    sha256: str = ""
    text: str = ""
    contains_recon: bool = False  # the file tags values as [RECON] (reconstructions, not the paper's)

    def template_samples(self) -> dict:
        t = self.template
        return self.plant.box.sample(t.n, t.method, t.seed, include_nominal=True)


def load_config(path_or_name: str = "textbook_integrator", packages=QFT_PRESETS) -> ProblemConfig:
    """A QFT problem (file or shipped name) with an explicit ``[plant]``; simulator studies (a
    ``[vehicle]`` instead of ``[plant]``) load through ``sims.study.load_study``."""
    text, source = read_config_text(path_or_name, packages)
    try:
        return parse_config(parse_toml(text, source), text=text, source=source)
    except QFTInputError as exc:
        raise exc.in_file(source) from None


def build_problem(r: ProblemRecord) -> ProblemConfig:
    """The :class:`ProblemConfig` of a validated record (the JAX objects built here)."""
    def tf(c):
        return None if c is None else TransferFunction(c.num, c.den)
    plant = r.plant.build() if isinstance(r.plant, PlantRecord) else r.plant
    return ProblemConfig(r.name, plant, tuple(Spec.from_record(s) for s in r.specs), r.frequencies_rad_s,
                         r.phase_step_deg, tf(r.controller), tf(r.prefilter), r.tune, r.template,
                         r.verification, r.loop, r.source, r.sha256, r.text, r.contains_recon)


def parse_config(raw: dict, *, plant: UncertainPlant | None = None, extra_sections=(), text: str = "",
                 source: str = "") -> ProblemConfig:
    """Parse the QFT sections of ``raw``. ``plant``: a plant set the caller derived (then the file
    must not have ``[plant]``); ``extra_sections``: top-level names a caller parses itself."""
    return build_problem(validate_config(raw, plant=plant, extra_sections=extra_sections, text=text,
                                         source=source))


__all__ = ["ProblemConfig", "TemplateConfig", "VerificationConfig", "QFT_SECTIONS", "TUNE_STRUCTURE_KEYS",
           "build_problem", "check_step_envelope", "load_config", "parse_config", "parse_loop",
           "require_stable"]
