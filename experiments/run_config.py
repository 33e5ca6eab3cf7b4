"""The effective config of ``qftjax run``: the chosen file, with ``--quick`` sample counts and a
``--seed`` applied to its raw TOML, written back as text so every tool (the study loader, the
``[tuning]`` reader, the stage cache) sees one config with one SHA-256."""
from __future__ import annotations

import copy

from qftjax.config import parse_toml
from qftjax.config.toml_write import dumps, provenance_header, set_dotted
from qftjax.errors import QFTInputError
from sims.study import load_study, parse_study

# --quick: a smoke-test configuration, NOT a result. It makes the whole study finish in a few
# minutes on 2 CPU cores (issue 14: <= 4 min cold); every stage still runs for real on these
# counts. A cold run is compile-bound (one XLA compilation of a rollout is ~15-20 s on 2 cores, its
# run well under a second at these batch sizes), so the values below minimise the number of
# *distinct* compiled programs as much as the sample counts:
#  - one flight length for every scenario (see _align_quick_durations) and two samples per
#    scenario case, so the gimbal cases (step, hanging mass on the gimbal) share one compiled
#    rollout per stack and the free-flight cases (hanging mass in hover, square, hover) another;
#    the hanging mass in hover is flown in [wind] (wind = true) for that reason (the turbulence
#    filters are a static part of the program) -- which also makes the tuning's three training
#    windows one compiled gradient;
#  - a 2 m square (S-curve jerk 3 m/s^3, 0.5 s holds: ~11 s) instead of the 20 m one (62 s);
#  - two tuning steps validated at the start and at the end only, on 2 x 1 flights;
#  - the certificate on 48 samples in two chunks: it cannot certify eps = 0.01, beta = 1e-6;
#  - the square mission's Monte Carlo and the certificate's worst-case search are off: each
#    would compile once more;
#  - the QFT tuner with 16 starts (as the full run) and 2 worst-case rounds, the verifier on 200 random plants.
QUICK = {
    "design.tune.n_starts": 16, "design.tune.max_rounds": 2, "verification.n_random": 200,
    "scenarios.step.n_plants": 2, "scenarios.step.amplitudes_deg": [15.0],
    "scenarios.disturbance.n_plants": 2, "scenarios.disturbance.n_wind": 1, "scenarios.disturbance.wind": True,
    "scenarios.square.n_plants": 1, "scenarios.square.n_wind": 2, "scenarios.square.mc_flights": 0,
    "scenarios.square.side_m": 2.0, "scenarios.square.jerk_m_s3": 3.0,
    "scenarios.square.start_hold_s": 0.5, "scenarios.square.end_hold_s": 0.5,
    "scenarios.hover.n_plants": 2, "scenarios.hover.n_wind": 1,
    "tuning.steps": 2, "tuning.warmup_steps": 0, "tuning.train_plants": 2, "tuning.train_wind": 1,
    "tuning.validation_every": 2, "tuning.validation_plants": 2, "tuning.validation_wind": 1,
    "tuning.test_plants": 2, "tuning.test_wind": 1, "tuning.checkpoint_every": 1, "tuning.train_duration_s": 4.0,
    "certify.n_samples": 48, "certify.chunk_size": 24, "certify.worst_case_starts": 0,
}
# --quick: XLA:CPU compiler options (smoke test only; a full run keeps XLA's defaults). The
# legacy elemental emitters (instead of the fusion emitters) compile the simulator's rollouts
# about a third faster (a gimbal rollout ~7 s instead of ~11 s of CPU), and without LLVM's
# expensive passes the tuning gradient ~15 % faster, for code of about the same speed at these
# sizes; the simulated metrics agree with the default build to float32 rounding and the design
# stage still verifies. (xla_backend_optimization_level = 0 would compile 2-3x faster, but the QFT
# tuner of the design stage then finds no feasible design: not used.) A flag already set in
# $XLA_FLAGS is kept.
QUICK_XLA_FLAGS = {"xla_cpu_use_fusion_emitters": "false", "xla_llvm_disable_expensive_passes": "true"}
# tables --quick may create (their defaults apply when absent); other keys only shrink existing ones
CREATABLE = ("tuning", "certify", "scenarios")


def _get(d, parts):
    for p in parts:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


def quick_compiler_flags() -> list[str]:
    """Add :data:`QUICK_XLA_FLAGS` to ``$XLA_FLAGS`` (those not already set there); returns the
    flags added. XLA reads the variable once, when JAX first creates its CPU client, so this must
    run before any JAX computation of the process (``qftjax run`` calls it first); later it has
    no effect and nothing is added."""
    import os

    try:
        from jax._src import xla_bridge
        if xla_bridge._backends:        # the client exists: XLA has read its flags already
            return []
    except (ImportError, AttributeError):
        pass
    flags = os.environ.get("XLA_FLAGS", "")
    added = [f"--{k}={v}" for k, v in QUICK_XLA_FLAGS.items() if f"--{k}=" not in flags and f"--{k} " not in flags]
    if added:
        os.environ["XLA_FLAGS"] = " ".join([flags, *added]).strip()
    return added


