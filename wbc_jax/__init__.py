"""wbc-jax: differentiable whole-body dynamics, estimation and control of humanoids in JAX."""

from wbc_jax import contacts, dynamics, errors, estimation, spatial  # noqa: F401
from wbc_jax.robot import DEFAULT_ROBOT, Robot, RobotState, load_robot  # noqa: F401

__version__ = "0.1.0"
