"""ArduCopterParams: the typed ArduCopter parameters (sims/controllers/ardu_params.py). Its values
are those of the string-keyed dict it replaced, it is a pytree of traced leaves in that dict's
leaf order, and .param files round-trip; bad names and values are refused as before."""
from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qftjax.errors import QFTInputError
from sims.controllers import ardu_params as ap
from sims.controllers import arducopter as ac
from sims.controllers.ardu_params import ArduCopterParams

# The defaults exactly as sims/controllers/arducopter.py built them before the typed parameters
# (a dict keyed by ArduPilot names; commit 550a990).
OLD_DEFAULT = {
    "ATC_INPUT_TC": 0.15, "ATC_RATE_FF_ENAB": 1.0,
    "ATC_ANG_RLL_P": 4.5, "ATC_ANG_PIT_P": 4.5, "ATC_ANG_YAW_P": 4.5,
    "ATC_ACCEL_R_MAX": 110000.0, "ATC_ACCEL_P_MAX": 110000.0, "ATC_ACCEL_Y_MAX": 27000.0,
    "ATC_ANG_LIM_TC": 1.0,
    **{f"ATC_RAT_{ax}_{k}": v for ax in ("RLL", "PIT") for k, v in
       dict(P=0.135, I=0.135, D=0.0036, IMAX=0.5, FLTT=20.0, FLTE=0.0, FLTD=20.0, FF=0.0).items()},
    **{f"ATC_RAT_YAW_{k}": v for k, v in
       dict(P=0.18, I=0.018, D=0.0, IMAX=0.5, FLTT=20.0, FLTE=2.5, FLTD=0.0, FF=0.0).items()},
    "ANGLE_MAX": 3000.0,
    "PSC_POSXY_P": 1.0, "PSC_VELXY_P": 2.0, "PSC_VELXY_I": 1.0, "PSC_VELXY_D": 0.25,
    "PSC_VELXY_FF": 0.0,
    "PSC_VELXY_IMAX": 1000.0, "PSC_VELXY_FLTE": 5.0, "PSC_VELXY_FLTD": 5.0,
    "PSC_POSZ_P": 1.0, "PSC_VELZ_P": 5.0, "PSC_VELZ_I": 0.0, "PSC_VELZ_D": 0.0, "PSC_VELZ_FF": 0.0,
    "PSC_VELZ_IMAX": 1000.0, "PSC_VELZ_FLTE": 5.0, "PSC_VELZ_FLTD": 5.0,
    "PSC_ACCZ_P": 0.5, "PSC_ACCZ_I": 1.0, "PSC_ACCZ_D": 0.0, "PSC_ACCZ_IMAX": 800.0,
    "PSC_ACCZ_FLTT": 0.0, "PSC_ACCZ_FLTE": 20.0, "PSC_ACCZ_FLTD": 0.0,
    "WPNAV_SPEED": 1000.0, "WPNAV_ACCEL": 250.0, "WPNAV_SPEED_UP": 250.0,
    "WPNAV_SPEED_DN": 150.0, "WPNAV_ACCEL_Z": 100.0,
    "WPNAV_JERK": 1.0,
}
OLD_IRIS_PLUS = {**OLD_DEFAULT,
                 "ATC_ANG_RLL_P": 11.25, "ATC_ANG_PIT_P": 11.25,
                 "ATC_RAT_RLL_P": 0.18225, "ATC_RAT_RLL_I": 0.18225, "ATC_RAT_RLL_D": 0.01125,
                 "ATC_RAT_PIT_P": 0.126, "ATC_RAT_PIT_I": 0.126, "ATC_RAT_PIT_D": 0.008325,
                 "PSC_VELXY_P": 1.0, "PSC_VELXY_I": 0.5}


def _as_dict(p: ArduCopterParams) -> dict:
    return {k: getattr(p, k) for k in ArduCopterParams.names()}


def test_fields_are_the_previous_defaults():
    assert ArduCopterParams.names() == tuple(OLD_DEFAULT)         # same names, same order
    assert all(k.isupper() for k in ArduCopterParams.names())
    assert _as_dict(ap.ARDUCOPTER_DEFAULT) == OLD_DEFAULT
    assert _as_dict(ap.IRIS_PLUS) == OLD_IRIS_PLUS
    assert all(type(v) is float for v in _as_dict(ap.ARDUCOPTER_DEFAULT).values())
    d = ArduCopterParams()
    assert (d.ATC_RAT_PIT_P, d.ATC_ACCEL_R_MAX, d.PSC_VELZ_P, d.WPNAV_SPEED, d.ANGLE_MAX) == \
        (0.135, 110000.0, 5.0, 1000.0, 3000.0)
    # the controllers' module re-exports the same objects
    assert ac.ARDUCOPTER_DEFAULT is ap.ARDUCOPTER_DEFAULT and ac.PRESETS is ap.PRESETS
    assert ac.parse_param_text is ap.parse_param_text and ac.make_params is ap.make_params


