"""The whole-body controller of Nori et al. 2015 (§4) as one step function, for any robot with
a description (two feet, optionally two hand contacts).

One call of :func:`control` is one control period: the FSM of §4.2, the momentum reference
(eq. 13), the force distribution at the sole inscribed-circle centres (eq. 16-17) and the
prioritized TSID (eq. 8-11) with the postural task (eq. 12); or, with
``ControllerKind.QP``, the inequality-constrained QP-TSID (:mod:`wbc_jax.control.qp_tsid`) on
the same contacts, references and FSM. It is pure: ``jit``-, ``vmap``- and ``grad``-able, its
traced parameters a registered pytree (:class:`ControllerParams`), its static settings a frozen
dataclass (:class:`ControllerConfig`).

What it reads is what a real robot has: the :class:`~wbc_jax.RobotState` from the encoders
and the base estimator, the contact (skin) flags of the arms and the time; it uses its own
``Robot`` model, which may differ from the plant's (mass errors, identified parameters).

The contacts come from the robot's description (:attr:`wbc_jax.Robot.contacts`): the two
foot contacts (left, right), whose frames are the sole contact sites, and for the
four-contact task set (``arms``) the two hand contacts, whose arm joints hold their posture
while the contact is active.
"""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from wbc_jax.control import ControlError
from wbc_jax.control import distribution as DIST
from wbc_jax.control import fsm as FSM
from wbc_jax.control import momentum as MOM
from wbc_jax.control import qp as QP
from wbc_jax.control import qp_tsid as QPT
from wbc_jax.control import tsid as TSID
from wbc_jax.dynamics import controller_quantities, total_mass
from wbc_jax.robot.state import RobotState


class ControllerKind(str, enum.Enum):
    """Which whole-body controller :func:`control` runs."""

    ANALYTIC = "analytic"  # eq. 16-17 then eq. 8-11 (the paper's)
    QP = "qp"  # the inequality-constrained QP-TSID (wbc_jax.control.qp_tsid)


