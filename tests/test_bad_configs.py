"""A corpus of bad configurations: every one is refused when the file is loaded, as a
QFTInputError naming the key path, before any costly work (no template, bound, verification or
simulation runs: stubs say so, not a clock). Each case is one small edit of a shipped config (the
paper study or a textbook problem). A handful run the real CLI in a subprocess (exit 2, one line
on stderr, no traceback, no output directory)."""
from __future__ import annotations

import ast
import copy
import math
import os
import subprocess
import sys
import tomllib

import pytest

from qftjax.config import shipped_config_text
from qftjax.errors import QFTInputError
from sims.study import STUDY_PRESETS, load_study, parse_study, validate_study

PAPER_TEXT = shipped_config_text("paper", STUDY_PRESETS)
PAPER = tomllib.loads(PAPER_TEXT)
TEXTBOOK = tomllib.loads(shipped_config_text("textbook_integrator", STUDY_PRESETS))
DELETE = object()


def edited(base: dict, path: str, value) -> dict:
    """``base`` with the dotted ``path`` set (list indices are integers; tables are created;
    ``DELETE`` removes the key)."""
    raw = copy.deepcopy(base)
    node, parts = raw, path.split(".")
    for p in parts[:-1]:
        if isinstance(node, list) and p.isdigit() and int(p) < len(node):
            node = node[int(p)]
        elif isinstance(node, dict):
            node = node.setdefault(p, {})
        else:                       # an earlier random edit replaced this table: nothing to edit
            return raw
    if isinstance(node, list):
        if not (parts[-1].isdigit() and int(parts[-1]) < len(node)):
            return raw
        last = int(parts[-1])
    elif isinstance(node, dict):
        last = parts[-1]
    else:
        return raw
    if value is DELETE:
        del node[last]
    else:
        node[last] = value
    return raw