def _case_durations(raw: dict, name: str) -> list[float]:
    """Flight lengths (s, rounded up to the position rate as the simulator does) of the cases of
    scenario ``name`` with the settings of ``raw``."""
    import math

    from sims.scenarios import scenario_cases, scenario_settings
    rate = float(_get(raw, ["sim", "pos_rate_hz"]) or 100.0)
    s = scenario_settings(name, _get(raw, ["scenarios", name])).to_dict()
    return [math.ceil(c.duration_s * rate - 1e-9) / rate for c in scenario_cases(name, s)]


def _align_quick_durations(raw: dict) -> list[str]:
    """--quick: every scenario flies as long as the (shrunk) square mission, so cases of one mode
    share one compiled rollout per stack (the length is a static part of the program). The
    hanging mass is only lengthened (never cut before it plays out); a change that would not give
    exactly the square's length is not made. Returns the overrides applied."""
    applied = []
    D = _case_durations(raw, "square")[0]
    targets = []
    if _case_durations(raw, "disturbance") and max(_case_durations(raw, "disturbance")) <= D:
        targets.append(("scenarios.disturbance.duration_s", D, "disturbance"))
    targets.append(("scenarios.hover.duration_s", D, "hover"))
    step = _get(raw, ["scenarios", "step"]) or {}
    from sims.scenarios import DEFAULTS
    lead = float(step.get("lead_s", DEFAULTS["step"]["lead_s"]))
    n_amp = len(step.get("amplitudes_deg", DEFAULTS["step"]["amplitudes_deg"]))
    step_s = round((D - lead) / (2 * n_amp), 9)
    if step_s >= 1.0:
        targets.append(("scenarios.step.step_s", step_s, "step"))
    for key, value, scen in targets:
        trial = copy.deepcopy(raw)
        set_dotted(trial, key, value, "--quick")
        if all(abs(d - D) < 1e-9 for d in _case_durations(trial, scen)):
            set_dotted(raw, key, value, "--quick")
            applied.append(f"{key} = {value!r}")
    return applied


def is_flight_study(raw: dict) -> bool:
    """True for the quadrotor studies (the plant derived from [vehicle]); False for a SISO QFT
    problem given by [plant], which has no flight stages."""
    return "plant" not in raw


def effective_raw(raw: dict, quick: bool, seed: int | None) -> tuple[dict, list[str]]:
    """(the raw config with the overrides, the overrides applied as 'key = value' lines)."""
    raw = copy.deepcopy(raw)
    applied = []
    if quick:
        for key, value in QUICK.items():
            parts = key.split(".")
            parent = _get(raw, parts[:-1])
            if parts[0] == "design" and not isinstance(parent, dict):
                continue                     # no [design.tune]: nothing to shrink
            if parent is None and parts[0] not in CREATABLE:
                continue
            if parts[0] in ("tuning", "certify", "scenarios") and not is_flight_study(raw):
                continue
            set_dotted(raw, key, value, "--quick")
            applied.append(f"{key} = {value!r}")
        if is_flight_study(raw):
            applied += _align_quick_durations(raw)
    if seed is not None:
        if not isinstance(seed, int) or seed < 0 or seed > 2**31 - 1 - 5000:
            raise QFTInputError("--seed", seed, f"an integer 0..{2**31 - 1 - 5000}")
        seeds = {"template.seed": seed, "verification.seed": seed + 1}
        if isinstance(_get(raw, ["design", "tune"]), dict):
            seeds["design.tune.seed"] = seed
        if is_flight_study(raw):
            from sims.scenarios import SCENARIOS
            for name in SCENARIOS:
                seeds[f"scenarios.{name}.seed"] = seed
            seeds.update({"tuning.seeds.train": seed + 1000, "tuning.seeds.validation": seed + 2000,
                          "tuning.seeds.test": seed + 3000, "certify.seed": seed + 4000})
        for key, value in seeds.items():
            set_dotted(raw, key, value, "--seed")
            applied.append(f"{key} = {value}")
    return raw, applied


def load_run_config(path_or_name: str, quick: bool = False, seed: int | None = None):
    """(StudyConfig, raw dict, overrides) of the effective config; every check runs here."""
    base = load_study(path_or_name)                    # the file's own errors name the file
    raw = parse_toml(base.text, base.source)
    if not quick and seed is None:
        return base, raw, []
    new, applied = effective_raw(raw, quick, seed)
    header = (f"effective config of qftjax run: {base.source}\nwith overrides: " + "; ".join(applied)
              + "\n" + provenance_header(base.text))
    text = dumps(new, header)
    try:
        study = parse_study(parse_toml(text, base.source), text=text, source=base.source)
    except QFTInputError as exc:
        raise exc.in_file(base.source + " (with --quick/--seed)") from None
    return study, new, applied
