"""Throughput of the closed loop: simulated seconds per wall-clock second, batch 1 and batched.

    python -m experiments.closed_loop_benchmark [--experiment double_support|four_contacts]
        [--batches 1,4096] [--duration 2.0] [--chunk 0] [--float32] [--controller analytic|qp]
        [--qp-iters K] [--qr-unroll U] [--plant-impl jax|warp] [--out results/closed_loop_benchmark.json]

Each robot of a batch runs the whole closed loop (MJX plant at 1 kHz, controller at 100 Hz)
with its own gains: the CoM stiffness and momentum damping spread linearly between those of
``default_params`` with ``com_omega`` 6 and 10 rad/s
(double support) or the regulated arm force f_d over [1, 3] N (four contacts). Compilation is
timed apart from the run. ``--chunk N`` runs a batch as sequential vmapped chunks of N robots
(``jax.lax.map`` with ``batch_size``), which bounds memory. Prints a table and writes JSON:
per batch ``compile_s``, ``run_s``, ``sim_seconds_per_wall_second`` (batch x duration / run_s),
``robot_steps_per_second`` (plant steps of all robots per second), ``fell_fraction``,
``tsid_ok_fraction`` and, with ``--controller qp`` (warm-started, ``--qp-iters`` iterations per
control step), ``qp_solved_fraction`` (control steps whose QP reported solved); the JSON is
rewritten after every batch. ``--qr-unroll U`` sets the controller's
:data:`wbc_jax.control.tsid.HOUSEHOLDER_UNROLL` (0: fully unrolled; GPU only, the CPU does not
take the QR path). ``--plant-impl warp`` steps the plant with MuJoCo Warp through MJX
(:data:`wbc_jax.sim.PLANT_IMPLS`; float32 only, needs ``warp-lang``); every row
then records ``plant_overflow_fraction``, the robots whose contacts ran out of slots (0 expected).

``--stages`` splits, at the largest batch, the closed loop's wall time per control period (its
run time over the scan's iterations: the control periods and the first, which evaluates the
initial state) into its stages, each timed apart as a compiled ``lax.scan``
of ``STAGE_REPEATS`` control periods over the same batch (``vmap``), from the state the run
ended in (positions; at rest): ``plant`` (the period's ``substeps`` MJX steps with the
actuation layer's plant side), ``sensors`` (encoders, base state, F/T readings, skin flags),
``estimation`` (the F/T joint-torque estimate: only with motor actuation, which this
benchmark does not run, so 0), ``controller`` (the whole-body controller's step, the QP
inside), ``actuation`` (the actuation layer's command), ``bookkeeping`` (the period's log:
contact wrenches, sole poses, overflow flag). The table gives each stage's microseconds per
period and per robot-second, its share, and how far the stages' sum is from the measured
total (``unaccounted``: the loop's own carry and selections, and what running the stages
together saves or costs).
"""

from __future__ import annotations

import argparse
import platform

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax._jsonfile import write_report


def _setup(args):
    from wbc_jax.sim import make_plant

    e, params_for = _experiment(args)
    if args.plant_impl != "jax":
        e["plant"] = make_plant(e["plant"].mj_model, args.plant_impl)
    return e, params_for


def _experiment(args):
    from wbc_jax.sim import LoopConfig, make_plant
    from wbc_jax.control.controller import default_params
    from wbc_jax.control import sole_polygons

    dtype = jnp.float32 if args.float32 else jnp.float64
    if args.experiment == "four_contacts":
        from experiments.four_contacts import setup

        e = setup(args.robot, duration=args.duration, dtype=dtype, controller=args.controller)
        e["robot"] = e["robot"].astype(dtype)
        base = e["params"]

        def params_for(s):  # s in [0, 1]
            return base.__class__(**{**base.__dict__, "arm_force": jnp.asarray(1.0 + 2.0 * s, dtype)})

        return e, params_for
    import wbc_jax

    robot = wbc_jax.load_robot(args.robot, scene="flat").astype(dtype)
    plant = make_plant(robot.mj_model)
    _, centres = sole_polygons(robot)
    qpos0 = robot.mj_model.key_qpos[0]
    cfg = LoopConfig(duration=args.duration, controller=args.controller)

    def params_for(s):
        return default_params(robot, qpos0[7:], dtype=dtype, com_omega=6.0 + 4.0 * s)

    e = dict(robot=robot, plant=plant, cfg=cfg, qpos0=qpos0, centres=centres, arm_points=None)
    return e, params_for


