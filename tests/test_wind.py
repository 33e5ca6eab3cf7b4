"""Wind: Dryden realised RMS and Welch PSD vs analytic, mean wind/profile, gusts, series, config."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal

from qftjax.errors import QFTInputError
from sims.environment.wind import (WindConfig, dryden_psd, dryden_sigma_length, dryden_step, make_wind_cases,
                         turbulence_uvw, wind_at)

DT = 1 / 400


@jax.jit
def _simulate_turbulence(c, key, noise_len):
    def one(ci, k):
        nz = jax.random.normal(k, (noise_len.shape[0], 5), jnp.float64)

        def body(x, n):
            x = dryden_step(ci, x, tuple(n[i] for i in range(5)))
            return x, jnp.stack(turbulence_uvw(ci, x))
        _, ys = jax.lax.scan(body, tuple(ci.x0[i] for i in range(5)), nz)
        return ys
    return jax.vmap(one)(c, jax.random.split(key, c.mean_speed.shape[0]))


@pytest.fixture(scope="module")
def turb():
    cfg = WindConfig(turbulence="moderate", altitude_m=5.0)
    c = make_wind_cases(cfg, 48, DT, seed=1, dtype=jnp.float64, mean_speed_m_s=10.0)
    ys = np.asarray(_simulate_turbulence(c, jax.random.key(0), jnp.zeros(int(120 / DT))))
    return cfg, ys


def test_dryden_rms_matches_sigma(turb):
    cfg, ys = turb
    sig, _ = cfg.sigmas_lengths()
    rms = np.sqrt(np.mean(ys ** 2, axis=(0, 1)))
    np.testing.assert_allclose(rms, sig, rtol=0.05)
    # the MIL-spec filters driven by variance-1/dt noise (no sqrt(pi)) would be sqrt(pi) too small
    assert np.all(np.abs(rms - np.array(sig) / math.sqrt(math.pi)) > 0.2 * np.array(sig))


def test_dryden_psd_matches_analytic(turb):
    cfg, ys = turb
    sig, L = cfg.sigmas_lengths()
    for j, ax in enumerate("uvw"):
        f, P = signal.welch(ys[:, :, j], fs=1 / DT, nperseg=8192, axis=-1)
        P = P.mean(axis=0)
        band = (f > 0.2) & (f < 20.0)
        ratio = P[band] / dryden_psd(f[band], sig[j], L[j], 10.0, ax)
        assert abs(np.mean(np.log(ratio))) < 0.05, (ax, np.mean(ratio))
        assert np.all(np.abs(np.log(ratio)) < 0.4), ax


def test_mil_spec_intensities():
    sig, L = dryden_sigma_length(5.0, 15 * 0.514444)
    h = 5.0 / 0.3048
    assert math.isclose(sig[2], 0.1 * 15 * 0.514444)
    assert math.isclose(sig[0], sig[2] / (0.177 + 0.000823 * h) ** 0.4)
    assert math.isclose(L[2], 5.0) and math.isclose(L[0], h / (0.177 + 0.000823 * h) ** 1.2 * 0.3048)


def test_mean_wind_profile_gust_and_series():
    cfg = WindConfig(turbulence="none", mean_speed_kmh=18.0, mean_speed_spread_kmh=0.0,
                     direction_deg=90.0, shear_exponent=0.2, shear_ref_height_m=5.0,
                     gust_amplitude_m_s=(0.0, 0.0, 2.0), gust_start_s=1.0, gust_duration_s=2.0)
    t = np.array([0.0, 10.0])
    v = np.zeros((2, 3))
    v[:, 0] = [0.0, 1.0]
    c = make_wind_cases(cfg, 2, DT, dtype=jnp.float64, series=(t, v)).index(0)
    x = tuple(c.x0[i] for i in range(5))
    w = np.array(wind_at(c, x, 0.0, 5.0), float)
    np.testing.assert_allclose(w, [0.0, 5.0, 0.0], atol=1e-12)
    w = np.array(wind_at(c, x, 2.0, 10.0), float)        # gust peak, 2x height, series at 0.2
    np.testing.assert_allclose(w, [0.2, 5.0 * 2 ** 0.2, 2.0], atol=1e-12)
    w = np.array(wind_at(c, x, 3.5, 5.0), float)
    np.testing.assert_allclose(w, [0.35, 5.0, 0.0], atol=1e-12)


def test_default_draws_in_range():
    c = make_wind_cases(WindConfig(), 2000, DT, seed=0)
    s = np.asarray(c.mean_speed) * 3.6
    assert s.min() >= 10.0 and s.max() <= 20.0 and abs(s.mean() - 15.0) < 0.3
    d = np.asarray(c.mean_dir)
    assert d.min() < -3.0 and d.max() > 3.0


@pytest.mark.parametrize("d,field", [({"turbulence": "gale"}, "wind.turbulence"),
                                     ({"mean_speed_kmh": -1.0}, "wind.mean_speed_kmh"),
                                     ({"v_floor_m_s": 0.0}, "wind.v_floor_m_s"),
                                     ({"speed": 3}, "wind.speed"),
                                     ({"altitude_m": float("nan")}, "wind.altitude_m")])
def test_bad_wind_config(d, field):
    with pytest.raises(QFTInputError) as e:
        WindConfig.from_dict(d)
    assert e.value.field == field
