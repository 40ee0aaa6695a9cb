"""What the controller sees of the plant: encoders and base state, F/T readings, skin flags."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from wbc_jax.estimation import ft_from_mujoco
from wbc_jax.robot.state import RobotState
from wbc_jax.sim.plant import Plant, contact_wrenches

SKIN_THRESHOLD_N = 0.1


def skin_flags(plant: Plant, d):
    """(2,) bool: contact sensed on the left / right arm (the geoms of its hand contact, e.g.
    forearm and hand).

    The simulated skin is the plant's contact data: an arm is in contact when the normal force
    on its hand contact's geoms exceeds ``SKIN_THRESHOLD_N``. (The generated models also carry
    MuJoCo ``touch`` sensors on those volumes; MJX 3.17 reports zero for them on capsule sites,
    while MuJoCo C reports the forces, so the contact data are used.) A plant without hand
    contacts senses none.
    """
    if not plant.arm_geoms:
        return jnp.zeros(2, bool)
    w = contact_wrenches(plant, d, plant.arm_geoms)
    return jnp.linalg.norm(w[:, :3], axis=-1) > SKIN_THRESHOLD_N


def sense(robot, plant: Plant, d, key, noise_std):
    """``(state, ft, skin)``: the :class:`RobotState` of the plant data ``d``, the F/T readings
    (n_ft, 6) with white noise of std ``noise_std`` (6,), the skin flags (2,)."""
    qpos, qvel = d.qpos, d.qvel
    state = RobotState.from_mujoco(robot, qpos, qvel)
    ft = ft_from_mujoco(robot, d)
    ft = ft + noise_std * jax.random.normal(key, ft.shape, ft.dtype)
    skin = skin_flags(plant, d)
    return state, ft, skin


