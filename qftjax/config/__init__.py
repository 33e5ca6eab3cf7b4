"""TOML configuration of a QFT design problem: parsed and validated once, frozen, echoed (with
the file's SHA-256) into every output.

Sections read here: ``[plant]`` (+ ``[plant.parameters]``), ``[template]``, ``[design]``
(+ ``[design.tune]``), ``[[specs]]``, ``[verification]`` and ``[loop]`` (the flown sampled
loop, :class:`qftjax.loop.SampledLoop`). A simulator study adds its own sections on top
(``sims.study.load_study``), passing the plant it derives from its vehicle.

The names are imported lazily: the file helpers (:mod:`qftjax.config.files`) and the validator
(:mod:`qftjax.config.validate`: every check, into plain records) need no JAX, so listing,
printing or checking a config stays cheap; :mod:`qftjax.config.problem` builds the JAX transfer
functions and the plant set.
"""
from qftjax.lazy import lazy_exports

_FILES = ("QFT_PRESETS", "parse_toml", "read_config_text", "shipped_config_text", "shipped_configs",
          "text_sha256")
_VALIDATE = ("QFT_SECTIONS", "TemplateConfig", "VerificationConfig", "PlantRecord", "ProblemRecord",
             "parse_loop", "validate_config")
_PROBLEM = ("ProblemConfig", "build_problem", "load_config", "parse_config")
_TARGETS = {**{n: "qftjax.config.files" for n in _FILES}, **{n: "qftjax.config.validate" for n in _VALIDATE},
            **{n: "qftjax.config.problem" for n in _PROBLEM}}

__all__ = ["ProblemConfig", "ProblemRecord", "PlantRecord", "TemplateConfig", "VerificationConfig",
           "QFT_SECTIONS", "QFT_PRESETS", "build_problem", "load_config", "parse_config", "parse_loop",
           "read_config_text", "shipped_config_text", "shipped_configs", "parse_toml", "text_sha256",
           "validate_config"]

__getattr__, __dir__ = lazy_exports(__name__, _TARGETS, __all__)
