"""Plant integrators (sims.vehicle.integrators): each scheme against solve_ivp (float64) with its
observed convergence order, the interface (rk4 = the RK4 step repeated), the [sim] key, and a
rollout flown with each scheme."""
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from qftjax.errors import QFTInputError
from sims.sim_config import INTEGRATORS, SimConfig
from sims.vehicle import Env, make_params, state_to_vec, vec_to_state
from sims.vehicle.dynamics import rk4_step, vector_field
from sims.vehicle.integrators import EVALUATIONS, STEPS, integrate_tick, step_of
from tests._vehicle_states import tumbling_state

F64 = jnp.float64
CMD = (600.0, 450.0, 520.0, 480.0)
ENV = Env((jnp.array(2.0), jnp.array(-1.0), jnp.array(0.3)), (0.0, 0.1, 0.0), (0.01, 0.0, -0.02),
          (0.0, 0.0, -0.5), (-0.25, 0.0, 0.0))
ORDER = {"rk4": 4, "rk2": 2, "euler": 1}


@pytest.fixture(scope="module")
def p64():
    return make_params({"rotor_inertia": 3e-5}, dtype=F64)


_run = jax.jit(lambda p, x0v, T, n, method: state_to_vec(integrate_tick(
    p, vec_to_state(x0v), CMD, ENV, T, n, normalise=False, unroll=False, method=method)),
    static_argnums=(3, 4))


def test_registry_matches_the_config_names():
    assert tuple(STEPS) == INTEGRATORS == tuple(EVALUATIONS) == tuple(ORDER)
    with pytest.raises(ValueError, match="integrator 'rk5'"):
        step_of("rk5")


@pytest.mark.parametrize("method", INTEGRATORS)
def test_scheme_matches_solve_ivp_at_its_order(p64, method):
    x0 = np.asarray(state_to_vec(tumbling_state(p64)))
    T = 0.2
    ref = solve_ivp(vector_field(p64, CMD, ENV), (0, T), x0, method="DOP853", rtol=1e-11,
                    atol=1e-12).y[:, -1]
    ns = (40, 80, 160) if method == "rk4" else (200, 400, 800)
    errs = [np.max(np.abs(np.asarray(_run(p64, jnp.asarray(x0), T, n, method)) - ref) / (1 + np.abs(ref)))
            for n in ns]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    k = ORDER[method]
    assert np.all(orders > k - 0.3) and np.all(orders < k + 0.5), (method, orders, errs)
    assert errs[-1] < {"rk4": 1e-9, "rk2": 1e-5, "euler": 1e-2}[method], errs


def test_rk4_tick_is_the_rk4_step_repeated(p64):
    x = tumbling_state(p64)
    a = integrate_tick(p64, x, CMD, ENV, 0.0025, 3, unroll=True, normalise=False)
    b = x
    for _ in range(3):
        b = rk4_step(p64, b, CMD, ENV, 0.0025 / 3)
    np.testing.assert_array_equal(np.asarray(state_to_vec(a)), np.asarray(state_to_vec(b)))
    c = integrate_tick(p64, x, CMD, ENV, 0.0025, 3, unroll=False, normalise=False)
    np.testing.assert_allclose(np.asarray(state_to_vec(c)), np.asarray(state_to_vec(b)), rtol=1e-14, atol=1e-14)


def test_sim_integrator_key():
    assert SimConfig().integrator == "rk4"
    assert SimConfig.from_dict({"integrator": "rk2"}).integrator == "rk2"
    for bad in ("rk5", 4, None):
        with pytest.raises(QFTInputError) as e:
            SimConfig.from_dict({"integrator": bad})
        assert e.value.field == "sim.integrator"


def test_rollout_flies_each_scheme_close_to_rk4():
    from sims.controllers.simple_pid import PIDAttitude, PIDPosition
    from sims.environment.wind import WindConfig, make_wind_cases
    from sims.rollout import ControllerStack, simulate
    from sims.trajectory import constant_reference
    from sims.vehicle import VehicleConfig
    cfg = SimConfig(duration_s=0.5, dtype="float64", sensor_noise=False, turbulence=False, substeps=2)
    p = VehicleConfig().sample_params(2, seed=0, dtype=F64)
    w = make_wind_cases(WindConfig(), 2, cfg.dt_att, seed=0, dtype=F64)
    stack, ref = ControllerStack(PIDPosition(), PIDAttitude()), constant_reference((0.5, -0.3, 5.5))
    out = {m: np.asarray(state_to_vec(simulate(p, w, stack, ref, cfg=replace(cfg, integrator=m)).final_state))
           for m in INTEGRATORS}
    assert np.max(np.abs(out["rk2"] - out["rk4"])) < 1e-3
    assert 0 < np.max(np.abs(out["euler"] - out["rk4"])) < 5e-2