STAGE_REPEATS = 10  # control periods per timed scan of a stage


def _scan_time(fn, carry, repeats=STAGE_REPEATS):
    """Seconds per iteration of ``carry = fn(carry)`` run ``repeats`` times in one compiled scan
    (compiled and run once first)."""
    import time

    def many(c):
        return jax.lax.scan(lambda c, _: (fn(c), None), c, None, length=repeats)[0]

    compiled = jax.jit(many).lower(carry).compile()
    jax.block_until_ready(compiled(carry))
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(carry))
    return (time.perf_counter() - t0) / repeats


def stage_split(e, plant, params, keys, cfg, qpos_end, total_period_s):
    """The per-stage times of one control period of the batch (module doc, ``--stages``)."""
    from mujoco import mjx

    from wbc_jax.actuation import IdealActuation, ideal_actuation
    from wbc_jax.actuation.layer import ActuationInputs
    from wbc_jax.control import fsm as FSM
    from wbc_jax.control.controller import Controller, Observation
    from wbc_jax.sim import contact_wrenches, plant_data, plant_overflow, sense
    from wbc_jax.sim.loop import _controller_config

    robot, m = e["robot"], plant.mjx_model
    fdt = m.body_mass.dtype
    dtype = params.q_des.dtype
    act = IdealActuation(ideal_actuation)
    controller = Controller(robot, jnp.asarray(e["centres"], dtype),
                            jnp.asarray(e["arm_points"] if e["arm_points"] is not None else np.zeros((2, 3)), dtype),
                            _controller_config(cfg))
    groups = [(g,) for g in plant.foot_geoms] + (list(plant.arm_geoms) if cfg.arms else [])
    d_base = jax.tree_util.tree_map(lambda x: x.astype(fdt) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                                    plant_data(plant))

    def start(qpos, p, k):  # one robot at rest at qpos: plant data, sensor readings, controller state
        d = mjx.forward(m, d_base.replace(qpos=jnp.asarray(qpos, fdt)))
        state, ft, skin = sense(robot, plant, d, k, p.ft_noise)
        obs = Observation(state, jnp.zeros((), dtype), skin, ft)
        return d, obs, controller.init(p, obs)

    d, obs, cstate = jax.jit(jax.vmap(start))(jnp.asarray(qpos_end), params, keys)
    tau = jnp.zeros((keys.shape[0], robot.n_joints), dtype)  # the actuation stage's input (its cost does not
    # depend on the values)
    ctl_carry = jax.vmap(lambda s: act.init(robot, s))(obs.state)

    def plant_stage(c):
        dd, command = c

        def one(dd, command):
            return jax.lax.fori_loop(0, cfg.substeps, lambda _, x: mjx.step(m, x.replace(
                ctrl=act.plant(m, command, x.qvel))), dd)

        return jax.vmap(one)(dd, command), command

    def sensors_stage(c):
        dd, kk, acc = c
        st, ft, skin = jax.vmap(lambda x, k, p: sense(robot, plant, x, k, p.ft_noise))(dd, kk, params)
        kk = jax.vmap(lambda k: jax.random.split(k)[0])(kk)
        return dd, kk, acc + jnp.sum(ft) + jnp.sum(st.joint_positions)

    def controller_stage(c):
        cs, acc = c
        tau_, cs, _ = jax.vmap(controller.step)(params, cs, obs)
        return cs, acc + jnp.sum(tau_)

    def actuation_stage(c):
        carry, acc = c

        def one(carry, t, o, cs):
            a = FSM.active_tasks(cs.fsm)
            inp = ActuationInputs(state=o.state, ft=o.ft, arm_active=jnp.stack([a.left_arm, a.right_arm]))
            command, carry, _ = act.command(robot, carry, t, inp, 1, cfg)
            return carry, jnp.sum(command)

        carry, out = jax.vmap(one)(carry, tau, obs, cstate)
        return carry, acc + jnp.sum(out)

    def bookkeeping_stage(c):
        dd, acc = c

        def one(x):
            wc = contact_wrenches(plant, x, groups)
            return (jnp.sum(wc) + jnp.sum(x.site_xpos[plant.sole_sites]) + jnp.sum(x.site_xmat[plant.sole_sites])
                    + plant_overflow(plant, x).astype(wc.dtype))

        return dd, acc + jnp.sum(jax.vmap(one)(dd))

    zero = jnp.zeros((), dtype)
    command = jax.vmap(lambda cs, t, o, c0: act.command(robot, c0, t, ActuationInputs(
        state=o.state, ft=o.ft, arm_active=jnp.zeros(2, bool)), 1, cfg)[0])(cstate, tau, obs, ctl_carry)
    t = dict(plant=_scan_time(plant_stage, (d, command)),
             sensors=_scan_time(sensors_stage, (d, keys, zero)),
             estimation=0.0,
             controller=_scan_time(controller_stage, (cstate, zero)),
             actuation=_scan_time(actuation_stage, (ctl_carry, zero)),
             bookkeeping=_scan_time(bookkeeping_stage, (d, zero)))
    total_parts = sum(t.values())
    batch = int(np.shape(keys)[0])
    per_robot_second = 1.0 / (cfg.control_dt * batch)  # periods per robot-second of the batch
    rows = {k: dict(us_per_period=1e6 * v, us_per_robot_second=1e6 * v * per_robot_second,
                    share_of_total=v / total_period_s) for k, v in t.items()}
    return dict(batch=batch, repeats=STAGE_REPEATS, stages=rows, sum_us_per_period=1e6 * total_parts,
                total_us_per_period=1e6 * total_period_s,
                unaccounted_fraction=(total_period_s - total_parts) / total_period_s,
                note="estimation: ideal actuation (no F/T torque estimate in this benchmark's loop)")