@pytest.mark.parametrize("preset,old", [("arducopter_default", OLD_DEFAULT), ("iris_plus", OLD_IRIS_PLUS)])
def test_make_params_is_the_previous_dict_as_arrays(preset, old):
    """The values the controllers fly with, leaf for leaf as the old dict pytree: 0-d arrays of
    JAX's default float, in the old dict's leaf order (sorted names)."""
    p = ac.make_params(preset, {"ATC_RAT_PIT_P": 0.2})
    want = {k: jnp.asarray(v, dtype=float) for k, v in {**old, "ATC_RAT_PIT_P": 0.2}.items()}
    leaves, _ = jax.tree_util.tree_flatten(p)
    old_leaves, _ = jax.tree_util.tree_flatten(want)
    assert len(leaves) == len(old_leaves) == len(OLD_DEFAULT)
    for a, b in zip(leaves, old_leaves):
        assert a.shape == () and a.dtype == b.dtype == jnp.float64 and float(a) == float(b)
    assert [k.name for k in (path[0] for path, _ in jax.tree_util.tree_flatten_with_path(p)[0])] \
        == sorted(OLD_DEFAULT)


def test_every_field_is_a_traced_leaf():
    """Under jit every value is traced (not static): a new value reuses the compiled program."""
    traced = []

    @jax.jit
    def f(p):
        traced.append(all(isinstance(getattr(p, k), jax.core.Tracer) for k in p.names()))
        return p.ATC_RAT_PIT_P * 2.0 + p.WPNAV_ACCEL
    p = ac.make_params()
    assert float(f(p)) == pytest.approx(250.27) and traced == [True]
    assert float(f(p.replace(ATC_RAT_PIT_P=jnp.asarray(0.5, dtype=float)))) == 251.0
    assert traced == [True]                                           # not traced again
    g = jax.grad(lambda p: f(p))(p)
    assert isinstance(g, ArduCopterParams) and float(g.ATC_RAT_PIT_P) == 2.0 and float(g.PSC_VELZ_P) == 0.0


def test_replace_and_frozen():
    p = ap.ARDUCOPTER_DEFAULT.replace(ATC_RAT_PIT_P=0.2, WPNAV_SPEED=500.0)
    assert p.ATC_RAT_PIT_P == 0.2 and p.WPNAV_SPEED == 500.0
    assert _as_dict(p) == {**OLD_DEFAULT, "ATC_RAT_PIT_P": 0.2, "WPNAV_SPEED": 500.0}
    assert ap.ARDUCOPTER_DEFAULT.ATC_RAT_PIT_P == 0.135               # the preset is untouched
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.ATC_RAT_PIT_P = 1.0
    with pytest.raises(QFTInputError) as ei:
        p.replace(ATC_RAT_PIT_PP=1.0)
    assert ei.value.field == "ATC_RAT_PIT_PP" and ei.value.value == 1.0
    assert "ATC_RAT_PIT_P" in str(ei.value)                           # did you mean


def test_make_params_refuses_as_before():
    with pytest.raises(QFTInputError) as ei:
        ac.make_params("iris")
    assert ei.value.field == "arducopter.preset"
    for bad, allowed in (({"ATC_RAT_PIT_PP": 1.0}, "known ArduPilot parameter name (63 supported"),
                         ({"ATC_RAT_PIT_P": "fast"}, "a number"),
                         ({"ATC_RAT_PIT_P": float("inf")}, "a finite number")):
        with pytest.raises(QFTInputError) as ei:
            ac.make_params(overrides=bad)
        (k, v), = bad.items()
        assert ei.value.field == f"arducopter.overrides.{k}" and ei.value.value == v
        assert allowed in ei.value.allowed


def test_param_file_round_trip(tmp_path):
    p = ap.IRIS_PLUS.replace(ATC_RAT_PIT_P=0.1 + 0.2, PSC_ACCZ_I=1e-7, ATC_RATE_FF_ENAB=0.0)
    path = p.to_param_file(tmp_path / "copter.param", header="written by a test\nsecond line")
    text = path.read_text()
    assert text.startswith("# written by a test\n# second line\n")
    assert "ATC_RAT_PIT_P,0.30000000000000004\n" in text
    back, unknown = ArduCopterParams.from_param_file(path)
    assert back == p and unknown == []
    assert _as_dict(back) == _as_dict(p)
    # the arrays the controllers fly with write the same file
    flown = ac.make_params("iris_plus", {"ATC_RAT_PIT_P": 0.1 + 0.2, "PSC_ACCZ_I": 1e-7,
                                         "ATC_RATE_FF_ENAB": 0.0})
    assert flown.to_param_file(tmp_path / "flown.param").read_text() == \
        p.to_param_file(tmp_path / "again.param").read_text()
    # what the study loader reads from the same file is the same parameters
    vals, unk = ac.parse_param_text(text)
    assert ap.ARDUCOPTER_DEFAULT.replace(**vals) == p and unk == []