P, T = "paper", "textbook"
TR = next(i for i, sp in enumerate(PAPER["specs"]) if sp["type"] == "tracking")     # the tracking spec
STABLE_TF = {"num": [3.0], "den": [1.0, 3.0]}
# (base, dotted path, value, expected key path in the error [prefix match], what it exercises)
CASES = [
    # plant (textbook problem: explicit [plant])
    (T, "plant.num", ["__import__('os').system('echo pwned')"], "plant.num[0]", "call refused"),
    (T, "plant.num", ["k.__class__"], "plant.num[0]", "attribute access"),
    (T, "plant.num", ["9**9**9"], "plant.num[0]", "huge power"),
    (T, "plant.num", ["-" * 5000 + "k"], "plant.num[0]", "deeply nested unary"),
    (T, "plant.num", ["(" * 300 + "k" + ")" * 300], "plant.num[0]", "nested parentheses"),
    (T, "plant.num", ["k" + "*k" * 600], "plant.num[0]", "too many terms"),
    (T, "plant.num", ["[k for k in ()]"], "plant.num[0]", "comprehension"),
    (T, "plant.num", ["lambda: 0"], "plant.num[0]", "lambda"),
    (T, "plant.num", ["1e999"], "plant.num[0]", "infinite constant"),
    (T, "plant.num", ["k*b"], "plant.num[0]", "unknown parameter"),
    (T, "plant.num", ["k", "1", "1", "1"], "plant", "improper plant"),
    (T, "plant.num", "k*a", "plant.num", "string where a list belongs"),
    (T, "plant.den", ["0", "a", "0"], "plant.den[0]", "zero leading coefficient"),
    (T, "plant.den", ["1", "a", "0"] + ["1"] * 0 + [], None, "valid control (not refused)"),
    (T, "plant.num", ["k/(a-3)"], "plant", "division by zero inside the box"),
    (T, "plant.delay", -0.1, "plant.delay", "negative delay"),
    (T, "plant.parameters.k", {"nominal": 20.0, "range": [1.0, 10.0]}, "plant.parameters.k.nominal",
     "nominal outside its range"),
    (T, "plant.parameters.k", {"nominal": 3.0, "range": [10.0, 1.0]}, "plant.parameters.k.range", "inverted range"),
    (T, "plant.parameters.k", {"nominal": math.nan, "range": [1.0, 10.0]}, "plant.parameters.k.nominal", "NaN"),
    (T, "plant.parameters.k", {"nominal": 3.0, "range": [1.0, math.inf]}, "plant.parameters.k.range[1]", "inf"),
    (T, "plant.parameters.k", {"nominal": 3.0, "range": "1:10"}, "plant.parameters.k.range", "string range"),
    (T, "plant.parameters.k", {"nominal": "3", "range": [1.0, 10.0]}, "plant.parameters.k.nominal", "string"),
    (T, "plant.parameters.k", {"nominl": 3.0}, "plant.parameters.k.nominl", "unknown key"),
    (T, "plant.parameters", [1, 2], "plant.parameters", "list where a table belongs"),
    (T, "plant.uncertainty_radius", -0.1, "plant.uncertainty_radius", "negative radius"),
    (T, "plant.dely", 0.1, "plant.dely", "unknown plant key"),
    # template
    (T, "template.n", 10 ** 6, "template.n", "10^12-plant grid"),
    (P, "template.n", 10 ** 6, "template.n", "10^12-plant grid (vehicle)"),
    (P, "template.n", 0, "template.n", "zero samples"),
    (P, "template.method", "lhs", "template.method", "unknown method"),
    (P, "template.n", 10.5, "template.n", "float count"),
    # design
    (P, "design.frequencies_rad_s", [1.0, 0.5, 2.0], "design.frequencies_rad_s", "non-increasing"),
    (P, "design.frequencies_rad_s", [0.0, 1.0], "design.frequencies_rad_s", "zero frequency"),
    (P, "design.frequencies_rad_s", "1, 2", "design.frequencies_rad_s", "string"),
    (P, "design.phase_step_deg", 0.0, "design.phase_step_deg", "zero phase step"),
    (P, "design.prefilter", {"num": [3.0], "den": [1.0, -3.0]}, "design.prefilter.den", "unstable prefilter 3/(s-3)"),
    (P, "design.prefilter", {"num": [1.0], "den": [1.0, 0.0]}, "design.prefilter.den", "prefilter integrator"),
    (P, "design.prefilter", {"num": [1.0, 2.0, 3.0], "den": [1.0, 3.0]}, "design.prefilter", "improper prefilter"),
    (P, "design.controller", {"num": [1.0], "den": [0.0]}, "design.controller.den", "zero denominator"),
    (P, "design.controller", {"num": [1.0], "den": [1.0, 0.0], "gain": 2}, "design.controller", "extra key"),
    (P, "design.controller", [0.38, 0.76], "design.controller", "list where a table belongs"),
    (P, "design.controler", STABLE_TF, "design.controler", "misspelt key"),
    (P, "design.axis", "yaw", "design.axis", "unknown axis"),
    # tune
    (P, "design.tune.n_start", 8, "design.tune.n_start", "typo n_start"),
    (P, "design.tune.n_starts", 10 ** 9, "design.tune.n_starts", "10^9 starts"),
    (P, "design.tune.n_starts", 0, "design.tune.n_starts", "zero starts"),
    (P, "design.tune.real_zeros", -1, "design.tune.real_zeros", "negative structure count"),
    (P, "design.tune.learning_rate", "fast", "design.tune.learning_rate", "string"),
    (P, "design.tune", [1], "design.tune", "list where a table belongs"),
    # specs
    (P, "specs.0.type", "stabilty", "specs[0].type", "unknown spec type"),
    (P, "specs.0.wieght", 1.2, "specs[0].wieght", "unknown spec key"),
    (P, "specs.0.weight", -1.2, "specs[0].weight", "negative weight"),
    (P, "specs.0.weight", math.nan, "specs[0].weight", "NaN weight"),
    (P, "specs.1.weight", {"num": [1.5, 0.0, 0.0], "den": [1.0, 5.0]}, "specs[1].weight", "improper weight"),
    (P, f"specs.{TR}.lower", {"num": [4.166666666666667, 25.0], "den": [1.0, 8.0, 25.0]}, f"specs[{TR}]",
     "swapped tracking bounds"),
    (P, f"specs.{TR}.upper", {"num": [100.0], "den": [1.0, 17.0, 80.0, 100.0]}, f"specs[{TR}]", "lower above upper"),
    (P, f"specs.{TR}.lower", {"num": [1.0], "den": [1.0, -1.0]}, f"specs[{TR}].lower.den", "unstable tracking model"),
    (P, f"specs.{TR}.upper", {"num": [1.0, 0.0, 0.0], "den": [1.0, 1.0]}, f"specs[{TR}].upper", "improper TU"),
    (P, "specs.0.freq_range", [10.0, 1.0], "specs[0].freq_range", "inverted freq range"),
    (P, "specs", [], "specs", "no specs"),
    # verification
    (P, "verification.n_random", 10 ** 12, "verification.n_random", "10^12 verification plants"),
    (P, "verification.n_random", -1, "verification.n_random", "negative count"),
    (P, "verification.step_time_s", -1.0, "verification.step_time_s", "negative step time"),
    (P, "verification.n_frequencies", 5, "verification.n_frequencies", "too few frequencies"),
    (P, "verification.discrete", True, "verification.discrete", "moved key"),
    # loop
    (P, "loop.derivative_filter_hz", -20.0, "loop.derivative_filter_hz", "negative filter"),
    (P, "loop.derivative_filter_hz", 250.0, "loop.derivative_filter_hz", "filter above Nyquist"),
    (P, "loop.computation_delay_samples", -1, "loop.computation_delay_samples", "negative delay"),
    (P, "loop.prewarp_rad_s", -1.0, "loop.prewarp_rad_s", "negative prewarp"),
    (P, "loop.prewarp_rad_s", 5000.0, "loop.prewarp_rad_s", "prewarp above Nyquist"),
    (P, "loop.rate_hz", "400", "loop.rate_hz", "string rate"),
    (P, "loop.rate_hz", 150.0, "sim.pos_rate_hz", "attitude rate not a multiple of the position rate"),
    # fuzzy
    (P, "fuzzy.x.error_breakpoints", [-1.0, 0.0, -0.5, 0.5, 1.0], "fuzzy.x.error_breakpoints", "non-increasing"),
    (P, "fuzzy.x.rules", [[0] * 5] * 4, "fuzzy.x.rules", "4x5 rule table"),
    (P, "fuzzy.x.rules", [[3] * 5] * 5, "fuzzy.x.rules", "rule outside -2..2"),
    (P, "fuzzy.x.rules", [[0.5] * 5] * 5, "fuzzy.x.rules", "non-integer rules"),
    (P, "fuzzy.x.defuzz", "mom", "fuzzy.x.defuzz", "unknown defuzz"),
    (P, "fuzzy.x.error_range_m", 0.0, "fuzzy.x.error_range_m", "zero range"),
    (P, "fuzzy.x.output_range_deg", [15.0, -15.0], "fuzzy.x.output_range_deg", "inverted output range"),
    (P, "fuzzy.masss", 1.5, "fuzzy.masss", "unknown key"),
    (P, "fuzzy.mass_kg", -1.0, "fuzzy.mass_kg", "negative mass"),
    # vehicle
    (P, "vehicle.mass", -1.5, "vehicle.mass", "negative mass"),
    (P, "vehicle.iyy", 0.0, "vehicle.iyy", "zero inertia"),
    (P, "vehicle.mass", {"nominal": 1.5, "range": [1.6, 1.4]}, "vehicle.mass.range", "inverted range"),
    (P, "vehicle.mass", {"nominal": 1.7, "range": [1.4, 1.6]}, "vehicle.mass.range", "nominal outside range"),
    (P, "vehicle.mass", math.nan, "vehicle.mass", "NaN"),
    (P, "vehicle.mass", "1.5", "vehicle.mass", "string mass"),
    (P, "vehicle.masss", 1.5, "vehicle.masss", "typo masss"),
    (P, "vehicle.frame", "h", "vehicle.frame", "unknown frame"),
    (P, "vehicle.omega_max", 100.0, "vehicle.omega_max", "cannot hover"),
    (P, "vehicle", [1, 2], "vehicle", "list where a table belongs"),
    # wind
    (P, "wind.turbulence", "extreme", "wind.turbulence", "unknown Dryden level"),
    (P, "wind.mean_speed_kmh", -5.0, "wind.mean_speed_kmh", "negative wind"),
    (P, "wind.gust_duration_s", 0.0, "wind.gust_duration_s", "zero gust"),
    (P, "wind.direction_deg", "north", "wind.direction_deg", "string heading"),
    (P, "wind.mean_sped_kmh", 1.0, "wind.mean_sped_kmh", "typo"),
    # sensors
    (P, "sensors.pos_noise_m", -0.1, "sensors.pos_noise_m", "negative noise"),
    (P, "sensors.lowpass_hz", 1000.0, "sensors.lowpass_hz", "low-pass above Nyquist"),
    (P, "sensors.lowpas_hz", 20.0, "sensors.lowpas_hz", "typo"),
    # sim
    (P, "sim.substeps", -1, "sim.substeps", "negative substeps"),
    (P, "sim.substeps", 10 ** 8, "sim.substeps", "10^8 substeps"),
    (P, "sim.duration_s", 0.0, "sim.duration_s", "zero duration"),
    (P, "sim.pos_rate_hz", 150.0, ("sim.pos_rate_hz", "navigation.rate_hz"), "rate not a divisor"),
    (P, "sim.dtype", "float16", "sim.dtype", "unknown dtype"),
    (P, "sim.chunk_size", 0, "sim.chunk_size", "zero chunk"),
    (P, "sim.max_sat_fraction", 2.0, "sim.max_sat_fraction", "fraction above 1"),
    (P, "sim.att_rate_hz", 400.0, "sim.att_rate_hz", "moved key"),
    # attitude
    (P, "attitude.yaw_rate_p", -1.0, "attitude.yaw_rate_p", "negative gain"),
    (P, "attitude.torque_max_nm", [1.0, -1.0, 1.0], "attitude.torque_max_nm[1]", "negative limit"),
    (P, "attitude.yaw_rate_pp", 1.0, "attitude.yaw_rate_pp", "typo"),
    # arducopter
    (P, "arducopter.preset", "solo", "arducopter.preset", "unknown preset"),
    (P, "arducopter.overrides.ATC_FOO", 1.0, "arducopter.overrides.ATC_FOO", "unknown parameter name"),
    (P, "arducopter.overrides.WPNAV_ACCEL", -250.0, "arducopter.overrides.WPNAV_ACCEL", "negative WPNAV_ACCEL"),
    (P, "arducopter.overrides.ATC_RAT_PIT_P", "x", "arducopter.overrides.ATC_RAT_PIT_P", "string gain"),
    (P, "arducopter.param_file", "/nonexistent/copter.param", "arducopter.param_file", "missing .param file"),
    # scenarios
    (P, "scenarios.sqaure", {"side_m": 20.0}, "scenarios.sqaure", "misspelt scenario table"),
    (P, "scenarios.square.speed_m_s", -1.5, "scenarios.square.speed_m_s", "negative speed"),
    (P, "scenarios.square.n_plants", 10 ** 9, "scenarios.square.n_plants", "10^9 simulations"),
    (P, "scenarios.step.amplitudes_deg", [90.0], "scenarios.step.amplitudes_deg", "step beyond the gimbal"),
    (P, "scenarios.disturbance.rotor", 7, "scenarios.disturbance.rotor", "no rotor 7"),
    (P, "scenarios.hover.duration_s", 0.0, "scenarios.hover.duration_s", "zero duration"),
    (P, "scenarios.hover", [1], "scenarios.hover", "list where a table belongs"),
    # top level
    (P, "vehicl", {"mass": 1.5}, "vehicl", "misspelt section"),
    (P, "name", 3, "name", "number name"),
    # certify
    (P, "certify.epsilon", 1.5, "certify.epsilon", "epsilon above 1"),
    (P, "certify.n_samples", 0, "certify.n_samples", "zero samples"),
    (P, "certify.executor", "slurm", "certify.executor", "unknown executor"),
    (P, "certify.epsilonn", 0.01, "certify.epsilonn", "typo"),
]
REFUSED = [c for c in CASES if c[3] is not None]


