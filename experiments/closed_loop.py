"""Closed-loop whole-body control of the iCub in MJX: the plant, the sensors, the controller.

* **Plant**: MJX stepping the generated iCub scene at ``sim_dt`` (1 kHz by default), with its
  own (true) model, contacts and joint damping; MJX's JAX implementation, or MuJoCo Warp
  (:data:`PLANT_IMPLS`, ``make_plant(m, "warp")``).
* **Sensors** (all the controller sees): joint encoders, the base pose and velocity (what the
  IMU-based base estimator of a real iCub provides; taken from the plant here), the six F/T
  sensors (MuJoCo force/torque sensors, URDF convention, optional noise and bias) and the
  forearm skin flags (MuJoCo touch sensors ``l_forearm_skin``/``r_forearm_skin``).
* **Controller** at ``control_dt`` (100 Hz as in the paper), with its *own* ``Robot`` model
  (which may differ from the plant: mass errors, identified parameters): FSM (§4.2), momentum
  reference (eq. 13), force distribution at the sole inscribed-circle centres (eq. 16-17),
  prioritized TSID (eq. 8-11) with the postural task (eq. 12).
* **Actuation** (pluggable, with state; the interface is written above :class:`IdealActuation`):

  - :class:`IdealActuation` (the default; a bare callback such as ``ideal_actuation`` is
    wrapped in it) delivers the commanded joint torque, i.e. the motor also cancels the
    joint's own viscous damping (``tau + D qdot``), clipped to the URDF effort limits by the
    plant's actuator ranges;
  - :class:`MotorActuation` (:func:`make_motor_actuation`): the controller estimates the
    joint torques from the F/T sensors, runs the joint-torque controller of eq. 4 with *its*
    motor coefficients and sends voltages; the plant turns them into joint torques through
    the *true* motor model (eq. 3) at every simulation step.

The whole rollout is one ``lax.scan`` over control steps with an inner scan over plant steps,
``vmap``-able over robots and parameters. Its first iteration evaluates the initial state with
the plant step itself (integration undone), so that a compiled rollout holds MJX's forward
pass once.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from wbc_jax import RobotState
from wbc_jax._precision import full_float32_matmuls
from wbc_jax.control import distribution as DIST
from wbc_jax.control import fsm as FSM
from wbc_jax.control import momentum as MOM
from wbc_jax.control import qp as QP
from wbc_jax.control import qp_tsid as QPT
from wbc_jax.control import tsid as TSID
from wbc_jax.dynamics import controller_quantities, total_mass
from wbc_jax.estimation import ft_from_mujoco
from wbc_jax.progress import scan_tick

FEET = ("l_sole_contact", "r_sole_contact")
ARM_FRAMES = ("l_hand", "r_hand")  # the arm contacts of the four-contact experiment (palms on the table)
SIDES = ("l", "r")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static settings of a rollout."""

    duration: float = 10.0
    sim_dt: float = 0.001
    control_dt: float = 0.01
    t_switch: float = 0.0  # S1 -> S2 (the plant starts standing: no need to wait)
    settle: float = 1.0  # CoM reference starts moving after this time
    arms: bool = False  # the four-contact task set (forearm contacts on a table)
    controller: str = "analytic"  # "analytic" (eq. 8-17) or "qp" (wbc_jax.control.qp_tsid)
    qp_iters: int = 25  # interior-point iterations of the QP controller per control step
    # QP controller: joint-acceleration bounds that stop every joint JOINT_LIMIT_MARGIN inside
    # its range within this horizon (s; 0: none; qp_tsid.joint_limit_acceleration_bounds)
    qp_joint_limits: float = 0.0

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.sim_dt))

    @property
    def n_control(self) -> int:
        return int(round(self.duration / self.control_dt))


#: How far inside its range (rad) the QP controller's joint-limit bounds stop a joint: the
#: metrics count a joint within 1e-3 rad of a limit as at it.
JOINT_LIMIT_MARGIN = 0.02


def joint_ranges(robot, margin=0.0):
    """``(q_min, q_max)`` (n,) of the robot's joints from its MuJoCo model, each shrunk by
    ``margin`` (``-inf, inf`` for an unlimited joint; a range narrower than ``2 margin`` is
    shrunk to its middle)."""
    m = robot.mj_model
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in robot.joint_names]
    r = np.asarray(m.jnt_range[ids], np.float64)
    limited = np.asarray(m.jnt_limited[ids], bool) & (r[:, 0] < r[:, 1])
    mid = r.mean(1)
    lo = np.where(limited, np.minimum(r[:, 0] + margin, mid), -np.inf)
    hi = np.where(limited, np.maximum(r[:, 1] - margin, mid), np.inf)
    return lo, hi


@dataclasses.dataclass(frozen=True)
class ControllerParams:
    """Traced parameters of the controller (batch them with vmap)."""

    posture_kp: jax.Array  # (n,)
    posture_kd: jax.Array  # (n,)
    q_des: jax.Array  # (n,)
    momentum: MOM.MomentumGains
    com_amplitude: jax.Array  # () m
    com_frequency: jax.Array  # () Hz
    com_axis: jax.Array  # (3,) unit vector (world)
    foot_weights: jax.Array  # (12,) diagonal of W for the two feet, [force; torque] in sole axes
    ft_noise: jax.Array  # (6,) std of the F/T noise [N, Nm]
    q_des_end: jax.Array  # (n,) posture reference at the end of the posture ramp
    posture_ramp: jax.Array  # (2,) start time and duration (s) of the smooth ramp q_des -> q_des_end
    arm_force: jax.Array  # () regulated normal force f_d of each arm contact (N)
    arm_weights: jax.Array  # (12,) diagonal of W for the two arm contacts, world axes
    friction: jax.Array = 1.0  # () friction coefficient of the QP controller's cones
    qp_weights: object = None  # wbc_jax.control.qp_tsid.QPTSIDWeights of the QP controller
    qp_f_min: jax.Array = 1.0  # () N, minimum normal force of an active contact (QP controller)
    qp_cop_margin: jax.Array = 0.005  # () m, CoP distance kept from the sole borders (QP controller)