def print_stages(sp):
    print(f"stages at batch {sp['batch']} (us per control period, us per robot-second, share of the loop's total):")
    for k, r in sp["stages"].items():
        print(f"  {k:<12} {r['us_per_period']:12.1f} {r['us_per_robot_second']:12.3f} {100 * r['share_of_total']:7.1f} %")
    print(f"  {'sum':<12} {sp['sum_us_per_period']:12.1f}   total {sp['total_us_per_period']:.1f}: unaccounted "
          f"{100 * sp['unaccounted_fraction']:.1f} %")


def run(args):
    """The benchmark of the module doc, with ``HOUSEHOLDER_UNROLL`` set to ``args.qr_unroll``
    for its duration (restored afterwards, also on an error)."""
    from wbc_jax.control import tsid as TSID

    before = TSID.HOUSEHOLDER_UNROLL
    TSID.HOUSEHOLDER_UNROLL = getattr(args, "qr_unroll", 1)
    try:
        return _run(args, TSID.HOUSEHOLDER_UNROLL)
    finally:
        TSID.HOUSEHOLDER_UNROLL = before


def _run(args, qr_unroll):
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    from wbc_jax.sim import compile_and_run, plant_for_worlds, rollout
    from experiments.double_support import with_qp_iters
    from wbc_jax.control import qp as QP

    e, params_for = _setup(args)
    e = with_qp_iters(e, args.qp_iters)
    cfg = e["cfg"]
    rows = []
    for batch in args.batches:
        s = np.linspace(0.0, 1.0, batch)
        params = [params_for(float(x)) for x in s[: min(batch, 2)]]
        # build the batched pytree without a Python loop over 4096 robots: interpolate leaves
        p0, p1 = params[0], params[-1]
        w = jnp.asarray(s, p0.q_des.dtype)
        batched = jax.tree_util.tree_map(
            lambda a, b: a[None] + (b - a)[None] * w.reshape((-1,) + (1,) * jnp.ndim(a)), p0, p1)
        keys = jax.random.split(jax.random.PRNGKey(0), batch)

        plant = plant_for_worlds(e["plant"], min(args.chunk or batch, batch))

        def _metrics(logs):
            h = logs["base_height"]
            out = dict(fell=jnp.min(h) < h[0] - 0.1, tsid_ok=jnp.mean(logs["tsid_ok"]), final_com=logs["com"][-1],
                       overflow=jnp.any(logs["plant_overflow"]))
            if cfg.controller == "qp":
                out["qp_solved"] = jnp.mean(logs["qp_status"] == QP.SOLVED)
            return out

        def one(p, k):
            logs = rollout(e["robot"], plant, p, cfg, e["qpos0"], k, sole_centres=e["centres"],
                           arm_points=e["arm_points"])
            out = _metrics(logs)
            if args.stages:  # the final plant positions, where the stages are timed from
                out["qpos_end"] = logs["qpos"][-1]
            return out

        if args.chunk and args.chunk < batch:
            fn = lambda P, K: jax.lax.map(lambda a: one(*a), (P, K), batch_size=args.chunk)  # noqa: E731
        else:
            fn = jax.vmap(one)
        out, t_compile, t_run = compile_and_run(fn, batched, keys)
        row = dict(batch=batch, duration_s=cfg.duration, compile_s=t_compile, run_s=t_run,
                   sim_seconds_per_wall_second=batch * cfg.duration / t_run,
                   robot_steps_per_second=batch * cfg.n_control * cfg.substeps / t_run,
                   fell_fraction=float(np.mean(np.asarray(out["fell"]))),
                   tsid_ok_fraction=float(np.mean(np.asarray(out["tsid_ok"]))), chunk=args.chunk or None,
                   plant_overflow_fraction=float(np.mean(np.asarray(out["overflow"]))))
        if "qp_solved" in out:
            row["qp_solved_fraction"] = float(np.mean(np.asarray(out["qp_solved"])))
        if args.stages and batch == max(args.batches):
            row["stages"] = stage_split(e, plant, batched, keys, cfg, np.asarray(out["qpos_end"]),
                                        t_run / (cfg.n_control + 1))  # (the scan's first iteration evaluates
            print_stages(row["stages"])  # the initial state with a plant and a controller period of its own)
        rows.append(row)
        print(f"batch {batch:6d}  compile {t_compile:7.1f} s  run {t_run:8.2f} s  "
              f"{row['sim_seconds_per_wall_second']:9.2f} sim-s/wall-s  fell {row['fell_fraction']:.3f}", flush=True)
        # rewritten after every batch, so a run stopped by a time limit keeps what it measured
        result = dict(experiment=args.experiment, precision="float32" if args.float32 else "float64",
                      controller=cfg.controller, plant_impl=args.plant_impl, qp_iters=cfg.qp_iters if cfg.controller == "qp" else None,
                      qr_unroll=qr_unroll,
                      control_rate_hz=1.0 / cfg.control_dt, sim_rate_hz=1.0 / cfg.sim_dt, rows=rows,
                      device=jax.devices()[0].device_kind, platform=jax.devices()[0].platform,
                      n_devices=len(jax.devices()), jax=jax.__version__, host=platform.node())
        out = write_report(args.out, result)
    print(f"wrote {out}")
    return result


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--experiment", choices=("double_support", "four_contacts"), default="double_support")
    ap.add_argument("--robot", default="iCubGazeboV2_5", help="icub-models name or generated MJCF path")
    ap.add_argument("--batches", type=lambda s: [int(x) for x in s.split(",")], default=[1, 4096])
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds per rollout")
    ap.add_argument("--chunk", type=int, default=0, help="robots per sequential vmapped chunk (0: whole batch)")
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--controller", choices=("analytic", "qp"), default="analytic")
    ap.add_argument("--qp-iters", type=int, default=None,
                    help="interior-point iterations per control step of the QP controller (default: the loop's)")
    ap.add_argument("--qr-unroll", type=int, default=1,
                    help="unroll of the controller's Householder QR loops (1: loops, 0: fully unrolled)")
    ap.add_argument("--plant-impl", choices=("jax", "warp"), default="jax",
                    help="MJX implementation of the plant (warp: MuJoCo Warp, float32, needs warp-lang)")
    ap.add_argument("--stages", action="store_true",
                    help="split the largest batch's time per control period into the loop's stages")
    ap.add_argument("--out", default="results/closed_loop_benchmark.json")
    args = ap.parse_args(argv)
    if args.plant_impl == "warp":
        from wbc_jax.sim import warp_unavailable

        if not args.float32:
            ap.error("--plant-impl warp runs in float32 (MuJoCo Warp has no float64): add --float32")
        if warp_unavailable():
            ap.error(f"--plant-impl warp: {warp_unavailable()}")
    if args.qr_unroll < 0:
        ap.error(f"--qr-unroll takes a count >= 0 (0: fully unrolled), got {args.qr_unroll}")
    if args.qp_iters is not None and (args.controller != "qp" or args.qp_iters < 1):
        ap.error(f"--qp-iters takes a positive count, with --controller qp (got {args.qp_iters} "
                 f"with --controller {args.controller})")
    return run(args)


if __name__ == "__main__":
    main()
