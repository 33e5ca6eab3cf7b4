"""The effective config of ``qftjax run``: the chosen file, with ``--quick`` sample counts and a
``--seed`` applied to its raw TOML, written back as text so every tool (the study loader, the
``[tuning]`` reader, the stage cache) sees one config with one SHA-256."""
from __future__ import annotations

import copy

from qftjax.config import parse_toml
from qftjax.config.toml_write import dumps, provenance_header, set_dotted
from qftjax.errors import QFTInputError
from sims.study import load_study, parse_study

# --quick: sample counts that make the whole study finish in minutes on 2 cores (a smoke run, not a
# result: the certificate cannot certify with 48 samples, the tuning takes two steps, the square
# mission's Monte Carlo and the certificate's worst-case search are off: each would compile once more).
QUICK = {
    "design.tune.n_starts": 16, "design.tune.max_rounds": 2, "verification.n_random": 200,
    "scenarios.step.n_plants": 1, "scenarios.step.amplitudes_deg": [15.0],
    "scenarios.disturbance.n_plants": 2,
    "scenarios.square.n_plants": 1, "scenarios.square.n_wind": 2, "scenarios.square.mc_flights": 0,
    "scenarios.hover.n_plants": 2, "scenarios.hover.n_wind": 1,
    "tuning.steps": 2, "tuning.warmup_steps": 0, "tuning.train_plants": 2, "tuning.train_wind": 1, "tuning.validation_every": 1,
    "tuning.validation_plants": 2, "tuning.validation_wind": 1, "tuning.test_plants": 2,
    "tuning.test_wind": 1, "tuning.checkpoint_every": 1, "tuning.train_duration_s": 4.0,
    "certify.n_samples": 48, "certify.chunk_size": 24, "certify.worst_case_starts": 0,
}
# tables --quick may create (their defaults apply when absent); other keys only shrink existing ones
CREATABLE = ("tuning", "certify", "scenarios")


def _get(d, parts):
    for p in parts:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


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
