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
SIDES = ("l", "r")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static settings of a rollout."""

    duration: float = 10.0
    sim_dt: float = 0.001
    control_dt: float = 0.01
    t_switch: float = 0.0  # S1 -> S2 (the plant starts standing: no need to wait)
    settle: float = 1.0  # CoM reference starts moving after this time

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
             foot_weights=c([1.0, 1.0, 1.0, 10.0, 10.0, 10.0] * 2), ft_noise=c(np.zeros(6)))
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
    skin_adr: tuple  # sensordata address of the two skin touch sensors (l, r)
    floor_geom: int
    sole_sites: tuple  # site ids of l_sole_contact, r_sole_contact


def make_plant(mj_model) -> Plant:
    gid = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    sid = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SENSOR, n)  # noqa: E731
    skin = tuple(int(mj_model.sensor_adr[sid(f"{s}_forearm_skin")]) if sid(f"{s}_forearm_skin") >= 0 else -1
                 for s in SIDES)
    sites = tuple(mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, f) for f in FEET)
    return Plant(mjx.put_model(mj_model), mj_model, (gid("l_sole_box"), gid("r_sole_box")), skin, gid("floor"),
                 np.asarray(sites))


def foot_contact_wrenches(plant: Plant, d):
    """True contact wrenches on the two soles (2, 6), ``[force; torque about the world origin]``."""
    m = plant.mjx_model
    con = d._impl.contact
    n = con.geom1.shape[0]
    out = []
    for g in plant.foot_geoms:
        total = jnp.zeros(6, d.qpos.dtype)
        for i in range(n):
            f = mjx._src.support.contact_force(m, d, i, to_world_frame=True)
            sgn = jnp.where(con.geom2[i] == g, 1.0, jnp.where(con.geom1[i] == g, -1.0, 0.0))  # force on geom2
            fw = sgn * f[:3]
            total = total + jnp.concatenate([fw, jnp.cross(con.pos[i], fw)])
        out.append(total)
    return jnp.stack(out)


def sense(robot, plant: Plant, d, key, noise_std):
    qpos, qvel = d.qpos, d.qvel
    state = RobotState.from_mujoco(robot, qpos, qvel)
    ft = ft_from_mujoco(robot, d)
    ft = ft + noise_std * jax.random.normal(key, ft.shape, ft.dtype)
    skin = jnp.stack([d.sensordata[a] > 0.0 if a >= 0 else jnp.array(False) for a in plant.skin_adr])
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


def control(robot, sole_centres, params: ControllerParams, cfg: LoopConfig, state, t, fsm_state, com0):
    """One controller step: joint torques (n,), next FSM state, and a log dict."""
    q = controller_quantities(robot, state, FEET)
    mass = total_mass(robot)
    fsm_state = FSM.fsm_step(fsm_state, t, cfg.t_switch, jnp.array(False), jnp.array(False))
    tm = jnp.maximum(t - cfg.settle, 0.0)
    xd, xd_dot, xd_ddot = MOM.com_sinusoid(tm, com0, params.com_amplitude, params.com_frequency, params.com_axis)
    hdot_star = MOM.momentum_rate_reference(mass, q["com"], q["momentum"], xd, xd_dot, xd_ddot, params.momentum)
    nu = state.generalized_velocity()
    points, rots, Jc, Jdnu = [], [], [], []
    for f, c in zip(FEET, sole_centres):
        pos, rot = q["pose"][f]
        J, a, r = _point(q["J"][f], q["Jdot_nu"][f], nu, rot, c)
        points.append(pos + r), rots.append(rot), Jc.append(J), Jdnu.append(a)
    points, rots = jnp.stack(points), jnp.stack(rots)
    C = DIST.centroidal_wrench_map(q["com"], points, rots)
    g = jnp.asarray(robot.mjx_model.opt.gravity, q["com"].dtype)
    f_grav = jnp.concatenate([mass * g, jnp.zeros(3, g.dtype)])
    active = jnp.array([True, True])
    dist = DIST.distribute_forces(C, hdot_star, f_grav, params.foot_weights, jnp.zeros(12, g.dtype), active)
    f_local = dist.f.reshape(2, 6)
    f_world = jnp.concatenate([jnp.einsum("kij,kj->ki", rots, f_local[:, :3]),
                               jnp.einsum("kij,kj->ki", rots, f_local[:, 3:])], -1).reshape(-1)
    n = robot.n_joints
    qerr = state.joint_positions - params.q_des
    qdd_star = -params.posture_kd * state.joint_velocities - params.posture_kp * qerr
    Jq = jnp.concatenate([jnp.zeros((n, 6), g.dtype), jnp.eye(n, dtype=g.dtype)], 1)
    res = TSID.prioritized_tsid(q["M"], q["h"], jnp.concatenate(Jc, 0), jnp.concatenate(Jdnu), f_world,
                                [(Jq, qdd_star)], active, n)
    log = dict(com=q["com"], com_des=xd, fsm=fsm_state, tsid_ok=res.ok, dist_ok=dist.ok, f_star=f_world.reshape(2, 6))
    return res.tau, fsm_state, log


def rollout(robot, plant: Plant, params: ControllerParams, cfg: LoopConfig, qpos0, key,
            actuation: Callable = ideal_actuation, sole_centres=None):
    """Simulate ``cfg.duration`` seconds; returns per-control-step logs (arrays, time first)."""
    m = plant.mjx_model
    d0 = mjx.make_data(m).replace(qpos=jnp.asarray(qpos0, m.body_mass.dtype))
    d0 = mjx.forward(m, d0)
    state0 = RobotState.from_mujoco(robot, d0.qpos, d0.qvel)
    com0 = controller_quantities(robot, state0, ())["com"]
    sole_centres = jnp.asarray(sole_centres if sole_centres is not None else np.zeros((2, 3)), com0.dtype)

    def plant_step(d, tau):
        d = d.replace(ctrl=actuation(m, tau, d.qvel))
        return mjx.step(m, d), None

    def step(carry, k):
        d, fsm_state, key = carry
        key, sub = jax.random.split(key)
        t = k * cfg.control_dt
        state, ft, skin = sense(robot, plant, d, sub, params.ft_noise)
        tau, fsm_state, log = control(robot, sole_centres, params, cfg, state, t, fsm_state, com0)
        tau = jnp.where(jnp.all(jnp.isfinite(tau)), tau, 0.0)
        d, _ = jax.lax.scan(lambda dd, _: plant_step(dd, tau), d, None, length=cfg.substeps)
        wf = foot_contact_wrenches(plant, d)
        log.update(t=t, tau=tau, foot_wrench_world=wf, base_height=d.qpos[2], skin=skin,
                   sole_pos=d.site_xpos[plant.sole_sites], sole_rot=d.site_xmat[plant.sole_sites])
        return (d, fsm_state, key), log

    init = (d0, jnp.asarray(FSM.S1), key)
    _, logs = jax.lax.scan(step, init, jnp.arange(cfg.n_control))
    return logs
