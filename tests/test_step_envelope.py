"""[verification] step_envelope: an empty TU/TL step envelope is caught at config load; the
switch turns the verifier's step check (and the tuner's step fit) off."""
import numpy as np
import pytest
from scipy import signal

from qftjax.config.files import parse_toml
from qftjax.config.problem import parse_config
from qftjax.errors import QFTInputError

BASE = """
name = "envelope"
[plant]
num = ["k"]
den = ["1", "1", "0"]
[plant.parameters]
k = { nominal = 2.0, range = [1.0, 3.0] }
[design]
frequencies_rad_s = [0.1, 1, 10]
controller = { num = [1, 1], den = [0.01, 1] }
prefilter = { num = [1], den = [1, 1] }
[[specs]]
type = "tracking"
upper = { num = [%s], den = [%s] }
lower = { num = [%s], den = [%s] }
[verification]
n_random = 0
%s
"""


def _cfg(upper, lower, extra=""):
    text = BASE % (*upper, *lower, extra)
    return parse_config(parse_toml(text, "test"), text=text)


def test_empty_envelope_is_reported_at_load_with_time_and_gap():
    # |TL| <= |TU| at every frequency, but TU = 25/(s^2+s+25) (zeta 0.1) undershoots to ~0.47
    # at 1.26 s, below the monotone step of TL = 4/(s+2)^2 (~0.72 there)
    with pytest.raises(QFTInputError) as e:
        _cfg(("25", "1, 1, 25"), ("4", "1, 4, 4"))
    assert e.value.field == "verification.step_envelope"
    msg = str(e.value)
    assert "step_envelope = false" in msg
    # the reported gap is the true largest one (scipy reference)
    t = np.linspace(0, 2.5, 20001)          # horizon 5 / slowest TL pole = 2.5 s
    gap = signal.step(([4.0], [1, 4, 4]), T=t)[1] - signal.step(([25.0], [1, 1, 25]), T=t)[1]
    reported = float(msg.split("by ")[1].split(" ")[0])
    assert abs(reported - gap.max()) < 2e-3


def test_switch_off_accepts_the_envelope_and_the_verifier_skips_the_step():
    import qftjax
    from qftjax.verify import verify
    qftjax.enable_x64()
    cfg = _cfg(("25", "1, 1, 25"), ("4", "1, 4, 4"), "step_envelope = false")
    assert cfg.verification.step_envelope is False
    kw = dict(template_samples=cfg.template_samples(), design_omegas=cfg.frequencies_rad_s, n_random=4)
    on = verify(cfg.plant, cfg.controller, cfg.prefilter, list(cfg.specs), **kw)
    off = verify(cfg.plant, cfg.controller, cfg.prefilter, list(cfg.specs), step_envelope=False, **kw)
    assert on.step is not None and not on.step["passed"]
    assert off.step is None


def test_non_empty_envelope_loads():
    cfg = _cfg(("4.166666666666667, 25", "1, 8, 25"), ("100", "1, 17, 80, 100"))
    assert cfg.verification.step_envelope is True
