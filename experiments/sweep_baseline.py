"""The "what a user would do otherwise" baseline of a sweep: a plain Python loop over MuJoCo C.

    python -m experiments.sweep_baseline --design default --size N --rollouts R [--duration S]
        [--robot NAME_OR_XML] [--out FILE.json]

For the first ``R`` rollouts of a sweep design (:mod:`experiments.sweep`), one after the
other on the CPU: a ``mujoco.MjData`` of the plant (the rollout's friction, push as
``xfrc_applied`` on the base), stepped by ``mujoco.mj_step`` at ``sim_dt``; every control
period the *same* controller as the batched loop (the whole-body controller
:meth:`wbc_jax.control.Controller.step` and, with the motor actuation, the F/T estimator and
eq. 4 of :class:`wbc_jax.actuation.MotorActuation`, with the rollout's controller model,
gains and F/T noise and bias) is called from Python with the NumPy state: one function
``jax.jit``-ed once (on the CPU) and reused for every period and rollout. The plant side of
the motor model (eq. 3 with the true coefficients) is a second jitted function called before
every ``mj_step``. Compilation is timed apart (a warm-up call).

Reports robot-seconds per wall-second (simulated time over wall time: ``R x duration``, or with
the design's ``stop_at_fall`` each fallen rollout's time up to its fall), prints a line and writes
JSON (with the device and the jax and mujoco versions). Each rollout also reports the
constraint-solver iterations MuJoCo needed per plant step (mean, median, 99th percentile,
max, and the model's limit): a batched MJX step iterates until its slowest rollout has
converged, so the tail of this distribution is what a batch pays.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def run_baseline(d, table, n_rollouts, log=print):
    """Run ``n_rollouts`` rollouts of the normalized design ``d`` (rows of ``table``)."""
    import jax
    import jax.numpy as jnp
    import mujoco

    from wbc_jax.actuation import ActuationInputs
    from wbc_jax.control import Controller, Observation
    from wbc_jax.sim import SKIN_THRESHOLD_N
    from experiments.sweep import _base
    from experiments.sweep_loop import PARAMETERS, apply_parameters
    from wbc_jax import RobotState
    from wbc_jax.control import fsm as FSM

    cpu = jax.devices("cpu")[0]
    n_rollouts = int(min(n_rollouts, d["size"]))
    results, wall, compile_s, simulated_total = [], 0.0, 0.0, 0.0
    stop_at_fall = bool(d.get("stop_at_fall", False))
    with jax.default_device(cpu):
        base = _base(d)
        cfg = base["cfg"]
        dt = base["dtype"]
        sampled = base["actuation"] is not None

        def prepare(p, key):  # once per rollout: the controller's model, gains, noise key
            x = apply_parameters(base, p, key)
            robot = x["robot"]
            state0 = RobotState.from_mujoco(robot, jnp.asarray(base["qpos0"], dt), jnp.zeros(robot.nv, dt))
            ctl = Controller(robot, jnp.asarray(base["centres"], dt),
                             jnp.asarray(base["arm_points"] if base.get("arm_points") is not None else np.zeros((2, 3)),
                                         dt), cfg)
            cstate0 = ctl.init(x["params"], Observation(state0, jnp.zeros((), dt), jnp.zeros(2, bool)))
            return dict(ctl=ctl, params=x["params"], act=x["actuation"], ft_bias=x["ft_bias"], key=x["key"]), cstate0

        def controller(c, qpos, qvel, ft_raw, skin, k, cstate, act_carry, pre_qpos, pre_qvel, qacc):
            ctl, params, act = c["ctl"], c["params"], c["act"]
            robot = ctl.robot
            t = k * cfg.control_dt
            state = RobotState.from_mujoco(robot, qpos, qvel)
            sub = jax.random.fold_in(c["key"], k)
            ft = ft_raw + params.ft_noise * jax.random.normal(sub, ft_raw.shape, dt) + c["ft_bias"]
            tau, cstate, _ = ctl.step(params, cstate, Observation(state, jnp.asarray(t, dt), skin, ft))
            tau = jnp.where(jnp.all(jnp.isfinite(tau)), tau, 0.0)
            if act is None:
                return tau, cstate, act_carry
            a = FSM.active_tasks(cstate.fsm)
            st = RobotState.from_mujoco(robot, pre_qpos, pre_qvel)
            nudot = jnp.concatenate([qacc[:3], st.base_rotation @ qacc[3:6], qacc[6:]])
            obs = ActuationInputs(state=state, ft=ft, arm_active=jnp.stack([a.left_arm, a.right_arm]),
                                  sample_state=st, sample_nudot=nudot)
            V, act_carry, _ = act.command(robot, act_carry, tau, obs, k, cfg)
            return V, cstate, act_carry

        prep_fn = jax.jit(prepare)
        ctrl_fn = jax.jit(controller)
        plant_fn = None
        if sampled:
            act0 = base["actuation"]
            pm = base["plant"].mjx_model
            plant_fn = jax.jit(lambda V, qvel: act0.plant(pm, V, qvel))
        for r in range(n_rollouts):
            p = {k: jnp.asarray(table[k][r], dt) for k in PARAMETERS}
            key = jax.random.fold_in(jax.random.PRNGKey(d["seed"]), int(table["index"][r]))
            m = _copy_model(base["plant"].mj_model)
            m.geom_friction[:, 0] = float(table["friction"][r])
            if d.get("solver_iterations"):  # the design's plant solver limits, as in the batched loop
                m.opt.iterations = int(d["solver_iterations"])
            if d.get("solver_ls_iterations"):
                m.opt.ls_iterations = int(d["solver_ls_iterations"])
            if base["table_geom"] >= 0:
                m.geom_pos[base["table_geom"], 2] += float(table["table_height"][r])
            data = mujoco.MjData(m)
            data.qpos[:] = base["qpos0"]
            mujoco.mj_forward(m, data)
            robot = base["robot"]
            if sampled:
                state0 = RobotState.from_mujoco(robot, jnp.asarray(data.qpos, dt), jnp.asarray(data.qvel, dt))
                act_carry = base["actuation"].init(robot, state0)
            else:
                act_carry = ()
            pre_qpos, pre_qvel = data.qpos.copy(), data.qvel.copy()
            damping = np.asarray(m.dof_damping[6:])
            push_t, push_d = float(table["push_time"][r]), float(table["push_duration"][r])
            ang = np.deg2rad(float(table["push_direction"][r]))
            force = float(table["push_impulse"][r]) / push_d * np.array([np.cos(ang), np.sin(ang), 0.0])
            ft_rows = [(s.sign, s.force_adr, s.torque_adr) for s in robot.ft_sensors]

            def sense():
                sd = data.sensordata
                return np.stack([sg * np.concatenate([sd[fa:fa + 3], sd[ta:ta + 3]]) for sg, fa, ta in ft_rows])

            arm_geoms = [set(g) for g in base["plant"].arm_geoms]
            frc = np.zeros(6)

            def skin_flags():
                on = np.zeros(2, bool)
                if not cfg.arms:
                    return on
                for i in range(data.ncon):
                    c = data.contact[i]
                    for s_, gs in enumerate(arm_geoms):
                        if c.geom1 in gs or c.geom2 in gs:
                            mujoco.mj_contactForce(m, data, i, frc)
                            on[s_] |= abs(frc[0]) > SKIN_THRESHOLD_N
                return on

            h0, fell = None, False
            if r == 0:  # compile once (timed apart)
                t0 = time.perf_counter()
                c0, cstate = prep_fn(p, key)
                out = ctrl_fn(c0, data.qpos, data.qvel, sense(), skin_flags(), 0, cstate, act_carry,
                              pre_qpos, pre_qvel, data.qacc)
                # a second call with the first's outputs: their types (e.g. the FSM state's integer
                # width) are those of every later call, so nothing compiles in the timed loop
                jax.block_until_ready(ctrl_fn(c0, data.qpos, data.qvel, sense(), skin_flags(), 1, *out[1:],
                                              pre_qpos, pre_qvel, data.qacc))
                if plant_fn is not None:
                    jax.block_until_ready(plant_fn(jnp.zeros(robot.n_joints, dt), jnp.zeros(robot.nv, dt)))
                compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            niter = []  # constraint-solver iterations of every plant step
            c, cstate = prep_fn(p, key)
            for k in range(cfg.n_control):
                cmd, cstate, act_carry = ctrl_fn(c, data.qpos, data.qvel, sense(), skin_flags(), k, cstate, act_carry,
                                                 pre_qpos, pre_qvel, data.qacc)
                cmd = np.asarray(cmd)
                for _ in range(cfg.substeps):
                    on = push_t <= data.time < push_t + push_d
                    data.xfrc_applied[base["base_body"], :3] = force if on else 0.0
                    pre_qpos, pre_qvel = data.qpos.copy(), data.qvel.copy()
                    if plant_fn is None:
                        data.ctrl[:] = cmd + damping * data.qvel[6:]
                    else:
                        data.ctrl[:] = np.asarray(plant_fn(cmd, data.qvel))
                    mujoco.mj_step(m, data)
                    niter.append(int(data.solver_niter[0]))
                h = float(data.qpos[2])
                h0 = h if h0 is None else h0
                fell = fell or h < h0 - 0.1
                simulated = (k + 1) * cfg.control_dt
                if fell and stop_at_fall:
                    break
            wall += time.perf_counter() - t0
            simulated_total += simulated
            ni = np.asarray(niter)
            results.append(dict(fell=bool(fell), simulated_s=simulated, final_base_height=float(data.qpos[2]),
                                solver_iterations=dict(mean=float(ni.mean()), p50=float(np.median(ni)),
                                                       p99=float(np.percentile(ni, 99)), max=int(ni.max()),
                                                       limit=int(m.opt.iterations))))
    periods = round(simulated_total / cfg.control_dt)
    out = dict(n_rollouts=n_rollouts, duration_s=d["duration"], wall_s=wall, compile_s=compile_s,
               stop_at_fall=stop_at_fall, simulated_robot_seconds=simulated_total,
               robot_seconds_per_wall_second=simulated_total / wall,
               control_period_wall_ms=1e3 * wall / max(periods, 1), device=cpu.device_kind,
               platform="cpu", jax=jax.__version__, mujoco=mujoco.__version__, actuation=d["actuation"],
               rollouts=results)
    log(f"MuJoCo C Python loop: {n_rollouts} rollouts, {simulated_total:.2f} simulated s in {wall:.1f} s -> "
        f"{out['robot_seconds_per_wall_second']:.3f} robot-s/wall-s ({out['control_period_wall_ms']:.2f} ms per "
        f"control period of {1e3 * cfg.control_dt:.0f} ms)")
    its = [r["solver_iterations"] for r in results]
    log("constraint-solver iterations per plant step: mean " + ", ".join(f"{i['mean']:.2f}" for i in its)
        + "; p99 " + ", ".join(f"{i['p99']:.0f}" for i in its) + "; max " + ", ".join(str(i["max"]) for i in its)
        + f" (limit {its[0]['limit'] if its else '-'})")
    return out


def _copy_model(m):
    import copy

    return copy.copy(m)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--design", default="default")
    ap.add_argument("--size", type=int, default=None)
    ap.add_argument("--rollouts", type=int, default=2)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--robot", default=None)
    ap.add_argument("--out", default="results/sweep_baseline.json")
    args = ap.parse_args(argv)
    from experiments.sweep import expand_design, load_design, normalize_design

    d = normalize_design(load_design(args.design), size=args.size, duration=args.duration, robot=args.robot)
    import jax

    from wbc_jax._jsonfile import write_report

    if d["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    res = run_baseline(d, expand_design(d), args.rollouts)
    out = write_report(args.out, res, indent=1)
    print(f"wrote {out}")
    return res


if __name__ == "__main__":
    main()
