"""Paper §4.4, second experiment: four non-coplanar contacts (both feet and both forearms).

    python -m experiments.four_contacts --out DIR [--duration 8] [--arm-force 2] [--mass-error 0.0]
                                        [--ft-noise 0.0] [--ft-noise-torque T] [--actuation ideal|motor]
                                        [--motor-params FILE] [--true-motor-seed N] ...
                                        [--controller analytic|qp] [--friction MU]
                                        [--start-elbow-delta D] [--posture-ramp START LENGTH]

The CoM reference is held at its initial position; the posture reference ramps (from
0.5 s, over 2 s) from the home posture to one with both elbows extended by 0.28 rad, which
lowers the arms onto the table in front of the robot (the hands touch first, at about 1.95 s).
That posture lies past the table surface, so the contact, not the posture task, stops the
hands: a target just at the surface is missed by a controller whose posture is a millimetre
off (float32 rounding);
``--posture-ramp`` moves the ramp and ``--start-elbow-delta`` starts with the elbows already
lowered (``--duration 1.8 --start-elbow-delta -0.04 --posture-ramp 0.2 0.5`` reaches S5). The skin
(MuJoCo touch sensors on the forearms and hands) drives the FSM S2 -> S3/S4 -> S5; in S3-S5 the arm contacts join the force
distribution with the equality constraints "normal force = f_d, torque = 0" and become rigid
contacts of the TSID. Writes ``DIR/metrics.json`` and ``DIR/four_contacts.png`` (analogues of
Figures 9 and 10), ``DIR/logs.npz``, ``DIR/scene.mjb`` and, at batch 1 unless ``--no-render``,
``DIR/filmstrip.png`` and ``DIR/rollout.gif`` (:mod:`wbc_jax.render`).

Metrics, besides those of :mod:`experiments.double_support`: ``fsm_states_visited`` (in
order), ``arm_force_rel_error`` (worst ``|f_n - f_d| / f_d`` over both arms from 1 s after
each arm's first contact to the end, plant contact forces; ``null`` when it cannot be
measured: an arm never touched, and is then listed in ``arms_never_touched``, or the run ended
within 1 s of a contact; :func:`arm_force_metrics`), ``feet_cop_shift_m`` (largest
displacement of either foot's mean CoP between the 0.5 s before the first arm contact and the
last 0.5 s), ``arm_force_N`` (mean normal force of each arm over its regulated window),
``contact_times_s``; ``actuation``, ``torque_tracking_rms_Nm`` and ``torque_estimation_rms_Nm``
over the whole run (the actuation options and these keys are those of
:mod:`experiments.double_support`; with ``--actuation motor`` the estimator adds each arm's
point contact while the FSM has it). ``--controller``, ``--qp-weight`` and ``--friction`` and their added
keys are those of :mod:`experiments.double_support`, as are the posture keys
(``posture_rms_error_rad``, ``max_posture_error_rad``, ``max_posture_error_joint``,
``joints_at_limit``), here over the whole run.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from experiments.double_support import (add_actuation_arguments, add_posture_argument, add_render_arguments,
                                        apply_qp_weights, check_posture_kp, contact_quality, parse_args_checked,
                                        plot_feet_cop, posture_metrics, qp_weights_from_args, run_metrics,
                                        save_and_render, set_friction, sole_polygons, torque_metrics)
from wbc_jax._jsonfile import write_report

ELBOW_DELTA = -0.28  # posture target of both elbows (rad, from home): 0.03 rad past the table surface
POSTURE_RAMP = (0.5, 2.0)  # start and length (s) of the posture reference's ramp


def arm_points(robot, qpos):
    """Nominal arm contact points: the lowest point of each hand capsule in the target
    posture, in the hand link frame."""
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    out = []
    for side in ("l", "r"):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{side}_hand_capsule")
        s = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{side}_hand")
        R = d.geom_xmat[g].reshape(3, 3)
        r, hl = m.geom_size[g][:2]
        ends = d.geom_xpos[g] + np.array([[0, 0, -hl], [0, 0, hl]]) @ R.T
        low = ends[np.argmin(ends[:, 2])] - np.array([0, 0, r])
        Rs, ps = d.site_xmat[s].reshape(3, 3), d.site_xpos[s]
        out.append(Rs.T @ (low - ps))
    return np.asarray(out)


def setup(robot_name="iCubGazeboV2_5", *, arm_force=2.0, duration=8.0, mass_error=0.0, ft_noise=0.0,
          start_elbow_delta=0.0, posture_ramp=POSTURE_RAMP, dtype=jnp.float64, ft_noise_torque=None,
          controller="analytic", friction=None, posture_kp=None):
    """Everything a four-contact rollout needs: ``dict(robot, plant, params, cfg, qpos0,
    centres, arm_points, polygons)``; ``robot`` is the controller's model (masses scaled by
    ``1 + mass_error``), the plant keeps the true one. ``start_elbow_delta`` starts the robot
    with its elbows already lowered by that much (the tests use it to shorten the approach).
    ``controller``, ``friction``, ``posture_kp``: as in :func:`experiments.double_support.setup`."""
    import wbc_jax
    from wbc_jax.sim import LoopConfig, make_plant
    from wbc_jax.control.controller import default_params

    robot = wbc_jax.load_robot(robot_name, scene="table")
    if friction is not None:
        set_friction(robot.mj_model, friction)
    plant = make_plant(robot.mj_model)
    if mass_error:
        robot = robot.with_inertial_parameters(robot.inertial_params * (1.0 + mass_error))
    polys, centres = sole_polygons(robot)
    qpos0 = robot.mj_model.key_qpos[0].copy()
    elbows = [robot.joint_index(f"{side}_elbow") for side in ("l", "r")]
    qpos0[7 + np.asarray(elbows)] += start_elbow_delta
    q_home = qpos0[7:].copy()
    q_end = q_home.copy()
    q_end[elbows] += ELBOW_DELTA - start_elbow_delta
    q_target = qpos0.copy()
    q_target[7:] = q_end
    cfg = LoopConfig(duration=duration, arms=True, settle=1e9, t_switch=0.2,  # CoM held; S1 -> S2 at 0.2 s
                     controller=controller)
    params = default_params(robot, q_home, dtype=dtype, q_des_end=jnp.asarray(q_end, dtype),
                            arm_force=jnp.asarray(arm_force, dtype),
                            ft_noise=jnp.asarray([ft_noise] * 3 + [ft_noise if ft_noise_torque is None
                                                                   else ft_noise_torque] * 3, dtype),
                            posture_ramp=jnp.asarray(posture_ramp, dtype),
                            friction=jnp.asarray(1.0 if friction is None else friction, dtype), posture_kp=posture_kp)
    return dict(robot=robot, plant=plant, params=params, cfg=cfg, qpos0=qpos0, centres=centres,
                arm_points=arm_points(robot, q_target), polygons=polys)


def simulate(e, key, actuation=None):
    """One rollout of a :func:`setup` dict (``actuation``: default the ideal one)."""
    from wbc_jax.actuation import ideal_actuation
    from wbc_jax.sim import rollout

    return rollout(e["robot"], e["plant"], e["params"], e["cfg"], e["qpos0"], key,
                   actuation=ideal_actuation if actuation is None else actuation, sole_centres=e["centres"],
                   arm_points=e["arm_points"])


def fsm_visited(fsm):
    """The FSM states in the order they were visited."""
    fsm = np.asarray(fsm)
    return [int(fsm[0])] + [int(s) for a, s in zip(fsm[:-1], fsm[1:]) if s != a]


def arm_force_metrics(t, fsm, fn_arm, f_d):
    """The arm-force regulation metrics of one run from its logs (``t`` (T,), FSM states (T,),
    arm normal forces ``fn_arm`` (T, 2) in the order left, right; ``f_d`` in N):
    ``(arm_force_rel_error, arm_force_N, contact_times_s, arms_never_touched)``. The error is
    the worst ``|f_n - f_d| / f_d`` over both arms from 1 s after each arm's first contact (the
    FSM has that arm's force task) to the end; ``None`` when it cannot be measured: an arm never
    touched (listed in ``arms_never_touched``: the regulation failed) or the run ended within
    1 s of a contact."""
    from wbc_jax.control import fsm as FSM

    active = {"l": np.isin(fsm, [FSM.S4, FSM.S5]), "r": np.isin(fsm, [FSM.S3, FSM.S5])}
    rel_err, mean_f, t_contact, never = [], {}, {}, []
    for k, side in enumerate(("l", "r")):
        on = np.nonzero(active[side])[0]
        if len(on) == 0:
            never.append(side)
            continue
        t_contact[side] = float(t[on[0]])
        win = t >= t[on[0]] + 1.0
        if not win.any():
            continue
        rel_err.append(float(np.max(np.abs(fn_arm[win, k] - f_d)) / f_d))
        mean_f[side] = float(np.mean(fn_arm[win, k]))
    worst = float(max(rel_err)) if len(rel_err) == 2 else None
    return worst, mean_f, t_contact, never


def run(args):
    jax.config.update("jax_enable_x64", True)
    from wbc_jax.sim import compile_and_run

    e = setup(args.robot, arm_force=args.arm_force, duration=args.duration, mass_error=args.mass_error,
              ft_noise=args.ft_noise, ft_noise_torque=args.ft_noise_torque, controller=args.controller,
              friction=args.friction, start_elbow_delta=args.start_elbow_delta, posture_ramp=tuple(args.posture_ramp),
              posture_kp=args.posture_kp)
    e, qp_weights = apply_qp_weights(e, args)
    cfg, polys = e["cfg"], e["polygons"]
    out = Path(args.out)
    actuation, extra = None, {}
    if args.actuation == "motor":
        from experiments.double_support import motor_actuation_from_args

        actuation = motor_actuation_from_args(args, e, out)
        extra = dict(motor_params=str(args.motor_params) if args.motor_params else "nominal",
                     true_motor_seed=None if args.true_motor_params else args.true_motor_seed,
                     true_motor_params=str(args.true_motor_params) if args.true_motor_params else None,
                     torque_ks=args.torque_ks, delay_compensation=bool(args.delay_compensation))
    from wbc_jax.progress import LoopProgress

    batch = getattr(args, "batch", 1)
    keys = jax.random.split(jax.random.PRNGKey(getattr(args, "seed", 0)), batch)
    with LoopProgress(cfg.n_control, "four contacts", enabled=getattr(args, "progress", None)):
        logs, t_compile, t_run = compile_and_run(jax.vmap(lambda key: simulate(e, key, actuation)), keys)
    logs = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], logs)  # robot 0 for the metrics
    t = logs["t"]
    fsm = logs["fsm"]
    visited = fsm_visited(fsm)
    A = logs["arm_wrench_world"]  # (T, 2, 6)
    fn_arm = A[..., 2]
    worst, mean_f, t_contact, never = arm_force_metrics(t, fsm, fn_arm, args.arm_force)
    whole, cop = run_metrics(logs, polys)
    first = min(t_contact.values()) if t_contact else t[-1]
    before = (t >= first - 0.5) & (t < first)
    after = t >= t[-1] - 0.5
    shift = float(np.max(np.linalg.norm(cop[before].mean(0) - cop[after].mean(0), axis=-1))) if before.any() else None
    err = logs["com"] - logs["com_des"]
    metrics = dict(
        fsm_states_visited=visited, contact_times_s=t_contact, arm_force_rel_error=worst,
        arms_never_touched=never, arm_force_N=mean_f, arm_force_desired_N=args.arm_force, feet_cop_shift_m=shift,
        com_rms_error_m=np.sqrt(np.mean(err ** 2, axis=0)).tolist(),
        **{k: whole[k] for k in ("min_cop_margin_m", "max_friction_cone_violation", "fell")},
        control_rate_hz=1.0 / cfg.control_dt, sim_rate_hz=1.0 / cfg.sim_dt, duration_s=cfg.duration,
        compile_s=t_compile, run_s=t_run, sim_seconds_per_wall_second=batch * cfg.duration / t_run, batch=batch,
        tsid_ok_fraction=float(np.mean(logs["tsid_ok"])), mass_error=args.mass_error, ft_noise=args.ft_noise,
        device=jax.devices()[0].device_kind, jax=jax.__version__,
    )
    metrics.update(actuation=args.actuation, ft_noise_torque=float(e["params"].ft_noise[3]),
                   **torque_metrics(logs, np.ones(t.shape, bool), e["robot"].joint_names), **extra)
    mu = float(e["params"].friction)
    metrics.update(controller=args.controller, qp_weights=qp_weights,
                   qp_iters=e["cfg"].qp_iters if args.controller == "qp" else None, friction=mu,
                   **contact_quality(logs, polys, e["centres"], mu),
                   **posture_metrics(logs, np.ones(t.shape, bool), e["plant"].mj_model, e["robot"].joint_names))
    if "voltage" in logs:
        metrics.update(estimate_ok_fraction=float(np.mean(logs["estimate_ok"])),
                       actuation_ok_fraction=float(np.mean(logs["actuation_ok"])))
    write_report(out / "metrics.json", metrics)
    np.savez_compressed(out / "logs.npz", **{k: v for k, v in logs.items()})
    save_and_render(out, e["plant"].mj_model, args)
    _plot(out / "four_contacts.png", t, fn_arm, args.arm_force, cop, polys, fsm)
    if getattr(args, "print_metrics", True):  # the command line prints its own summary
        print(json.dumps(metrics, indent=2))
    return metrics


def _plot(path, t, fn_arm, fd, cop, polys, fsm):
    try:
        from matplotlib.figure import Figure  # no pyplot: the caller's backend is left alone
    except ImportError:
        print("matplotlib not installed: skipped the plot")
        return
    fig = Figure(figsize=(16, 4.5))
    ax = fig.subplots(1, 3)
    ax[0].plot(t, fn_arm[:, 0], label="left arm f_n")
    ax[0].plot(t, fn_arm[:, 1], label="right arm f_n")
    ax[0].axhline(fd, ls="--", c="k", lw=0.8, label="f_d")
    ax[0].set(xlabel="t [s]", ylabel="[N]", title="arm contact forces (cf. Fig. 9)")
    ax[0].legend(fontsize=7)
    ax[1].plot(t, fsm)
    ax[1].set(xlabel="t [s]", ylabel="state", title="FSM state (1..5 = S1..S5)")
    plot_feet_cop(ax[2], cop, polys, "feet CoP (cf. Fig. 10)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def add_arguments(ap):
    """The experiment's own options (the command line adds ``--out``, ``--robot``, ``--batch``, ``--seed``)."""
    ap.add_argument("--duration", type=float, default=8.0, help="simulated seconds (default 8)")
    ap.add_argument("--arm-force", type=float, default=2.0, help="regulated normal force f_d of each arm (N)")
    ap.add_argument("--mass-error", type=float, default=0.0, help="controller model masses scaled by 1 + this")
    ap.add_argument("--ft-noise", type=float, default=0.0, help="F/T noise std (N, and N m unless --ft-noise-torque)")
    ap.add_argument("--start-elbow-delta", type=float, default=0.0,
                    help="start with both elbows already lowered by this much (rad, negative lowers; shortens the "
                         f"approach to the table, whose posture target stays at {ELBOW_DELTA} rad)")
    ap.add_argument("--posture-ramp", type=float, nargs=2, metavar=("START", "LENGTH"), default=POSTURE_RAMP,
                    help="the posture reference ramps to the target from START over LENGTH seconds "
                         f"(default {POSTURE_RAMP[0]:g} {POSTURE_RAMP[1]:g})")
    add_posture_argument(ap)
    add_actuation_arguments(ap)
    add_render_arguments(ap)


def check_arguments(args):
    """``ValueError`` naming the option for a posture ramp or a starting elbow angle the run
    cannot use (the command line reports it as a usage error)."""
    start, length = args.posture_ramp
    if not (math.isfinite(start) and math.isfinite(length) and start >= 0 and length > 0):
        raise ValueError(f"--posture-ramp START LENGTH needs START >= 0 and LENGTH > 0, got {[start, length]}")
    if not (math.isfinite(args.start_elbow_delta) and abs(args.start_elbow_delta) < 1.0):
        raise ValueError(f"--start-elbow-delta must be a finite angle below 1 rad in size, got {args.start_elbow_delta}")
    check_posture_kp(args)
    qp_weights_from_args(args)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/four_contacts")
    ap.add_argument("--robot", default="iCubGazeboV2_5")
    ap.add_argument("--batch", type=int, default=1, help="robots (differing by their F/T noise); metrics of robot 0")
    ap.add_argument("--seed", type=int, default=0, help="seed of the F/T noise")
    add_arguments(ap)
    return run(parse_args_checked(ap, argv, check_arguments))


if __name__ == "__main__":
    main()
