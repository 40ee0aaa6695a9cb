"""Paper §4.4, first experiment: balancing on both feet while the CoM follows eq. 18.

    python -m experiments.double_support --out DIR [--duration 24] [--batch 1] [--mass-error 0.0]
                                         [--ft-noise 0.0] [--ft-noise-torque T] [--float32]
                                         [--actuation ideal|motor] [--motor-params FILE]
                                         [--true-motor-seed N] [--true-motor-spread 0.3]
                                         [--true-motor-params FILE] [--torque-ks plant|K]
                                         [--delay-compensation] [--controller analytic|qp]
                                         [--friction MU] [--qp-weight NAME=VALUE ...]

The CoM reference is ``x_d(t) = x_0 + A sin(2 pi f_r t)`` along the transverse (world y)
axis with A = 0.02 m, f_r = 0.15 Hz, starting after 1 s of settling; the posture is held at
the home posture. Writes ``DIR/metrics.json`` and ``DIR/double_support.png`` (the analogues of
the paper's Figures 7 and 8: feet forces and CoM over time; feet CoP within the foot outlines),
``DIR/logs.npz`` (robot 0's per-step logs), ``DIR/scene.mjb`` (the plant model) and, at batch 1
unless ``--no-render``, ``DIR/filmstrip.png`` and ``DIR/rollout.gif`` (:mod:`wbc_jax.render`).

Actuation (``--actuation``): ``ideal`` (default) delivers the desired joint torques;
``motor`` closes the loop through the motors (:class:`wbc_jax.actuation.MotorActuation`):
the controller estimates the joint torques from the six F/T readings (their noise,
``--ft-noise`` N on the forces and ``--ft-noise-torque`` N m on the torques, reaches it
through the estimator), runs eq. 4 with its coefficients (``--motor-params FILE``, a
parameter file of :mod:`wbc_jax.actuation.parameters`; default the nominal ones) and sends
voltages; the plant's *true* coefficients are the nominal ones times independent factors
uniform in ``[1 - spread, 1 + spread]`` drawn from ``--true-motor-seed`` (default seed 0,
spread 0.3), or those of ``--true-motor-params FILE``; they are written to
``DIR/true_motor_parameters.json`` (the controller's to ``DIR/controller_motor_parameters.json``).
``--torque-ks``: the controller's sign smoothing of eq. 4, ``plant`` (default: the plant's own,
from :func:`wbc_jax.actuation.stable_plant_k_s`) or a number in s/rad.

Metrics (evaluation window: 3 reference periods after settling, or what the run has):
``com_rms_error_m`` [x, y, z] RMS of CoM minus reference; ``min_cop_margin_m`` smallest signed
distance of either foot's CoP to its sole-polygon border over the whole run (positive inside,
from the plant's contact forces); ``max_friction_cone_violation`` largest
``|f_t| - mu f_n`` (N, 0 when inside) of either foot's net contact force; ``fell`` base
height dropped by more than 0.1 m; ``control_rate_hz``, ``sim_rate_hz``;
``sim_seconds_per_wall_second`` of the batched rollout after compilation; ``batch``;
``torque_tracking_rms_Nm`` RMS over the joints and the control steps of the window of the
plant's true joint torque (mean over each control period) minus the desired one (ideal
actuation: only the actuator range clipping and the implicit damping step remain);
``torque_estimation_rms_Nm`` (motor actuation; ``null`` otherwise) the same for the
controller's F/T-based estimate minus the true joint torque at the instant of the readings;
``torque_tracking_rms_by_joint_Nm``; ``actuation``; with the motor actuation also
``estimate_ok_fraction``, ``actuation_ok_fraction``, ``voltage_saturated_fraction``.

Controller (``--controller``): ``analytic`` (default; eq. 16 + the prioritized TSID) or
``qp`` (:mod:`wbc_jax.control.qp_tsid`: friction cones, CoP and torque limits as hard
constraints). ``--friction MU`` sets the friction coefficient of every geom of the plant
(MuJoCo's sliding friction) and the QP controller's cone coefficient (default: the
model's, 1.0). ``--qp-weight NAME=VALUE`` (repeatable, with ``--controller qp``) sets a field
of :class:`wbc_jax.control.qp_tsid.QPTSIDWeights`, e.g. ``internal_force_reg=1e-2``. Added
keys: ``controller``, ``qp_weights`` (every weight of the QP's cost; ``null`` with the analytic
controller), ``friction``; ``max_friction_cone_ratio`` the
largest ``|f_t| / (mu f_n)`` of either foot's plant contact force (> 1: outside the Coulomb
cone of ``mu``), ``max_commanded_friction_cone_ratio`` and ``min_commanded_cop_margin_m``
the same ratio and the CoP's signed distance to the sole border (m, positive inside) of the
wrenches the controller commands (its ``f_star``: eq. 16 or the QP's), and with the QP
controller ``qp_solved_fraction``, ``qp_used_fraction``, ``qp_status_counts``.
Posture (:func:`posture_metrics`): ``posture_rms_error_rad`` and ``max_posture_error_rad``
(with ``max_posture_error_joint``) of the joint positions against the posture reference over
the evaluation window, and ``joints_at_limit`` (joint name: first time, s) the joints that
reached a range limit of the plant during the run.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax._jsonfile import write_report
from wbc_jax.control.controller import sole_polygons  # noqa: F401 - the experiments' sole polygons


def foot_cops(logs, mu=1.0):
    """Per-foot CoP (T, 2, 2) in the sole frames, normal forces (T, 2), cone violations (T, 2)."""
    W = np.asarray(logs["foot_wrench_world"])  # (T, 2, 6) about the world origin
    P = np.asarray(logs["sole_pos"])
    R = np.asarray(logs["sole_rot"]).reshape(P.shape[:-1] + (3, 3))
    f = W[..., :3]
    tau_o = W[..., 3:] - np.cross(P, f)  # about the sole-frame origin
    f_s = np.einsum("...ji,...j->...i", R, f)
    t_s = np.einsum("...ji,...j->...i", R, tau_o)
    fn = f_s[..., 2]
    safe = np.where(np.abs(fn) > 1e-9, fn, 1.0)
    cop = np.stack([-t_s[..., 1] / safe, t_s[..., 0] / safe], -1)
    viol = np.linalg.norm(f_s[..., :2], axis=-1) - mu * fn
    return cop, fn, viol


def polygon_margin(v, p):
    """Signed distance (positive inside) of points p (..., 2) to a CCW convex polygon v (k, 2)."""
    e = np.roll(v, -1, 0) - v
    nrm = np.stack([e[:, 1], -e[:, 0]], -1) / np.linalg.norm(e, axis=1, keepdims=True)  # outward
    d = np.einsum("kj,...kj->...k", nrm, p[..., None, :] - v)
    return -d.max(-1)


def set_friction(mj_model, mu):
    """Set the sliding friction of every geom of ``mj_model`` to ``mu`` (in place)."""
    mj_model.geom_friction[:, 0] = float(mu)


SETTLE_S = 1.0  # the CoM reference rests, then moves; the metrics' window starts here
COM_AMPLITUDE_M = 0.02  # the paper's sinusoid amplitude (eq. 18), for the iCub
REFERENCE_ROBOT = "iCubGazeboV2_5"  # the robot the paper's amplitude is for


def home_com_height(robot) -> float:
    """Height (m) of the robot's CoM above the ground in its home posture (first keyframe)."""
    from wbc_jax import RobotState
    from wbc_jax.dynamics import com_position

    m = robot.mj_model
    state = RobotState.from_mujoco(robot, m.key_qpos[0], np.zeros(m.nv))
    return float(np.asarray(com_position(robot, state))[2])


