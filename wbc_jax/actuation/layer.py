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

In a closed loop (:func:`wbc_jax.sim.rollout`) an :class:`ActuationLayer` sits between the
controller and the plant: :class:`IdealActuation` applies the commanded torque;
:class:`MotorActuation` (:func:`make_motor_actuation`) estimates the joint torques from the
F/T sensors, runs :func:`actuation_command` after the controller, holds ``V`` over the plant
substeps and applies :func:`mjx_plant_actuation` at every plant step.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax.actuation.coupling import Transmission, robot_transmission
from wbc_jax.actuation.errors import ParameterFileError
from wbc_jax.actuation.motor import MotorCoefficients, motor_torque, nominal_coefficients, perturbed_coefficients
from wbc_jax.actuation.parameters import load_motor_parameters
from wbc_jax.actuation.torque_control import (TorqueControlGains, TorqueControlState, init_torque_control_state,
                                              torque_control_step)
from wbc_jax.estimation import Contact, estimate_joint_torques
from wbc_jax.robot.state import RobotState

__all__ = ["ActuationInputs", "ActuationLayer", "IdealActuation", "MotorActuation", "ideal_actuation", "make_motor_actuation",
           "true_motor_coefficients", "actuation_command", "plant_joint_torque", "mjx_plant_actuation",
           "stable_plant_k_s"]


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


def ideal_actuation(plant_m, tau, qvel):
    """Joint torque as commanded (the motor cancels its own joint damping)."""
    return tau + plant_m.dof_damping[6:] * qvel[6:]


@dataclasses.dataclass(frozen=True)
class ActuationInputs:
    """What an :class:`ActuationLayer` senses at one control period (the ``obs`` of
    :meth:`ActuationLayer.command`; a registered pytree, every field traced).

    * ``state``: the :class:`~wbc_jax.RobotState` the whole-body controller used at ``t_k``
      (joint encoders and base estimator; mixed base velocity, world axes);
    * ``ft``: (n_ft, 6) the F/T readings in ``robot.ft_sensor_names`` order, noise (and any
      bias) included, rows ``[force (N); torque (N m)]`` in the sensor's axes, URDF
      convention (:func:`wbc_jax.estimation.ft_from_mujoco`);
    * ``arm_active``: (2,) bool, the FSM's active arm contacts (left, right);
    * ``sample_state``: the :class:`~wbc_jax.RobotState` at the instant of the F/T readings
      (the start of the plant's last step, ``t_k - sim_dt``), or ``None``;
    * ``sample_nudot``: (nv,) the plant's own mixed acceleration at that instant (m/s^2 and
      rad/s^2 for the base, world axes; rad/s^2 for the joints; a diagnostic a real robot does
      not have), or ``None``.

    The rollout fills ``sample_state`` and ``sample_nudot`` only for a layer whose
    ``uses_sample_state`` is True; otherwise they are ``None``.
    """

    state: RobotState
    ft: jax.Array
    arm_active: jax.Array
    sample_state: RobotState | None = None
    sample_nudot: jax.Array | None = None

    def replace(self, **kw) -> ActuationInputs:
        return dataclasses.replace(self, **kw)


jax.tree_util.register_dataclass(ActuationInputs, data_fields=["state", "ft", "arm_active", "sample_state",
                                                               "sample_nudot"], meta_fields=[])