jax.tree_util.register_dataclass(ControllerParams, data_fields=[f.name for f in dataclasses.fields(ControllerParams)],
                                 meta_fields=[])


def default_params(robot, q_des, dtype=jnp.float64, com_omega=8.0, **overrides) -> ControllerParams:
    """Gains: eq. 13's K_p^com is a stiffness (N/m) on the CoM error, set to ``m omega^2``
    (``com_omega`` rad/s), and K_d^h a rate (1/s) on the momentum error, ``2 omega`` (critically
    damped) for the linear part and 10 1/s for the angular part; posture 30 1/s^2, 11 1/s."""
    n = robot.n_joints
    c = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    mass = float(np.asarray(total_mass(robot)))
    p = dict(posture_kp=c(np.full(n, 30.0)), posture_kd=c(np.full(n, 2 * np.sqrt(30.0))), q_des=c(q_des),
             momentum=MOM.MomentumGains.create(kp_com=mass * com_omega ** 2,
                                               kd_momentum=np.array([2 * com_omega] * 3 + [10.0] * 3), dtype=dtype),
             com_amplitude=c(0.02), com_frequency=c(0.15), com_axis=c([0.0, 1.0, 0.0]),
             foot_weights=c([1.0, 1.0, 1.0, 10.0, 10.0, 10.0] * 2), ft_noise=c(np.zeros(6)), q_des_end=c(q_des),
             posture_ramp=c([0.5, 2.0]), arm_force=c(10.0), arm_weights=c([1.0, 1.0, 1.0, 100.0, 100.0, 100.0] * 2),
             friction=c(1.0), qp_weights=QPT.QPTSIDWeights.create(dtype), qp_f_min=c(1.0), qp_cop_margin=c(0.005))
    p.update(overrides)
    return ControllerParams(**p)


def ideal_actuation(plant_m, tau, qvel):
    """Joint torque as commanded (the motor cancels its own joint damping)."""
    return tau + plant_m.dof_damping[6:] * qvel[6:]


# --- actuation layers ---------------------------------------------------------------------------
#
# An actuation layer has three methods, called by ``rollout``:
#
# * ``init(robot, state0)`` -> its state (a pytree carried in the control ``lax.scan``);
# * ``command(robot, carry, tau_d, obs, k, cfg)`` -> ``(command, carry, log)``, once per
#   control period, after the whole-body controller: ``tau_d`` (n,) the desired joint torques
#   (N m, finite), ``k`` the control-step index, ``obs`` a dict of what the robot senses:
#   ``state`` (the ``RobotState`` the whole-body controller used), ``ft`` (6, 6) the F/T
#   readings (noise included), ``arm_active`` (2,) bool the FSM's active arm contacts (left,
#   right), and, for a layer whose ``uses_sample_state`` is True, ``sample_state`` (the
#   ``RobotState`` at the instant of the F/T readings) and ``sample_nudot`` (nv,) the plant's
#   own mixed acceleration at that instant (a diagnostic a real robot does not have);
#   ``command`` is held over the plant substeps, ``log`` a dict of per-step arrays;
# * ``plant(plant_m, command, qvel)`` -> the MJX ``ctrl`` (joint-torque actuators), at every
#   plant step.


@dataclasses.dataclass(frozen=True)
class IdealActuation:
    """The commanded joint torque is the plant's joint torque (``fn(plant_m, tau, qvel)``,
    default :func:`ideal_actuation`); no state, nothing logged."""

    fn: Callable = ideal_actuation
    uses_sample_state = False

    def init(self, robot, state0):
        return ()

    def command(self, robot, carry, tau_d, obs, k, cfg):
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
    (``obs["sample_state"]``):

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
        from wbc_jax.actuation import init_torque_control_state

        nu0 = state0.generalized_velocity()
        return (init_torque_control_state(self.transmission.n, nu0.dtype), nu0, jnp.zeros(robot.n_joints, nu0.dtype))

    def estimate(self, robot, state, accelerations, ft, arm_active, cfg):
        """``tau_hat`` (n,) N m from the F/T readings with the active contacts."""
        from wbc_jax.estimation import estimate_joint_torques

        tau_hat = estimate_joint_torques(robot, state, accelerations, ft, self.contacts)
        if cfg.arms and self.arm_contacts:
            with_arms = estimate_joint_torques(robot, state, accelerations, ft, self.contacts + self.arm_contacts)
            use = jnp.any(jnp.asarray(arm_joint_masks(robot)) & arm_active[:, None], 0)
            tau_hat = jnp.where(use, with_arms, tau_hat)
        return tau_hat

    def command(self, robot, carry, tau_d, obs, k, cfg):
        from wbc_jax.actuation import TorqueControlState, actuation_command

        pi, nu_prev, tau_d_prev = carry
        sample, ft = obs["sample_state"], obs["ft"]
        nu = sample.generalized_velocity()
        acc_fd = (nu - nu_prev) / cfg.control_dt
        acc = acc_fd + self.plant_acceleration * (obs["sample_nudot"] - acc_fd)
        tau_hat = self.estimate(robot, sample, acc, ft, obs["arm_active"], cfg)
        finite = lambda x: jnp.all(jnp.isfinite(x))  # noqa: E731
        est_ok = (k > 0) & finite(ft) & finite(acc) & finite(tau_hat)
        shift = self.delay_compensation * (tau_d - tau_d_prev)
        tau_meas = jnp.where(est_ok, tau_hat + shift, tau_d)
        V, new = actuation_command(self.transmission, self.coeffs, self.gains, pi, tau_d, tau_meas,
                                   obs["state"].joint_velocities, cfg.control_dt)
        act_ok = finite(V) & finite(new.integral)
        V = jnp.where(act_ok, V, 0.0)
        new = TorqueControlState(jnp.where(act_ok, new.integral, pi.integral))
        log = dict(tau_hat=tau_hat, voltage=V, estimate_ok=est_ok, actuation_ok=act_ok, torque_integral=new.integral,
                   nudot_estimator=acc, nudot_plant=obs["sample_nudot"], qdot_sample=sample.joint_velocities,
                   qpos_sample=jnp.concatenate([sample.base_position, sample.base_quaternion, sample.joint_positions]))
        return V, (new, nu, tau_d), log

    def plant(self, plant_m, command, qvel):
        from wbc_jax.actuation import mjx_plant_actuation

        return mjx_plant_actuation(self.transmission, self.true_coeffs, self.plant_k_s, self.v_max)(plant_m, command,
                                                                                                     qvel)


