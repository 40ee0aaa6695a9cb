"""The actuation layer between a whole-body controller and a simulated (or real) robot.

Two sides, both pure functions of arrays (``jit``/``vmap``-able, float32 or float64):

* **Controller side** (:func:`actuation_command`, at the control rate, e.g. 100 Hz): from the
  desired joint torques ``tau_d`` (n,) of the whole-body controller, the estimated joint
  torques ``tau_hat`` (n,) and velocities ``qdot`` (n,), the controller's coefficients
  (nominal or identified) and the PI state, the voltage command ``V`` (n motors) and the new
  state. Joint quantities are mapped to the motor side (``tau_theta = T^T tau_q``,
  ``thetadot = T^-1 qdot``, eq. 6) and eq. 4 runs per motor.
* **Plant side** (:func:`plant_joint_torque`, at the simulation rate, V held between control
  periods): the *true* motor model turns ``V`` and the joint velocities into the torque
  applied to the joints: ``tau_theta = (V - friction_true(thetadot)) / kt_true`` (inverse of
  eq. 3), ``tau_q = T^-T tau_theta``.

Units: ``V`` in PWM duty, ``[-1, 1]`` (see :mod:`wbc_jax.actuation.motor`), torques N m,
velocities rad/s; joint vectors in the robot's ``joint_names`` order, motor vectors in the
transmission's ``motor_names`` order (see :mod:`wbc_jax.actuation.coupling`).

Coulomb friction in an explicit simulation step: with the exact sign, the friction torque
switches by ``2 kc / kt`` whenever a velocity crosses zero, which chatters at a fixed step.
The plant therefore takes a smoothing ``k_s`` (s/rad) for its own sign function;
:func:`stable_plant_k_s` picks, per motor, the steepest ``tanh`` whose slope at zero velocity
keeps an explicit step stable for the motor's effective inertia.

Wiring in a closed loop (``experiments/closed_loop.py``'s ``rollout``): carry the
:class:`~wbc_jax.actuation.torque_control.TorqueControlState` in the control scan, call
:func:`actuation_command` after the controller, hold ``V`` over the plant substeps and pass
:func:`mjx_plant_actuation`'s function as the ``actuation`` callback with ``V`` in place of the
torque.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax.actuation.coupling import Transmission
from wbc_jax.actuation.motor import MotorCoefficients, motor_torque
from wbc_jax.actuation.torque_control import (TorqueControlGains, TorqueControlState, init_torque_control_state,
                                              torque_control_step)

__all__ = ["ActuationLayer", "actuation_command", "plant_joint_torque", "mjx_plant_actuation", "stable_plant_k_s"]


def actuation_command(transmission: Transmission, coeffs: MotorCoefficients, gains: TorqueControlGains,
                      state: TorqueControlState, tau_d, tau_hat, qdot, dt):
    """Voltage command (n,) and new PI state from joint-side ``tau_d``, ``tau_hat`` (n,) N m and
    ``qdot`` (n,) rad/s, with eq. 4 applied on the motor side (coupled groups through T).

    ``coeffs``/``gains``/``state`` are per motor, in ``transmission.motor_names`` order.
    """
    tau_d_m = transmission.motor_torque(tau_d)
    tau_hat_m = transmission.motor_torque(tau_hat)
    thetadot = transmission.motor_velocity(qdot)
    return torque_control_step(coeffs, gains, state, tau_d_m, tau_hat_m, thetadot, dt)


def plant_joint_torque(transmission: Transmission, true_coeffs: MotorCoefficients, voltage, qdot, k_s=None,
                       v_max=None):
    """Joint torque (n,) N m that the motors with the *true* coefficients apply for ``voltage``
    (n,) at joint velocities ``qdot`` (n,) rad/s: the inverse of eq. 3 on the motor side, mapped
    with ``tau_q = T^-T tau_theta``.

    ``k_s`` (scalar or (n,), s/rad) smooths the plant's Coulomb sign (``None``: exact sign);
    ``v_max`` (scalar or (n,)) saturates the voltage first (``None``: no saturation).
    """
    voltage = jnp.asarray(voltage)
    if v_max is not None:
        v_max = jnp.asarray(v_max, voltage.dtype)
        voltage = jnp.clip(voltage, -v_max, v_max)
    thetadot = transmission.motor_velocity(qdot)
    tau_m = motor_torque(true_coeffs, voltage, thetadot, k_s)
    return transmission.joint_torque(tau_m)


def mjx_plant_actuation(transmission: Transmission, true_coeffs: MotorCoefficients, k_s=None, v_max=1.0,
                        cancel_joint_damping=True):
    """A plant callback ``actuation(plant_m, V, qvel) -> ctrl`` for an MJX model whose actuators
    are joint-torque motors in joint order (the generated iCub scenes).

    ``qvel``: the MJX generalized velocity (the joints are its last n entries). ``ctrl`` is the
    joint torque of :func:`plant_joint_torque`; with ``cancel_joint_damping`` the model's joint
    damping (``plant_m.dof_damping``, imported from the URDF) is added back, so that the motor
    model's friction is the only joint friction (as the closed loop's ideal actuation does).
    """
    n = transmission.n

    def actuation(plant_m, voltage, qvel):
        qdot = qvel[qvel.shape[0] - n:]
        tau = plant_joint_torque(transmission, true_coeffs, voltage, qdot, k_s, v_max)
        if cancel_joint_damping:
            damping = plant_m.dof_damping[plant_m.dof_damping.shape[0] - n:]
            tau = tau + damping.astype(tau.dtype) * qdot
        return tau

    return actuation


def stable_plant_k_s(mj_model, transmission: Transmission, coeffs: MotorCoefficients, dt: float, alpha=0.5,
                     qpos=None, k_s_min=1.0, k_s_max=1000.0) -> np.ndarray:
    """Per-motor plant smoothing ``k_s`` (n,) s/rad for an explicit step of ``dt`` seconds.

    The friction's slope at zero velocity, ``(kv + kc k_s) / kt`` (N m s/rad), acts as a
    damping integrated explicitly; a step is stable when ``dt * slope / I_eff < 2``, with
    ``I_eff = 1 / (T^-1 M^-1 T^-T)_ii`` the motor's effective inertia (kg m^2) at ``qpos``
    (default: the model's ``qpos0``; the free base is left free, the conservative case). This
    picks ``k_s`` so that ``dt * slope / I_eff = alpha`` per motor (``alpha = 0.5``: a factor 4
    of margin for the coupling between joints), clipped to ``[k_s_min, k_s_max]``. Host-side
    (NumPy, MuJoCo C).
    """
    import mujoco

    d = mujoco.MjData(mj_model)
    if qpos is not None:
        d.qpos[:] = np.asarray(qpos)
    mujoco.mj_forward(mj_model, d)
    M = np.zeros((mj_model.nv, mj_model.nv))
    mujoco.mj_fullM(mj_model, d, M)  # includes the armature
    n = transmission.n
    Minv_q = np.linalg.inv(M)[-n:, -n:]
    Tinv = np.asarray(transmission.T_inv, dtype=np.float64)
    inertia = 1.0 / np.diag(Tinv @ Minv_q @ Tinv.T)
    c = jax.tree_util.tree_map(lambda a: np.asarray(a, dtype=np.float64), coeffs)
    viscous = np.maximum(c.kvp, c.kvn) / c.kt
    coulomb = np.maximum(c.kcp, c.kcn) / c.kt
    budget = alpha * inertia / dt - viscous
    k_s = np.where(coulomb > 0, budget / np.where(coulomb > 0, coulomb, 1.0), k_s_max)
    return np.clip(k_s, k_s_min, k_s_max)


@dataclasses.dataclass(frozen=True)
class ActuationLayer:
    """Bundles the transmission, the torque-control gains and the control period ``dt`` (s).

    A pytree (``transmission``, ``gains`` and ``dt`` traced), so it can sit inside jitted and
    vmapped code; its methods are the module's functions with these arguments filled in.
    """

    transmission: Transmission
    gains: TorqueControlGains
    dt: jax.Array

    @staticmethod
    def create(transmission: Transmission, dt=0.01, gains: TorqueControlGains | None = None,
               dtype=jnp.float64) -> "ActuationLayer":
        gains = gains if gains is not None else TorqueControlGains.create(transmission.n, dtype=dtype)
        return ActuationLayer(transmission.astype(dtype), gains.astype(dtype), jnp.asarray(dt, dtype))

    def init_state(self) -> TorqueControlState:
        return init_torque_control_state(self.transmission.n, self.transmission.T.dtype)

    def command(self, coeffs: MotorCoefficients, state: TorqueControlState, tau_d, tau_hat, qdot):
        """``(V, new_state)``, see :func:`actuation_command`."""
        return actuation_command(self.transmission, coeffs, self.gains, state, tau_d, tau_hat, qdot, self.dt)

    def plant(self, true_coeffs: MotorCoefficients, voltage, qdot, k_s=None):
        """Joint torque (n,), see :func:`plant_joint_torque` (saturated at the gains' ``v_max``)."""
        return plant_joint_torque(self.transmission, true_coeffs, voltage, qdot, k_s, self.gains.v_max)


jax.tree_util.register_dataclass(ActuationLayer, data_fields=["transmission", "gains", "dt"], meta_fields=[])