def scaled_com_amplitude(robot) -> float:
    """The paper's CoM amplitude scaled to ``robot``'s size: ``COM_AMPLITUDE_M`` times the
    ratio of its home CoM height to the iCub's (TALOS: 0.877 m / 0.562 m, 0.031 m)."""
    import wbc_jax

    return COM_AMPLITUDE_M * home_com_height(robot) / home_com_height(wbc_jax.load_robot(REFERENCE_ROBOT))


def bent_knee_posture(robot, qpos, bend):
    """``qpos`` with the legs crouched by ``bend`` rad from it (stretched for ``bend < 0``): every joint of the robot
    description's ``[crouch]`` table moved by its factor times ``bend`` (for the iCub the knee
    pitch by ``-bend`` and the hip and ankle pitch by ``+-bend / 2``, so that the feet keep their
    orientation), and the base translated by the feet's mean displacement, so that they stand
    on the ground where they stood before (the two legs of a model may differ slightly: the
    iCub's feet end 11 um from their place at ``bend = 0.4``). ``ModelError`` naming the culprit
    when the description has no crouch, ``bend`` leaves a joint's range, or the feet would turn."""
    import mujoco

    from wbc_jax.errors import ModelError

    bend = float(bend)
    if not np.isfinite(bend):
        raise ModelError(f"knee bend {bend!r}: a finite angle (rad)")
    q = np.array(qpos, np.float64)
    if bend == 0:
        return q
    crouch = robot.crouch
    if not crouch:
        raise ModelError(f"knee bend: the description of robot {robot.name!r} has no [crouch] table (the leg "
                         "joints a crouch moves, docs/guides/bring-your-own-robot.md)")
    mj_model = robot.mj_model
    feet = [int(robot.info.frame_body[robot.frame_id(c.frame)]) for c in robot.contacts_of_kind("foot")]
    if not feet:
        raise ModelError(f"knee bend: robot {robot.name!r} has no foot contacts in its description")
    d = mujoco.MjData(mj_model)

    def feet_poses(x):
        d.qpos[:] = x
        mujoco.mj_kinematics(mj_model, d)
        return d.xpos[feet].copy(), d.xmat[feet].copy()

    p0, r0 = feet_poses(q)
    for joint, factor in crouch.items():
        j = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        if j < 0:
            raise ModelError(f"knee bend: the model has no joint {joint} (of the [crouch] table)")
        a = mj_model.jnt_qposadr[j]
        q[a] += factor * bend
        lo, hi = mj_model.jnt_range[j]
        if mj_model.jnt_limited[j] and not lo <= q[a] <= hi:
            raise ModelError(f"knee bend {bend}: {joint} at {q[a]:.3f} rad leaves its range [{lo:.3f}, {hi:.3f}]")
    p1, r1 = feet_poses(q)
    if np.max(np.abs(r1 - r0)) > 1e-9:
        raise ModelError("knee bend: the feet turn with the [crouch] factors of this robot's description")
    q[:3] += (p0 - p1).mean(axis=0)  # the base is free: translating it moves both feet by as much
    return q


