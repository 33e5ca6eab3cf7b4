"""Shared vehicle states for the dynamics and integrator tests."""
import jax.numpy as jnp
import numpy as np

from sims.vehicle import PlantState, hover_state


def tumbling_state(p) -> PlantState:
    """A float64 state far from hover: moving, tilted, spinning, rotors unequal."""
    x0 = hover_state(p, pos=(1.0, -2.0, 3.0), yaw=0.3, dtype=jnp.float64)
    q = np.array([0.9, 0.2, -0.3, 0.25])
    q /= np.linalg.norm(q)
    return PlantState(x0.pos, (0.5, -0.2, 1.0), tuple(jnp.asarray(q)), (1.5, -2.0, 0.7),
                      tuple(x0.rotor[i] * (1 + 0.05 * i) for i in range(4)))