def test_corpus_size():
    assert len(REFUSED) >= 60


# the costly work a config leads to: none of it may run while a config is loaded and refused
HEAVY_WORK = [("qftjax.templates", "compute_template"), ("qftjax.bounds", "compute_bounds"),
              ("qftjax.verify", "verify"), ("qftjax.verify", "verification_samples"),
              ("sims.rollout", "rollout"), ("sims.rollout", "simulate"), ("sims.rollout", "simulate_chunked")]


@pytest.fixture
def heavy_work_calls(monkeypatch):
    """Replace every entry point of HEAVY_WORK (in each project module holding it, so ``from x
    import f`` copies too) and ``ProblemConfig.template_samples`` by a stub that records the call
    and raises: the list of calls made (empty when loading did no template, bound, verification
    or simulation)."""
    import importlib

    from qftjax.config.problem import ProblemConfig
    calls, stubs = [], {}

    def project_modules():
        return [m for m in list(sys.modules.values())
                if getattr(m, "__name__", "").split(".")[0] in ("qftjax", "sims", "optimize", "experiments")]

    def stub(name):
        def refuse(*args, **kwargs):
            calls.append(name)
            raise AssertionError(f"{name} ran while the config was being loaded")
        return refuse
    for modname, attr in HEAVY_WORK:
        real = getattr(importlib.import_module(modname), attr)
        stubs[attr, modname] = (stub(f"{modname}.{attr}"), real)
        for mod in project_modules():
            if getattr(mod, attr, None) is real:
                monkeypatch.setattr(mod, attr, stubs[attr, modname][0])
    monkeypatch.setattr(ProblemConfig, "template_samples", stub("ProblemConfig.template_samples"))
    yield calls
    # a module first imported during the test bound a stub: give it the real function back
    for (attr, _), (fake, real) in stubs.items():
        for mod in project_modules():
            if getattr(mod, attr, None) is fake:
                setattr(mod, attr, real)