def controller_kind(value) -> ControllerKind:
    """``"analytic"``/``"qp"`` or a :class:`ControllerKind` -> the member (ValueError otherwise)."""
    try:
        return ControllerKind(value)
    except ValueError:
        raise ValueError(f"controller must be one of {[k.value for k in ControllerKind]}, got {value!r}") from None


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Static settings of the controller (not traced; a change recompiles)."""

    control_dt: float = 0.01  # s, the control period (100 Hz as in the paper)
    t_switch: float = 0.0  # S1 -> S2 (the plant starts standing: no need to wait)
    settle: float = 1.0  # CoM reference starts moving after this time
    arms: bool = False  # the four-contact task set (hand contacts on a table)
    controller: ControllerKind = ControllerKind.ANALYTIC
    qp_iters: int = 25  # interior-point iterations of the QP controller per control step
    # QP controller: joint-acceleration bounds that stop every joint JOINT_LIMIT_MARGIN inside
    # its range within this horizon (s; 0: none; qp_tsid.joint_limit_acceleration_bounds)
    qp_joint_limits: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "controller", controller_kind(self.controller))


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


POSTURE_KP = 30.0  # 1/s^2: the posture task's stiffness for a robot whose description gives none


def default_params(robot, q_des, dtype=jnp.float64, com_omega=8.0, posture_kp=None, **overrides) -> ControllerParams:
    """Gains: eq. 13's K_p^com is a stiffness (N/m) on the CoM error, set to ``m omega^2``
    (``com_omega`` rad/s), and K_d^h a rate (1/s) on the momentum error, ``2 omega`` (critically
    damped) for the linear part and 10 1/s for the angular part; the posture task's stiffness
    ``posture_kp`` (1/s^2, every joint; ``None``: the robot description's ``[controller]
    posture_kp``, else :data:`POSTURE_KP`), with the critical damping ``2 sqrt(posture_kp)``
    (1/s). ``ValueError`` for a ``posture_kp`` that is not a finite number > 0."""
    n = robot.n_joints
    c = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    mass = float(np.asarray(total_mass(robot)))
    if posture_kp is None:
        kp = float(robot.controller_defaults.get("posture_kp", POSTURE_KP))
    else:
        kp = float(posture_kp)
        if not (np.isfinite(kp) and kp > 0):
            raise ValueError(f"posture_kp must be a finite stiffness > 0 (1/s^2), got {posture_kp!r}")
    p = dict(posture_kp=c(np.full(n, kp)), posture_kd=c(np.full(n, 2 * np.sqrt(kp))), q_des=c(q_des),
             momentum=MOM.MomentumGains.create(kp_com=mass * com_omega ** 2,
                                               kd_momentum=np.array([2 * com_omega] * 3 + [10.0] * 3), dtype=dtype),
             com_amplitude=c(0.02), com_frequency=c(0.15), com_axis=c([0.0, 1.0, 0.0]),
             foot_weights=c([1.0, 1.0, 1.0, 10.0, 10.0, 10.0] * 2), ft_noise=c(np.zeros(6)), q_des_end=c(q_des),
             posture_ramp=c([0.5, 2.0]), arm_force=c(10.0), arm_weights=c([1.0, 1.0, 1.0, 100.0, 100.0, 100.0] * 2),
             friction=c(1.0), qp_weights=QPT.QPTSIDWeights.create(dtype), qp_f_min=c(1.0), qp_cop_margin=c(0.005))
    p.update(overrides)
    return ControllerParams(**p)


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


def contact_frames(robot, kind: str) -> tuple:
    """The frames of the robot's two contacts of ``kind`` (``"foot"``: left and right sole
    contact sites; ``"hand"``: left and right hand contacts), from its description."""
    names = tuple(c.name for c in robot.contacts_of_kind(kind))
    if len(names) != 2:
        raise ControlError(f"the whole-body controller needs two {kind} contacts (left, right) in the description of "
                         f"robot {robot.name!r}; it has {len(names)}: {list(names)} (models/<robot>.toml "
                         "[[contacts]], docs/guides/bring-your-own-robot.md)")
    return names


def arm_joint_masks(robot):
    """(2, n) bool: the joints of the left and right hand contact's arm (the description's
    ``joints`` group of each hand contact)."""
    contact_frames(robot, "hand")
    return robot.contact_joint_masks("hand")


def _joint_acc_bounds(robot, cfg, state, dtype):
    """The QP controller's joint-limit bounds of ``cfg.qp_joint_limits`` (``None``: off)."""
    if not cfg.qp_joint_limits:
        return None
    lo, hi = (jnp.asarray(x, dtype) for x in joint_ranges(robot, JOINT_LIMIT_MARGIN))
    return QPT.joint_limit_acceleration_bounds(state.joint_positions, state.joint_velocities, lo, hi,
                                               jnp.asarray(cfg.qp_joint_limits, dtype))


@dataclasses.dataclass(frozen=True)
class Observation:
    """What the controller reads at one control period, as a real robot has it.

    ``state``: the :class:`~wbc_jax.RobotState` from the joint encoders and the base estimator
    (IMU and leg odometry on a robot; the plant's base state in simulation). ``t``: () s since
    the controller started. ``skin``: (2,) bool, contact sensed on the left / right hand
    contact (the arms' tactile skin; only read by the four-contact task set). ``ft``: (n_ft, 6)
    the F/T readings (URDF convention), optional: the whole-body controller itself does not use
    them; they are here for the torque-control layer under it
    (:class:`wbc_jax.actuation.MotorActuation`) and for logging.
    """

    state: RobotState
    t: jax.Array
    skin: jax.Array
    ft: jax.Array | None = None