def setup(robot_name="iCubGazeboV2_5", *, duration=1.0 + 3 / 0.15 + 0.5, mass_error=0.0, ft_noise=0.0,
          ft_noise_torque=None, dtype=jnp.float64, controller="analytic", friction=None, knee_bend=0.0,
          com_amplitude=COM_AMPLITUDE_M, posture_kp=None):
    """Everything a double-support rollout needs: ``dict(robot, plant, params, cfg, qpos0,
    centres, polygons)``; ``robot`` is the controller's model (masses scaled by
    ``1 + mass_error``), the plant keeps the true one. F/T noise std: ``ft_noise`` (N) on the
    forces and ``ft_noise_torque`` (N m; default ``ft_noise``) on the torques of every sensor.
    ``controller``: ``"analytic"`` or ``"qp"``; ``friction``: the plant's geom friction and
    the QP controller's cone coefficient (``None``: the model's, 1.0). ``knee_bend``: start and
    hold the posture of :func:`bent_knee_posture`, crouched from the home posture (0: the home posture).
    ``com_amplitude``: of the CoM sinusoid (m; the paper's 0.02 m for the iCub,
    :func:`scaled_com_amplitude` for another robot). ``posture_kp``: the posture task's
    stiffness (1/s^2; ``None``: the robot description's, see
    :func:`wbc_jax.control.controller.default_params`)."""
    import wbc_jax
    from wbc_jax.sim import LoopConfig, make_plant
    from wbc_jax.control.controller import default_params

    robot = wbc_jax.load_robot(robot_name, scene="flat")
    if friction is not None:
        set_friction(robot.mj_model, friction)
    plant = make_plant(robot.mj_model)
    if mass_error:
        robot = robot.with_inertial_parameters(robot.inertial_params * (1.0 + mass_error))
    robot = robot.astype(dtype)
    polys, centres = sole_polygons(robot)
    qpos0 = bent_knee_posture(robot, robot.mj_model.key_qpos[0], knee_bend)
    q_des = qpos0[7:]
    cfg = LoopConfig(duration=duration, controller=controller, settle=SETTLE_S)
    ftt = ft_noise if ft_noise_torque is None else ft_noise_torque
    params = default_params(robot, q_des, dtype=dtype, ft_noise=jnp.asarray([ft_noise] * 3 + [ftt] * 3, dtype),
                            friction=jnp.asarray(1.0 if friction is None else friction, dtype),
                            com_amplitude=jnp.asarray(com_amplitude, dtype), posture_kp=posture_kp)
    return dict(robot=robot, plant=plant, params=params, cfg=cfg, qpos0=qpos0, centres=centres, polygons=polys)


def evaluation_window(t, cfg):
    period = 1.0 / 0.15
    return (t >= cfg.settle) & (t <= cfg.settle + 3 * period)


def check_arguments(args):
    """``ValueError`` naming the option when the command-line options cannot give a run with
    metrics (the command line reports it as a usage error)."""
    check_duration(args.duration)
    qp_weights_from_args(args)
    check_posture_kp(args)
    a = getattr(args, "com_amplitude", None)
    if a is not None and a != "scaled":
        try:
            ok = np.isfinite(float(a)) and float(a) >= 0
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(f"--com-amplitude {a!r}: a finite amplitude >= 0 (m) or 'scaled'")
    bend = getattr(args, "knee_bend", 0.0)
    from wbc_jax.errors import ModelError

    try:
        check_knee_bend_fits(args.robot, bend)
    except ModelError as e:
        raise ValueError(f"--knee-bend {bend}: {e}") from None


def check_knee_bend_fits(robot_name, bend):
    """``ModelError`` naming the culprit when :func:`bent_knee_posture` cannot crouch the home
    posture of robot ``robot_name`` by ``bend`` rad (nothing to check for 0)."""
    if bend == 0:
        return
    import wbc_jax

    r = wbc_jax.load_robot(robot_name, scene="flat")
    bent_knee_posture(r, r.mj_model.key_qpos[0], bend)


