"""``[tuning]``: the joint tuning run (typed, validated with the shared config checks).

Every key is optional; defaults fit a ≤ ~15 min run on 2 CPU cores (see README of the report):
training flights are short free-flight windows (``train_duration_s``) of the square mission in
wind, hover in wind and the hanging mass in hover, all the same length and mode so one compiled
gradient serves them; validation and test fly the full square mission and the gimbal hanging
mass (forward only).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from qftjax.config.schema import boolean, check_keys, choice, integer, number, table

AGGREGATIONS = ("mean", "worst_k", "cvar")
TRAIN_SCENARIOS = ("square", "hover", "disturbance_hover")
# the flown cases (optimize.joint.flights): case name -> (scenario, case inside the scenario)
CASES = {"square": ("square", "square"), "hover": ("hover", "hover"),
         "disturbance_hover": ("disturbance", "hover"), "disturbance_gimbal": ("disturbance", "gimbal")}
EVAL_CASES = ("square", "disturbance_gimbal")      # validation and test: full length
QFT_MODES = ("tune", "fixed", "prefilter")
WEIGHT_KEYS = ("position_aad", "attitude_aad", "peak", "recovery", "saturation", "tilt", "effort",
               "failure")


@dataclass(frozen=True)
class Weights:
    """Loss weights: position AAD per m, attitude AAD per deg, disturbance peak per deg, recovery
    (mean attitude error from 1 s after the snatch) per deg, rotor saturation (mean softplus
    excess over 95 % of ω_max, per fraction), tilt (softplus excess over ``tilt_limit_deg``, per
    deg), effort (mean squared attitude setpoint, per deg²), failure (per failed fraction of the
    flight, no gradient)."""

    position_aad: float = 1.0
    attitude_aad: float = 0.1
    peak: float = 0.02
    recovery: float = 0.05
    saturation: float = 1.0
    tilt: float = 0.1
    effort: float = 0.0005
    failure: float = 10.0


@dataclass(frozen=True)
class TuningConfig:
    steps: int = 24
    learning_rate: float = 0.08
    schedule: str = "cosine"           # "cosine" | "constant" (with linear warm-up)
    warmup_steps: int = 2
    clip_norm: float = 1.0
    train_plants: int = 4              # plants per scenario per step (fresh each step)
    train_wind: int = 2                # wind cases per plant
    train_duration_s: float = 10.0     # training window (s) of every training scenario
    train_scenarios: tuple = TRAIN_SCENARIOS
    fresh_batches: bool = True         # False: one fixed training set
    validation_every: int = 4
    patience: int = 0                  # stop after this many validations without a better verified one (0: off)
    budget_s: float | None = None      # wall-time budget (s) of the optimisation loop: it stops (checkpointed)
                                       # before a step that would overrun it, at the measured time per step
    validation_plants: int = 4
    validation_wind: int = 2
    test_plants: int = 8
    test_wind: int = 2
    seed_train: int = 1000
    seed_validation: int = 2000
    seed_test: int = 3000
    aggregation: str = "cvar"
    cvar_alpha: float = 0.5
    worst_k: int = 4
    weights: Weights = field(default_factory=Weights)
    tilt_limit_deg: float = 30.0
    position_measure: str = "estimate"  # position loss on |estimate − reference| (what the loop controls and a
                                        # flight log records) or "true" |position − reference|
    position_integral: bool = False
    tune_integral_limit: bool = False        # with position_integral: tune the integral clamps too (log
                                             # in θ, from the config's integral_limit); False: kept fixed
    acceleration_feedforward: bool = False   # [RECON] tune a reference-acceleration feedforward too
    checkpoint_every: int = 4
    constraint_margin_db: float = 0.1   # every iterate's QFT margins exceed the tuner's requirement plus this
                                        # (projection after each step; entries where the band leaves no
                                        # room: the requirement)
    qft_start: str = "auto"             # "auto": [design] if it verifies, else the QFT tuner; "config"; "tune"
    n_sobol: int = 32                   # template plants of the QFT constraint (nominal + vertices + Sobol)
    qft: str = "tune"                   # "tune": QFT controller/prefilter tuned under the bounds; "fixed": the
                                        # start design (verified) kept, only the fuzzy controllers tuned;
                                        # "prefilter": the start controller kept (its loop bounds hold),
                                        # the prefilter tuned under the tracking bounds

    @property
    def seeds(self) -> dict:
        return {"train": self.seed_train, "validation": self.seed_validation, "test": self.seed_test}

    @classmethod
    def from_dict(cls, d: dict | None) -> "TuningConfig":
        d = {} if d is None else table(d, "tuning")
        names = [f.name for f in fields(cls) if not f.name.startswith("seed_")] + ["seeds"]
        check_keys(d, names, "tuning")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            p = f"tuning.{k}"
            if k in ("steps", "train_plants", "train_wind", "validation_plants", "validation_wind",
                     "test_plants", "test_wind", "worst_k", "validation_every", "checkpoint_every"):
                kw[k] = integer(v, p, lo=1)
            elif k in ("warmup_steps", "n_sobol", "patience"):
                kw[k] = integer(v, p, lo=0)
            elif k in ("learning_rate", "clip_norm", "train_duration_s", "tilt_limit_deg", "budget_s"):
                kw[k] = number(v, p, lo=0.0, lo_open=True)
            elif k == "constraint_margin_db":
                kw[k] = number(v, p, lo=0.0, hi=3.0, unit="dB")
            elif k == "cvar_alpha":
                kw[k] = number(v, p, lo=0.0, hi=1.0, hi_open=True)
            elif k == "schedule":
                kw[k] = choice(v, p, ("cosine", "constant"))
            elif k == "aggregation":
                kw[k] = choice(v, p, AGGREGATIONS)
            elif k == "qft_start":
                kw[k] = choice(v, p, ("auto", "config", "tune"))
            elif k == "qft":
                kw[k] = choice(v, p, QFT_MODES)
            elif k == "position_measure":
                kw[k] = choice(v, p, ("estimate", "true"))
            elif k in ("position_integral", "tune_integral_limit", "acceleration_feedforward", "fresh_batches"):
                kw[k] = boolean(v, p)
            elif k == "train_scenarios":
                if not isinstance(v, (list, tuple)) or not v:
                    from qftjax.errors import QFTInputError
                    raise QFTInputError(p, v, f"a non-empty list from {list(TRAIN_SCENARIOS)}")
                kw[k] = tuple(choice(s, p, TRAIN_SCENARIOS) for s in v)
            elif k == "seeds":
                s = check_keys(table(v, p), ("train", "validation", "test"), p)
                for part, val in s.items():
                    kw[f"seed_{part}"] = integer(val, f"{p}.{part}", lo=0)
            elif k == "weights":
                w = check_keys(table(v, p), WEIGHT_KEYS, p)
                kw[k] = Weights(**{n: number(x, f"{p}.{n}", lo=0.0) for n, x in w.items()})
        cfg = cls(**kw)
        if cfg.tune_integral_limit and not cfg.position_integral:
            from qftjax.errors import QFTInputError
            raise QFTInputError("tuning.tune_integral_limit", True, "false unless tuning.position_integral = true "
                                "(the clamps belong to the integral path)")
        if len(set(cfg.seeds.values())) < 3:
            from qftjax.errors import QFTInputError
            raise QFTInputError("tuning.seeds", cfg.seeds, "three different seeds (train, validation, test)")
        return cfg


def tuning_config(study) -> TuningConfig:
    """The typed ``[tuning]`` of a study (its raw TOML text is parsed again; the section is
    optional), its flight batches checked against the memory budget; an error names the file."""
    from qftjax.config import parse_toml
    from qftjax.errors import QFTInputError
    raw = parse_toml(study.text, study.source) if study.text else {}
    try:
        cfg = TuningConfig.from_dict(raw.get("tuning"))
        check_tuning_budget(cfg, study)
    except QFTInputError as exc:
        raise (exc.in_file(study.source) if study.source else exc) from None
    return cfg


# Memory of one simulated flight per position tick in a batch (float32; float64 doubles it): the
# carry the per-tick checkpointed gradient keeps, plus the recorded time series. XLA's memory
# analysis of the hover gradient (paper study, batches of 8 and 32 flights, 2 s) gives 363 B per
# flight and tick; rounded up. Validation and test flights (forward only) are counted the same.
FLIGHT_TICK_BYTES = 512


def check_tuning_budget(cfg: TuningConfig, study) -> None:
    """Refuse (at load, before anything is compiled) a [tuning] whose largest simulator batch
    would not fit in the memory budget (``qftjax.config.budget``), naming the key that makes it
    large: each training case flies ``train_plants × train_wind`` flights of
    ``train_duration_s``; validation and test fly ``*_plants × *_wind`` flights of the longest
    evaluation case (cases run one after another, so the largest one sets the peak)."""
    import math

    from qftjax.config.budget import require_product_fits
    from sims.scenario_settings import case_durations
    default = TuningConfig()
    rate = study.sim.pos_rate_hz
    per_tick = FLIGHT_TICK_BYTES * (2 if study.sim.dtype == "float64" else 1)
    ticks = math.ceil(cfg.train_duration_s * rate - 1e-9)
    n = cfg.train_plants * cfg.train_wind
    require_product_fits([("tuning.train_plants", cfg.train_plants, cfg.train_plants / default.train_plants),
                          ("tuning.train_wind", cfg.train_wind, cfg.train_wind / default.train_wind),
                          ("tuning.train_duration_s", cfg.train_duration_s,
                           cfg.train_duration_s / default.train_duration_s)],
                         f"a training batch of {n:.3g} flights × {ticks:.3g} position ticks",
                         float(n) * ticks * per_tick)
    durations = []
    for name in EVAL_CASES:
        scen, case = CASES[name]
        durations += [d for c, d in case_durations(scen, study.scenario(scen).to_dict()).items() if c == case]
    ticks = math.ceil(max(durations) * rate - 1e-9)
    for split in ("validation", "test"):
        P, W = getattr(cfg, f"{split}_plants"), getattr(cfg, f"{split}_wind")
        require_product_fits([(f"tuning.{split}_plants", P, P / getattr(default, f"{split}_plants")),
                              (f"tuning.{split}_wind", W, W / getattr(default, f"{split}_wind"))],
                             f"a {split} batch of {P * W:.3g} flights × {ticks:.3g} position ticks "
                             f"(the longest {split} case, {max(durations):.3g} s)", float(P * W) * ticks * per_tick)