@pytest.mark.parametrize("base,path,value,field,what", CASES, ids=[f"{c[1]}:{c[4]}" for c in CASES])
def test_bad_config_refused_at_load(base, path, value, field, what, heavy_work_calls):
    raw = edited(PAPER if base == P else TEXTBOOK, path, value)
    if field is None:
        parse_study(raw)
        assert heavy_work_calls == []
        return
    with pytest.raises(QFTInputError) as e:
        parse_study(raw)
    assert heavy_work_calls == [], "refused, but only after costly work"
    assert e.value.field.startswith(field if isinstance(field, tuple) else (field,)), (e.value.field, str(e.value))
    text = str(e.value)
    assert "\n" not in text and len(text) < 2000
    for internal in ("transfer function denominator", "transfer function coefficients"):
        assert internal not in text


def _verdict(parse, raw):
    """(field, message) of the QFTInputError ``parse(raw)`` raises, None when it accepts."""
    try:
        parse(raw)
    except QFTInputError as exc:
        return exc.field, str(exc)
    return None


@pytest.mark.parametrize("base,path,value,field,what", CASES, ids=[f"{c[1]}:{c[4]}" for c in CASES])
def test_check_path_gives_the_same_verdicts(base, path, value, field, what):
    """``validate_study`` (no JAX object built: what ``qftjax config check`` runs) refuses what
    ``parse_study`` refuses, with the same key path and message, and accepts what it accepts."""
    raw = edited(PAPER if base == P else TEXTBOOK, path, value)
    assert _verdict(validate_study, raw) == _verdict(parse_study, raw)