class ActuationLayer(Protocol):
    """What :func:`wbc_jax.sim.rollout` calls between the whole-body controller and the plant.

    * ``init(robot, state0)`` -> its state (a pytree carried in the control ``lax.scan``);
    * ``command(robot, carry, tau_d, obs, k, cfg)`` -> ``(command, carry, log)``, once per
      control period, after the whole-body controller: ``tau_d`` (n,) the desired joint
      torques (N m, finite), ``k`` the control-step index, ``cfg`` the loop's settings
      (``control_dt``, ``arms``), ``obs`` an :class:`ActuationInputs` of what the robot
      senses: ``state`` (the ``RobotState`` the whole-body controller used), ``ft`` (n_ft, 6)
      the F/T readings (noise included), ``arm_active`` (2,) bool the FSM's active arm
      contacts (left, right), and, for a layer whose ``uses_sample_state`` is True,
      ``sample_state`` (the ``RobotState`` at the instant of the F/T readings) and
      ``sample_nudot`` (nv,) the plant's own mixed acceleration at that instant (a diagnostic
      a real robot does not have; both ``None`` otherwise); ``command`` is held over the plant
      substeps, ``log`` a dict of per-step arrays;
    * ``plant(plant_m, command, qvel)`` -> the MJX ``ctrl`` (joint-torque actuators), at
      every plant step.

    Implementations: :class:`IdealActuation` (the commanded torque is applied) and
    :class:`MotorActuation` (torque control through the motor model of eq. 3-6).
    """

    uses_sample_state: bool

    def init(self, robot, state0): ...

    def command(self, robot, carry, tau_d, obs: ActuationInputs, k, cfg): ...

    def plant(self, plant_m, command, qvel): ...


@dataclasses.dataclass(frozen=True)
class IdealActuation:
    """The commanded joint torque is the plant's joint torque (``fn(plant_m, tau, qvel)``,
    default :func:`ideal_actuation`); no state, nothing logged."""

    fn: Callable = ideal_actuation
    uses_sample_state = False

    def init(self, robot, state0):
        return ()

    def command(self, robot, carry, tau_d, obs: ActuationInputs, k, cfg):
        return tau_d, carry, {}

    def plant(self, plant_m, command, qvel):
        return self.fn(plant_m, command, qvel)


