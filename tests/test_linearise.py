"""Hover linearisation: ideal pitch/roll/yaw = 1/(I s^2 (tau_m s + 1)), altitude with drag,
agreement with the simulator's own step response, batched plants."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal

from qftjax.linear.tf import TransferFunction
from sims.vehicle import make_params
from sims.vehicle.linearise import axis_coefficients, axis_transfer_functions, hover_jacobians

IDEAL = {"drag_lin_xy": 0.0, "drag_lin_z": 0.0, "drag_quad_xy": 0.0, "drag_quad_z": 0.0}


def _same_tf(num, den, num_ref, den_ref, rtol=1e-9):
    num, den = np.asarray(num, float), np.asarray(den, float)
    num_ref, den_ref = np.asarray(num_ref, float), np.asarray(den_ref, float)
    assert len(den) == len(den_ref), (den, den_ref)
    s = den_ref[0] / den[0]
    np.testing.assert_allclose(den * s, den_ref, rtol=rtol, atol=rtol * np.abs(den_ref).max())
    np.testing.assert_allclose(np.trim_zeros(num * s, "f"), np.trim_zeros(num_ref, "f"), rtol=rtol)


@pytest.mark.parametrize("frame", ["+", "x"])
def test_ideal_attitude_axes(frame):
    for jr in (0.0, 2e-5):   # rotor gyroscopics do not enter the hover linearisation of roll/pitch
        vals = dict(IDEAL, ixx=0.027, iyy=0.031, izz=0.06, tau_m=0.027, rotor_inertia=jr)
        p = make_params(vals, frame=frame)
        c = axis_coefficients(p)
        axes = (("roll", 0.027), ("pitch", 0.031)) + ((("yaw", 0.06),) if jr == 0 else ())
        for ax, inertia in axes:
            _same_tf(*c[ax], [1.0], [inertia * 0.027, inertia, 0.0, 0.0])
        _same_tf(*c["altitude"], [1.0], [float(p.mass) * 0.027, float(p.mass), 0.0, 0.0])


def test_altitude_with_linear_drag():
    p = make_params({"drag_lin_z": 0.2, "tau_m": 0.03})
    m = float(p.mass)
    num, den = axis_coefficients(p)["altitude"]
    ref_den = np.polymul([0.03, 1.0], np.polymul([m, 0.2], [1.0, 0.0]))
    _same_tf(num, den, [1.0], ref_den)


def test_batched_transfer_functions_match_templates_formula():
    iyy = np.array([0.023, 0.029, 0.035])
    tau = np.array([0.02, 0.03, 0.04])
    p = make_params(dict(IDEAL, iyy=iyy, tau_m=tau))
    tfs = axis_transfer_functions(p)
    P = tfs["pitch"]
    assert isinstance(P, TransferFunction)
    w = np.array([0.1, 1.0, 10.0, 100.0])
    got = np.asarray(P.freqresp(w))
    s = 1j * w
    ref = 1.0 / (iyy[:, None] * s ** 2 * (tau[:, None] * s + 1))
    np.testing.assert_allclose(got, ref, rtol=1e-9)


def test_jacobians_vmap_and_linear_model_matches_nonlinear_sim():
    p = make_params(dict(IDEAL, iyy=np.array([0.025, 0.033])))
    A, B, C = jax.vmap(hover_jacobians)(p)
    assert A.shape == (2, 17, 17) and B.shape == (2, 17, 4) and C.shape == (2, 4, 17)
    # tiny pitch-torque pulse: nonlinear response ~ linear prediction
    from sims.vehicle import Env, hover_state, integrate_tick, mix_unclipped, euler_from_quat
    q = p.index(0)
    x = hover_state(q, dtype=jnp.float64)
    T0 = float(q.mass) * 9.80665
    step = jax.jit(lambda x, tq: integrate_tick(q, x, mix_unclipped(q, T0, (0.0, tq, 0.0)),
                                                Env.zero(jnp.float64), 0.0025, 4,
                                                unroll=False))
    pitch = []
    for k in range(80):
        x = step(x, 1e-4)
        pitch.append(float(euler_from_quat(x.quat)[1]))
    num, den = axis_coefficients(q)["pitch"]
    t = 0.0025 * np.arange(1, 81)
    _, y = signal.step((num * 1e-4, den), T=np.concatenate([[0.0], t]))
    np.testing.assert_allclose(pitch, y[1:], rtol=1e-3, atol=1e-12)