jax.tree_util.register_dataclass(MotorActuation, data_fields=["transmission", "gains", "coeffs", "true_coeffs",
                                                              "plant_k_s", "v_max", "delay_compensation",
                                                              "plant_acceleration"],
                                 meta_fields=["contacts", "arm_contacts"])


def true_motor_coefficients(motor_names, seed=0, spread=0.3, dtype=jnp.float64):
    """The simulated plant's "true" coefficients: every coefficient of every motor the nominal
    one times an independent factor uniform in ``[1 - spread, 1 + spread]`` drawn from
    ``jax.random.PRNGKey(seed)`` (:func:`wbc_jax.actuation.perturbed_coefficients`)."""
    from wbc_jax.actuation import nominal_coefficients, perturbed_coefficients

    names = tuple(getattr(motor_names, "motor_names", motor_names))
    return perturbed_coefficients(nominal_coefficients(names, dtype), jax.random.PRNGKey(seed), spread)


def _coefficients(robot, tr, spec, what, fallback_to_nominal, dtype):
    """Host side: ``spec`` (None: nominal; a path: a parameter file for ``robot``; a
    ``MotorCoefficients``) -> checked ``MotorCoefficients`` (n,)."""
    from pathlib import Path

    from wbc_jax.actuation import MotorCoefficients, ParameterFileError, load_motor_parameters, nominal_coefficients

    nominal = nominal_coefficients(tr.motor_names, dtype)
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


def make_motor_actuation(robot, plant: Plant, cfg: LoopConfig, controller_coefficients=None, true_coefficients=None,
                         *, gains=None, k_s="plant", plant_k_s=None, v_max=1.0, delay_compensation=False,
                         plant_acceleration=False, sole_centres=None, arm_points=None, qpos=None,
                         fallback_to_nominal=False, dtype=None) -> MotorActuation:
    """A :class:`MotorActuation` for ``robot`` (the controller's model) and ``plant``, checked on
    the host (errors here, not NaNs in the loop).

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
      sole_centres: (2, 3) foot contact points in the ``l_sole_contact``/``r_sole_contact``
        frames (any point of the foot gives the same estimate: full-wrench contacts).
      arm_points: (2, 3) arm contact points in the ``l_hand``/``r_hand`` frames (force contacts),
        for ``cfg.arms``.
    """
    from wbc_jax.actuation import TorqueControlGains, icub_transmission, stable_plant_k_s
    from wbc_jax.estimation import Contact

    dtype = dtype or robot.mjx_model.body_mass.dtype
    if plant.mj_model.nu != robot.n_joints:
        raise ValueError(f"the plant has {plant.mj_model.nu} actuators, the controller's robot {robot.n_joints} joints")
    tr = icub_transmission(robot, dtype=dtype)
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
    contacts = tuple(Contact(f, tuple(c)) for f, c in zip(FEET, sc))
    arm_contacts = ()
    if cfg.arms:
        ap = np.zeros((2, 3)) if arm_points is None else np.asarray(arm_points, np.float64)
        arm_contacts = tuple(Contact(f, tuple(c), "force") for f, c in zip(ARM_FRAMES, ap))
    return MotorActuation(tr, gains, coeffs, true, plant_k_s, jnp.asarray(v_max, dtype),
                          jnp.asarray(1.0 if delay_compensation else 0.0, dtype),
                          jnp.asarray(1.0 if plant_acceleration else 0.0, dtype), contacts, arm_contacts)


#: MJX implementations of the plant (``mjx.put_model(..., impl=...)``): ``"jax"`` (MJX's JAX
#: implementation, any backend, float32 or float64) and ``"warp"`` (MuJoCo Warp through MJX's FFI,
#: float32; NVIDIA GPUs, or the CPU through Warp's own compiler; needs the ``warp-lang`` package,
#: the ``warp`` extra).
PLANT_IMPLS = ("jax", "warp")


def warp_unavailable() -> str | None:
    """Why the ``"warp"`` plant cannot be built here (``None``: it can)."""
    try:
        import warp  # noqa: F401
    except ImportError as e:
        return (f"the warp plant needs the warp-lang package (pip install 'wbc-jax[warp]'): {e}")
    return None


@dataclasses.dataclass(frozen=True)
class Plant:
    """The simulated robot: an MJX model of a generated scene, and what its sensors are.

    ``impl`` is the MJX implementation that steps it (:data:`PLANT_IMPLS`). A ``"warp"`` plant
    keeps every world's contacts in one pool shared by the worlds of a ``vmap``: its data are
    sized for ``worlds`` rollouts per vmapped call (:func:`plant_for_worlds`), ``contacts`` and
    ``constraints`` per world (twice the JAX implementation's static counts). A rollout that
    would have needed more sets MuJoCo Warp's overflow flag, which the rollout logs as
    ``plant_overflow``."""

    mjx_model: object
    mj_model: object
    foot_geoms: tuple  # geom ids of the two sole boxes
    arm_geoms: tuple  # per arm (l, r): geom ids of the forearm and hand capsules
    sole_sites: tuple  # site ids of l_sole_contact, r_sole_contact
    impl: str = "jax"
    worlds: int = 1  # warp: rollouts per vmapped plant call the data are sized for
    contacts: int = 0  # warp: contacts per world
    constraints: int = 0  # warp: constraint rows per world


def _static_sizes(mj_model):
    """Contacts and constraint rows per world of MJX's JAX implementation (static: every
    possible contact of every colliding geom pair, every limited joint)."""
    d = mjx.make_data(mjx.put_model(mj_model, impl="jax"))
    return int(d._impl.contact.dist.shape[0]), int(d._impl.efc_J.shape[0])