@pytest.mark.parametrize("path", ["vehicle.masss", "design.tune.n_start", "scenarios.sqaure", "fuzzy.x.defuz"])
def test_unknown_keys_say_did_you_mean(path):
    with pytest.raises(QFTInputError) as e:
        parse_study(edited(PAPER, path, {} if path.startswith("scenarios") else 1))
    assert "did you mean" in e.value.allowed


def test_memory_refusal_names_an_estimate():
    with pytest.raises(QFTInputError) as e:
        parse_study(edited(PAPER, "template.n", 10 ** 6))
    assert "1e+12 plants" in e.value.allowed and "iB of memory" in e.value.allowed


def test_malicious_expression_is_never_executed(tmp_path):
    marker = tmp_path / "pwned"
    raw = edited(TEXTBOOK, "plant.num", [f"__import__('pathlib').Path({str(marker)!r}).touch()"])
    with pytest.raises(QFTInputError):
        parse_study(raw)
    assert not marker.exists()


# ------------------------------------------------------------------ whole files
FILE_CASES = [
    ("syntax", b"name = \"x\"\n[design\nfoo = 1\n", "config"),
    ("unterminated", b"name = \"x\n", "config"),
    ("empty", b"", "config"),
    ("comments_only", b"# nothing here\n\n", "config"),
    ("not_utf8", PAPER_TEXT.encode().replace(b"paper-pitch", b"paper-\xff\xfe"), "--config"),
    ("binary", bytes(range(256)), "--config"),
    ("deep_tables", ("x = " + "[" * 2000 + "]" * 2000 + "\n").encode(), "config"),
]


