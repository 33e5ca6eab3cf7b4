"""Nonlinear quadrotor model: parameters, rigid-body dynamics, mixer, hover linearisation."""
from .params import (GRAVITY, RECON_VEHICLE, VehicleConfig, VehicleParams, make_params,
                     validate_params)
from .dynamics import (Env, PlantState, derivative, euler_from_quat, hover_state, integrate_tick,
                       quat_from_euler, rk4_step, state_to_vec, vec_to_state)
from .mixer import mix, mix_unclipped, wrench

__all__ = ["GRAVITY", "RECON_VEHICLE", "VehicleConfig", "VehicleParams", "make_params",
           "validate_params", "Env", "PlantState", "derivative", "euler_from_quat", "hover_state",
           "integrate_tick", "quat_from_euler", "rk4_step", "state_to_vec", "vec_to_state", "mix",
           "mix_unclipped", "wrench"]