@dataclasses.dataclass(frozen=True)
class ControllerState:
    """The controller's memory between control periods (a registered pytree).

    ``fsm``: () int32 the task-sequencing state (:mod:`wbc_jax.control.fsm`). ``com0``: (3,)
    the CoM at :meth:`Controller.init`, the centre of the CoM reference. ``q_hold``: (n,) the
    arm postures held while a hand contact is active. ``warm``: the QP controller's warm start
    (:class:`wbc_jax.control.qp.QPWarmStart`, the previous solution), ``None`` for the analytic
    controller.
    """

    fsm: jax.Array
    com0: jax.Array
    q_hold: jax.Array
    warm: QP.QPWarmStart | None = None


@dataclasses.dataclass(frozen=True)
class ControllerLog:
    """What one control step reports besides the torques.

    ``com``, ``com_des`` (3,) the CoM and its reference; ``fsm`` () the FSM state after the
    step; ``tsid_ok`` the TSID (or QP) succeeded; ``dist_ok`` the force distribution
    succeeded; ``contact_points`` (k, 3) the contact points (world); ``q_des`` (n,) the
    posture reference of the step (arm postures held on contact included); ``f_star`` (k, 6)
    the commanded contact wrenches (world axes at the contact points). The QP controller adds
    ``qp_status`` (:data:`wbc_jax.control.qp.STATUS_NAMES`), ``qp_used`` (its solution was
    applied) and ``qp_primal_residual``; they are ``None`` for the analytic controller.
    """

    com: jax.Array
    com_des: jax.Array
    fsm: jax.Array
    tsid_ok: jax.Array
    dist_ok: jax.Array
    contact_points: jax.Array
    q_des: jax.Array
    f_star: jax.Array
    qp_status: jax.Array | None = None
    qp_used: jax.Array | None = None
    qp_primal_residual: jax.Array | None = None

    def as_dict(self) -> dict:
        """The fields that are set, by name (the rollout's log keys)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) is not None}


@dataclasses.dataclass(frozen=True)
class Controller:
    """The whole-body controller of one robot: :meth:`init` and :meth:`step`.

    ``robot``: the controller's own model (it may differ from the plant's: mass errors,
    identified parameters). ``config``: the static :class:`ControllerConfig`. The contacts come
    from the robot's description (:attr:`wbc_jax.Robot.contacts`): the two foot contacts (left,
    right), whose wrenches act at ``sole_centres`` (2, 3) in the sole contact frames (default:
    the centres of the largest circles inscribed in the soles, :func:`sole_polygons`), and for
    the four-contact task set the two hand contacts, at ``arm_points`` (2, 3) in the hand frames
    (default: the frame origins), whose arm joints hold their posture while the contact is
    active.

    A registered pytree (``robot``, ``sole_centres`` and ``arm_points`` are its leaves,
    ``config`` static), and both methods are pure: ``jit``, ``vmap`` (over parameters, states
    or robots) and ``grad`` apply. Build it on the host (:meth:`create` checks the description).
    """

    robot: object
    sole_centres: jax.Array
    arm_points: jax.Array
    config: ControllerConfig = ControllerConfig()

    @staticmethod
    def create(robot, config: ControllerConfig = ControllerConfig(), sole_centres=None, arm_points=None,
               dtype=None) -> "Controller":
        """Check the robot's description for the contacts the task set needs
        (:class:`ControlError` naming the missing entry) and fill in the default points."""
        contact_frames(robot, "foot")
        if config.arms:
            arm_joint_masks(robot)
        if dtype is None:
            dtype = robot.mjx_model.body_mass.dtype
        if sole_centres is None:
            sole_centres = sole_polygons(robot)[1]
        if arm_points is None:
            arm_points = np.zeros((2, 3))
        return Controller(robot, jnp.asarray(sole_centres, dtype), jnp.asarray(arm_points, dtype), config)

    def init(self, params: ControllerParams, obs: Observation) -> ControllerState:
        """The state before the first step: FSM in S1, the CoM reference centred on the CoM of
        ``obs.state``, the arm postures of ``obs.state`` held, the QP controller cold-started."""
        state = obs.state
        com0 = controller_quantities(self.robot, state, ()).com
        cfg = self.config
        warm = None
        if controller_kind(cfg.controller) is ControllerKind.QP:
            dtype = jnp.asarray(state.joint_positions).dtype
            sz = QPT.qp_sizes(self.robot.nv, self.robot.n_joints, _qp_kinds(cfg),
                              joint_acc_bounds=bool(cfg.qp_joint_limits))
            warm = QP.cold_start(sz["n"], sz["m"], dtype)
        return ControllerState(jnp.asarray(FSM.S1, jnp.int32), com0, jnp.asarray(state.joint_positions), warm)

    def step(self, params: ControllerParams, cstate: ControllerState, obs: Observation):
        """One control period: ``(tau (n,), next ControllerState, ControllerLog)``.

        Contacts, in this order: left sole, right sole (wrenches in sole axes at
        ``sole_centres``), left arm, right arm (wrenches in world axes at ``arm_points``,
        used with ``config.arms``; the skin flag of an arm is its hand contact's tactile
        sensor). The arm contacts are point contacts (force only: their rotational rows are
        left out of the TSID constraints) and carry the equality constraints "normal force =
        f_d, torque = 0" of §4.4 in the distribution.

        With :attr:`ControllerKind.QP` the same contacts, references and FSM feed
        :func:`wbc_jax.control.qp_tsid.qp_tsid` instead of eq. 16 + eq. 8-11 (friction cones
        with ``params.friction``, CoP in the soles, torque limits of the model's actuators),
        warm-started from the previous step's solution.
        """
        robot, cfg = self.robot, self.config
        state, t, skin = obs.state, obs.t, obs.skin
        qp_mode = controller_kind(cfg.controller) is ControllerKind.QP
        q_hold, warm = cstate.q_hold, cstate.warm
        feet = contact_frames(robot, "foot")
        arm_frames = contact_frames(robot, "hand") if cfg.arms else ()
        q = controller_quantities(robot, state, feet + arm_frames)
        mass = total_mass(robot)
        prev = FSM.active_tasks(cstate.fsm)
        fsm_state = FSM.fsm_step(cstate.fsm, t, cfg.t_switch, skin[1], skin[0])
        act = FSM.active_tasks(fsm_state)
        tm = jnp.maximum(t - cfg.settle, 0.0)
        xd, xd_dot, xd_ddot = MOM.com_sinusoid(tm, cstate.com0, params.com_amplitude, params.com_frequency,
                                               params.com_axis)
        moving = t >= cfg.settle  # before: the reference rests at com0 (velocity and acceleration zero)
        xd_dot, xd_ddot = jnp.where(moving, xd_dot, 0.0), jnp.where(moving, xd_ddot, 0.0)
        hdot_star = MOM.momentum_rate_reference(mass, q.com, q.momentum, xd, xd_dot, xd_ddot, params.momentum)
        nu = state.generalized_velocity()
        dtype = q.com.dtype
        points, rots, Jc, Jdnu = [], [], [], []
        for f, c in zip(feet, self.sole_centres):
            fq = q.frame(f)
            J, a, r = _point(fq.J, fq.Jdot_nu, nu, fq.rotation, c)
            points.append(fq.position + r), rots.append(fq.rotation), Jc.append(J), Jdnu.append(a)
        point_rows = jnp.asarray([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype)  # an arm contact does not constrain rotation
        for f, c in zip(arm_frames, self.arm_points):
            fq = q.frame(f)
            J, a, r = _point(fq.J, fq.Jdot_nu, nu, fq.rotation, c)
            points.append(fq.position + r), rots.append(jnp.eye(3, dtype=dtype)), Jc.append(J * point_rows[:, None])
            Jdnu.append(a * point_rows)
        points, rots = jnp.stack(points), jnp.stack(rots)
        nc = len(points)
        feet_on = act.feet | (fsm_state == FSM.S1)  # standing from the start: the feet are always contacts
        active = jnp.stack([feet_on, feet_on] + ([act.left_arm, act.right_arm] if cfg.arms else []))
        C = DIST.centroidal_wrench_map(q.com, points, rots)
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
            contacts = QPT.QPContacts(
                Jc=jnp.concatenate(Jc, 0), Jc_dot_nu=jnp.concatenate(Jdnu), active=active, kinds=_qp_kinds(cfg),
                points=points, rotations=rots,
                rectangles=jnp.concatenate([sole_rectangles(robot, self.sole_centres).astype(dtype),
                                            jnp.zeros((nc - 2, 4), dtype)]),
                weights=weights, wrench_des=w_d)
            refs = QPT.QPReferences(com=q.com, f_grav=f_grav, hdot_star=hdot_star, qdd_star=qdd_star)
            limits = QPT.QPLimits(tau_max=jnp.asarray(QPT.torque_limits(robot), dtype), mu=params.friction,
                                  f_min=params.qp_f_min, cop_margin=params.qp_cop_margin,
                                  joint_acc_bounds=_joint_acc_bounds(robot, cfg, state, dtype))
            res = QPT.qp_tsid(q.M, q.h, contacts, refs, limits, params.qp_weights, warm=warm, iters=cfg.qp_iters)
            log = ControllerLog(com=q.com, com_des=xd, fsm=fsm_state, tsid_ok=res.ok, dist_ok=dist.ok,
                                contact_points=points, q_des=q_des, f_star=res.f.reshape(nc, 6),
                                qp_status=res.qp.status, qp_used=res.used, qp_primal_residual=res.qp.primal_residual)
            return res.tau, ControllerState(fsm_state, cstate.com0, q_hold, res.qp.warm), log
        res = TSID.prioritized_tsid(q.M, q.h, jnp.concatenate(Jc, 0), jnp.concatenate(Jdnu), f_world,
                                    [(Jq, qdd_star)], active, n)
        log = ControllerLog(com=q.com, com_des=xd, fsm=fsm_state, tsid_ok=res.ok, dist_ok=dist.ok,
                            contact_points=points, q_des=q_des, f_star=f_world.reshape(nc, 6))
        return res.tau, ControllerState(fsm_state, cstate.com0, q_hold, None), log


for _cls, _static in ((Observation, []), (ControllerState, []), (ControllerLog, []),
                      (Controller, ["config"])):
    jax.tree_util.register_dataclass(_cls, data_fields=[f.name for f in dataclasses.fields(_cls)
                                                        if f.name not in _static], meta_fields=_static)


def _qp_kinds(cfg):
    return (QPT.SURFACE, QPT.SURFACE) + ((QPT.POINT, QPT.POINT) if cfg.arms else ())


def sole_polygons(robot):
    """``(polygons, centres)``: the two feet's sole polygons (list of (4, 2) vertices, in their
    contact frames) and the contact points of the controller (2, 3): the centres of the
    largest circles inscribed in the soles (where eq. 16-17 places the feet's wrenches)."""
    from wbc_jax.contacts import chebyshev_centre, sole_surface

    out, centres = [], []
    for foot in contact_frames(robot, "foot"):
        v = np.asarray(sole_surface(robot, foot).vertices)
        c, _ = chebyshev_centre(jnp.asarray(v))
        out.append(v)
        centres.append([float(c[0]), float(c[1]), 0.0])
    return out, np.asarray(centres)


def sole_rectangles(robot, sole_centres):
    """(2, 4) ``(x_min, x_max, y_min, y_max)`` of the left and right sole boxes relative to the
    contact points ``sole_centres`` (2, 3) (sole-site axes; may be traced), for the QP controller."""
    from wbc_jax.contacts import sole_surface

    c = jnp.asarray(sole_centres)
    box = []
    for side in contact_frames(robot, "foot"):
        v = jnp.asarray(sole_surface(robot, side).vertices).astype(c.dtype)
        box.append(jnp.stack([v[:, 0].min(), v[:, 0].max(), v[:, 1].min(), v[:, 1].max()]))
    return jnp.stack(box) - jnp.stack([c[:, 0], c[:, 0], c[:, 1], c[:, 1]], 1)
