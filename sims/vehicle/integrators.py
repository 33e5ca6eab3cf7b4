"""The plant integrator over one control tick, behind one small interface: a *step*
``(params, state, cmd, env, h, gimbal, gimbal_friction) -> state`` advances the rigid body by
``h`` seconds with the rotor commands, wind and disturbance held; :func:`integrate_tick` takes
``substeps`` steps of ``dt / substeps`` and renormalises the quaternion.

Schemes (``[sim] integrator``, :data:`sims.sim_config.INTEGRATORS`): ``"rk4"`` classical
Runge–Kutta (4 derivative evaluations a step, order 4; the default), ``"rk2"`` explicit midpoint
(2 evaluations, order 2), ``"euler"`` forward Euler (1 evaluation, order 1). The work-precision
study (``qftjax bench --only work_precision``) measures which one, at how many substeps, the
study's answers need.
"""
from __future__ import annotations

from collections.abc import Callable

import jax

from sims.sim_config import INTEGRATORS
from sims.vehicle.dynamics import Env, PlantState, axpy, derivative, fusion_fence, normalise_quat, rk4_step
from sims.vehicle.params import VehicleParams

Step = Callable[..., PlantState]     # (p, x, cmd, env, h, gimbal, gimbal_friction) -> PlantState


def midpoint_step(p: VehicleParams, x: PlantState, cmd, env: Env, h, gimbal: bool = False,
                  gimbal_friction=0.0) -> PlantState:
    """One explicit-midpoint (RK2) step of length ``h`` (s) with inputs held constant."""
    f = lambda s: derivative(p, fusion_fence(s, p), cmd, env, gimbal, gimbal_friction)  # noqa: E731
    return axpy(h, f(axpy(h / 2, f(x), x)), x)


def euler_step(p: VehicleParams, x: PlantState, cmd, env: Env, h, gimbal: bool = False,
               gimbal_friction=0.0) -> PlantState:
    """One forward-Euler step of length ``h`` (s) with inputs held constant."""
    return axpy(h, derivative(p, x, cmd, env, gimbal, gimbal_friction), x)


STEPS: dict[str, Step] = {"rk4": rk4_step, "rk2": midpoint_step, "euler": euler_step}
EVALUATIONS = {"rk4": 4, "rk2": 2, "euler": 1}      # derivative evaluations per step
assert tuple(STEPS) == INTEGRATORS


def step_of(method: str) -> Step:
    """The step function of scheme ``method`` (one of :data:`STEPS`)."""
    try:
        return STEPS[method]
    except KeyError:
        raise ValueError(f"integrator {method!r}: one of {sorted(STEPS)}") from None


def integrate_tick(p: VehicleParams, x: PlantState, cmd, env: Env, dt, substeps: int,
                   gimbal: bool = False, gimbal_friction=0.0, normalise: bool = True,
                   unroll: bool = True, method: str = "rk4") -> PlantState:
    """Advance one control tick of length ``dt`` (s) with ``substeps`` steps (static count) of
    scheme ``method``.

    ``unroll``: True = Python-unrolled (fastest run, slower compile), False = ``fori_loop``.
    """
    step = step_of(method)
    h = dt / substeps
    if unroll:
        for _ in range(substeps):
            x = step(p, x, cmd, env, h, gimbal, gimbal_friction)
    else:
        x = jax.lax.fori_loop(0, substeps, lambda i, s: step(p, s, cmd, env, h, gimbal, gimbal_friction), x)
    return normalise_quat(x) if normalise else x


__all__ = ["EVALUATIONS", "STEPS", "Step", "euler_step", "integrate_tick", "midpoint_step", "step_of"]
