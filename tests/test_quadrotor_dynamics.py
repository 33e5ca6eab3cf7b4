"""Quadrotor dynamics: RK4 vs solve_ivp (float64), convergence order, invariants, hover, bad input."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from qftjax.errors import QFTInputError
from sims.vehicle import (
    Env,
    PlantState,
    derivative,
    hover_state,
    integrate_tick,
    make_params,
    state_to_vec,
    vec_to_state,
    wrench,
)
from sims.vehicle.dynamics import rk4_step, vector_field
from tests._vehicle_states import tumbling_state

F64 = jnp.float64


@pytest.fixture(scope="module")
def p64():
    return make_params({"rotor_inertia": 3e-5}, dtype=F64)


CMD = (600.0, 450.0, 520.0, 480.0)
ENV = Env((jnp.array(2.0), jnp.array(-1.0), jnp.array(0.3)), (0.0, 0.1, 0.0), (0.01, 0.0, -0.02),
          (0.0, 0.0, -0.5), (-0.25, 0.0, 0.0))


_rk4_run = jax.jit(lambda p, x0v, h, n: state_to_vec(jax.lax.fori_loop(
    0, n, lambda i, x: rk4_step(p, x, CMD, ENV, h), vec_to_state(x0v))), static_argnums=3)


def test_rk4_matches_solve_ivp_open_loop_and_is_fourth_order(p64):
    x0 = np.asarray(state_to_vec(tumbling_state(p64)))
    T = 0.4
    ref = solve_ivp(vector_field(p64, CMD, ENV), (0, T), x0, method="DOP853", rtol=1e-10,
                    atol=1e-12).y[:, -1]
    errs = []
    for n in (25, 50, 100):
        xn = np.asarray(_rk4_run(p64, jnp.asarray(x0), T / n, n))
        errs.append(np.max(np.abs(xn - ref) / (1 + np.abs(ref))))
    assert errs[-1] < 1e-7
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.7) and np.all(orders < 4.5), orders


def test_hover_is_equilibrium(p64):
    x0 = hover_state(p64, pos=(0.0, 0.0, 5.0), yaw=0.7, dtype=F64)
    d = state_to_vec(derivative(p64, x0, x0.rotor, Env.zero(F64)))
    assert np.max(np.abs(np.asarray(d))) < 1e-12
    thrust, tau = wrench(p64, x0.rotor)
    np.testing.assert_allclose(float(thrust), float(p64.mass) * 9.80665, rtol=1e-12)
    assert max(abs(float(t)) for t in tau) < 1e-12


def test_energy_and_angular_momentum_conserved_without_drag_or_input():
    p = make_params({"drag_lin_xy": 0.0, "drag_lin_z": 0.0, "drag_quad_xy": 0.0,
                     "drag_quad_z": 0.0, "ixx": 0.02, "iyy": 0.035}, dtype=F64)
    x = tumbling_state(p)
    zero4 = (0.0, 0.0, 0.0, 0.0)
    x = PlantState(x.pos, x.vel, x.quat, x.omega, zero4)   # rotors stopped, no input
    J = np.array([0.02, 0.035, 0.055])

    def invariants(v):
        from sims.vehicle.dynamics import rotmat
        s = vec_to_state(jnp.asarray(v))
        R = np.array(rotmat(s.quat), dtype=float)
        w = np.array(s.omega, dtype=float)
        e = 0.5 * float(p.mass) * np.sum(np.array(s.vel) ** 2) + float(p.mass) * 9.80665 * float(
            s.pos[2]) + 0.5 * w @ (J * w)
        return e, R @ (J * w), np.array(s.vel[:2])
    step = jax.jit(lambda s: integrate_tick(p, s, zero4, Env.zero(F64), 0.0025, 4, unroll=False))
    e0, h0, v0 = invariants(state_to_vec(x))
    for _ in range(400):
        x = step(x)
    e1, h1, v1 = invariants(state_to_vec(x))
    assert abs(e1 - e0) < 1e-8 * abs(e0)
    np.testing.assert_allclose(h1, h0, atol=1e-9)
    np.testing.assert_allclose(v1, v0, atol=1e-12)


def test_gimbal_locks_translation(p64):
    x = tumbling_state(p64)
    d = derivative(p64, x, CMD, ENV, gimbal=True, gimbal_friction=0.01)
    assert all(float(c) == 0.0 for c in (*d.pos, *d.vel))
    assert any(abs(float(c)) > 0 for c in d.omega)


@pytest.mark.parametrize("field,value", [("mass", -1.0), ("ixx", 0.0), ("tau_m", -0.01),
                                         ("b", float("nan")), ("omega_max", 100.0)])
def test_bad_parameters_raise(field, value):
    with pytest.raises(QFTInputError) as e:
        make_params({field: value})
    assert field in e.value.field


def test_bad_frame_and_unknown_key():
    with pytest.raises(QFTInputError):
        make_params(frame="h")
    with pytest.raises(QFTInputError):
        make_params({"masss": 1.0})


def test_config_sections_parse_to_recon_defaults():
    import tomllib
    from importlib import resources

    from sims.environment.wind import WindConfig
    from sims.rollout import SimConfig
    from sims.sensors import SensorConfig
    from sims.vehicle import VehicleConfig
    from sims.vehicle.params import RECON_VEHICLE
    d = tomllib.loads((resources.files("sims") / "configs" / "paper.toml").read_text())
    assert VehicleConfig.from_dict(d["vehicle"]).box == RECON_VEHICLE
    assert WindConfig.from_dict(d["wind"]) == WindConfig()
    assert SensorConfig.from_dict(d["sensors"]) == SensorConfig()
    assert SimConfig.from_dict(d["sim"]) == SimConfig()
    s = VehicleConfig().sample(16, seed=1)
    assert np.all((s["mass"] >= 1.4) & (s["mass"] <= 1.6)) and np.all(s["ixx"] == s["iyy"])
    p = VehicleConfig().sample_params(16, seed=1)
    assert p.batch_size == 16 and p.mass.dtype == jnp.float32


@pytest.mark.parametrize("d,field", [({"mass": {"nominal": 1.5, "range": [1.6, 1.7]}}, "vehicle.mass.range"),
                                     ({"ixx": {"nominal": -1.0}}, "vehicle.ixx.nominal"),
                                     ({"tau_m": {"nominal": 0.03, "range": [-0.01, 0.04]}}, "vehicle.tau_m.range[0]"),
                                     ({"frame": "y"}, "vehicle.frame"),
                                     ({"wingspan": 1.0}, "vehicle.wingspan")])
def test_bad_vehicle_config(d, field):
    from sims.vehicle import VehicleConfig
    with pytest.raises(QFTInputError) as e:
        VehicleConfig.from_dict(d)
    assert e.value.field == field