@pytest.mark.parametrize("name,content,field", FILE_CASES, ids=[c[0] for c in FILE_CASES])
def test_bad_files_refused(tmp_path, name, content, field):
    f = tmp_path / f"{name}.toml"
    f.write_bytes(content)
    with pytest.raises(QFTInputError) as e:
        load_study(str(f))
    assert e.value.field == field
    assert str(f) in e.value.one_line() or str(f) in str(e.value)


def test_missing_file_and_directory_refused(tmp_path):
    for path in (tmp_path / "missing.toml", tmp_path):
        with pytest.raises(QFTInputError) as e:
            load_study(str(path))
        assert e.value.field == "--config"
    with pytest.raises(QFTInputError):
        load_study("../../etc/passwd")


def test_errors_name_the_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(PAPER_TEXT.replace("omega_max = 838.0", "omega_max = -838.0"))
    with pytest.raises(QFTInputError) as e:
        load_study(str(f))
    line = e.value.one_line()
    assert line.startswith(str(f)) and "vehicle.omega_max" in line and "-838" in line


# ------------------------------------------------------------------ the real CLI
CLI_CASES = [
    ("design", ("[scenarios.square]", "[scenarios.sqaure]"), "scenarios.sqaure"),
    ("design", ("prefilter = { num = [3], den = [1, 3] }", "prefilter = { num = [3], den = [1, -3] }"),
     "design.prefilter.den"),
    ("run", ("n = 10\n", "n = 1000000\n"), "template.n"),
    ("sweep", ("mass = { nominal = 1.5", "mass = { nominal = \"1.5\""), "vehicle.mass.nominal"),
    ("config", ("turbulence = \"light\"", "turbulence = \"extreme\""), "wind.turbulence"),
]


@pytest.mark.parametrize("command,edit,field", CLI_CASES, ids=[c[0] + ":" + c[2] for c in CLI_CASES])
def test_cli_bad_config_exit_2_one_line(tmp_path, command, edit, field):
    f = tmp_path / "bad.toml"
    assert edit[0] in PAPER_TEXT
    f.write_text(PAPER_TEXT.replace(edit[0], edit[1], 1))
    out = tmp_path / "out" / "result"
    argv = {"design": ["design", "--config", str(f), "--out", str(out)],
            "run": ["run", "--config", str(f), "--out", str(out)],
            "sweep": ["sweep", "--config", str(f), "--vary", "vehicle.iyy.range.1=0.035:0.04:2", "--out", str(out)],
            "config": ["config", "check", str(f)]}[command]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    r = subprocess.run([sys.executable, "-m", "experiments.cli", *argv], capture_output=True, text=True,
                       timeout=300, env=env)
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert lines and "Traceback" not in r.stderr
    last = lines[-1]
    assert last.startswith(f"qftjax {command}: error: {f}: {field}"), last
    assert "got" in last
    assert not (tmp_path / "out").exists(), "an output directory was left behind"


# ------------------------------------------------------------------ property-based
from hypothesis import HealthCheck, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from qftjax.config import parse_toml  # noqa: E402
from qftjax.plants import parse_expression  # noqa: E402

NAMES = ("a", "b", "k")