def qp_weights_from_args(args):
    """The ``--qp-weight NAME=VALUE`` options as a dict of
    :class:`wbc_jax.control.qp_tsid.QPTSIDWeights` fields (empty: the defaults); ``ValueError``
    naming the option for an unknown field, a value that is not a number or that
    :meth:`~wbc_jax.control.qp_tsid.QPTSIDWeights.check` refuses, a repeated field, weights
    without ``--controller qp``, or a ``--qp-iters`` below 1 or without ``--controller qp``."""
    import dataclasses

    from wbc_jax.control.qp_tsid import QPTSIDWeights

    items = getattr(args, "qp_weight", None) or []
    if items and getattr(args, "controller", "analytic") != "qp":
        raise ValueError(f"--qp-weight sets the QP controller's cost: it needs --controller qp, got {items}")
    iters = getattr(args, "qp_iters", None)
    if iters is not None:
        if getattr(args, "controller", "analytic") != "qp":
            raise ValueError(f"--qp-iters sets the QP controller's iterations: it needs --controller qp, got {iters}")
        check_qp_iters(iters)
    horizon = getattr(args, "qp_joint_limits", None)
    if horizon is not None:
        if getattr(args, "controller", "analytic") != "qp":
            raise ValueError(f"--qp-joint-limits bounds the QP controller's accelerations: it needs --controller qp, "
                             f"got {horizon}")
        if not np.isfinite(horizon) or horizon <= 0:
            raise ValueError(f"--qp-joint-limits must be a horizon > 0 in seconds, got {horizon}")
    names = [f.name for f in dataclasses.fields(QPTSIDWeights)]
    out = {}
    for item in items:
        name, sep, value = str(item).partition("=")
        name = name.strip()
        if not sep or name not in names:
            raise ValueError(f"--qp-weight expects NAME=VALUE with NAME one of {', '.join(names)}, got {item!r}")
        try:
            v = float(value)
        except ValueError:
            raise ValueError(f"--qp-weight {name}: {value!r} is not a number") from None
        try:
            v = QPTSIDWeights.check(name, v)
        except ValueError as e:
            raise ValueError(f"--qp-weight {e}") from None
        if name in out:
            raise ValueError(f"--qp-weight {name} given twice")
        out[name] = v
    return out


def check_qp_iters(iters):
    """``ValueError`` naming ``--qp-iters`` for a value below 1 (``None``: the loop's default)."""
    if iters is not None and iters < 1:
        raise ValueError(f"--qp-iters must be a positive number of iterations, got {iters}")


def with_qp_iters(e, iters):
    """``e`` (a :func:`setup` dict) with ``iters`` interior-point iterations per control step in
    its loop configuration (``e`` itself for ``None``); checked by :func:`check_qp_iters`."""
    import dataclasses

    check_qp_iters(iters)
    if iters is None:
        return e
    return dict(e, cfg=dataclasses.replace(e["cfg"], qp_iters=int(iters)))


def apply_qp_weights(e, args):
    """``e`` (a :func:`setup` dict) with the ``--qp-weight`` options in its parameters and
    ``--qp-iters`` and ``--qp-joint-limits`` in its loop configuration, and the full set of
    weights for the metrics (``None`` with the analytic controller)."""
    import dataclasses

    from wbc_jax.control.qp_tsid import QPTSIDWeights

    if getattr(args, "controller", "analytic") != "qp":
        return e, None
    p = e["params"]
    w = QPTSIDWeights.create(p.q_des.dtype, **qp_weights_from_args(args))
    e = with_qp_iters(dict(e, params=dataclasses.replace(p, qp_weights=w)), getattr(args, "qp_iters", None))
    horizon = getattr(args, "qp_joint_limits", None)
    if horizon is not None:
        e = dict(e, cfg=dataclasses.replace(e["cfg"], qp_joint_limits=float(horizon)))
    return e, {f.name: float(getattr(w, f.name)) for f in dataclasses.fields(w)}


def parse_args_checked(ap, argv, check=check_arguments):
    """``ap.parse_args(argv)``, with ``check(args)`` (``ValueError``) as a usage error."""
    args = ap.parse_args(argv)
    try:
        check(args)
    except ValueError as e:
        ap.error(str(e))
    return args


def check_duration(duration, settle=SETTLE_S):
    """The run must outlast the settling time, whose end starts the evaluation window of the
    metrics (a shorter run has no window: its CoM and torque metrics would be NaN)."""
    if not duration > settle + 0.01:
        raise ValueError(f"--duration must exceed the settling time {settle:g} s, after which the metrics are "
                         f"taken (at least one control period more), got {duration:g}")


def torque_metrics(logs, window, joint_names):
    """``torque_tracking_rms_Nm``, ``torque_tracking_rms_by_joint_Nm``, ``torque_estimation_rms_Nm``
    (``None`` without an estimate) over the control steps ``window`` of one robot's logs."""
    e = np.asarray(logs["tau_applied"])[window] - np.asarray(logs["tau"])[window]
    out = dict(torque_tracking_rms_Nm=float(np.sqrt(np.mean(e ** 2))),
               torque_tracking_rms_by_joint_Nm=dict(zip(joint_names, np.sqrt(np.mean(e ** 2, 0)).tolist())),
               torque_estimation_rms_Nm=None)
    if "tau_hat" in logs:
        r = np.asarray(logs["tau_hat"])[window] - np.asarray(logs["tau_applied_at_sample"])[window]
        out["torque_estimation_rms_Nm"] = float(np.sqrt(np.mean(r ** 2)))
    return out


JOINT_LIMIT_TOL = 1e-3  # rad: a joint this close to a limit of its range counts as at the limit


