"""``[certify]``: the Monte Carlo robustness certificate's sample budget, statistics, requirement
thresholds and executor. Every threshold default is [RECON] (derived from the paper's stated
results where it gives them: ≈ 20° hanging-mass peak attenuated in ≈ 1 s)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from qftjax.config.schema import boolean, check_keys, choice, integer, number, number_list, table
from qftjax.errors import QFTInputError

REQUIREMENT_CLASSES = ("frequency", "step", "hanging_mass", "square")
MAX_SAMPLES = 10_000_000


@dataclass(frozen=True)
class CertifyConfig:
    """epsilon, beta: the certificate's violation probability and confidence 1 − β; n_samples
    (None = the zero-failure size ln(1/β)/ln(1/(1−ε))); seed: the fresh-sample seed (refused when
    it equals a design/tuning seed); chunk_size: samples per chunk (memory bound); requirements:
    the classes checked. Thresholds: step_envelope_tol (normalised step, outside [TL, TU]),
    hanging_peak_deg, hanging_recovery_s and hanging_recovery_fraction (back within this fraction
    of the peak within the time), square_pos_aad_m (x, y, z), square_att_aad_deg (roll, pitch),
    max_sat_fraction (share of ticks with a rotor at a limit), freq_margin_db (every QFT spec's
    margin ≥ this on the dense grid), min_phase_margin_deg. worst_case_*: the separate adversarial
    search (gradient ascent from starts through the simulator). development_seeds: every seed whose
    outcomes informed a design or configuration choice (tuning, studies that guided a spec),
    refused for the certificate like the design and tuning seeds."""

    epsilon: float = 0.01
    beta: float = 1e-6
    n_samples: int | None = None
    seed: int = 52817
    development_seeds: tuple = ()
    chunk_size: int = 128
    executor: str = "local"
    address: str | None = None
    requirements: tuple = REQUIREMENT_CLASSES
    step_envelope_tol: float = 0.05          # [RECON] sensor-noise allowance, normalised units
    hanging_peak_deg: float = 20.0           # [PAPER ≈ 20°]
    hanging_recovery_s: float = 1.0          # [PAPER ≈ 1 s]
    hanging_recovery_fraction: float = 0.2   # [RECON]
    square_pos_aad_m: tuple = (1.0, 1.0, 0.5)    # [RECON]
    square_att_aad_deg: tuple = (2.0, 2.0)       # [RECON]
    max_sat_fraction: float = 0.05           # [RECON]
    freq_margin_db: float = 0.0
    min_phase_margin_deg: float = 30.0       # [RECON]
    check_sampled_loop: bool = True
    worst_case_starts: int = 8
    worst_case_steps: int = 10

    @property
    def sample_count(self) -> int:
        from qftjax.stats import zero_failure_sample_size
        return self.n_samples if self.n_samples is not None else zero_failure_sample_size(self.epsilon, self.beta)

    @classmethod
    def from_dict(cls, d: dict | None) -> "CertifyConfig":
        d = check_keys(table(d or {}, "certify"), tuple(cls.__dataclass_fields__), "certify")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            p = f"certify.{k}"
            if k in ("epsilon", "beta"):
                kw[k] = number(v, p, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
            elif k == "n_samples":
                kw[k] = integer(v, p, lo=1, hi=MAX_SAMPLES)
            elif k in ("seed",):
                kw[k] = integer(v, p, lo=0)
            elif k == "development_seeds":
                if not isinstance(v, list):
                    raise QFTInputError(p, v, "a list of integer seeds (0 or more), e.g. [7001]")
                kw[k] = tuple(integer(x, f"{p}[{i}]", lo=0) for i, x in enumerate(v))
            elif k == "chunk_size":
                kw[k] = integer(v, p, lo=1, hi=65536)
            elif k == "executor":
                kw[k] = choice(v, p, ("local", "ray"))
            elif k == "address":
                if not isinstance(v, str) or not v:
                    raise QFTInputError(p, v, "a Ray cluster address string, e.g. 'ray://host:10001'")
                kw[k] = v
            elif k == "requirements":
                if not (isinstance(v, list) and v):
                    raise QFTInputError(p, v, f"a non-empty list from {list(REQUIREMENT_CLASSES)}")
                kw[k] = tuple(choice(x, p, REQUIREMENT_CLASSES) for x in v)
            elif k == "square_pos_aad_m":
                kw[k] = number_list(v, p, length=3, lo=0.0, lo_open=True)
            elif k == "square_att_aad_deg":
                kw[k] = number_list(v, p, length=2, lo=0.0, lo_open=True)
            elif k in ("hanging_recovery_fraction", "max_sat_fraction"):
                kw[k] = number(v, p, lo=0.0, hi=1.0, lo_open=True)
            elif k in ("freq_margin_db",):
                kw[k] = number(v, p, lo=-20.0, hi=20.0)
            elif k == "check_sampled_loop":
                kw[k] = boolean(v, p)
            elif k in ("worst_case_starts", "worst_case_steps"):
                kw[k] = integer(v, p, lo=0, hi=1000)
            else:
                kw[k] = number(v, p, lo=0.0, lo_open=True)
        return cls(**kw)

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def certify_seeds(study) -> dict:
    """Seeds that fixed the design, or whose outcomes informed a design choice (``[certify]
    development_seeds``), which a certificate must not reuse. The ``[tuning]`` seeds are added
    by the commands that read that section (its parser is in ``optimize``)."""
    p = study.problem
    used = {"template.seed": p.template.seed, "verification.seed": p.verification.seed}
    if p.tune is not None:
        t = p.tune if isinstance(p.tune, dict) else getattr(p.tune, "__dict__", {})
        if "seed" in t:
            used["design.tune.seed"] = t["seed"]
    for name, s in study.scenarios:
        used[f"scenarios.{name}.seed"] = s["seed"]
    dev = getattr(getattr(study, "certify", None), "development_seeds", ())
    if dev:
        used["certify.development_seeds"] = list(dev)
    return used


def excluded_seeds(used: dict) -> list[int]:
    """The distinct seeds of :func:`certify_seeds` (and any added to it), sorted."""
    out: set[int] = set()
    for v in used.values():
        out.update(int(x) for x in (v if isinstance(v, (list, tuple)) else [v]))
    return sorted(out)


def check_fresh_seed(seed: int, used: dict) -> None:
    clash = sorted(k for k, v in used.items() if v == seed or (isinstance(v, (list, tuple)) and seed in v))
    if clash:
        raise QFTInputError("certify.seed", seed, "a seed never used to design or tune this design "
                            f"(it equals {', '.join(clash)}); a certificate counts only on fresh samples")