def _exprs():
    leaf = st.one_of(st.sampled_from(NAMES),
                     st.floats(0.01, 100.0, allow_nan=False).map(lambda x: repr(round(x, 6))),
                     st.integers(0, 50).map(str))

    def extend(inner):
        return st.one_of(
            st.tuples(inner, st.sampled_from(["+", "-", "*", "/"]), inner).map(lambda t: f"({t[0]} {t[1]} {t[2]})"),
            inner.map(lambda e: f"-{e}"),
            st.tuples(inner, st.integers(0, 3)).map(lambda t: f"({t[0]})**{t[1]}"))
    return st.recursive(leaf, extend, max_leaves=12)


@settings(max_examples=150, deadline=None)
@given(text=_exprs(), a=st.floats(0.5, 5.0), b=st.floats(0.5, 5.0), k=st.floats(0.5, 5.0))
def test_expressions_evaluate_like_python(text, a, b, k):
    params = {"a": a, "b": b, "k": k}
    try:
        ref = eval(text, {"__builtins__": {}}, dict(params))    # reference: our own generated grammar only
    except (ZeroDivisionError, OverflowError):
        assume(False)
    assume(isinstance(ref, (int, float)) and math.isfinite(ref))
    e = parse_expression(text, set(NAMES), "plant.num[0]")
    got = float(e(params))
    assert math.isclose(got, ref, rel_tol=1e-9, abs_tol=1e-9 * max(1.0, abs(ref))), (text, got, ref)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=80) | st.from_regex(r"[\w\s\(\)\*\+\-/\.\[\]'\",:=<>!~%&|^@]{0,60}", fullmatch=True))
def test_random_text_never_escapes_as_other_errors(text):
    """Any text: a QFTInputError or a small arithmetic tree, found without evaluating anything
    (parsing cannot run long: it never computes, and what it accepts is bounded)."""
    from unittest import mock

    from qftjax import plants
    with mock.patch.object(plants, "_eval", side_effect=AssertionError("parsing evaluated the expression")):
        try:
            e = parse_expression(text, set(NAMES), "plant.num[0]")
        except QFTInputError:
            return
    nodes = list(ast.walk(e.tree))
    assert len(nodes) <= plants.MAX_EXPRESSION_NODES and _depth(e.tree) <= plants.MAX_EXPRESSION_DEPTH
    assert all(isinstance(n, (ast.BinOp, ast.UnaryOp, ast.Name, ast.Constant, ast.operator, ast.unaryop, ast.Load))
               for n in nodes), ast.dump(e.tree)
    assert e.names <= set(NAMES)


def _depth(node) -> int:
    return 1 + max((_depth(c) for c in ast.iter_child_nodes(node)), default=0)


_JUNK = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 20, 10 ** 20),
                  st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
                  st.lists(st.integers(-3, 3) | st.floats(-5, 5) | st.text(max_size=3), max_size=6),
                  st.dictionaries(st.text(max_size=6), st.integers(-3, 3) | st.text(max_size=3), max_size=3))


def _paths(node, prefix=""):
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            p = f"{prefix}.{k}" if prefix else k
            out.append(p)
            out += _paths(v, p)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            p = f"{prefix}.{i}"
            out.append(p)
            out += _paths(v, p)
    return out


PAPER_PATHS = [p for p in _paths(PAPER) if not p.startswith(("description",))]
TEXTBOOK_PATHS = _paths(TEXTBOOK)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_random_config_edits_raise_only_input_errors(data):
    textbook = data.draw(st.booleans())
    base, paths = (TEXTBOOK, TEXTBOOK_PATHS) if textbook else (PAPER, PAPER_PATHS)
    raw = base
    for _ in range(data.draw(st.integers(1, 2))):
        raw = edited(raw, data.draw(st.sampled_from(paths)), data.draw(_JUNK))
    try:
        parse_study(raw)
    except QFTInputError as exc:
        assert exc.field and "\n" not in exc.one_line()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_random_config_edits_same_verdict_without_jax_objects(data):
    """Random edits: the JAX-free validation and the full parse agree (refusal, key, message)."""
    textbook = data.draw(st.booleans())
    base, paths = (TEXTBOOK, TEXTBOOK_PATHS) if textbook else (PAPER, PAPER_PATHS)
    raw = base
    for _ in range(data.draw(st.integers(1, 2))):
        raw = edited(raw, data.draw(st.sampled_from(paths)), data.draw(_JUNK))
    try:
        expected = _verdict(parse_study, raw)
    except Exception as exc:        # a non-QFTInputError failure: the check path fails alike
        with pytest.raises(type(exc)):
            validate_study(raw)
        return
    assert _verdict(validate_study, raw) == expected


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=200).map(lambda b: b.decode("latin-1")))
def test_random_toml_text_raises_only_input_errors(text):
    try:
        raw = parse_toml(text, "junk.toml")
    except QFTInputError:
        return
    try:
        parse_study(raw)
    except QFTInputError:
        pass


