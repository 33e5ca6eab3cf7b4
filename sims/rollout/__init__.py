"""Multi-rate closed-loop quadrotor simulation in ``lax.scan``, vectorised over plants x wind cases.

How to plug controllers in
--------------------------
Controllers follow :mod:`sims.controllers.base`: a *position* controller
``step(state, obs, ref, dt) -> (AttitudeSetpoint, state)`` at ``SimConfig.pos_rate_hz`` (100 Hz)
and an *attitude* controller ``step(state, obs, setpoint, dt) -> (torques (3,) N m, state)`` at
``SimConfig.att_rate_hz`` (400 Hz); yaw is handled inside the attitude controller (from
``setpoint.yaw_rate``). Both must be pytrees (``jax.tree_util.register_dataclass``) with their
tunable numbers as leaves, so ``jax.grad`` reaches them. They see one plant (unbatched
``Observation``); the simulator vmaps. Pass them as ``ControllerStack(position, attitude)``.
A position controller whose class sets ``runs_every_attitude_tick = True`` (ArduCopter's
AC_PosControl: ``update_flight_mode`` is a 400 Hz fast task) is stepped at every attitude tick
with ``dt`` = 1/att_rate_hz; between estimator updates it reads the navigation estimate
propagated by the bias-corrected IMU acceleration (the EKF's output predictor), or the last
measured position and velocity without a navigation model. One that also sets
``advances_path_clock = True`` (ArduCopter: AC_WPNav's ``track_dt_scalar``) owns the reference's
clock: each tick its ``path_clock_rate(state, obs, dt)`` (0-1) advances the clock, and the tick
reads the reference table there (:func:`reference_at`), for the controller, the metrics and the
recorded ``ref_pos``; other stacks read the table at the tick's time.
Per tick: sensors -> (every pos tick) position controller -> setpoint; if
``Reference.use_attitude_ref`` the setpoint is (ref.euler roll, pitch, yaw_rate 0, thrust = m g of
the true plant) instead -> attitude controller -> torques -> mixer (+ clipping) -> rotor commands,
held for ``substeps`` RK4 steps. Conventions: world z up, x forward, y left; positive pitch
accelerates +x, positive roll accelerates -y (see quadrotor/dynamics.py).

Example::

    res = simulate(params, wind, ControllerStack(PIDPosition(), PIDAttitude()), traj.at,
                   Disturbance(), SimConfig(duration_s=10.0), key=jax.random.key(0))
    res.status, res.metrics["pos_mae_m"]

``params`` (VehicleParams) and ``wind`` (WindCases) carry the same leading batch size B (use
:func:`cross` for every plant x every wind case); the controller stack, reference and disturbance
are shared by the batch. ``rollout`` is the pure differentiable core (``jax.grad`` through it;
``SimConfig.remat_tick`` checkpoints every position tick, so a gradient stores one carry per tick;
``SimConfig.remat_segment_s`` adds an outer segment level for very long horizons); ``simulate_chunked``
runs any number of samples in bounded memory. Samples never raise: each carries a status code
(STATUS_*), its state is frozen at the first failure so no NaN leaks into the metrics.

Per tick only what changes per tick and per sample: the navigation filter's covariance and gains
(the same for every sample) are run once for the batch before the scan (:func:`_nav_schedule`)
and the GPS/baro updates are traced per kind of tick (a ``lax.switch`` on the tick, not a
per-sample select), a ``series`` row is built only on the ticks kept (``record_every``), and
wind terms the batch does not have (shear, gust, a series: ``WindFeatures``) are not traced.

Layout (one module per part; everything public is re-exported here):
:mod:`sims.rollout.results` (status codes, ``ControllerStack``, ``RolloutResult``, ``cross``),
:mod:`sims.rollout.reference` (the reference table), :mod:`sims.rollout.carry` (the scan carry
pytrees), :mod:`sims.rollout.tick` (one sample's tick loop, ``SampleRun``), :mod:`sims.rollout.core`
(the pure batched ``rollout``), :mod:`sims.rollout.runner` (input checks, the compiled-program
cache, shards and chunks: ``simulate``, ``simulate_chunked``). The plant integrator is chosen by
``SimConfig.integrator`` (:mod:`sims.vehicle.integrators`).
"""
from sims.rollout.carry import Health, ImuCarry, MetricSums, NavCarry, RolloutCarry, select
from sims.rollout.core import nav_schedule, rollout, single
from sims.rollout.reference import reference_at, reference_table
from sims.rollout.results import (
    STATUS_ATTITUDE,
    STATUS_NAMES,
    STATUS_NONFINITE,
    STATUS_OK,
    STATUS_POSITION,
    STATUS_SATURATED,
    ControllerStack,
    RolloutResult,
    cross,
    masked_mean,
    status_counts,
)
from sims.rollout.runner import MIN_SHARD, check_inputs, jitted, n_workers, run_shards, simulate, simulate_chunked
from sims.rollout.tick import SampleRun
from sims.sim_config import SimConfig  # the [sim] section (no JAX)

__all__ = ["STATUS_ATTITUDE", "STATUS_NAMES", "STATUS_NONFINITE", "STATUS_OK", "STATUS_POSITION",
           "STATUS_SATURATED", "ControllerStack", "Health", "ImuCarry", "MIN_SHARD", "MetricSums", "NavCarry",
           "RolloutCarry", "RolloutResult", "SampleRun", "SimConfig", "check_inputs", "cross", "jitted",
           "masked_mean", "n_workers", "nav_schedule", "reference_at", "reference_table", "rollout",
           "run_shards", "select", "simulate", "simulate_chunked", "single", "status_counts"]