def joint_ranges(mj_model, joint_names):
    """(n, 2) position range of each joint of a MuJoCo model, ``-inf, inf`` where unlimited."""
    out = np.full((len(joint_names), 2), [-np.inf, np.inf])
    for k, name in enumerate(joint_names):
        j = mj_model.joint(name).id
        if mj_model.jnt_limited[j]:
            out[k] = mj_model.jnt_range[j]
    return out


def posture_metrics(logs, window, mj_model, joint_names, at_limit_rad=JOINT_LIMIT_TOL):
    """How far the posture strays from its reference over the control steps ``window``:
    ``posture_rms_error_rad`` (RMS of ``q - q_des`` over the joints and steps),
    ``max_posture_error_rad`` and its joint ``max_posture_error_joint``, and, over the whole
    run, ``joints_at_limit`` the joints that came within ``at_limit_rad`` of a range limit of
    the plant (``mj_model``; the contact forces of a joint limit are outside the controller's
    model), each with the first time it did (s)."""
    e = np.asarray(logs["q"])[window] - np.asarray(logs["q_des"])[window]
    worst = np.max(np.abs(e), 0) if e.size else np.zeros(len(joint_names))
    j = int(np.argmax(worst))
    q, t = np.asarray(logs["q"]), np.asarray(logs["t"])
    lo, hi = joint_ranges(mj_model, joint_names).T
    hit = (q <= lo + at_limit_rad) | (q >= hi - at_limit_rad)  # (T, n)
    at_limit = {name: float(t[np.argmax(hit[:, k])]) for k, name in enumerate(joint_names) if hit[:, k].any()}
    return dict(posture_rms_error_rad=float(np.sqrt(np.mean(e ** 2))) if e.size else None,
                max_posture_error_rad=float(worst[j]), max_posture_error_joint=joint_names[j],
                joints_at_limit=at_limit)


def contact_quality(logs, polys, centres, mu):
    """``max_friction_cone_ratio`` (plant feet forces), ``max_commanded_friction_cone_ratio``,
    ``min_commanded_cop_margin_m`` (the controller's foot wrenches ``f_star``, world axes at
    the sole contact points ``centres`` (2, 3) in sole axes), and the QP controller's status
    fractions when logged. Ratios are taken where the normal force exceeds 1 N."""
    W = np.asarray(logs["foot_wrench_world"])
    R = np.asarray(logs["sole_rot"]).reshape(W.shape[:-1] + (3, 3))
    f_s = np.einsum("...ji,...j->...i", R, W[..., :3])
    on = f_s[..., 2] > 1.0
    ratio = np.linalg.norm(f_s[..., :2], axis=-1) / (mu * np.where(on, f_s[..., 2], 1.0))
    out = dict(max_friction_cone_ratio=float(np.max(np.where(on, ratio, 0.0))))
    F = np.asarray(logs["f_star"])[:, :2]  # (T, 2, 6): left, right foot, world axes at the contact points
    fl = np.einsum("...ji,...j->...i", R, F[..., :3])
    tl = np.einsum("...ji,...j->...i", R, F[..., 3:])
    on_c = fl[..., 2] > 1.0
    fz = np.where(on_c, fl[..., 2], 1.0)
    out["max_commanded_friction_cone_ratio"] = float(np.max(np.where(on_c, np.linalg.norm(fl[..., :2], axis=-1) /
                                                                     (mu * fz), 0.0)))
    cop = np.stack([-tl[..., 1] / fz, tl[..., 0] / fz], -1) + np.asarray(centres)[None, :, :2]
    margins = np.stack([polygon_margin(polys[k], cop[:, k]) for k in range(2)], -1)
    out["min_commanded_cop_margin_m"] = float(np.min(np.where(on_c, margins, np.inf)))
    if "qp_status" in logs:
        st = np.asarray(logs["qp_status"])
        out.update(qp_solved_fraction=float(np.mean(st == 0)), qp_used_fraction=float(np.mean(logs["qp_used"])),
                   qp_status_counts={name: int(np.sum(st == k)) for k, name in
                                     ((0, "solved"), (1, "max_iterations"), (2, "infeasible"), (3, "bad_input"))})
    return out


def run_metrics(logs, polys):
    """``(metrics, cop)`` over a whole run (NumPy logs, time first; ``polys`` the sole polygons):
    ``min_cop_margin_m`` (both feet), ``max_friction_cone_violation``, ``min_normal_force_N``,
    ``fell`` (the base 0.1 m below its start) and ``tsid_ok_fraction``; ``cop`` (T, 2, 2) of
    :func:`foot_cops`."""
    cop, fn_, viol = foot_cops(logs)
    margins = np.stack([polygon_margin(polys[k], cop[:, k]) for k in range(2)], -1)
    return dict(min_cop_margin_m=float(margins.min()), max_friction_cone_violation=float(max(0.0, viol.max())),
                min_normal_force_N=float(fn_.min()),
                fell=bool(logs["base_height"].min() < logs["base_height"][0] - 0.1),
                tsid_ok_fraction=float(np.mean(logs["tsid_ok"]))), cop