def make_plant(mj_model, impl: str = "jax", worlds: int = 1) -> Plant:
    """The plant of a generated scene's ``mujoco.MjModel``, stepped by MJX's ``impl``
    (:data:`PLANT_IMPLS`; ``"warp"`` sized for ``worlds`` rollouts per vmapped call).
    ``ValueError`` for another ``impl``; ``RuntimeError`` saying what to install when
    ``"warp"`` is asked for without ``warp-lang``."""
    if impl not in PLANT_IMPLS:
        raise ValueError(f"plant impl {impl!r}: one of {', '.join(PLANT_IMPLS)}")
    gid = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    sites = tuple(mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, f) for f in FEET)
    arms = tuple((gid(f"{s}_forearm_capsule"), gid(f"{s}_hand_capsule")) for s in SIDES)
    feet = (gid("l_sole_box"), gid("r_sole_box"))
    if impl == "jax":
        return Plant(mjx.put_model(mj_model, impl="jax"), mj_model, feet, arms, np.asarray(sites))
    why = warp_unavailable()
    if why:
        raise RuntimeError(why)
    import warp

    # warnings (overflows, say) stay; no banner and no line per kernel module loaded
    warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)
    ncon, nefc = _static_sizes(mj_model)
    # MuJoCo Warp's collision functions can write more candidate contacts than MuJoCo's (a box
    # on a plane: seen 8 where MJX's JAX implementation has 4), so twice the static counts
    plant = Plant(mjx.put_model(mj_model, impl="warp"), mj_model, feet, arms, np.asarray(sites), impl="warp",
                  contacts=max(2 * ncon, 1), constraints=max(2 * nefc, 1))
    return plant_for_worlds(plant, worlds)


def plant_for_worlds(plant: Plant, worlds: int) -> Plant:
    """``plant`` with its data sized for ``worlds`` rollouts per vmapped call (``"warp"``; the
    ``"jax"`` plant needs no sizing and is returned as it is)."""
    if plant.impl != "warp":
        return plant
    if int(worlds) < 1:
        raise ValueError(f"worlds must be at least 1, got {worlds}")
    return dataclasses.replace(plant, worlds=int(worlds))


def plant_data(plant: Plant):
    """The plant's initial ``mjx.Data`` (one world; ``qpos`` the model's ``qpos0``)."""
    if plant.impl == "warp":
        return mjx.make_data(plant.mj_model, impl="warp", naconmax=plant.contacts * plant.worlds,
                             njmax=plant.constraints)
    return mjx.make_data(plant.mjx_model)


def plant_overflow(plant: Plant, d):
    """() bool: the step of ``d`` ran out of contact or constraint slots (``"warp"``; always
    False for ``"jax"``, whose slots are static). MuJoCo Warp's overflow flags also say when
    its solver stopped at its iteration limit; that is a solver setting (``solver_iterations``),
    not lost physics, and is not counted."""
    if plant.impl == "warp":
        from mujoco.mjx.third_party.mujoco_warp import OverflowType

        slots = int(OverflowType.ALL) & ~int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
        return jnp.any((d._impl.overflow & slots) != 0)
    return jnp.zeros((), bool)


def feet_only_contacts(plant: Plant) -> Plant:
    """``plant`` with the arms' collision geoms (forearm and hand capsules) taken out of collision
    (``contype = conaffinity = 0``), so that only the soles touch the ground. On flat ground in
    double support the arms never reach it before the base has dropped by the fall criterion,
    and the step has half the contacts (8 instead of 16) and 64 constraint rows instead of 96; the
    arms' touch sensors then read 0. A copy: ``plant`` is unchanged."""
    m = copy.deepcopy(plant.mj_model)
    for pair in plant.arm_geoms:
        for g in pair:
            if g >= 0:
                m.geom_contype[g] = 0
                m.geom_conaffinity[g] = 0
    return make_plant(m, plant.impl, plant.worlds)


def contact_wrenches(plant: Plant, d, groups):
    """True contact wrenches (len(groups), 6) on groups of robot geoms, ``[force; torque about the
    world origin]``, from the plant's contact forces (ground truth for the metrics only).

    All contacts at once: MJX's contact layout (constraint addresses, dimensions) is static, so
    the forces of each contact dimension are one gather, and each group's total one product."""
    if plant.impl == "warp":
        return _body_wrenches(plant, d, groups)
    m = plant.mjx_model
    con = d._impl.contact
    dtype = d.qpos.dtype
    active = np.asarray(con.efc_address) >= 0
    parts = [mjx._src.support.contact_force_dim(m, d, int(dim)) for dim in np.unique(np.asarray(con.dim)[active])]
    if not parts:
        return jnp.zeros((len(groups), 6), dtype)
    f = jnp.concatenate([p[0][:, :3] for p in parts])  # contact frame: normal, tangents
    idx = np.concatenate([p[1] for p in parts])
    fw = jnp.einsum("nk,nkj->nj", f, con.frame[idx])  # world axes (MuJoCo: the force on geom2)
    w = jnp.concatenate([fw, jnp.cross(con.pos[idx], fw)], -1)
    g1, g2 = con.geom1[idx], con.geom2[idx]
    sign = jnp.stack([jnp.where(jnp.isin(g2, jnp.asarray(g)), 1.0, jnp.where(jnp.isin(g1, jnp.asarray(g)), -1.0, 0.0))
                      for g in groups]).astype(dtype)
    return sign @ w