@pytest.mark.parametrize("tf", [{"num": [[0]], "den": [1, 2]}, {"num": [], "den": [1]}, {"num": [0], "den": [1, 1]},
                                {"num": [1], "den": [0, 0]}, {"num": [1], "den": [1, float("nan")]}])
def test_degenerate_weight_transfer_functions_are_input_errors(tf):
    """Found by the random-edit test: nested, empty, all-zero or non-finite num/den."""
    from qftjax.specs import Weight
    with pytest.raises(QFTInputError, match=r"specs\[2\]\.lower"):
        Weight.parse(tf, "specs[2].lower")


# Fresh bad inputs found by setting every key of the shipped configs to each of a list of junk
# values (huge integers, subnormal and huge floats, tables): each crashed with a Python error
# (TypeError, OverflowError, ZeroDivisionError, LinAlgError) before; now refused at load, naming
# the key, the same way with and without the JAX objects.
FRESH_BAD = [
    ("paper", "wind.turbulence", {"a": 1}, "wind.turbulence"),
    ("paper", "navigation.gps_v_noise_m", 1e300, "navigation.gps_v_noise_m"),
    ("paper", "navigation.accel_noise_m_s2", 10 ** 400, "navigation.accel_noise_m_s2"),
    ("paper", "navigation.gps_rate_hz", 1e-320, "navigation.gps_rate_hz"),
    ("paper", "sim.pos_rate_hz", 1e-320, "sim.pos_rate_hz"),
    ("paper", "sim.remat_segment_s", 1e-320, "sim.remat_segment_s"),
    ("paper", "sim.substeps", 10 ** 30, "sim.substeps"),
    ("paper", "design.phase_step_deg", 1e-320, "design.phase_step_deg"),
    ("paper", "design.prefilter.den.0", 1e-320, "design.prefilter.den"),
    ("paper", "specs.2.lower.den.0", 1e-320, "specs[2].lower.den"),
    ("paper", "specs.1.weight.den.0", 1e-320, "specs[1].weight.den"),
    ("paper", "scenarios.step.n_plants", 10 ** 30, "scenarios.step.n_plants"),
    ("paper", "scenarios.step.amplitudes_deg.0", 10 ** 400, "scenarios.step.amplitudes_deg"),
    ("paper", "verification.n_random", 10 ** 30, "verification.n_random"),
    ("paper", "fuzzy.yaw_p", 10 ** 400, "fuzzy.yaw_p"),
    ("textbook", "template.n", 10 ** 30, "template.n"),
]


@pytest.mark.parametrize("base,path,value,field", FRESH_BAD, ids=[c[1] for c in FRESH_BAD])
def test_fresh_bad_inputs_refused_naming_the_key(base, path, value, field):
    raw = edited(PAPER if base == "paper" else TEXTBOOK, path, value)
    for fn in (validate_study, parse_study):
        with pytest.raises(QFTInputError) as e:
            fn(raw)
        assert e.value.field == field, (fn.__name__, e.value.one_line())
    assert _verdict(validate_study, raw) == _verdict(parse_study, raw)


def test_integer_beyond_the_float_range_is_a_plant_coefficient_error_not_a_crash():
    raw = edited(TEXTBOOK, "plant.num.0", 10 ** 400)
    with pytest.raises(QFTInputError) as e:
        validate_study(raw)
    assert e.value.field.startswith("plant.num") and "finite" in e.value.one_line()
    validate_study(edited(TEXTBOOK, "plant.den.0", -2 ** 63 - 1))       # a large but finite coefficient
