"""Parameter boxes, sampling, safe expression parsing, templates."""
import numpy as np
import pytest

from qftjax.errors import QFTInputError
from qftjax.linear.tf import tf
from qftjax.plants import UncertainPlant, parse_expression
from qftjax.templates import compute_template
from qftjax.uncertainty import ParameterBox

BOX = ParameterBox.from_dict({"k": {"nominal": 2.0, "range": [1.0, 10.0]}, "a": {"range": [1.0, 3.0]}, "c": 0.5})


def test_box_parsing_and_sampling_methods():
    assert BOX.uncertain == ("k", "a") and BOX.nominal_dict()["a"] == 2.0
    g = BOX.sample(5, "grid")
    assert len(g["k"]) == 25 and set(np.round(g["k"], 9)) == set(np.round(np.linspace(1, 10, 5), 9))
    v = BOX.sample(method="vertices")
    assert len(v["k"]) == 4 and np.all(v["c"] == 0.5)
    e = BOX.sample(4, "edges")
    on_edge = (np.isclose(e["k"], 1) | np.isclose(e["k"], 10)) | (np.isclose(e["a"], 1) | np.isclose(e["a"], 3))
    assert np.all(on_edge) and len(e["k"]) == 12
    for m in ("uniform", "sobol"):
        s = BOX.sample(256, m, seed=3)
        assert np.all(BOX.contains(s)) and len(s["a"]) == 256
    np.testing.assert_array_equal(BOX.sample(8, "uniform", 1)["k"], BOX.sample(8, "uniform", 1)["k"])


@pytest.mark.parametrize("spec,field", [
    ({"k": {"range": [3.0, 1.0]}}, "k.range"),
    ({"k": {"range": [1.0, 3.0], "nominal": 5.0}}, "k.nominal"),
    ({}, "parameters"),
    ({"k": {"range": [1.0, float("nan")]}}, "k"),
    ({"k": {"ragne": [1.0, 2.0]}}, "k"),
])
def test_box_bad_input_names_the_field(spec, field):
    with pytest.raises(QFTInputError) as e:
        ParameterBox.from_dict(spec)
    assert field in e.value.field


def test_expression_plant_matches_hand_written_tf():
    P = UncertainPlant.from_expressions(["k*a"], ["1", "a + c", "0"], BOX)
    s = BOX.sample(20, "uniform", seed=0)
    w = np.logspace(-1, 2, 30)
    ours = np.asarray(P.freqresp(s, w))
    ref = np.stack([np.asarray(tf([k * a], [1.0, a + 0.5, 0.0]).freqresp(w)) for k, a in zip(s["k"], s["a"])])
    np.testing.assert_allclose(ours, ref, rtol=1e-12)


@pytest.mark.parametrize("text,msg", [
    ("__import__('os')", "not allowed"), ("k.real", "not allowed"), ("q*2", "unknown parameter"),
    ("k ^ 2", "operators"), ("'x'", "numeric"), ("k +", "valid"), ("k if a else 1", "not allowed"),
])
def test_expression_parser_rejects_everything_but_arithmetic(text, msg):
    with pytest.raises(QFTInputError, match=msg):
        parse_expression(text, {"k", "a"})


def test_powers_and_unary_minus():
    e = parse_expression("-k**2 + (a/2)", {"k", "a"})
    assert e({"k": 3.0, "a": 4.0}) == pytest.approx(-7.0)


def test_improper_plant_and_division_by_zero_rejected():
    with pytest.raises(QFTInputError, match="proper"):
        UncertainPlant.from_expressions(["1", "0", "0"], ["1", "a"], BOX)
    box = ParameterBox.from_dict({"a": {"range": [0.0, 1.0], "nominal": 0.5}})
    with pytest.raises(QFTInputError, match="not finite"):
        UncertainPlant.from_expressions(["1/a"], ["1", "1"], box)


def test_template_nominal_and_unstructured_radius():
    P = UncertainPlant.from_expressions(["k"], ["1", "a", "0"], BOX, radius=0.1)
    s = BOX.sample(4, "grid", include_nominal=True)
    T = compute_template(P, s, [1.0, 10.0])
    n = len(s["k"])
    assert T.points.shape == (2, n + 16 * n)
    nom = np.asarray(P.nominal().freqresp(np.array([1.0, 10.0])))
    np.testing.assert_allclose(T.nominal, nom, rtol=1e-12)
    rel = np.abs(T.points[:, n:].reshape(2, n, 16) / T.points[:, :n, None] - 1.0)
    np.testing.assert_allclose(rel, 0.1, rtol=1e-9)
    ph, mg = T.nichols()
    assert ph.shape == mg.shape == T.points.shape


def test_callable_plant_and_delay():
    box = ParameterBox.from_dict({"tau": {"range": [0.01, 0.05]}})
    P = UncertainPlant.from_expressions(["1"], ["1", "1"], box, delay="tau")
    s = box.sample(3, "grid")
    r = np.asarray(P.freqresp(s, np.array([2.0])))[:, 0]
    np.testing.assert_allclose(r, np.exp(-2j * s["tau"]) / (2j + 1), rtol=1e-12)
    Q = UncertainPlant.from_callable(lambda p: P.tf(p), box)
    np.testing.assert_allclose(np.asarray(Q.freqresp(s, [2.0]))[:, 0], r)
    with pytest.raises(QFTInputError, match="frequenc"):
        compute_template(P, s, [0.0, 1.0])
