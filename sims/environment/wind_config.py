"""The ``[wind]`` section (:class:`WindConfig`: mean wind, Dryden turbulence level, shear, gusts),
parsed and validated without JAX; the wind model is :mod:`sims.environment.wind` (which re-exports
it)."""
from __future__ import annotations

from dataclasses import dataclass

from qftjax.errors import finite_number, require

INTENSITY_W20_KT = {"none": 0.0, "light": 15.0, "moderate": 30.0, "severe": 45.0}


@dataclass(frozen=True)
class WindConfig:
    """[wind] section. Defaults [RECON]: mean speed uniform in 15 +- 5 km/h, direction uniform,
    light Dryden turbulence (W20 = 15 kt) at 5 m, frozen-field speed floored at 1 m/s, no shear."""

    mean_speed_kmh: float = 15.0
    mean_speed_spread_kmh: float = 5.0
    direction_deg: float | str = "uniform"
    shear_exponent: float = 0.0
    shear_ref_height_m: float = 5.0
    turbulence: str = "light"
    w20_m_s: float | None = None       # overrides `turbulence`
    sigma_m_s: tuple | None = None     # (sigma_u, sigma_v, sigma_w) given directly; overrides W20
    altitude_m: float = 5.0            # altitude for the Dryden scale lengths
    airspeed_m_s: float | None = None  # frozen-field speed; None = mean wind speed
    v_floor_m_s: float = 1.0
    gust_amplitude_m_s: tuple = (0.0, 0.0, 0.0)
    gust_start_s: float = 0.0
    gust_duration_s: float = 1.0

    @classmethod
    def from_dict(cls, d: dict | None) -> "WindConfig":
        from qftjax.config.schema import check_keys, number_list
        d = dict(check_keys({} if d is None else d, cls.__dataclass_fields__, "wind"))
        for k in ("sigma_m_s", "gust_amplitude_m_s"):
            if d.get(k) is not None:
                v = d[k]
                d[k] = number_list(v if isinstance(v, (list, tuple)) else [v] * 3, f"wind.{k}",
                                   length=3, unit="m/s")
        if isinstance(d.get("direction_deg"), str):
            require(d["direction_deg"] == "uniform", "wind.direction_deg", d["direction_deg"],
                    '"uniform" or a heading in degrees')

        cfg = cls(**d)
        cfg.validate()
        return cfg

    def validate(self):
        def fin(name, v, lo=None, strict=False):
            ok = finite_number(v)
            if ok and lo is not None:
                ok = v > lo if strict else v >= lo
            require(ok, f"wind.{name}", v, "a finite number" + (f" {'>' if strict else '>='} {lo}"
                                                                  if lo is not None else ""))
        fin("mean_speed_kmh", self.mean_speed_kmh, 0.0)
        fin("mean_speed_spread_kmh", self.mean_speed_spread_kmh, 0.0)
        require(self.mean_speed_spread_kmh <= self.mean_speed_kmh, "wind.mean_speed_spread_kmh",
                self.mean_speed_spread_kmh, "<= mean_speed_kmh (speeds stay >= 0)")
        if self.direction_deg != "uniform":
            fin("direction_deg", self.direction_deg)
        fin("shear_exponent", self.shear_exponent, 0.0)
        fin("shear_ref_height_m", self.shear_ref_height_m, 0.0, True)
        require(isinstance(self.turbulence, str) and self.turbulence in INTENSITY_W20_KT, "wind.turbulence",
                self.turbulence, f"one of {list(INTENSITY_W20_KT)}")
        if self.w20_m_s is not None:
            fin("w20_m_s", self.w20_m_s, 0.0)
        if self.sigma_m_s is not None:
            for s in self.sigma_m_s:
                fin("sigma_m_s", s, 0.0)
        fin("altitude_m", self.altitude_m, 0.0, True)
        if self.airspeed_m_s is not None:
            fin("airspeed_m_s", self.airspeed_m_s, 0.0)
        fin("v_floor_m_s", self.v_floor_m_s, 0.0, True)
        for g in self.gust_amplitude_m_s:
            fin("gust_amplitude_m_s", g)
        fin("gust_start_s", self.gust_start_s, 0.0)
        fin("gust_duration_s", self.gust_duration_s, 0.0, True)

    def sigmas_lengths(self):
        from sims.environment.wind import KT, dryden_sigma_length
        w20 = self.w20_m_s if self.w20_m_s is not None else INTENSITY_W20_KT[self.turbulence] * KT
        sig, L = dryden_sigma_length(self.altitude_m, w20)
        if self.sigma_m_s is not None:
            sig = tuple(self.sigma_m_s)
        return sig, L

    @property
    def turbulent(self) -> bool:
        return max(self.sigmas_lengths()[0]) > 0


__all__ = ["INTENSITY_W20_KT", "WindConfig"]