def test_param_file_unknown_names_ignored_and_reported(tmp_path):
    """As the study loader does: names this model does not use are ignored and listed (sorted);
    ``NAME VALUE`` and ``NAME,VALUE`` lines, ``#`` comments; values over ``base``."""
    f = tmp_path / "tuned.param"
    f.write_text("# Iris+ tuned\nSYSID_THISMAV,1\nATC_RAT_PIT_P,0.126\nATC_RAT_PIT_I  0.126   # as P\n"
                 "ATC_RAT_PIT_D\t0.008325\nFRAME_CLASS,1\n\n")
    p, unknown = ArduCopterParams.from_param_file(f)
    assert unknown == ["FRAME_CLASS", "SYSID_THISMAV"]
    assert _as_dict(p) == {**OLD_DEFAULT, "ATC_RAT_PIT_P": 0.126, "ATC_RAT_PIT_I": 0.126,
                           "ATC_RAT_PIT_D": 0.008325}
    p2, _ = ArduCopterParams.from_param_file(f, base=ap.IRIS_PLUS)
    assert _as_dict(p2) == {**OLD_IRIS_PLUS, "ATC_RAT_PIT_I": 0.126}
    # the study loader's path: the same names ignored, the same values applied
    _, att = ac.from_config(ac.ArduCopterConfig.from_dict({}, *ac.parse_param_text(f.read_text())))
    assert jax.tree_util.tree_map(float, att.params) == p


@pytest.mark.parametrize("line,name,value,allowed", [
    ("ATC_RAT_PIT_P,abc", "ATC_RAT_PIT_P", "abc", "a number"),
    ("ATC_RAT_PIT_P nan", "ATC_RAT_PIT_P", "nan", "a finite number"),
    ("WPNAV_ACCEL,-250", "WPNAV_ACCEL", -250.0, "> 0"),
    ("ANGLE_MAX,9000", "ANGLE_MAX", 9000.0, "<= 8000"),
    ("ATC_RATE_FF_ENAB,0.5", "ATC_RATE_FF_ENAB", 0.5, "0 or 1"),
    ("ATC_RAT_RLL_D,-0.1", "ATC_RAT_RLL_D", -0.1, ">= 0"),
])
def test_param_file_bad_values_refused(tmp_path, line, name, value, allowed):
    f = tmp_path / "bad.param"
    f.write_text(f"ATC_RAT_PIT_I,0.1\n{line}\n")
    with pytest.raises(QFTInputError) as ei:
        ArduCopterParams.from_param_file(f)
    assert name in ei.value.field and str(f) in ei.value.field
    assert ei.value.value == value and allowed in ei.value.allowed


def test_param_file_malformed_or_missing(tmp_path):
    f = tmp_path / "bad.param"
    f.write_text("ATC_RAT_PIT_P 1 2\n")
    with pytest.raises(QFTInputError) as ei:
        ArduCopterParams.from_param_file(f)
    assert ei.value.field == f"{f}:1"
    with pytest.raises(QFTInputError) as ei:
        ArduCopterParams.from_param_file(tmp_path / "missing.param")
    assert ei.value.field == "param_file"


def test_to_param_file_refuses_batched_values(tmp_path):
    p = ac.make_params().replace(PSC_VELZ_P=jnp.asarray([4.0, 5.0]))
    with pytest.raises(QFTInputError) as ei:
        p.to_param_file(tmp_path / "x.param")
    assert ei.value.field == "PSC_VELZ_P"


def test_retune_param_file_report_unchanged(tmp_path):
    """``qftjax retune --param-file``'s report (retune.json ``param_file_effect``) names the
    defaults as Python floats, as before."""
    from experiments.retune import apply_param_file
    f = tmp_path / "my.param"
    f.write_text("ATC_RAT_PIT_P,0.15\nATC_RAT_PIT_I 0.135\nMOT_THST_HOVER,0.35\n")
    raw = {}
    eff = apply_param_file(raw, str(f))
    assert json.loads(json.dumps(eff))["changed_from_defaults"] == \
        {"ATC_RAT_PIT_P": {"default": 0.135, "file": 0.15}}
    assert eff["arducopter_parameters"] == {"ATC_RAT_PIT_I": 0.135, "ATC_RAT_PIT_P": 0.15}
    assert eff["unknown_ignored"] == ["MOT_THST_HOVER"] and raw["arducopter"]["param_file"] == str(f.resolve())


def test_controllers_carry_the_params_as_leaves():
    pc, at = ac.from_config(ac.ArduCopterConfig())
    assert isinstance(pc.params, ArduCopterParams) and isinstance(at.params, ArduCopterParams)
    assert len(jax.tree_util.tree_leaves(at)) == len(OLD_DEFAULT) + 1
    np.testing.assert_array_equal(np.asarray(jax.tree_util.tree_leaves(at.params)),
                                  np.asarray([OLD_DEFAULT[k] for k in sorted(OLD_DEFAULT)]))