def _body_wrenches(plant: Plant, d, groups):
    """:func:`contact_wrenches` from the external wrenches on the geoms' bodies (``cfrc_ext``,
    which the F/T sensors make MuJoCo compute): the warp plant's contacts sit in a pool shared by
    the worlds of a vmap, its bodies' wrenches are per world. The same as the contact sum when
    the group's bodies touch nothing else and get no applied wrench (the soles and the arms'
    capsules; the pushes act on the base)."""
    m = plant.mj_model
    cfrc = d._impl.cfrc_ext  # per body: [torque; force] about the tree's subtree CoM, world axes
    out = []
    for grp in groups:
        bodies = np.unique([int(m.geom_bodyid[g]) for g in grp if g >= 0]).astype(np.int32)
        if bodies.size == 0:
            out.append(jnp.zeros(6, d.qpos.dtype))
            continue
        c = cfrc[bodies]
        f = c[:, 3:]
        tau = c[:, :3] + jnp.cross(d.subtree_com[np.asarray(m.body_rootid)[bodies]], f)
        out.append(jnp.concatenate([f.sum(0), tau.sum(0)]))
    return jnp.stack(out)


SKIN_THRESHOLD_N = 0.1


def skin_flags(plant: Plant, d):
    """(2,) bool: contact sensed on the left / right arm (forearm or hand).

    The skin of the simulated iCub is its contact data: an arm is in contact when the normal
    force on its forearm and hand geoms exceeds ``SKIN_THRESHOLD_N``. (The generated models
    also carry MuJoCo ``touch`` sensors on those volumes; MJX 3.17 reports zero for them on
    capsule sites in this model, while MuJoCo C reports the forces, so the contact data are
    used.)
    """
    w = contact_wrenches(plant, d, plant.arm_geoms)
    return jnp.linalg.norm(w[:, :3], axis=-1) > SKIN_THRESHOLD_N


def sense(robot, plant: Plant, d, key, noise_std):
    qpos, qvel = d.qpos, d.qvel
    state = RobotState.from_mujoco(robot, qpos, qvel)
    ft = ft_from_mujoco(robot, d)
    ft = ft + noise_std * jax.random.normal(key, ft.shape, ft.dtype)
    skin = skin_flags(plant, d)
    return state, ft, skin


def _point(J, Jdnu, nu, rot, offset_local):
    """Jacobian (6, nv) and bias acceleration (6,) of a point at ``offset_local`` in a frame,
    from the frame's own (mixed, world axes)."""
    r = rot @ offset_local
    S = jnp.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
    Jp = jnp.concatenate([J[:3] - S @ J[3:], J[3:]], 0)
    w = J[3:] @ nu
    a = Jdnu[:3] + jnp.cross(Jdnu[3:], r) + jnp.cross(w, jnp.cross(w, r))
    return Jp, jnp.concatenate([a, Jdnu[3:]]), r


def _smoothstep(x):
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x), 6 * x * (1 - x)


def arm_joint_masks(robot):
    """(2, n) bool: the joints of the left and right arm (shoulder, elbow, wrist)."""
    names = robot.joint_names
    return np.array([[n.startswith(f"{s}_") and any(k in n for k in ("shoulder", "elbow", "wrist")) for n in names]
                     for s in SIDES])


def _joint_acc_bounds(robot, cfg, state, dtype):
    """The QP controller's joint-limit bounds of ``cfg.qp_joint_limits`` (``None``: off)."""
    if not cfg.qp_joint_limits:
        return None
    lo, hi = (jnp.asarray(x, dtype) for x in joint_ranges(robot, JOINT_LIMIT_MARGIN))
    return QPT.joint_limit_acceleration_bounds(state.joint_positions, state.joint_velocities, lo, hi,
                                               jnp.asarray(cfg.qp_joint_limits, dtype))