def evaluate(logs, cfg, polys, joint_names):
    """Metrics of one robot's logs (NumPy arrays, time first): the experiment's keys of the
    module doc that come from the logs."""
    t = logs["t"]
    period = 1.0 / 0.15
    window = evaluation_window(t, cfg)
    err = logs["com"] - logs["com_des"]
    com_rms = np.sqrt(np.mean(err[window] ** 2, axis=0))
    whole, cop = run_metrics(logs, polys)
    out = dict(com_rms_error_m=com_rms.tolist(), **whole,
               evaluation_window_s=[float(cfg.settle), float(min(t[-1], cfg.settle + 3 * period))])
    out.update(torque_metrics(logs, window, joint_names))
    if "voltage" in logs:
        out.update(estimate_ok_fraction=float(np.mean(logs["estimate_ok"])),
                   actuation_ok_fraction=float(np.mean(logs["actuation_ok"])),
                   voltage_saturated_fraction=float(np.mean(np.abs(logs["voltage"]) >= 1.0 - 1e-9)))
    return out, cop


def motor_actuation_from_args(args, e, out: Path):
    """The :class:`~wbc_jax.actuation.MotorActuation` of the command-line options; writes
    the true and the controller's coefficients to ``out``. A bad parameter file (another robot,
    missing motors, unidentified coefficients, not a parameter file) stops the command here,
    before anything is compiled, with the file's error message (exit status 1)."""
    from wbc_jax.actuation import ParameterFileError

    try:
        return _motor_actuation_from_args(args, e, out)
    except ParameterFileError as err:
        raise SystemExit(f"error: {err}") from err


def _motor_actuation_from_args(args, e, out: Path):
    from wbc_jax.actuation import make_motor_actuation, true_motor_coefficients
    from wbc_jax.actuation import robot_transmission, save_motor_parameters

    robot, dtype = e["robot"], e["params"].q_des.dtype
    tr = robot_transmission(robot, dtype=dtype)
    if args.true_motor_params:
        true, origin = args.true_motor_params, {"file": str(args.true_motor_params)}
    else:
        true = true_motor_coefficients(tr, args.true_motor_seed, args.true_motor_spread, dtype)
        origin = {"seed": args.true_motor_seed, "spread": args.true_motor_spread,
                  "distribution": "nominal x independent U[1 - spread, 1 + spread] per coefficient, "
                                  "jax.random.PRNGKey(seed)"}
    k_s = args.torque_ks if args.torque_ks == "plant" else float(args.torque_ks)
    act = make_motor_actuation(robot, e["plant"], e["cfg"], args.motor_params, true, k_s=k_s,
                               delay_compensation=args.delay_compensation, sole_centres=e["centres"],
                               arm_points=e.get("arm_points"), qpos=e["qpos0"], dtype=dtype)
    out.mkdir(parents=True, exist_ok=True)
    save_motor_parameters(out / "true_motor_parameters.json", robot, tr, act.true_coeffs, transmission=tr,
                          extra={"true_plant": origin, "plant_k_s": np.asarray(act.plant_k_s).tolist()})
    save_motor_parameters(out / "controller_motor_parameters.json", robot, tr, act.coeffs, transmission=tr,
                          extra={"source": str(args.motor_params) if args.motor_params else "nominal"})
    return act


def _com_amplitude(args) -> float:
    """``--com-amplitude``: a number (m), or ``scaled`` (:func:`scaled_com_amplitude`)."""
    a = getattr(args, "com_amplitude", None)
    if a is None:
        return COM_AMPLITUDE_M
    if a == "scaled":
        import wbc_jax

        return scaled_com_amplitude(wbc_jax.load_robot(args.robot))
    return float(a)


