"""ArduCopter parameters as a typed value: :class:`ArduCopterParams`, one field per ArduPilot
parameter the :mod:`sims.controllers.arducopter` controllers read, named exactly as ArduPilot spells
it and in ArduPilot units (cdeg, cm, cm/s, cm/s², normalised motor units; conversions to SI happen in
the controllers' ``step``).

It is a JAX pytree whose every field is a leaf (traced under ``jit``, differentiable, vmappable):
the presets hold Python floats, :func:`make_params` gives the 0-d float arrays the controllers fly
with. ``replace`` updates fields by name; ``from_param_file`` / ``to_param_file`` read and write
ArduPilot's ``.param`` text (``NAME,VALUE`` or ``NAME VALUE`` per line, ``#`` comments). Names a
``.param`` file holds that this model does not use are ignored and reported, as the study loader
does (``[arducopter] param_file``).

The class, its presets and the ``.param`` parser are plain values in
:mod:`sims.controllers.arducopter_config` (no JAX, what a config check reads); this module
registers the class as the JAX pytree and builds the arrays (:func:`make_params`), and re-exports
those names.
"""
from __future__ import annotations

import jax

from qftjax.errors import QFTInputError
from sims.controllers.arducopter_config import (  # re-exported: the parameters as plain values (no JAX)
    ARDUCOPTER_DEFAULT,
    IRIS_PLUS,
    NAMES,
    PRESETS,
    ArduCopterParams,
    param_value,
    parse_param_text,
)

# Every field a leaf. The leaves flatten in name order, the order of the string-keyed dict these
# parameters were before, so compiled programs see their arguments in the same order.
jax.tree_util.register_dataclass(ArduCopterParams, data_fields=sorted(NAMES), meta_fields=[])


def make_params(preset: str = "arducopter_default", overrides: dict | None = None) -> ArduCopterParams:
    """The parameters the controllers fly with: a preset, then ``overrides`` (ArduPilot names →
    numbers, checked by :meth:`ArduCopterParams.with_overrides`), every value a 0-d float array."""
    if preset not in PRESETS:
        raise QFTInputError("arducopter.preset", preset, f"one of {sorted(PRESETS)}")
    return PRESETS[preset].with_overrides(overrides).as_arrays()


__all__ = ["ARDUCOPTER_DEFAULT", "IRIS_PLUS", "NAMES", "PRESETS", "ArduCopterParams", "make_params",
           "param_value", "parse_param_text"]
