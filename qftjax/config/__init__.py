"""TOML configuration of a QFT design problem: parsed and validated once, frozen, echoed (with
the file's SHA-256) into every output.

Sections read here: ``[plant]`` (+ ``[plant.parameters]``), ``[template]``, ``[design]``
(+ ``[design.tune]``), ``[[specs]]``, ``[verification]`` and ``[loop]`` (the flown sampled
loop, :class:`qftjax.loop.SampledLoop`). A simulator study adds its own sections on top
(``sims.study.load_study``), passing the plant it derives from its vehicle.

The names are imported lazily: the file helpers (:mod:`qftjax.config.files`) need no JAX, so
listing or printing a shipped config stays cheap; the parser (:mod:`qftjax.config.problem`)
builds JAX transfer functions.
"""
from qftjax.lazy import lazy_exports

_FILES = ("QFT_PRESETS", "parse_toml", "read_config_text", "shipped_config_text", "shipped_configs",
          "text_sha256")
_PROBLEM = ("QFT_SECTIONS", "ProblemConfig", "TemplateConfig", "VerificationConfig", "load_config",
            "parse_config", "parse_loop")
_TARGETS = {**{n: "qftjax.config.files" for n in _FILES}, **{n: "qftjax.config.problem" for n in _PROBLEM}}

__all__ = ["ProblemConfig", "TemplateConfig", "VerificationConfig", "QFT_SECTIONS", "QFT_PRESETS",
           "load_config", "parse_config", "parse_loop", "read_config_text", "shipped_config_text",
           "shipped_configs", "parse_toml", "text_sha256"]

__getattr__, __dir__ = lazy_exports(__name__, _TARGETS, __all__)