@dataclasses.dataclass(frozen=True)
class MotorActuation:
    """Joint-torque control through the motors (Nori et al. 2015, §3.2-3.3, eq. 3-6).

    **Controller side**, once per control period ``dt`` (the whole-body controller's rate),
    from one consistent sensor snapshot: MuJoCo computes its sensors before it integrates, so
    the F/T readings available at ``t_k`` are those of the plant's last step, at
    ``t_k - sim_dt``; the encoders and the base state are read at that same instant
    (``obs.sample_state``):

    1. accelerations from what a real robot has: the backward difference of the sampled mixed
       velocity ``nu`` (base velocity of the base estimator, joint velocities of the encoders)
       between control steps, ``nudot_k = (nu_k - nu_{k-1}) / dt``, the mean acceleration over
       the last period (it lags the true one by about ``dt / 2``). ``plant_acceleration = 1``
       replaces it by the plant's own acceleration at the sample (a diagnostic: the estimator
       is then exact up to rounding, see the tests);
    2. the joint torques ``tau_hat`` (n,) from the six F/T readings *with their noise* and that
       acceleration, by :func:`wbc_jax.estimation.estimate_joint_torques` with the active
       contacts (``contacts``: the feet, always; ``arm_contacts``: each arm's point contact,
       used for that arm's joints while the FSM has it active), with the controller's own
       ``Robot`` model; ``tau_hat`` is the total torque each joint transmits, which is what
       the motors apply (the plant's joint damping is cancelled by the motors, see below);
    3. eq. 4 on the motor side (coupled torso through ``T``, eq. 5-6) with the controller's
       ``coeffs`` and ``gains``, the velocity feed-forward from the encoders at ``t_k``, the PI
       state carried in the scan: the voltage ``V`` (n) in PWM duty, held over the period.

    ``tau_hat_k`` measures the torque of the previous voltage; eq. 4 compares it with
    ``tau_d_k`` (``delay_compensation = 0``, the default) or, with ``delay_compensation = 1``,
    with ``tau_d_{k-1}``, the target that voltage was computed for (the PI error is then
    ``tau_hat_k - tau_d_{k-1}``; the feed-forward still uses ``tau_d_k``).

    **Safe fallback** (never NaN to the plant; flags logged): on the first step (no previous
    velocity, so no acceleration), or when the readings, the acceleration or ``tau_hat`` are not
    finite, the PI error is taken as zero (``estimate_ok = False``: feed-forward of eq. 4 only,
    the integral held); if the voltage itself is not finite (``actuation_ok = False``) the
    voltage is 0 (amplifiers off, the motors only brake by their friction) and the PI state
    is kept.

    **Plant side**, at every simulation step: :func:`wbc_jax.actuation.mjx_plant_actuation`
    with the *true* coefficients ``true_coeffs``, the plant's sign smoothing ``plant_k_s``
    (n,) s/rad and saturation ``v_max``: ``tau_theta = (V - friction_true(thetadot)) / kt``,
    ``tau_q = T^-T tau_theta``, the model's joint damping added back so that the motor model's
    friction is the only joint friction.

    A pytree: every array field is traced (so rollouts can be ``vmap``-ed over controller
    coefficients, true coefficients, gains, ``delay_compensation`` or ``plant_acceleration``);
    ``contacts`` and ``arm_contacts`` are static. Build it with :func:`make_motor_actuation`.
    """

    transmission: object  # wbc_jax.actuation.Transmission
    gains: object  # TorqueControlGains (m,)
    coeffs: object  # MotorCoefficients (m,): the controller's (nominal, loaded or fitted)
    true_coeffs: object  # MotorCoefficients (m,): the plant's
    plant_k_s: jax.Array  # (m,) s/rad, the plant's tanh smoothing of the Coulomb sign
    v_max: jax.Array  # () plant amplifier saturation, PWM duty
    delay_compensation: jax.Array  # () 0 or 1, see above
    plant_acceleration: jax.Array  # () 0 (finite differences) or 1 (the plant's, diagnostic)
    contacts: tuple = ()  # static: estimator contacts always active (the feet)
    arm_contacts: tuple = ()  # static: (left, right) arm contacts, used when cfg.arms

    uses_sample_state = True

    def replace(self, **kw) -> "MotorActuation":
        return dataclasses.replace(self, **kw)

    def init(self, robot, state0):
        nu0 = state0.generalized_velocity()
        return (init_torque_control_state(self.transmission.n, nu0.dtype), nu0, jnp.zeros(robot.n_joints, nu0.dtype))

    def estimate(self, robot, state, accelerations, ft, arm_active, cfg):
        """``tau_hat`` (n,) N m from the F/T readings with the active contacts."""
        tau_hat = estimate_joint_torques(robot, state, accelerations, ft, self.contacts)
        if cfg.arms and self.arm_contacts:
            with_arms = estimate_joint_torques(robot, state, accelerations, ft, self.contacts + self.arm_contacts)
            use = jnp.any(jnp.asarray(robot.contact_joint_masks("hand")) & arm_active[:, None], 0)
            tau_hat = jnp.where(use, with_arms, tau_hat)
        return tau_hat

    def command(self, robot, carry, tau_d, obs: ActuationInputs, k, cfg):
        pi, nu_prev, tau_d_prev = carry
        sample, ft = obs.sample_state, obs.ft
        nu = sample.generalized_velocity()
        acc_fd = (nu - nu_prev) / cfg.control_dt
        acc = acc_fd + self.plant_acceleration * (obs.sample_nudot - acc_fd)
        tau_hat = self.estimate(robot, sample, acc, ft, obs.arm_active, cfg)
        finite = lambda x: jnp.all(jnp.isfinite(x))  # noqa: E731
        est_ok = (k > 0) & finite(ft) & finite(acc) & finite(tau_hat)
        shift = self.delay_compensation * (tau_d - tau_d_prev)
        tau_meas = jnp.where(est_ok, tau_hat + shift, tau_d)
        V, new = actuation_command(self.transmission, self.coeffs, self.gains, pi, tau_d, tau_meas,
                                   obs.state.joint_velocities, cfg.control_dt)
        act_ok = finite(V) & finite(new.integral)
        V = jnp.where(act_ok, V, 0.0)
        new = TorqueControlState(jnp.where(act_ok, new.integral, pi.integral))
        log = dict(tau_hat=tau_hat, voltage=V, estimate_ok=est_ok, actuation_ok=act_ok, torque_integral=new.integral,
                   nudot_estimator=acc, nudot_plant=obs.sample_nudot, qdot_sample=sample.joint_velocities,
                   qpos_sample=jnp.concatenate([sample.base_position, sample.base_quaternion, sample.joint_positions]))
        return V, (new, nu, tau_d), log

    def plant(self, plant_m, command, qvel):
        return mjx_plant_actuation(self.transmission, self.true_coeffs, self.plant_k_s, self.v_max)(plant_m, command,
                                                                                                     qvel)


