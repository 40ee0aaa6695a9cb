"""Contact-wrench and joint-torque estimation from the six-axis F/T sensors (paper §3.2)."""

from wbc_jax.estimation.external import Contact, ExternalWrenchEstimate, estimate_external_wrenches  # noqa: F401
from wbc_jax.estimation.internal import estimate_joint_torques, internal_wrenches, predict_ft  # noqa: F401
from wbc_jax.estimation.measurements import (MeasurementError, check_ft_measurements, ft_from_mujoco,  # noqa: F401
                                             kinematics_from_imu)
from wbc_jax.estimation.subtrees import SubtreePartition, subtree_partition  # noqa: F401