def run(args):
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    from wbc_jax.sim import compile_and_run, rollout
    from wbc_jax.dynamics import total_mass
    from wbc_jax.progress import LoopProgress

    check_arguments(args)
    dtype = jnp.float32 if args.float32 else jnp.float64
    e = setup(args.robot, duration=args.duration, mass_error=args.mass_error, ft_noise=args.ft_noise,
              ft_noise_torque=args.ft_noise_torque, dtype=dtype, controller=args.controller, friction=args.friction,
              knee_bend=args.knee_bend, com_amplitude=_com_amplitude(args), posture_kp=args.posture_kp)
    e, qp_weights = apply_qp_weights(e, args)
    robot, plant, params, cfg, qpos0, centres, polys = (e[k] for k in ("robot", "plant", "params", "cfg", "qpos0",
                                                                        "centres", "polygons"))
    out = Path(args.out)
    extra = {}
    if args.actuation == "motor":
        actuation = motor_actuation_from_args(args, e, out)
        extra = dict(motor_params=str(args.motor_params) if args.motor_params else "nominal",
                     true_motor_seed=None if args.true_motor_params else args.true_motor_seed,
                     true_motor_spread=None if args.true_motor_params else args.true_motor_spread,
                     true_motor_params=str(args.true_motor_params) if args.true_motor_params else None,
                     torque_ks=args.torque_ks, delay_compensation=bool(args.delay_compensation))
    else:
        from wbc_jax.actuation import ideal_actuation as actuation
    batch = args.batch
    keys = jax.random.split(jax.random.PRNGKey(getattr(args, "seed", 0)), batch)

    def one(key):
        return rollout(robot, plant, params, cfg, qpos0, key, actuation=actuation, sole_centres=centres)

    with LoopProgress(cfg.n_control, "double support", enabled=getattr(args, "progress", None)):
        logs, t_compile, t_run = compile_and_run(jax.vmap(one), keys)
    logs = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], logs)  # robot 0 for the metrics
    t = logs["t"]
    ev, cop = evaluate(logs, cfg, polys, robot.joint_names)
    metrics = dict(
        com_rms_error_m=ev["com_rms_error_m"], min_cop_margin_m=ev["min_cop_margin_m"],
        max_friction_cone_violation=ev["max_friction_cone_violation"], min_normal_force_N=ev["min_normal_force_N"],
        fell=ev["fell"], control_rate_hz=1.0 / cfg.control_dt, sim_rate_hz=1.0 / cfg.sim_dt, duration_s=cfg.duration,
        evaluation_window_s=ev["evaluation_window_s"],
        batch=batch, compile_s=t_compile, run_s=t_run, sim_seconds_per_wall_second=batch * cfg.duration / t_run,
        tsid_ok_fraction=ev["tsid_ok_fraction"], mass_error=args.mass_error, ft_noise=args.ft_noise,
        knee_bend=args.knee_bend, com_amplitude_m=float(params.com_amplitude),
        controller_mass_kg=float(total_mass(robot)), device=jax.devices()[0].device_kind, jax=jax.__version__,
        dtype=str(jnp.dtype(dtype)),
    )
    metrics.update(actuation=args.actuation, ft_noise_torque=float(params.ft_noise[3]),
                   **{k: v for k, v in ev.items() if k not in metrics}, **extra)
    mu = float(params.friction)
    metrics.update(controller=args.controller, qp_weights=qp_weights,
                   qp_iters=cfg.qp_iters if args.controller == "qp" else None,
                   qp_joint_limits=cfg.qp_joint_limits if args.controller == "qp" else None, friction=mu,
                   **contact_quality(logs, polys, centres, mu),
                   **posture_metrics(logs, evaluation_window(t, cfg), plant.mj_model, robot.joint_names))
    write_report(out / "metrics.json", metrics)
    np.savez_compressed(out / "logs.npz", **{k: v for k, v in logs.items()})
    save_and_render(out, plant.mj_model, args)
    _plot(out / "double_support.png", t, logs, cop, polys)
    if getattr(args, "print_metrics", True):  # the command line prints its own summary
        print(json.dumps(metrics, indent=2))
    return metrics


def save_and_render(out: Path, mj_model, args):
    """Save the plant model beside ``logs.npz`` (``scene.mjb``: the rollout can be replayed
    without the robot's sources) and, at batch 1 unless ``--no-render``, render it
    (``filmstrip.png``, ``rollout.gif``, :mod:`wbc_jax.render`; a missing OpenGL backend is
    a warning, not an error)."""
    from wbc_jax.render import render_or_warn, save_scene

    save_scene(mj_model, out)
    if getattr(args, "no_render", False) or getattr(args, "batch", 1) != 1:
        return None
    return render_or_warn(out, frames=getattr(args, "render_frames", 6), gif_frames=getattr(args, "gif_frames", 60))