jax.tree_util.register_dataclass(MotorActuation, data_fields=["transmission", "gains", "coeffs", "true_coeffs",
                                                              "plant_k_s", "v_max", "delay_compensation",
                                                              "plant_acceleration"],
                                 meta_fields=["contacts", "arm_contacts"])


def true_motor_coefficients(transmission: Transmission, seed=0, spread=0.3, dtype=jnp.float64):
    """The simulated plant's "true" coefficients: every coefficient of every motor of
    ``transmission`` the nominal one (:func:`wbc_jax.actuation.nominal_coefficients`) times an
    independent factor uniform in ``[1 - spread, 1 + spread]`` drawn from
    ``jax.random.PRNGKey(seed)`` (:func:`wbc_jax.actuation.perturbed_coefficients`)."""
    return perturbed_coefficients(nominal_coefficients(transmission, dtype), jax.random.PRNGKey(seed), spread)


def _coefficients(robot, tr, spec, what, fallback_to_nominal, dtype):
    """Host side: ``spec`` (None: nominal; a path: a parameter file for ``robot``; a
    ``MotorCoefficients``) -> checked ``MotorCoefficients`` (n,)."""
    nominal = nominal_coefficients(tr, dtype)
    if spec is None:
        return nominal
    if isinstance(spec, (str, Path)):
        return load_motor_parameters(spec, robot, tr, fallback=nominal if fallback_to_nominal else None, dtype=dtype)
    if not isinstance(spec, MotorCoefficients):
        raise TypeError(f"{what}: expected None, a parameter-file path or MotorCoefficients, got {type(spec).__name__}")
    x = np.asarray(spec.to_array(), np.float64)
    if x.shape != (tr.n, 5):
        raise ParameterFileError(f"{what}: coefficients for {tr.n} motors {list(tr.motor_names)[:4]}... are needed, "
                                 f"got shape {x.shape[:-1]}")
    if not np.all(np.isfinite(x)) or not np.all(x[:, 0] > 0):
        bad = [tr.motor_names[i] for i in np.flatnonzero(~np.all(np.isfinite(x), 1) | ~(x[:, 0] > 0))]
        raise ParameterFileError(f"{what}: non-finite coefficients or kt <= 0 for motors {bad}")
    return spec.astype(dtype)


