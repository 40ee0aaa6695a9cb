"""Closed-loop whole-body control of the iCub in MJX: the plant, the sensors, the controller.

* **Plant**: MJX stepping the generated iCub scene at ``sim_dt`` (1 kHz by default), with its
  own (true) model, contacts and joint damping.
* **Sensors** (all the controller sees): joint encoders, the base pose and velocity (what the
  IMU-based base estimator of a real iCub provides; taken from the plant here), the six F/T
  sensors (MuJoCo force/torque sensors, URDF convention, optional noise and bias) and the
  forearm skin flags (MuJoCo touch sensors ``l_forearm_skin``/``r_forearm_skin``).
* **Controller** at ``control_dt`` (100 Hz as in the paper), with its *own* ``Robot`` model
  (which may differ from the plant: mass errors, identified parameters): FSM (§4.2), momentum
  reference (eq. 13), force distribution at the sole inscribed-circle centres (eq. 16-17),
  prioritized TSID (eq. 8-11) with the postural task (eq. 12).
* **Actuation** (pluggable): ``ideal_actuation`` delivers the commanded joint torque, i.e. the
  motor also cancels the joint's own viscous damping (``tau + D qdot``), clipped to the
  URDF effort limits by the plant's actuator ranges.

The whole rollout is one ``lax.scan`` over control steps with an inner scan over plant steps,
``vmap``-able over robots and parameters.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from wbc_jax import RobotState
from wbc_jax.control import distribution as DIST
from wbc_jax.control import fsm as FSM
from wbc_jax.control import momentum as MOM
from wbc_jax.control import tsid as TSID
from wbc_jax.dynamics import controller_quantities, total_mass
from wbc_jax.estimation import ft_from_mujoco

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

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.sim_dt))

    @property
    def n_control(self) -> int:
        return int(round(self.duration / self.control_dt))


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
             posture_ramp=c([0.5, 2.0]), arm_force=c(10.0), arm_weights=c([1.0, 1.0, 1.0, 100.0, 100.0, 100.0] * 2))
    p.update(overrides)
    return ControllerParams(**p)


def ideal_actuation(plant_m, tau, qvel):
    """Joint torque as commanded (the motor cancels its own joint damping)."""
    return tau + plant_m.dof_damping[6:] * qvel[6:]


@dataclasses.dataclass(frozen=True)
class Plant:
    """The simulated robot: an MJX model of a generated scene, and what its sensors are."""

    mjx_model: object
    mj_model: object
    foot_geoms: tuple  # geom ids of the two sole boxes
    arm_geoms: tuple  # per arm (l, r): geom ids of the forearm and hand capsules
    sole_sites: tuple  # site ids of l_sole_contact, r_sole_contact


def make_plant(mj_model) -> Plant:
    gid = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    sites = tuple(mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, f) for f in FEET)
    arms = tuple((gid(f"{s}_forearm_capsule"), gid(f"{s}_hand_capsule")) for s in SIDES)
    return Plant(mjx.put_model(mj_model), mj_model, (gid("l_sole_box"), gid("r_sole_box")), arms, np.asarray(sites))


def contact_wrenches(plant: Plant, d, groups):
    """True contact wrenches (len(groups), 6) on groups of robot geoms, ``[force; torque about the
    world origin]``, from the plant's contact forces (ground truth for the metrics only)."""
    m = plant.mjx_model
    con = d._impl.contact
    n = con.geom1.shape[0]
    forces = [mjx._src.support.contact_force(m, d, i, to_world_frame=True)[:3] for i in range(n)]
    out = []
    for group in groups:
        total = jnp.zeros(6, d.qpos.dtype)
        for i in range(n):
            on2 = jnp.any(jnp.stack([con.geom2[i] == g for g in group]))
            on1 = jnp.any(jnp.stack([con.geom1[i] == g for g in group]))
            fw = jnp.where(on2, 1.0, jnp.where(on1, -1.0, 0.0)) * forces[i]  # MuJoCo: force on geom2
            total = total + jnp.concatenate([fw, jnp.cross(con.pos[i], fw)])
        out.append(total)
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