def control(robot, sole_centres, arm_points, params: ControllerParams, cfg: LoopConfig, state, t, fsm_state, com0,
            skin, q_hold=None):
    """One controller step: joint torques (n,), next FSM state, and a log dict (``com``,
    ``com_des``, ``fsm``, ``tsid_ok``, ``dist_ok``, ``contact_points``, ``q_des`` (n,) the posture
    reference of the step, arm postures held on contact included, ``f_star`` the commanded
    contact wrenches; the QP controller adds its status).

    Contacts, in this order: left sole, right sole (wrenches in sole axes at the centre of the
    largest inscribed circle), left arm, right arm (wrenches in world axes at a nominal point
    under each hand, used when ``cfg.arms``; the skin flag of an arm is its forearm or hand
    touch sensor). The arm contacts are point contacts (force only: their rotational rows
    are left out of the TSID constraints) and carry the equality
    constraints "normal force = f_d, torque = 0" of §4.4 in the distribution.

    ``cfg.controller == "qp"``: the same contacts, references and FSM feed
    :func:`wbc_jax.control.qp_tsid.qp_tsid` instead of eq. 16 + eq. 8-11 (friction cones with
    ``params.friction``, CoP in the soles, torque limits of the model's actuators); ``q_hold``
    is then ``(q_hold, QPWarmStart)``, the previous step's solution (:func:`initial_hold`).
    """
    qp_mode = cfg.controller == "qp"
    if cfg.controller not in ("analytic", "qp"):
        raise ValueError(f"LoopConfig.controller must be 'analytic' or 'qp', got {cfg.controller!r}")
    q_hold, warm = q_hold if qp_mode else (q_hold, None)
    arm_frames = ARM_FRAMES if cfg.arms else ()
    q = controller_quantities(robot, state, FEET + arm_frames)
    mass = total_mass(robot)
    prev = FSM.active_tasks(fsm_state)
    fsm_state = FSM.fsm_step(fsm_state, t, cfg.t_switch, skin[1], skin[0])
    act = FSM.active_tasks(fsm_state)
    tm = jnp.maximum(t - cfg.settle, 0.0)
    xd, xd_dot, xd_ddot = MOM.com_sinusoid(tm, com0, params.com_amplitude, params.com_frequency, params.com_axis)
    moving = t >= cfg.settle  # before: the reference rests at com0 (velocity and acceleration zero)
    xd_dot, xd_ddot = jnp.where(moving, xd_dot, 0.0), jnp.where(moving, xd_ddot, 0.0)
    hdot_star = MOM.momentum_rate_reference(mass, q["com"], q["momentum"], xd, xd_dot, xd_ddot, params.momentum)
    nu = state.generalized_velocity()
    dtype = q["com"].dtype
    points, rots, Jc, Jdnu = [], [], [], []
    for f, c in zip(FEET, sole_centres):
        pos, rot = q["pose"][f]
        J, a, r = _point(q["J"][f], q["Jdot_nu"][f], nu, rot, c)
        points.append(pos + r), rots.append(rot), Jc.append(J), Jdnu.append(a)
    point_rows = jnp.asarray([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype)  # an arm contact does not constrain rotation
    for f, c in zip(arm_frames, arm_points):
        pos, rot = q["pose"][f]
        J, a, r = _point(q["J"][f], q["Jdot_nu"][f], nu, rot, c)
        points.append(pos + r), rots.append(jnp.eye(3, dtype=dtype)), Jc.append(J * point_rows[:, None])
        Jdnu.append(a * point_rows)
    points, rots = jnp.stack(points), jnp.stack(rots)
    nc = len(points)
    feet_on = act.feet | (fsm_state == FSM.S1)  # standing from the start: the feet are always contacts
    active = jnp.stack([feet_on, feet_on] + ([act.left_arm, act.right_arm] if cfg.arms else []))
    C = DIST.centroidal_wrench_map(q["com"], points, rots)
    g = jnp.asarray(robot.mjx_model.opt.gravity, dtype)
    f_grav = jnp.concatenate([mass * g, jnp.zeros(3, g.dtype)])
    weights = jnp.concatenate([params.foot_weights] + ([params.arm_weights] if cfg.arms else []))
    equality = None
    if cfg.arms:
        # §4.4: w_la = w_ra = w_d, the whole arm wrench is prescribed: normal (world z) force
        # f_d, no tangential force, no torque
        E = np.zeros((12, 6 * nc))
        for k in range(2):
            E[6 * k:6 * k + 6, 6 * (2 + k):6 * (3 + k)] = np.eye(6)
        w_d = jnp.zeros(6, dtype).at[2].set(params.arm_force)
        e = jnp.concatenate([w_d, w_d])
        eq_active = jnp.concatenate([jnp.full(6, act.left_arm), jnp.full(6, act.right_arm)])
        equality = (jnp.asarray(E, dtype), e, eq_active)
    dist = DIST.distribute_forces(C, hdot_star, f_grav, weights, jnp.zeros(6 * nc, dtype), active, equality)
    f_local = dist.f.reshape(nc, 6)
    f_world = jnp.concatenate([jnp.einsum("kij,kj->ki", rots, f_local[:, :3]),
                               jnp.einsum("kij,kj->ki", rots, f_local[:, 3:])], -1).reshape(-1)
    n = robot.n_joints
    s_ramp, ds = _smoothstep((t - params.posture_ramp[0]) / params.posture_ramp[1])
    dq = params.q_des_end - params.q_des
    q_des = params.q_des + s_ramp * dq
    qd_des = ds / params.posture_ramp[1] * dq * ((t >= params.posture_ramp[0]) & (s_ramp < 1.0))
    if cfg.arms:
        # on contact, an arm's posture reference becomes its posture at contact (it no longer
        # pushes the arm towards the table: the force task regulates the contact)
        masks = jnp.asarray(arm_joint_masks(robot))
        for k, (was, now) in enumerate(((prev.left_arm, act.left_arm), (prev.right_arm, act.right_arm))):
            q_hold = jnp.where(masks[k] & now & ~was, state.joint_positions, q_hold)
            q_des = jnp.where(masks[k] & now, q_hold, q_des)
            qd_des = jnp.where(masks[k] & now, 0.0, qd_des)
    qerr = state.joint_positions - q_des
    qdd_star = -params.posture_kd * (state.joint_velocities - qd_des) - params.posture_kp * qerr
    Jq = jnp.concatenate([jnp.zeros((n, 6), dtype), jnp.eye(n, dtype=dtype)], 1)
    if qp_mode:
        w_d = jnp.zeros((nc, 6), dtype).at[2:, 2].set(params.arm_force).reshape(-1)
        res = QPT.qp_tsid(q["M"], q["h"], jnp.concatenate(Jc, 0), jnp.concatenate(Jdnu), active, n,
                          kinds=_qp_kinds(cfg), points=points, rotations=rots,
                          rectangles=jnp.concatenate([sole_rectangles(robot, sole_centres).astype(dtype),
                                                      jnp.zeros((nc - 2, 4), dtype)]),
                          com=q["com"], f_grav=f_grav, hdot_star=hdot_star, qdd_star=qdd_star,
                          tau_max=jnp.asarray(QPT.torque_limits(robot), dtype), mu=params.friction,
                          f_min=params.qp_f_min, cop_margin=params.qp_cop_margin, contact_weights=weights,
                          wrench_des=w_d, weights=params.qp_weights, warm=warm, iters=cfg.qp_iters,
                          joint_acc_bounds=_joint_acc_bounds(robot, cfg, state, dtype))
        log = dict(com=q["com"], com_des=xd, fsm=fsm_state, tsid_ok=res.ok, dist_ok=dist.ok, contact_points=points,
                   q_des=q_des, f_star=res.f.reshape(nc, 6), qp_status=res.qp.status, qp_used=res.used,
                   qp_primal_residual=res.qp.primal_residual)
        return res.tau, fsm_state, (q_hold, res.qp.warm), log
    res = TSID.prioritized_tsid(q["M"], q["h"], jnp.concatenate(Jc, 0), jnp.concatenate(Jdnu), f_world,
                                [(Jq, qdd_star)], active, n)
    log = dict(com=q["com"], com_des=xd, fsm=fsm_state, tsid_ok=res.ok, dist_ok=dist.ok, contact_points=points,
               q_des=q_des, f_star=f_world.reshape(nc, 6))
    return res.tau, fsm_state, q_hold, log


def _qp_kinds(cfg):
    return (QPT.SURFACE, QPT.SURFACE) + ((QPT.POINT, QPT.POINT) if cfg.arms else ())


def sole_rectangles(robot, sole_centres):
    """(2, 4) ``(x_min, x_max, y_min, y_max)`` of the left and right sole boxes relative to the
    contact points ``sole_centres`` (2, 3) (sole-site axes; may be traced), for the QP controller."""
    from wbc_jax.contacts import sole_surface

    c = jnp.asarray(sole_centres)
    box = []
    for side in ("left", "right"):
        v = jnp.asarray(sole_surface(robot, side).vertices).astype(c.dtype)
        box.append(jnp.stack([v[:, 0].min(), v[:, 0].max(), v[:, 1].min(), v[:, 1].max()]))
    return jnp.stack(box) - jnp.stack([c[:, 0], c[:, 0], c[:, 1], c[:, 1]], 1)


def initial_hold(robot, cfg: LoopConfig, q0):
    """The initial ``q_hold`` carry of :func:`control`: ``q0`` (n,), with the QP controller
    ``(q0, cold-start QPWarmStart)``."""
    if cfg.controller != "qp":
        return q0
    dtype = jnp.asarray(q0).dtype
    sz = QPT.qp_sizes(robot.nv, robot.n_joints, _qp_kinds(cfg), joint_acc_bounds=bool(cfg.qp_joint_limits))
    return q0, QP.cold_start(sz["n"], sz["m"], dtype)


PARK_HEIGHT = 10.0  # m: a stopped rollout's plant is parked this far above its initial posture


@full_float32_matmuls
def rollout(robot, plant: Plant, params: ControllerParams, cfg: LoopConfig, qpos0, key,
            actuation=ideal_actuation, sole_centres=None, arm_points=None, *, reducer=None, disturbance=None,
            ft_bias=None):
    """Simulate ``cfg.duration`` seconds; returns per-control-step logs (arrays, time first).

    ``actuation``: an actuation layer (:class:`IdealActuation`, :class:`MotorActuation`) or a
    bare callback ``fn(plant_m, tau, qvel) -> ctrl`` (wrapped in :class:`IdealActuation`).

    Logs of every layer, besides the controller's: ``tau`` (n,) the desired joint torques
    ``tau_d`` (N m) sent to the actuation layer; ``tau_applied`` (n,) the plant's true joint
    torque (MuJoCo ``qfrc_actuator + qfrc_passive`` at the joints: motor torque net of the
    joint damping, after the actuators' range clipping) averaged over the period's plant steps;
    ``tau_applied_at_sample`` (n,) the same at the instant of the F/T readings the controller
    used (the previous period's last plant step; zero torque at step 0). A
    :class:`MotorActuation` adds ``tau_hat`` (n,) the estimate, ``voltage`` (n,) the command
    (PWM duty), ``estimate_ok``, ``actuation_ok`` (flags of its fallback), ``torque_integral``
    (n,) the PI state after the step (N m s, motor side), ``nudot_estimator`` (nv,) the
    acceleration the estimator used, ``nudot_plant`` (nv,) the plant's at the sample,
    ``qpos_sample`` (7 + n,) the MuJoCo ``qpos`` and ``qdot_sample`` (n,) the joint velocities at
    the sample. ``qpos`` (nq,) is the plant's MuJoCo ``qpos`` at the end of each control period
    (what :mod:`wbc_jax.render` replays, with the contact wrenches of the same instant).

    Options for batched studies (:mod:`experiments.sweep`), all default off:

    * ``reducer``: an object with ``init()`` -> a pytree, ``update(acc, log)`` -> the updated
      pytree (called once per control step with that step's log dict, the same keys as
      above) and ``finalize(acc)`` -> the result; the rollout then returns ``finalize`` of the
      running reduction instead of the stacked logs, so nothing per step is kept in memory
      (the reduction lives in the scan carry). A reducer whose ``stops`` attribute is true
      also has ``halted(acc)`` -> a boolean: from the control period after the one that made it
      true, the rollout stops simulating: its plant steps start from a parked state
      (:data:`PARK_HEIGHT` above the initial posture, at rest, zero control, no disturbance;
      no contact and no active constraint, so a batched constraint solver, which iterates
      until its slowest problem has converged, is not held up by it) and ``update`` is no
      longer applied (e.g. :class:`experiments.sweep_loop.MetricsReducer` with
      ``stop_at_fall``: a fallen robot stops at its fall);
    * ``disturbance``: ``fn(plant_m, d) -> xfrc_applied`` (nbody, 6), the external wrenches
      (MuJoCo ``xfrc_applied``: world force and torque at each body's CoM) during the plant step
      that starts from ``d`` (``d.time`` is the simulated time), e.g. a push on the base;
    * ``ft_bias``: (6, 6) constant offsets added to the F/T readings (after the noise).
    """
    if not hasattr(actuation, "command"):
        actuation = IdealActuation(actuation)
    sampled = bool(getattr(actuation, "uses_sample_state", False))
    m = plant.mjx_model
    # The initial data are not passed through mjx.forward here: the scan's first iteration
    # evaluates them with the plant step itself (see ``step``), so that the program holds one
    # copy of MJX's forward pass instead of two (a quarter of a closed loop's compilation).
    fdt = m.body_mass.dtype  # the data in the model's precision, whatever jax_enable_x64 says
    d0 = jax.tree_util.tree_map(lambda x: x.astype(fdt) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                                plant_data(plant)).replace(qpos=jnp.asarray(qpos0, fdt))
    state0 = RobotState.from_mujoco(robot, d0.qpos, d0.qvel)
    com0 = controller_quantities(robot, state0, ())["com"]
    sole_centres = jnp.asarray(sole_centres if sole_centres is not None else np.zeros((2, 3)), com0.dtype)
    arm_points = jnp.asarray(arm_points if arm_points is not None else np.zeros((2, 3)), com0.dtype)
    groups = [(g,) for g in plant.foot_geoms] + (list(plant.arm_geoms) if cfg.arms else [])
    nj = robot.n_joints
    frozen = ("qpos", "qvel", "act", "time", "qacc_warmstart")  # what mjx.step's integration writes

    def joint_torque(d):
        return (d.qfrc_actuator + d.qfrc_passive)[m.nv - nj:]

    stops = bool(getattr(reducer, "stops", False))
    park_qpos = d0.qpos.at[2].add(PARK_HEIGHT)

    def plant_step(d, command, first, halted):
        """One MJX step; with ``first`` (the scan's first iteration) the integration is undone
        and the inputs are zero, so the step is ``mjx.forward`` of the initial state; with
        ``halted`` (a stopped rollout) it starts from the parked state with zero inputs."""
        off = first
        if stops:
            d = d.replace(qpos=jnp.where(halted, park_qpos, d.qpos), qvel=jnp.where(halted, 0.0, d.qvel),
                          qacc_warmstart=jnp.where(halted, 0.0, d.qacc_warmstart))
            off = first | halted
        pre = (d.qpos, d.qvel)
        d_in = d.replace(ctrl=jnp.where(off, 0.0, actuation.plant(m, command, d.qvel)))
        if disturbance is not None:
            d_in = d_in.replace(xfrc_applied=jnp.where(off, 0.0, disturbance(m, d_in)))
        d = mjx.step(m, d_in)
        d = d.replace(**{f: jnp.where(first, getattr(d_in, f), getattr(d, f)) for f in frozen})
        return d, ((joint_torque(d), pre) if sampled else joint_torque(d))

    def observe(d, pre, obs):
        """The sensor snapshot at the instant of the F/T readings (the last plant step's
        start) and the plant's mixed acceleration there."""
        qpos, qvel = pre
        st = RobotState.from_mujoco(robot, qpos, qvel)
        R = st.base_rotation
        nudot = jnp.concatenate([d.qacc[:3], R @ d.qacc[3:6], d.qacc[6:]])
        return dict(obs, sample_state=st, sample_nudot=nudot)

    def plant_period(d, command, pre, first, halted):
        """The plant steps of one control period and the plant's half of the period's log."""
        d, out = jax.lax.scan(lambda dd, _: plant_step(dd, command, first, halted), d, None, length=cfg.substeps)
        if sampled:
            applied, pres = out
            pre = jax.tree_util.tree_map(lambda x: x[-1], pres)
        else:
            applied = out
        wc = contact_wrenches(plant, d, groups)
        log = dict(qpos=d.qpos, foot_wrench_world=wc[:2], arm_wrench_world=wc[2:], base_height=d.qpos[2],
                   sole_pos=d.site_xpos[plant.sole_sites], sole_rot=d.site_xmat[plant.sole_sites],
                   tau_applied=jnp.mean(applied, 0), plant_overflow=plant_overflow(plant, d))
        return d, pre, log

    def controller_period(d, ctl, pre, k):
        """Sensing, control and actuation command of control period ``k``, from the plant data
        ``d`` at its start; the controller's half of the period's log."""
        fsm_state, q_hold, key, act_carry = ctl
        key, sub = jax.random.split(key)
        t = jnp.asarray(k * cfg.control_dt, com0.dtype)  # the model's precision also under jax_enable_x64
        tau_at_sample = joint_torque(d)
        state, ft, skin = sense(robot, plant, d, sub, params.ft_noise)
        if ft_bias is not None:
            ft = ft + ft_bias
        tau, fsm_state, q_hold, log = control(robot, sole_centres, arm_points, params, cfg, state, t, fsm_state, com0,
                                              skin, q_hold)
        tau = jnp.where(jnp.all(jnp.isfinite(tau)), tau, 0.0)  # never NaN to the plant
        act = FSM.active_tasks(fsm_state)
        obs = dict(state=state, ft=ft, arm_active=jnp.stack([act.left_arm, act.right_arm]))
        if sampled:
            obs = observe(d, pre, obs)
        command, act_carry, act_log = actuation.command(robot, act_carry, tau, obs, k, cfg)
        log.update(t=t, tau=tau, q=state.joint_positions, skin=skin, tau_applied_at_sample=tau_at_sample, **act_log)
        return (fsm_state, q_hold, key, act_carry), command, log

    # Iteration i of the scan runs the plant steps of period i - 1 with the command carried from
    # iteration i - 1, then the controller of period i on the data they leave. Iteration 0's plant
    # steps only evaluate the initial state (``plant_step``), and its log row is dropped; the
    # controller of the extra last iteration is not applied.
    def step(carry, i):
        d, command, ctl, pre, acc, pending = carry
        first = i == 0
        halted = reducer.halted(acc) if stops else False
        d, pre, plant_log = plant_period(d, command, pre, first, halted)
        log = dict(pending, **plant_log)  # period i - 1
        scan_tick(i - 1)  # progress bars (a no-op unless one is active when the loop is traced)
        ctl, command, pending = controller_period(d, ctl, pre, i)
        if reducer is not None:
            keep = (first | halted) if stops else first
            acc = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), acc, reducer.update(acc, log))
            return (d, command, ctl, pre, acc, pending), None
        return (d, command, ctl, pre, acc, pending), log

    pre0 = (d0.qpos, d0.qvel) if sampled else ()
    acc0 = reducer.init() if reducer is not None else ()
    ctl0 = (jnp.asarray(FSM.S1, jnp.int32), initial_hold(robot, cfg, state0.joint_positions), key,
            actuation.init(robot, state0))
    # the command and the controller's log of a period, as zeros of their shapes
    _, command0, pending0 = jax.tree_util.tree_map(
        lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(controller_period, d0, ctl0, pre0, 0))
    init = (d0, command0, ctl0, pre0, acc0, pending0)
    carry, logs = jax.lax.scan(step, init, jnp.arange(cfg.n_control + 1))
    if reducer is not None:
        return reducer.finalize(carry[4])
    return jax.tree_util.tree_map(lambda x: x[1:], logs)


# XLA:CPU options for short horizons, where compilation dominates: backend optimizations off
# (about 20 % less compilation of a closed loop on a CPU; the compiled loop runs slower)
FAST_COMPILE_OPTIONS = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def compile_and_run(fn, *args):
    """``(outputs, compile_s, run_s)`` of ``jax.jit(fn)(*args)``, compilation timed apart."""
    import time

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, t_compile, time.perf_counter() - t0
