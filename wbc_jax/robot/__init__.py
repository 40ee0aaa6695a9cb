"""Robots and their states (see :mod:`wbc_jax.robot.robot` for the conventions)."""

from wbc_jax.robot.loading import DEFAULT_ROBOT, load_robot, robot_from_mujoco  # noqa: F401
from wbc_jax.robot.robot import (FTSensor, Robot, RobotInfo, inertial_parameters_from_mujoco,  # noqa: F401
                                 mujoco_inertials_from_parameters)
from wbc_jax.robot.state import RobotState, state_is_valid  # noqa: F401