def control(robot, sole_centres, arm_points, params: ControllerParams, cfg: LoopConfig, state, t, fsm_state, com0,
            skin, q_hold=None):
    """One controller step: joint torques (n,), next FSM state, and a log dict.

    Contacts, in this order: left sole, right sole (wrenches in sole axes at the centre of the
    largest inscribed circle), left arm, right arm (wrenches in world axes at a nominal point
    under each hand, used when ``cfg.arms``; the skin flag of an arm is its forearm or hand
    touch sensor). The arm contacts are point contacts (force only: their rotational rows
    are left out of the TSID constraints) and carry the equality
    constraints "normal force = f_d, torque = 0" of §4.4 in the distribution.
    """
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
    res = TSID.prioritized_tsid(q["M"], q["h"], jnp.concatenate(Jc, 0), jnp.concatenate(Jdnu), f_world,
                                [(Jq, qdd_star)], active, n)
    log = dict(com=q["com"], com_des=xd, fsm=fsm_state, tsid_ok=res.ok, dist_ok=dist.ok, contact_points=points,
               f_star=f_world.reshape(nc, 6))
    return res.tau, fsm_state, q_hold, log


def rollout(robot, plant: Plant, params: ControllerParams, cfg: LoopConfig, qpos0, key,
            actuation: Callable = ideal_actuation, sole_centres=None, arm_points=None):
    """Simulate ``cfg.duration`` seconds; returns per-control-step logs (arrays, time first)."""
    m = plant.mjx_model
    d0 = mjx.make_data(m).replace(qpos=jnp.asarray(qpos0, m.body_mass.dtype))
    d0 = mjx.forward(m, d0)
    state0 = RobotState.from_mujoco(robot, d0.qpos, d0.qvel)
    com0 = controller_quantities(robot, state0, ())["com"]
    sole_centres = jnp.asarray(sole_centres if sole_centres is not None else np.zeros((2, 3)), com0.dtype)
    arm_points = jnp.asarray(arm_points if arm_points is not None else np.zeros((2, 3)), com0.dtype)
    groups = [(g,) for g in plant.foot_geoms] + (list(plant.arm_geoms) if cfg.arms else [])

    def plant_step(d, tau):
        d = d.replace(ctrl=actuation(m, tau, d.qvel))
        return mjx.step(m, d), None

    def step(carry, k):
        d, fsm_state, q_hold, key = carry
        key, sub = jax.random.split(key)
        t = k * cfg.control_dt
        state, ft, skin = sense(robot, plant, d, sub, params.ft_noise)
        tau, fsm_state, q_hold, log = control(robot, sole_centres, arm_points, params, cfg, state, t, fsm_state, com0,
                                              skin, q_hold)
        tau = jnp.where(jnp.all(jnp.isfinite(tau)), tau, 0.0)  # never NaN to the plant
        d, _ = jax.lax.scan(lambda dd, _: plant_step(dd, tau), d, None, length=cfg.substeps)
        wc = contact_wrenches(plant, d, groups)
        log.update(t=t, tau=tau, q=state.joint_positions, foot_wrench_world=wc[:2], arm_wrench_world=wc[2:], base_height=d.qpos[2], skin=skin,
                   sole_pos=d.site_xpos[plant.sole_sites], sole_rot=d.site_xmat[plant.sole_sites])
        return (d, fsm_state, q_hold, key), log

    init = (d0, jnp.asarray(FSM.S1), state0.joint_positions, key)
    _, logs = jax.lax.scan(step, init, jnp.arange(cfg.n_control))
    return logs


def compile_and_run(fn, *args):
    """``(outputs, compile_s, run_s)`` of ``jax.jit(fn)(*args)``, compilation timed apart."""
    import time

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, t_compile, time.perf_counter() - t0
