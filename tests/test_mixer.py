"""Mixer and its inverse compose to the identity; limits and geometry signs."""
import jax.numpy as jnp
import numpy as np
import pytest

from sims.vehicle import make_params, mix, mix_unclipped, wrench
from sims.vehicle.mixer import allocation_matrix


@pytest.mark.parametrize("frame", ["+", "x"])
def test_mixer_inverse_identity(frame):
    p = make_params(frame=frame, dtype=jnp.float64)
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = rng.uniform(8, 25)
        tau = tuple(rng.uniform(-0.3, 0.3, 2)) + (rng.uniform(-0.03, 0.03),)
        om = mix_unclipped(p, T, tau)
        T2, tau2 = wrench(p, om)
        np.testing.assert_allclose(float(T2), T, rtol=1e-12)
        np.testing.assert_allclose(np.array(tau2, float), tau, atol=1e-12)
        cmd, sat = mix(p, T, tau)
        assert not bool(sat)
        np.testing.assert_allclose(np.array(cmd, float), np.array(om, float), rtol=1e-12)
    # wrench of arbitrary rotor speeds mixes back to the same speeds
    om = tuple(rng.uniform(300, 700, 4))
    T, tau = wrench(p, om)
    np.testing.assert_allclose(np.array(mix_unclipped(p, T, tau), float), om, rtol=1e-10)
    M = np.asarray(allocation_matrix(p))
    f = float(p.b) * np.array(om) ** 2
    np.testing.assert_allclose(M @ f, [float(T), *map(float, tau)], rtol=1e-10, atol=1e-12)


def test_plus_frame_signs():
    p = make_params(dtype=jnp.float64)
    h = float(p.hover_omega())
    # rotor 3 (rear) faster -> positive pitch torque (nose down); rotor 4 (left) faster -> +roll
    _, tau = wrench(p, (h, h, h * 1.1, h))
    assert float(tau[1]) > 0 and abs(float(tau[0])) < 1e-12
    _, tau = wrench(p, (h, h, h, h * 1.1))
    assert float(tau[0]) > 0 and abs(float(tau[1])) < 1e-12
    _, tau = wrench(p, (h * 1.1, h, h, h))   # CCW rotor faster -> negative yaw torque
    assert float(tau[2]) < 0


def test_mixer_saturation_flag_and_clip():
    p = make_params(dtype=jnp.float64)
    cmd, sat = mix(p, 200.0, (0.0, 0.0, 0.0))
    assert bool(sat) and np.allclose(np.array(cmd, float), float(p.omega_max))
    cmd, sat = mix(p, 0.0, (0.0, 0.0, 0.0))
    assert bool(sat) and np.allclose(np.array(cmd, float), float(p.omega_min))
