"""The sensor-noise model of identification datasets (:func:`identification.excitation.add_noise`
adds it; :func:`identification.inertial.prepare_dataset` weights rows by it)."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Standard deviations of white Gaussian noise added to a dataset (:func:`add_noise`).

    Defaults, assumed for the iCub (documented choices, not measured here):

    * F/T sensors: ``ft_force`` 0.5 N and ``ft_torque`` 0.02 N m per axis (the levels the
      estimation experiments of this project use; the iCub's strain-gauge sensors are of
      that order once their offsets are removed);
    * encoders: ``joint_position`` 5e-4 rad (0.03 deg, a 14-bit absolute encoder's
      quantization is 3.8e-4 rad); ``joint_velocity`` 5e-3 rad/s and ``joint_acceleration``
      0.05 rad/s^2: what remains after the filtering that gives velocities and accelerations
      from the encoders;
    * ``generalized_forces``: ``base_force`` 1 N, ``base_torque`` 0.05 N m, ``joint_torque``
      0.05 N m (only used when a dataset carries them).
    """

    ft_force: float = 0.5
    ft_torque: float = 0.02
    joint_position: float = 5e-4
    joint_velocity: float = 5e-3
    joint_acceleration: float = 0.05
    base_force: float = 1.0
    base_torque: float = 0.05
    joint_torque: float = 0.05

    def ft_std(self) -> np.ndarray:
        """(6,) ``[force (3); torque (3)]`` std of one F/T reading."""
        return np.array([self.ft_force] * 3 + [self.ft_torque] * 3)

    def generalized_force_std(self, n_joints) -> np.ndarray:
        """(6 + n,) std of ``generalized_forces``."""
        return np.array([self.base_force] * 3 + [self.base_torque] * 3 + [self.joint_torque] * n_joints)
