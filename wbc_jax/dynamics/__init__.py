"""Floating-base rigid-body dynamics, mixed representation (conventions: :mod:`wbc_jax.robot.robot`).

Every function takes ``(robot, state, ...)`` for one robot; batch with ``jax.vmap``, compile
with ``jax.jit``, differentiate with ``jax.grad`` (also with respect to
``robot.inertial_params``).
"""

from wbc_jax.dynamics.centroidal import (centroidal_bias, centroidal_momentum, centroidal_momentum_matrix,  # noqa: F401
                                         com_jacobian, com_position, total_mass)
from wbc_jax.dynamics.frames import frame_bias_acceleration, frame_jacobian, frame_pose  # noqa: F401
from wbc_jax.dynamics.regressor import regressor  # noqa: F401
from wbc_jax.dynamics.rigid_body import (bias_forces, external_generalized_forces, forward_dynamics,  # noqa: F401
                                         generalized_gravity, inverse_dynamics, mass_matrix)
from wbc_jax.dynamics.bundle import (ControllerQuantities, FrameQuantities, WholeBodyBundle,  # noqa: F401
                                     controller_quantities, whole_body_bundle)