def make_motor_actuation(robot, plant, cfg, controller_coefficients=None, true_coefficients=None,
                         *, gains=None, k_s="plant", plant_k_s=None, v_max=1.0, delay_compensation=False,
                         plant_acceleration=False, sole_centres=None, arm_points=None, qpos=None,
                         fallback_to_nominal=False, dtype=None) -> MotorActuation:
    """A :class:`MotorActuation` for ``robot`` (the controller's model) and ``plant`` (a
    :class:`wbc_jax.sim.Plant`) under the loop settings ``cfg`` (a :class:`wbc_jax.sim.LoopConfig`:
    ``sim_dt``, ``arms``), checked on the host (errors here, not NaNs in the loop).

    Args:
      controller_coefficients, true_coefficients: ``None`` (the nominal coefficients of
        :func:`wbc_jax.actuation.nominal_coefficients`), a parameter-file path (loaded with
        :func:`wbc_jax.actuation.load_motor_parameters`: a file for another robot raises
        ``RobotMismatchError``, one without some of the robot's motors ``MissingMotorsError``,
        one with unidentified coefficients ``UnidentifiedCoefficientError`` unless
        ``fallback_to_nominal``) or ``MotorCoefficients`` (n,) in the transmission's motor order.
      gains: ``TorqueControlGains`` (default ``TorqueControlGains.create``: kp 0.3, ki 10 1/s).
      k_s: the controller's sign smoothing in eq. 4 (s/rad): ``"plant"`` uses the plant's
        ``plant_k_s`` (the friction structure of the simulated motor is then exact, so the
        coefficients are the only model error), or a scalar / (n,) array.
      plant_k_s: the plant's sign smoothing (n,) s/rad; default
        :func:`wbc_jax.actuation.stable_plant_k_s` for the true coefficients at ``cfg.sim_dt``
        and ``qpos`` (default: the model's first keyframe).
      v_max: amplifier saturation (PWM duty) of the plant and of the controller's command.
      delay_compensation: compare ``tau_hat_k`` with ``tau_d_{k-1}`` (see :class:`MotorActuation`).
      plant_acceleration: the estimator uses the plant's acceleration instead of finite
        differences (diagnostic).
      sole_centres: (2, 3) foot contact points in the frames of the two foot contacts (any
        point of the foot gives the same estimate: full-wrench contacts).
      arm_points: (2, 3) arm contact points in the frames of the two hand contacts (force
        contacts), for ``cfg.arms``.
    """
    dtype = dtype or robot.mjx_model.body_mass.dtype
    if plant.mj_model.nu != robot.n_joints:
        raise ValueError(f"the plant has {plant.mj_model.nu} actuators, the controller's robot {robot.n_joints} joints")
    tr = robot_transmission(robot, dtype=dtype)
    coeffs = _coefficients(robot, tr, controller_coefficients, "controller coefficients", fallback_to_nominal, dtype)
    true = _coefficients(robot, tr, true_coefficients, "true coefficients", fallback_to_nominal, dtype)
    if plant_k_s is None:
        q = plant.mj_model.key_qpos[0] if qpos is None and plant.mj_model.nkey else qpos
        plant_k_s = stable_plant_k_s(plant.mj_model, tr, true, cfg.sim_dt, qpos=q)
    plant_k_s = jnp.broadcast_to(jnp.asarray(plant_k_s, dtype), (tr.n,))
    if gains is None:
        gains = TorqueControlGains.create(tr.n, v_max=v_max, dtype=dtype)
    if isinstance(k_s, str):
        if k_s != "plant":
            raise ValueError(f"k_s must be 'plant' or a number/array, got {k_s!r}")
        k_s = plant_k_s
    gains = dataclasses.replace(gains, k_s=jnp.broadcast_to(jnp.asarray(k_s, dtype), (tr.n,))).astype(dtype)
    sc = np.zeros((2, 3)) if sole_centres is None else np.asarray(sole_centres, np.float64)
    contacts = tuple(Contact(f, tuple(c)) for f, c in zip(_two_contacts(robot, "foot"), sc))
    arm_contacts = ()
    if cfg.arms:
        ap = np.zeros((2, 3)) if arm_points is None else np.asarray(arm_points, np.float64)
        arm_contacts = tuple(Contact(f, tuple(c), "force") for f, c in zip(_two_contacts(robot, "hand"), ap))
    return MotorActuation(tr, gains, coeffs, true, plant_k_s, jnp.asarray(v_max, dtype),
                          jnp.asarray(1.0 if delay_compensation else 0.0, dtype),
                          jnp.asarray(1.0 if plant_acceleration else 0.0, dtype), contacts, arm_contacts)




def _two_contacts(robot, kind: str) -> tuple:
    names = tuple(c.name for c in robot.contacts_of_kind(kind))
    if len(names) != 2:
        raise ValueError(f"motor actuation with the F/T estimator needs two {kind} contacts in the description of "
                         f"robot {robot.name!r}; it has {list(names)}")
    return names
