"""TOML configuration of a QFT design problem: parsed and validated once, frozen, echoed (with
the file's SHA-256) into every output.

Sections read here: ``[plant]`` (+ ``[plant.parameters]``), ``[template]``, ``[design]``
(+ ``[design.tune]``), ``[[specs]]``, ``[verification]`` and ``[loop]`` (the flown sampled
loop, :class:`qftjax.loop.SampledLoop`). A simulator study adds its own sections on top
(``sims.study.load_study``), passing the plant it derives from its vehicle.
"""
from qftjax.config.files import (QFT_PRESETS, parse_toml, read_config_text, shipped_config_text,
                                 shipped_configs, text_sha256)
from qftjax.config.problem import (QFT_SECTIONS, ProblemConfig, TemplateConfig, VerificationConfig,
                                   load_config, parse_config, parse_loop)

__all__ = ["ProblemConfig", "TemplateConfig", "VerificationConfig", "QFT_SECTIONS", "QFT_PRESETS",
           "load_config", "parse_config", "parse_loop", "read_config_text", "shipped_config_text",
           "shipped_configs", "parse_toml", "text_sha256"]
