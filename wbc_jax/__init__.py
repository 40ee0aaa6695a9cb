"""wbc-jax: differentiable whole-body dynamics, estimation and control of humanoids in JAX."""

from wbc_jax._mjx_import import import_mjx

import_mjx()  # before any module imports mujoco.mjx (see wbc_jax._mjx_import)

from wbc_jax import contacts, dynamics, errors, estimation, spatial  # noqa: E402,F401
from wbc_jax.robot import DEFAULT_ROBOT, Robot, RobotState, load_robot  # noqa: E402,F401

__version__ = "0.1.0"
