"""The QFT sections of a config, parsed and validated into plain records, without JAX.

:func:`validate_config` gives every verdict :func:`qftjax.config.problem.parse_config` gives (the
same QFTInputError, key path and message, in the same order) and builds no JAX object: transfer
functions are NumPy coefficients (:class:`~qftjax.linear.margins.NpTF`), the plant an expression
record (:class:`PlantRecord`), the specs :class:`~qftjax.spec_records.SpecRecord`; the checks that
evaluate them (stability, tracking models, the step envelope, the plant at the box's corners) run
in NumPy, float64. :meth:`ProblemRecord.build` (``parse_config``) then builds the
:class:`~qftjax.config.problem.ProblemConfig` with its JAX transfer functions and plant.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from qftjax.config.budget import DEFAULT_STARTS, check_problem_budget
from qftjax.config.files import text_sha256
from qftjax.config.schema import boolean, check_keys, choice, integer, number, number_list, numeric_leaves, table
from qftjax.errors import QFTInputError
from qftjax.linear import kernels as K
from qftjax.linear.margins import NpTF
from qftjax.loop import FILTER_MODES, SampledLoop
from qftjax.plants import UncertainPlant
from qftjax.spec_records import SPEC_KINDS, SpecRecord, coefficients, parse_spec, require_normalisable
from qftjax.templates import check_frequencies
from qftjax.uncertainty import SAMPLING_METHODS, ParameterBox

QFT_SECTIONS = ("name", "description", "plant", "template", "design", "specs", "verification", "loop")

# [design.tune]: structure counts (optimize.structures) and tuner options (optimize.qft_tuner)
TUNE_STRUCTURE_KEYS = ("integrators", "real_zeros", "real_poles", "complex_zeros", "complex_poles",
                       "lead_lag", "notch", "proper")
_TUNE_INT = ("n_starts", "seed", "max_rounds", "n_sobol", "n_dense", "n_verify_random",
             "worst_case_random", "prefilter_plants", "n_outer", "n_inner", "lbfgs_steps", "n_screen",
             "n_screen_global", "n_polish")
_TUNE_KEYS = TUNE_STRUCTURE_KEYS + _TUNE_INT + ("margin_db", "learning_rate", "min_root_rad_s",
                                                "tracking_margin_db", "discrete", "prefilter",
                                                "search_box_decades", "max_root_multiple", "screen_pad",
                                                "tighten_margin_db")
_MOVED_TO_LOOP = {"rate_hz": "[loop] rate_hz", "derivative_filter_hz": "[loop] derivative_filter_hz",
                  "delay_samples": "[loop] computation_delay_samples",
                  "computation_delay_samples": "[loop] computation_delay_samples",
                  "filter_mode": "[loop] filter_mode", "prewarp_rad_s": "[loop] prewarp_rad_s"}

MIN_PHASE_STEP_DEG = 1e-3      # design.phase_step_deg: smallest bound-phase step (deg)


@dataclass(frozen=True)
class TemplateConfig:
    method: str = "grid"
    n: int = 10
    seed: int = 0


@dataclass(frozen=True)
class VerificationConfig:
    """``[verification]``: fresh random plants (and their seed), dense-grid size, step horizon (s;
    None = from TL's settling time)."""

    n_random: int = 1000
    seed: int = 1
    n_frequencies: int = 400
    step_time_s: float | None = None
    step_envelope: bool = True      # check the closed-loop steps against the TU/TL step envelope
    # rational loops: the closed-loop poles decide stability; true adds the Nyquist winding count
    # as a cross-check (both must say stable). A continuous loop with a delay always uses Nyquist.
    nyquist_cross_check: bool = False


@dataclass(frozen=True)
class PlantRecord:
    """``[plant]``, parsed and checked (the expressions at the nominal parameters and at the
    box's corners): the coefficient expressions as written, the parameter box, the delay and the
    unstructured radius (a number, or coefficients of a magnitude weight). :meth:`build` gives
    the :class:`~qftjax.plants.UncertainPlant` (with a JAX transfer function as the radius)."""

    num: Any
    den: Any
    delay: Any
    box: ParameterBox
    radius: float | NpTF = 0.0

    def build(self) -> UncertainPlant:
        radius: Any = self.radius
        if isinstance(radius, NpTF):
            from qftjax.linear.tf import TransferFunction
            radius = TransferFunction(radius.num, radius.den)
        return UncertainPlant.from_expressions(self.num, self.den, self.box, self.delay, radius, "plant")


@dataclass(frozen=True)
class ProblemRecord:
    """The QFT sections as :func:`validate_config` parsed them: :class:`ProblemConfig`'s fields
    with plain values (``plant``: a :class:`PlantRecord`, or the plant set a caller derived;
    ``specs``: :class:`~qftjax.spec_records.SpecRecord`; ``controller``/``prefilter``: NumPy
    coefficients). :meth:`build` makes the :class:`~qftjax.config.problem.ProblemConfig`."""

    name: str
    plant: PlantRecord | UncertainPlant
    specs: tuple[SpecRecord, ...]
    frequencies_rad_s: np.ndarray
    phase_step_deg: float
    controller: NpTF | None
    prefilter: NpTF | None
    tune: dict | None
    template: TemplateConfig
    verification: VerificationConfig
    loop: SampledLoop | None = None
    source: str = ""
    sha256: str = ""
    text: str = ""
    contains_recon: bool = False

    def build(self):
        """The :class:`~qftjax.config.problem.ProblemConfig` (JAX transfer functions, the plant)."""
        from qftjax.config.problem import build_problem
        return build_problem(self)


def tf_coefficients(d, field_name: str, proper: bool = False, stable: bool = False) -> NpTF:
    """A ``{num = [...], den = [...]}`` table → its coefficients, checked (``proper``: deg num <=
    deg den; ``stable``: every pole in Re(s) < 0)."""
    if not (isinstance(d, dict) and set(d) == {"num", "den"}):
        raise QFTInputError(field_name, d, "a table {num = [...], den = [...]} (descending powers)")
    for k in ("num", "den"):
        if not isinstance(d[k], list) or not d[k]:
            raise QFTInputError(f"{field_name}.{k}", d[k], "a non-empty list of numbers")
    num = np.asarray(number_list(d["num"], f"{field_name}.num"), float)
    den = np.asarray(number_list(d["den"], f"{field_name}.den"), float)
    if not np.any(den):
        raise QFTInputError(f"{field_name}.den", d["den"], "the denominator must not be zero")
    if len(num) > 21 or len(den) > 21:
        raise QFTInputError(field_name, d, "at most 21 coefficients (degree 20) in num and den")
    require_normalisable(num, den, field_name, d)
    t = coefficients(num, den)         # finite, a nonzero denominator: TransferFunction's checks pass
    if proper:
        n_deg, d_deg = K.degree(t.num), K.degree(t.den)
        if n_deg > d_deg:
            raise QFTInputError(field_name, d, f"a proper transfer function (numerator degree {n_deg} > "
                                f"denominator degree {d_deg})")
    if stable:
        require_stable(t, field_name, d)
    return t


def require_stable(t, field_name: str, shown=None) -> None:
    """Refuse a transfer function (a ``TransferFunction`` or coefficients) with a pole at
    Re(s) >= 0 (a prefilter, a spec model)."""
    p = np.asarray(K.roots(np.asarray(t.den, float), np)).reshape(-1)
    bad = p[np.real(p) >= -1e-12]
    if bad.size:
        raise QFTInputError(f"{field_name}.den", shown["den"] if isinstance(shown, dict) else shown,
                            f"a stable denominator (every pole in Re(s) < 0); poles at "
                            f"{[complex(round(z.real, 6), round(z.imag, 6)) for z in bad]}")


def magnitude(t, w) -> np.ndarray:
    """|t(jw)| of a continuous transfer function without delay (coefficients or a
    ``TransferFunction``), NumPy Horner evaluation."""
    s = 1j * np.asarray(w, float)
    return np.abs(K.polyval(np.asarray(t.num, float), s, np) / K.polyval(np.asarray(t.den, float), s, np))


def parse_loop(d) -> SampledLoop:
    """``[loop]`` → SampledLoop; omit ``derivative_filter_hz``/``prewarp_rad_s`` for none."""
    check_keys(d, ("rate_hz", "derivative_filter_hz", "filter_mode", "computation_delay_samples",
                   "prewarp_rad_s"), "loop")
    kw: dict[str, Any] = {}
    if "rate_hz" in d:
        kw["rate_hz"] = number(d["rate_hz"], "loop.rate_hz", lo=0, lo_open=True, unit="Hz")
    if "derivative_filter_hz" in d:
        kw["derivative_filter_hz"] = number(d["derivative_filter_hz"], "loop.derivative_filter_hz", lo=0,
                                            lo_open=True, unit="Hz")
    if "filter_mode" in d:
        kw["filter_mode"] = choice(d["filter_mode"], "loop.filter_mode", FILTER_MODES)
    if "computation_delay_samples" in d:
        kw["computation_delay_samples"] = integer(d["computation_delay_samples"],
                                                  "loop.computation_delay_samples", lo=0, hi=10)
    if "prewarp_rad_s" in d:
        v = d["prewarp_rad_s"]
        if v == 0 and not isinstance(v, bool):
            raise QFTInputError("loop.prewarp_rad_s", v, "a prewarp frequency > 0 rad/s; omit the key "
                                "for plain Tustin (0 is not accepted as 'off')")
        kw["prewarp_rad_s"] = number(v, "loop.prewarp_rad_s", lo=0, lo_open=True, unit="rad/s")
    return SampledLoop(**kw)


def parse_plant(plant_d) -> PlantRecord:
    """``[plant]`` → :class:`PlantRecord`, checked as :meth:`UncertainPlant.from_expressions`
    checks it (in NumPy)."""
    check_keys(plant_d, ("num", "den", "delay", "uncertainty_radius", "parameters"), "plant")
    params = plant_d.get("parameters")
    if isinstance(params, dict):
        for k, v in params.items():
            f = f"plant.parameters.{k}"
            if not (isinstance(k, str) and k.isidentifier() and not k.startswith("_")):
                raise QFTInputError(f, k, "a parameter name is an identifier (letters, digits, _)")
            if isinstance(v, dict):
                check_keys(v, ("nominal", "range"), f)
                if not v:
                    raise QFTInputError(f, v, "give 'nominal' and/or 'range'")
                if "range" in v and not (isinstance(v["range"], list) and len(v["range"]) == 2):
                    raise QFTInputError(f"{f}.range", v["range"], "[lower, upper]")
            elif not isinstance(v, (int, float)) or isinstance(v, bool):
                raise QFTInputError(f, v, "a number (fixed) or a table {nominal = ..., range = [lower, upper]}")
            if isinstance(v, dict):
                if "nominal" in v:
                    number(v["nominal"], f"{f}.nominal")
                if "range" in v:
                    number_list(v["range"], f"{f}.range", length=2)
            else:
                number(v, f)
            if isinstance(v, dict) and "range" in v:
                lo, hi = v["range"]
                if lo > hi:
                    raise QFTInputError(f"{f}.range", v["range"], "[lower, upper] with lower <= upper")
                if "nominal" in v and not lo <= v["nominal"] <= hi:
                    raise QFTInputError(f"{f}.nominal", v["nominal"], f"a nominal inside the range [{lo:g}, {hi:g}]")
    elif params is not None:
        raise QFTInputError("plant.parameters", params, "a table of parameters ([plant.parameters])")
    box = ParameterBox.from_dict(params, "plant.parameters")
    radius: float | NpTF
    r = plant_d.get("uncertainty_radius", 0.0)
    if isinstance(r, dict):
        radius = tf_coefficients(r, "plant.uncertainty_radius")
    else:
        radius = number(r, "plant.uncertainty_radius", lo=0.0)
    rec = PlantRecord(plant_d.get("num"), plant_d.get("den"), plant_d.get("delay", 0.0), box, radius)
    # the expression checks (a radius weight takes no part in them): the plant is not kept
    UncertainPlant.from_expressions(rec.num, rec.den, box, rec.delay, 0.0 if isinstance(radius, NpTF) else radius,
                                    "plant")
    return rec


def _parse_tune(tune, loop: SampledLoop | None) -> dict:
    check_keys(tune, _TUNE_KEYS, "design.tune", moved=_MOVED_TO_LOOP)
    for k, v in tune.items():
        f = f"design.tune.{k}"
        if k == "proper" or k == "discrete":
            boolean(v, f)
        elif k in TUNE_STRUCTURE_KEYS:
            integer(v, f, lo=0, hi=8)
        elif k in _TUNE_INT:
            integer(v, f, lo=1 if k in ("n_starts", "max_rounds") else 0)
        elif k in ("margin_db", "learning_rate"):
            number(v, f, lo=0.0)
        elif k == "min_root_rad_s":
            number(v, f, lo=0.0, lo_open=True, unit="rad/s")
        elif k == "tracking_margin_db":
            number(v, f, lo=0.0, hi=6.0, hi_open=True, unit="dB")
        elif k == "search_box_decades":
            number(v, f, lo=0.5, hi=30.0, unit="decades")
        elif k == "max_root_multiple":
            number(v, f, lo=1.0, hi=1e6, unit="times the highest design frequency")
        elif k == "screen_pad":
            number(v, f, lo=0.0, lo_open=True, hi=10.0, unit="natural-log units")
        elif k == "tighten_margin_db":
            if v is not False:      # false: the stage is off
                number(v, f, lo=0.0, hi=6.0, unit="dB (or false: off)")
        elif k == "prefilter":
            check_keys(v, TUNE_STRUCTURE_KEYS, f)
            for kk, vv in v.items():
                boolean(vv, f"{f}.{kk}") if kk == "proper" else integer(vv, f"{f}.{kk}", lo=0, hi=8)
            _check_prefilter_structure(v, f)
    if tune.get("discrete") and loop is None:
        raise QFTInputError("design.tune.discrete", True, "tuning the sampled loop needs a [loop] section "
                            "(rate_hz, derivative_filter_hz, ...); or set discrete = false")
    return dict(tune)


def _check_prefilter_structure(v: dict, field: str) -> None:
    """A tuned prefilter (``[design.tune.prefilter]``, the counts of optimize.structures with its
    prefilter defaults: no integrator, one real pole) is proper: zeros <= poles."""
    def n(key: str, default: int = 0) -> int:
        return int(v.get(key, default))

    if n("integrators"):
        raise QFTInputError(f"{field}.integrators", v["integrators"], "0: a prefilter has no integrators "
                            "(it is DC-gain normalised, F(0) = 1)")
    zeros = n("real_zeros") + 2 * n("complex_zeros") + n("lead_lag") + 2 * n("notch")
    poles = n("real_poles", 1) + 2 * n("complex_poles") + n("lead_lag") + 2 * n("notch")
    if zeros > poles:
        raise QFTInputError(field, f"{zeros} zeros > {poles} poles", "a proper prefilter: real_zeros + "
                            "2 complex_zeros <= real_poles (default 1) + 2 complex_poles (lead_lag and "
                            "notch add as many poles as zeros)")


def check_spec_models(s: SpecRecord, sd: dict, field: str) -> None:
    """Tracking models stable, TL <= TU at every design-relevant frequency; weights proper."""
    if s.kind == "tracking":
        assert s.upper is not None and s.lower is not None  # tracking: checked by parse_spec
        require_stable(s.upper, f"{field}.upper", sd["upper"])
        require_stable(s.lower, f"{field}.lower", sd["lower"])
        w = np.logspace(-3, 4, 141)
        tu, tl = magnitude(s.upper, w), magnitude(s.lower, w)
        bad = np.nonzero(tl > tu * (1 + 1e-9) + 1e-300)[0]
        if bad.size:
            raise QFTInputError(f"{field}.lower", sd["lower"], f"|lower| <= |upper| at every frequency (the lower "
                                f"tracking bound is above the upper one from {w[bad[0]]:.3g} rad/s: swapped?)")
        if np.all(tu <= tl * (1 + 1e-6)):
            raise QFTInputError(f"{field}.upper", sd["upper"], "|upper| above |lower| somewhere (upper and lower "
                                "are equal: no room for the plant uncertainty)")
    else:
        assert s.weight is not None  # non-tracking: checked by parse_spec
        if isinstance(s.weight, NpTF):
            n_deg, d_deg = K.degree(s.weight.num), K.degree(s.weight.den)
            if n_deg > d_deg:
                raise QFTInputError(f"{field}.weight", sd["weight"], f"a proper weight (numerator degree {n_deg} > "
                                    f"denominator degree {d_deg})")


def _parse_verification(v) -> VerificationConfig:
    check_keys(v, ("n_random", "seed", "n_frequencies", "step_time_s", "step_envelope", "nyquist_cross_check"),
               "verification",
               moved={"discrete": "the flown loop is described once, in [loop] (rate_hz, "
                                  "derivative_filter_hz, computation_delay_samples, prewarp_rad_s)"})
    kw: dict[str, Any] = {}
    if "n_random" in v:
        kw["n_random"] = integer(v["n_random"], "verification.n_random", lo=0)
    if "seed" in v:
        kw["seed"] = integer(v["seed"], "verification.seed", lo=0)
    if "n_frequencies" in v:
        kw["n_frequencies"] = integer(v["n_frequencies"], "verification.n_frequencies", lo=10)
    if "step_time_s" in v:
        kw["step_time_s"] = number(v["step_time_s"], "verification.step_time_s", lo=0, lo_open=True, unit="s")
    if "step_envelope" in v:
        kw["step_envelope"] = boolean(v["step_envelope"], "verification.step_envelope")
    if "nyquist_cross_check" in v:
        kw["nyquist_cross_check"] = boolean(v["nyquist_cross_check"], "verification.nyquist_cross_check")
    return VerificationConfig(**kw)


def check_step_envelope(specs, vcfg: VerificationConfig) -> None:
    """With ``[verification] step_envelope = true``: the TU/TL step envelope must be non-empty
    (step(TU) >= step(TL) - tolerance at every time up to the horizon), else every design fails
    the verifier's step check; raises naming the time and the gap. ``specs``: ``Spec`` or
    :class:`~qftjax.spec_records.SpecRecord` (NumPy step responses either way)."""
    tr = [s for s in specs if s.kind == "tracking"]
    if not (vcfg.step_envelope and tr):
        return
    from qftjax.linear.timeresp import STEP_TOL, settle_horizon, step_response
    horizon = vcfg.step_time_s or settle_horizon(tr[0].lower)
    t, yu = step_response(tr[0].upper, horizon, 1201)
    _, yl = step_response(tr[0].lower, horizon, 1201)
    gap = np.asarray(yu) - np.asarray(yl)
    j = int(np.argmin(gap))
    if gap[j] < -STEP_TOL:
        raise QFTInputError("verification.step_envelope", True,
                            f"a non-empty TU/TL step envelope: step(TU) < step(TL) by {-gap[j]:.4g} at "
                            f"t = {float(t[j]):.4g} s, so every design fails the step check; set "
                            "[verification] step_envelope = false (frequency-domain tracking only) or "
                            "change TU/TL")


def validate_config(raw: dict, *, plant: Any = None, extra_sections=(), text: str = "",
                    source: str = "") -> ProblemRecord:
    """Parse and validate the QFT sections of ``raw`` into a :class:`ProblemRecord` (no JAX).
    ``plant``: a plant set the caller derived (any object with a ``box``; then the file must not
    have ``[plant]``); ``extra_sections``: top-level names a caller parses itself."""
    check_keys(raw, tuple(QFT_SECTIONS) + tuple(extra_sections), "")
    for k in ("name", "description"):
        if k in raw and not isinstance(raw[k], str):
            raise QFTInputError(k, raw[k], "a string")
    if plant is None:
        if raw.get("plant") is None:
            raise QFTInputError("plant", None, "a [plant] section with num, den and [plant.parameters] is "
                                "required (a quadrotor study describes its [vehicle] instead: sims.study)")
        plant = parse_plant(raw["plant"])
    elif "plant" in raw:
        raise QFTInputError("plant", "[plant]", "the plant set is derived here; remove [plant]")

    loop = parse_loop(raw["loop"]) if "loop" in raw else None

    t_d = check_keys(raw.get("template", {}), ("method", "n", "seed"), "template")
    tcfg = TemplateConfig(choice(t_d.get("method", "grid"), "template.method", SAMPLING_METHODS),
                          integer(t_d.get("n", 10), "template.n", lo=1),
                          integer(t_d.get("seed", 0), "template.seed", lo=0))

    specs_d = raw.get("specs")
    if not isinstance(specs_d, list) or not specs_d:
        raise QFTInputError("specs", specs_d, "at least one [[specs]] table")
    for i, sd in enumerate(specs_d):
        table(sd, f"specs[{i}]")
        for k in ("weight", "upper", "lower"):
            if k in sd:
                numeric_leaves(sd[k], f"specs[{i}].{k}")
        kind = choice(sd.get("type"), f"specs[{i}].type", SPEC_KINDS)
        check_keys(sd, ("type", "name", "freq_range") + (("upper", "lower") if kind == "tracking" else ("weight",)),
                   f"specs[{i}]")
        if "name" in sd and not isinstance(sd["name"], str):
            raise QFTInputError(f"specs[{i}].name", sd["name"], "a string")
        if "freq_range" in sd and isinstance(sd["freq_range"], list) and len(sd["freq_range"]) == 2:
            lo, hi = sd["freq_range"]
            number(lo, f"specs[{i}].freq_range[0]", lo=0.0, unit="rad/s")
            if not (isinstance(hi, (int, float)) and not isinstance(hi, bool) and hi > lo):
                raise QFTInputError(f"specs[{i}].freq_range", sd["freq_range"], "[low, high] rad/s with low < high")
    specs = tuple(parse_spec(d, i) for i, d in enumerate(specs_d))
    for i, s in enumerate(specs):
        check_spec_models(s, specs_d[i], f"specs[{i}]")
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise QFTInputError("specs.name", names, "spec names must be unique (set name = ... on repeats)")

    d = raw.get("design")
    if d is None:
        raise QFTInputError("design", None, "a [design] section with frequencies_rad_s is required")
    check_keys(d, ("frequencies_rad_s", "phase_step_deg", "controller", "prefilter", "tune"), "design")
    if "frequencies_rad_s" not in d:
        raise QFTInputError("design.frequencies_rad_s", None, "a list of design frequencies in rad/s")
    if not isinstance(d["frequencies_rad_s"], list):
        raise QFTInputError("design.frequencies_rad_s", d["frequencies_rad_s"], "a list of numbers (rad/s)")
    number_list(d["frequencies_rad_s"], "design.frequencies_rad_s", min_length=0)
    freqs = check_frequencies(np.asarray(d["frequencies_rad_s"], float), "design.frequencies_rad_s")
    if np.any(np.diff(freqs) <= 0):
        raise QFTInputError("design.frequencies_rad_s", d["frequencies_rad_s"],
                            "strictly increasing frequencies (rad/s)")
    if freqs.size > 1000:
        raise QFTInputError("design.frequencies_rad_s", f"{freqs.size} frequencies", "at most 1000 design frequencies")
    step = number(d.get("phase_step_deg", 1.0), "design.phase_step_deg", lo=MIN_PHASE_STEP_DEG, hi=30, unit="deg")
    ctrl = tf_coefficients(d["controller"], "design.controller") if "controller" in d else None
    pre = (tf_coefficients(d["prefilter"], "design.prefilter", proper=True, stable=True)
           if "prefilter" in d else None)
    tune = d.get("tune")
    if tune is not None:
        tune = _parse_tune(table(tune, "design.tune"), loop)
    if ctrl is None and tune is None:
        raise QFTInputError("design.controller", None, "give a controller {num, den} or a [design.tune] table")

    vcfg = _parse_verification(raw.get("verification", {}))
    check_step_envelope(specs, vcfg)
    check_problem_budget(template_method=tcfg.method, template_n=tcfg.n, n_uncertain=len(plant.box.uncertain),
                         n_design_freqs=freqs.size, phase_step_deg=step, n_verify_random=vcfg.n_random,
                         n_verify_freqs=vcfg.n_frequencies,
                         n_starts=None if tune is None else int(tune.get("n_starts", DEFAULT_STARTS)))
    return ProblemRecord(str(raw.get("name", "unnamed")), plant, specs, freqs, step, ctrl, pre, tune,
                         tcfg, vcfg, loop, source, text_sha256(text) if text else "", text,
                         "[RECON]" in text)


__all__ = ["QFT_SECTIONS", "TUNE_STRUCTURE_KEYS", "PlantRecord", "ProblemRecord", "TemplateConfig",
           "VerificationConfig", "check_spec_models", "check_step_envelope", "magnitude", "parse_loop",
           "parse_plant", "require_stable", "tf_coefficients", "validate_config"]