def _plot(path, t, logs, cop, polys):
    try:
        from matplotlib.figure import Figure  # no pyplot: the caller's backend is left alone
    except ImportError:
        print("matplotlib not installed: skipped the plot")
        return
    W = np.asarray(logs["foot_wrench_world"])
    fig = Figure(figsize=(16, 4.5))
    ax = fig.subplots(1, 3)
    for k, name in enumerate(("left", "right")):
        ax[0].plot(t, W[:, k, 1], label=f"{name} foot f_y")
        ax[0].plot(t, W[:, k, 2], label=f"{name} foot f_z")
    ax[0].set(xlabel="t [s]", ylabel="contact force [N]", title="feet forces (cf. Fig. 7 top)")
    ax[0].legend(fontsize=7)
    ax[1].plot(t, logs["com"][:, 1], label="CoM y")
    ax[1].plot(t, logs["com_des"][:, 1], "--", label="reference y")
    ax[1].plot(t, logs["com"][:, 0] - logs["com"][0, 0] + logs["com"][0, 1], label="CoM x (shifted)")
    ax[1].set(xlabel="t [s]", ylabel="[m]", title="CoM (cf. Fig. 7 bottom)")
    ax[1].legend(fontsize=7)
    plot_feet_cop(ax[2], cop, polys, "feet CoP (cf. Fig. 8)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def plot_feet_cop(ax, cop, polys, title):
    """Both feet's CoP traces inside their sole outlines (sole frames, feet drawn apart)."""
    for k, name in enumerate(("left", "right")):
        v = np.vstack([polys[k], polys[k][:1]])
        off = 0.12 if k == 0 else -0.12
        ax.plot(v[:, 0], v[:, 1] + off, "k-")
        ax.plot(cop[:, k, 0], cop[:, k, 1] + off, ".", ms=2, label=f"{name} CoP")
    ax.set(aspect="equal", xlabel="sole x [m]", ylabel="sole y (offset) [m]", title=title)
    ax.legend(fontsize=7)


def add_posture_argument(ap):
    """``--posture-kp`` (shared with :mod:`experiments.four_contacts`)."""
    ap.add_argument("--posture-kp", type=float, default=None, metavar="KP",
                    help="the posture task's stiffness on every joint (1/s^2); default: the robot description's "
                         "[controller] posture_kp (the iCub's 300), else 30")


def check_posture_kp(args):
    """``ValueError`` naming ``--posture-kp`` unless it is absent or a finite number > 0."""
    kp = getattr(args, "posture_kp", None)
    if kp is not None and not (math.isfinite(kp) and kp > 0):
        raise ValueError(f"--posture-kp must be a finite stiffness > 0 (1/s^2), got {kp:g}")


def add_actuation_arguments(ap):
    """The ``--actuation`` options (shared with :mod:`experiments.four_contacts`)."""
    ap.add_argument("--actuation", choices=("ideal", "motor"), default="ideal",
                    help="ideal joint torques, or voltages through the motor model (eq. 3-4)")
    ap.add_argument("--motor-params", default=None,
                    help="the controller's motor-parameter file (JSON); default: nominal coefficients")
    ap.add_argument("--true-motor-seed", type=int, default=0,
                    help="seed of the plant's true coefficients (nominal x U[1-spread, 1+spread])")
    ap.add_argument("--true-motor-spread", type=float, default=0.3,
                    help="spread of the plant's true motor coefficients: nominal x independent U[1-spread, 1+spread] "
                         "per coefficient (default 0.3; --actuation motor)")
    ap.add_argument("--true-motor-params", default=None, help="the plant's true coefficients from a file instead")
    ap.add_argument("--torque-ks", default="plant", help="eq. 4 sign smoothing k_s: 'plant' or a number (s/rad)")
    ap.add_argument("--delay-compensation", action="store_true",
                    help="PI error against the previous period's tau_d (the one the measured torque answers)")
    ap.add_argument("--ft-noise-torque", type=float, default=None,
                    help="F/T torque noise std (N m); default: the --ft-noise value")
    ap.add_argument("--controller", choices=("analytic", "qp"), default="analytic",
                    help="analytic (eq. 16 + prioritized TSID) or qp (inequality-constrained TSID)")
    ap.add_argument("--friction", type=float, default=None,
                    help="friction coefficient of the plant's geoms and of the QP controller's cones (default 1.0)")
    ap.add_argument("--qp-weight", action="append", default=[], metavar="NAME=VALUE",
                    help="a weight of the QP controller's cost (a QPTSIDWeights field, e.g. "
                         "internal_force_reg=1e-2); repeatable; needs --controller qp")
    ap.add_argument("--qp-iters", type=int, default=None,
                    help="interior-point iterations of the QP controller per control step, warm-started from "
                         "the previous step (default 25); needs --controller qp")
    ap.add_argument("--qp-joint-limits", type=float, default=None, metavar="HORIZON",
                    help="joint-acceleration bounds in the QP that stop every joint 0.02 rad inside its range "
                         "within HORIZON s (e.g. 0.1); needs --controller qp")


def add_render_arguments(ap):
    """``--no-render``, ``--render-frames``, ``--gif-frames`` (shared with :mod:`experiments.four_contacts`)."""
    ap.add_argument("--no-render", action="store_true", help="do not render filmstrip.png / rollout.gif at batch 1")
    ap.add_argument("--render-frames", type=int, default=6, help="frames of the filmstrip")
    ap.add_argument("--gif-frames", type=int, default=60, help="frames of the GIF (0: none)")


def add_arguments(ap):
    """The experiment's own options (the command line adds ``--out``, ``--robot``, ``--batch``,
    ``--seed`` and the precision)."""
    ap.add_argument("--duration", type=float, default=1.0 + 3 / 0.15 + 0.5, help="simulated seconds (default 21.5)")
    ap.add_argument("--mass-error", type=float, default=0.0, help="controller model masses scaled by 1 + this")
    ap.add_argument("--ft-noise", type=float, default=0.0, help="F/T noise std (N, and N m unless --ft-noise-torque)")
    ap.add_argument("--knee-bend", type=float, default=0.0,
                    help="start and hold the home posture crouched by this (rad; negative: stretched), each leg "
                         "joint moved by its factor of the robot description's [crouch] table")
    ap.add_argument("--com-amplitude", default=None,
                    help="CoM sinusoid amplitude: m, or 'scaled' (the paper's 0.02 m times the robot's home CoM "
                         "height over the iCub's); default 0.02")
    add_posture_argument(ap)
    add_actuation_arguments(ap)
    add_render_arguments(ap)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/double_support")
    ap.add_argument("--robot", default="iCubGazeboV2_5")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="seed of the F/T noise (robot i of a batch: split key i)")
    ap.add_argument("--float32", action="store_true")
    add_arguments(ap)
    return run(parse_args_checked(ap, argv))


if __name__ == "__main__":
    main()
