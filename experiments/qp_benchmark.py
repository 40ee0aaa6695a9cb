"""Speed of the QP controller: per-step solve time at batch 1 and per-robot throughput.

    python -m experiments.qp_benchmark [--robot NAME_OR_MJCF] [--batch 1 16 256 4096] [--iters 30]
                                       [--float32] [--repeats 20] [--ablate-iters 1 10] [--ablate-bounds]
                                       [--warm-iters 4 8 12] [--out results/qp_benchmark.json]

Problems: the two-foot QP-TSID of :mod:`wbc_jax.control.qp_tsid` (``nx = nv + 12``
variables, ``nv - n + 12`` equalities, ``2 n + 34`` inequalities: 50, 18, 98 for the
iCub) at random states near the robot's home posture (joint angles uniform within +-0.2 rad
of it, base velocities and joint velocities N(0, 0.3^2)), feet frames ``--feet`` (default
``l_sole_contact r_sole_contact``), mu = 0.5.

Two timings per batch size ``B`` (``jax.jit`` of ``jax.vmap``, compiled first, the median
of ``--repeats`` calls, ``block_until_ready``):

* ``solve``: :func:`wbc_jax.control.qp.solve_qp` on the ``B`` prebuilt problems, the fixed
  number of interior-point iterations ``--iters`` on the ``n``-dimensional null space of the
  equalities (the torque parametrization of :func:`wbc_jax.control.qp_tsid.build_qp_tsid`),
  the torque limits as bounds on it (``reduced_bounds``), as in the controller;
* ``step``: the whole controller step for ``B`` robots: the model quantities
  (:func:`wbc_jax.dynamics.controller_quantities`: M, h, contact Jacobians, CoM), building
  the QP and solving it (:func:`wbc_jax.control.qp_tsid.qp_tsid`).

``--ablate-iters K ...`` times the solve again at the largest batch with ``K`` iterations
instead of ``--iters`` (same problems): the difference splits the solve into its fixed part
(scaling, elimination of the equalities, start, status) and its cost per iteration.
``--ablate-bounds`` does it again with the torque limits as ``2 n`` dense rows of the
reduced problem (``reduced_bounds=False``, the solver before bounds were told apart).

``--warm-iters K ...`` (default: the closed loop's own count, ``ControllerConfig.qp_iters``)
times, at the largest batch, what the closed loop pays per control step
once running: the problems of the states one control period (10 ms) later (positions advanced
by the velocities), each warm-started from the ``--iters`` solution of its state, solved with
``K`` iterations; with the solved fraction for each ``K``. The whole warm-started controller
step (model quantities, building the QP, solving it) is timed too, with the fraction of robots
whose solution the controller uses (solved, or an accurate iterate at the iteration limit).

Printed as a table (microseconds per call and per robot); ``--out`` gets the JSON with the
device, jax version, dtype, sizes and every number, rewritten after every measurement (a run
stopped by a time limit keeps what it measured). Every speed figure has the solved fraction
of the same problems beside it.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from wbc_jax._jsonfile import write_report
from wbc_jax.control.controller import ControllerConfig

LOOP_QP_ITERS = ControllerConfig.qp_iters  # the closed loop's interior-point iterations per control step


def _median_time(fn, args, repeats):
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def tsid_problems(robot, feet, dtype, weights=None):
    """``(states, problem, build)`` of the benchmark's problems (module doc) for ``robot`` (of
    ``dtype``): ``states(B, seed)`` a batch of random states, ``problem(state)`` the arguments
    ``(M, h, contacts, refs, limits, weights)`` of :func:`wbc_jax.control.qp_tsid.build_qp_tsid`,
    ``build(state)`` the :class:`~wbc_jax.control.qp_tsid.QPTSIDProblem`. ``feet``: the two
    foot contacts (``None``: the description's). ``weights``: a dict of
    :class:`~wbc_jax.control.qp_tsid.QPTSIDWeights` fields that differ from the defaults."""
    import jax.numpy as jnp

    import wbc_jax
    from wbc_jax._precision import full_float32_matmuls
    from wbc_jax.control import qp_tsid as QT
    from wbc_jax.dynamics import controller_quantities, total_mass

    n = robot.n_joints
    m = robot.mj_model
    q_home = np.asarray(m.key_qpos[0][7:] if m.nkey else np.zeros(n))
    tau_max = jnp.asarray(QT.torque_limits(robot), dtype)
    mass = float(total_mass(robot))
    f_grav = jnp.asarray([0, 0, -9.81 * mass, 0, 0, 0], dtype)
    from wbc_jax.contacts import sole_surface
    from wbc_jax.control.controller import contact_frames

    feet = contact_frames(robot, "foot") if feet is None else tuple(feet)
    # the sole rectangles about the contact sites (the description's foot boxes)
    rect = jnp.asarray([[float(v[:, 0].min()), float(v[:, 0].max()), float(v[:, 1].min()), float(v[:, 1].max())]
                        for v in (np.asarray(sole_surface(robot, f).vertices) for f in feet)], dtype)

    def states(B, seed=0):
        r = np.random.default_rng(seed)
        q = q_home + r.uniform(-0.2, 0.2, size=(B, n))
        base = np.tile(np.asarray(m.key_qpos[0][:7] if m.nkey else [0, 0, 0.6, 1, 0, 0, 0]), (B, 1))
        return wbc_jax.RobotState(base_position=jnp.asarray(base[:, :3], dtype),
                                  base_quaternion=jnp.asarray(base[:, 3:], dtype), joint_positions=jnp.asarray(q, dtype),
                                  base_velocity=jnp.asarray(0.3 * r.normal(size=(B, 6)), dtype),
                                  joint_velocities=jnp.asarray(0.3 * r.normal(size=(B, n)), dtype))

    @full_float32_matmuls  # as the closed loop computes them (no TensorFloat-32 on GPUs)
    def problem(state):
        qq = controller_quantities(robot, state, feet)
        hdot = jnp.zeros(6, dtype).at[2].set(9.81 * mass)
        contacts = QT.QPContacts(Jc=qq.J.reshape(-1, robot.nv), Jc_dot_nu=qq.Jdot_nu.reshape(-1),
                                 active=jnp.ones(2, bool), kinds=(QT.SURFACE, QT.SURFACE), points=qq.position,
                                 rotations=qq.rotation, rectangles=rect)
        refs = QT.QPReferences(com=qq.com, f_grav=f_grav, hdot_star=hdot,
                               qdd_star=-30.0 * (state.joint_positions - jnp.asarray(q_home, dtype)))
        limits = QT.QPLimits(tau_max=tau_max, mu=jnp.asarray(0.5, dtype), f_min=jnp.asarray(1.0, dtype),
                             cop_margin=jnp.asarray(0.005, dtype))
        w = QT.QPTSIDWeights.create(dtype, **weights) if weights else None
        return qq.M, qq.h, contacts, refs, limits, w

    def build(state):
        return QT.build_qp_tsid(*problem(state))

    return states, problem, build


def one_robot_step(robot, states, problem, build, step, repeats, iters):
    """One robot's controller step on this device, unbatched, against the same step with the QP
    solved by ProxQP (``proxsuite``'s dense solver, C++, warm-started as the closed loop is):
    the F/T joint-torque estimation (:func:`wbc_jax.estimation.estimate_joint_torques`, both
    feet's wrenches unknown), then the step at a state one control period after the one the
    warm start comes from. ``wbc_jax``: the jitted model quantities, QP build and solve
    (:data:`LOOP_QP_ITERS` iterations, warm). ``proxqp``: the jitted model quantities and QP
    build, the problem copied to NumPy, ProxQP's solve warm-started from the previous
    solution (``eps_abs`` 1e-8), the torques from its solution. Medians of ``repeats`` calls,
    each with its solved flag and the two torques' largest difference."""
    import jax.numpy as jnp
    import proxsuite

    from wbc_jax.control import qp as QP
    from wbc_jax.control.controller import contact_frames
    from wbc_jax.estimation import Contact, estimate_joint_torques, predict_ft

    s0 = jax.tree_util.tree_map(lambda x: x[0], states(1, seed=7))
    dt = 0.01
    s1 = s0.replace(joint_positions=s0.joint_positions + dt * s0.joint_velocities,
                    base_position=s0.base_position + dt * s0.base_velocity[:3])
    # the F/T estimation: the readings the model predicts at s1 with both feet in contact
    feet = contact_frames(robot, "foot")
    contacts = tuple(Contact(f, (0.0, 0.0, 0.0)) for f in feet)
    dtype = s1.joint_positions.dtype
    acc = jnp.zeros(robot.nv, dtype)
    from wbc_jax.dynamics import total_mass

    half = 0.5 * 9.81 * float(total_mass(robot))  # each foot carrying half the weight
    w_feet = jnp.asarray([[0.0, 0.0, half, 0.0, 0.0, 0.0]] * 2, dtype)
    ft = jax.jit(lambda s: predict_ft(robot, s, acc, contacts, w_feet))(s1)
    estimate = jax.jit(lambda s, f: estimate_joint_torques(robot, s, acc, f, contacts))
    t_est = _median_time(estimate, (s1, ft), repeats)

    # wbc_jax: warm-started from the previous period's solution, the loop's iterations
    warm = jax.jit(lambda s: step_warm_start(problem, s, iters))(s0)
    ours = jax.jit(lambda s, w: step(s, w, LOOP_QP_ITERS))
    t_ours = _median_time(ours, (s1, warm), repeats)
    tau_ours, status_ours, _ = ours(s1, warm)

    # ProxQP on the same problems
    build_j = jax.jit(build)

    def as_numpy(p):
        p = jax.device_get(p)
        H, g, A, b, C, d = (np.asarray(x, np.float64) for x in (p.H, p.g, p.A, p.b, p.C, p.d))
        return H, g, A, b, C, d, np.asarray(p.T, np.float64), np.asarray(p.t0, np.float64)

    t_build = _median_time(build_j, (s1,), repeats)  # model quantities and the QP, both paths' common part
    arrs0 = as_numpy(build_j(s0))
    H, A, C = arrs0[0], arrs0[2], arrs0[4]
    nx, ne, ni = H.shape[0], A.shape[0], C.shape[0]
    lower = np.full(ni, -1e30)

    def solve_prox(arrs, guess=None):
        H, g, A, b, C, d, T, t0 = arrs
        qp = proxsuite.proxqp.dense.QP(nx, ne, ni)
        qp.settings.eps_abs = 1e-8
        qp.settings.eps_rel = 0.0
        if guess is not None:
            qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
        qp.init(H, g, A, b, C, lower, d)
        qp.solve(*guess) if guess is not None else qp.solve()
        r = qp.results
        return T @ r.x + t0, r.info.status == proxsuite.proxqp.PROXQP_SOLVED, (r.x.copy(), r.y.copy(), r.z.copy())

    _, ok0, guess = solve_prox(arrs0)

    def prox_step(s):
        return solve_prox(as_numpy(build_j(s)), guess)

    prox_step(s1)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        tau_prox, ok_prox, _ = prox_step(s1)
        ts.append(time.perf_counter() - t0)
    t_prox = float(np.median(ts))
    diff = float(np.max(np.abs(np.asarray(tau_ours) - tau_prox)))
    out = dict(estimation_us=1e6 * t_est, model_and_qp_build_us=1e6 * t_build,
               wbc_jax=dict(step_us=1e6 * t_ours, qp_iters=LOOP_QP_ITERS, warm_started=True,
                            solved=bool(int(status_ours) == QP.SOLVED)),
               proxqp=dict(step_us=1e6 * t_prox, eps_abs=1e-8, warm_started=True, solved=bool(ok_prox),
                           version=getattr(proxsuite, "__version__", None)),
               estimation_plus_step_us=dict(wbc_jax=1e6 * (t_est + t_ours), proxqp=1e6 * (t_est + t_prox)),
               tau_max_abs_difference_Nm=diff)
    print(f"one robot, one control step: F/T estimation {out['estimation_us']:.0f} us; QP-TSID step, warm-started: "
          f"wbc_jax ({LOOP_QP_ITERS} iterations) {out['wbc_jax']['step_us']:.0f} us "
          f"({'solved' if out['wbc_jax']['solved'] else 'not solved'}), ProxQP {out['proxqp']['step_us']:.0f} us "
          f"({'solved' if ok_prox else 'not solved'}); estimation + step: {out['estimation_plus_step_us']['wbc_jax']:.0f} "
          f"and {out['estimation_plus_step_us']['proxqp']:.0f} us (of which the jitted model quantities and QP "
          f"build {out['model_and_qp_build_us']:.0f} us); torques differ by {diff:.2e} N m at most")
    return out


def step_warm_start(problem, state, iters):
    """The QP's warm start of ``state``'s solution (``iters`` iterations, cold)."""
    from wbc_jax.control import qp_tsid as QT

    return QT.qp_tsid(*problem(state), iters=iters).qp.warm


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="iCubGazeboV2_5", help="icub-models name, URDF or generated MJCF path")
    ap.add_argument("--feet", nargs=2, default=None,
                    help="the two foot contacts (default: the robot description's foot contacts)")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 4, 16, 64, 256, 1024, 4096])
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--ablate-iters", type=int, nargs="*", default=[],
                    help="iteration counts to time the solve with at the largest batch")
    ap.add_argument("--ablate-bounds", action="store_true",
                    help="repeat the iteration ablation with the torque limits as dense rows")
    ap.add_argument("--warm-iters", type=int, nargs="*", default=None,
                    help="iteration counts for warm-started solves one control period later, at the largest batch "
                         f"(default: the closed loop's, {LOOP_QP_ITERS}; none: give the option without values)")
    ap.add_argument("--proxqp", action="store_true",
                    help="also time one robot's controller step with the QP solved by ProxQP (proxsuite, C++), "
                         "beside the same step with wbc_jax's solver and the F/T torque estimation (batch 1)")
    ap.add_argument("--out", default="results/qp_benchmark.json")
    args = ap.parse_args(argv)
    if args.warm_iters is None:
        args.warm_iters = [LOOP_QP_ITERS]
    for name in ("ablate_iters", "warm_iters"):
        bad = [k for k in getattr(args, name) if k < 1]
        if bad or args.iters < 1:
            ap.error(f"--{name.replace('_', '-')} and --iters take iteration counts >= 1, got {bad or args.iters}")
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import wbc_jax
    from wbc_jax.control import qp as QP
    from wbc_jax.control import qp_tsid as QT

    dtype = jnp.float32 if args.float32 else jnp.float64
    robot = wbc_jax.load_robot(args.robot).astype(dtype)
    n, nv = robot.n_joints, robot.nv
    sizes = QT.qp_sizes(nv, n, (QT.SURFACE, QT.SURFACE))
    states, problem, build = tsid_problems(robot, args.feet, dtype)

    def step(state, warm=None, iters=args.iters):
        r = QT.qp_tsid(*problem(state), warm=warm, iters=iters)
        return r.tau, r.qp.status, r.used

    def solve_with(p, iters, warm=None, bounds=True):  # as in the controller: the torque-parametrized
        return QP.solve_qp(p.H, p.g, p.A, p.b, p.C, p.d, warm, iters=iters,  # null space, limits as bounds
                           nullspace=(p.x0, p.Z), reduced_bounds=bounds)

    def solve(p):
        r = solve_with(p, args.iters)
        return r.x, r.status

    build_b, solve_b, step_b = jax.jit(jax.vmap(build)), jax.jit(jax.vmap(solve)), jax.jit(jax.vmap(step))
    solve_1, step_1 = jax.jit(solve), jax.jit(step)
    rows, ablation, warm_rows, single, one_robot = [], [], [], None, None

    def report():
        out = dict(robot=robot.name, dtype=str(jnp.dtype(dtype)), iters=args.iters, qp_sizes=sizes, batch_1=single,
                   rows=rows, iteration_ablation=ablation, warm_started=warm_rows, one_robot_step=one_robot,
                   device=jax.devices()[0].device_kind, platform=jax.devices()[0].platform, jax=jax.__version__)
        write_report(args.out, out)
        return out

    print(f"robot {robot.name}: nv = {nv}, n = {n}; QP n = {sizes['n']}, p = {sizes['p']}, m = {sizes['m']}; "
          f"{args.iters} iterations; {jnp.dtype(dtype)}; device {jax.devices()[0].device_kind}; jax {jax.__version__}")
    # batch 1 without vmap (what one robot's control loop pays)
    s1 = jax.tree_util.tree_map(lambda x: x[0], states(1))
    p1 = jax.jit(build)(s1)
    t_solve1 = _median_time(solve_1, (p1,), args.repeats * 5)
    t_step1 = _median_time(step_1, (s1,), args.repeats * 5)
    status1 = int(solve_1(p1)[1])
    single = dict(solve_us=1e6 * t_solve1, step_us=1e6 * t_step1, status=status1,
                  solved_fraction=float(status1 == QP.SOLVED))
    print(f"batch 1 (no vmap): solve {single['solve_us']:.1f} us, whole step {single['step_us']:.1f} us, "
          f"{QP.STATUS_NAMES[status1]}")
    report()
    if args.proxqp:
        one_robot = one_robot_step(robot, states, problem, build, step, args.repeats * 5, args.iters)
        report()
    print(f"{'batch':>6} {'solve us/call':>14} {'solve us/robot':>15} {'step us/call':>13} {'step us/robot':>14} "
          f"{'solved':>7}")
    for B in args.batch:
        st = states(B, seed=B)
        p = build_b(st)
        t_solve = _median_time(solve_b, (p,), args.repeats)
        t_step = _median_time(step_b, (st,), args.repeats)
        status = np.asarray(solve_b(p)[1])
        solved = float(np.mean(status == QP.SOLVED))
        counts = {name: int(np.sum(status == code)) for code, name in QP.STATUS_NAMES.items()}
        row = dict(batch=B, solve_us_per_call=1e6 * t_solve, solve_us_per_robot=1e6 * t_solve / B,
                   step_us_per_call=1e6 * t_step, step_us_per_robot=1e6 * t_step / B, solved_fraction=solved,
                   status_counts=counts)
        rows.append(row)
        report()
        print(f"{B:>6} {row['solve_us_per_call']:>14.1f} {row['solve_us_per_robot']:>15.3f} "
              f"{row['step_us_per_call']:>13.1f} {row['step_us_per_robot']:>14.3f} {solved:>7.3f}  "
              + " ".join(f"{k} {v}" for k, v in counts.items() if v))
    B = max(args.batch)
    st_big = states(B, seed=B) if args.ablate_iters or args.warm_iters else None
    p = build_b(st_big) if st_big is not None else None
    if args.ablate_iters:
        for bounds in (True, False) if args.ablate_bounds else (True,):
            part = []
            for k in sorted(set(args.ablate_iters) | {args.iters}):
                solve_k = jax.jit(jax.vmap(lambda q, k=k, b=bounds: solve_with(q, k, bounds=b).status))
                part.append(dict(batch=B, iters=k, reduced_bounds=bounds,
                                 solve_us_per_call=1e6 * _median_time(solve_k, (p,), args.repeats),
                                 solved_fraction=float(np.mean(np.asarray(solve_k(p)) == QP.SOLVED))))
                ablation.append(part[-1])
                report()
            if len(part) > 1:
                (k0, t0), (k1, t1) = [(a["iters"], a["solve_us_per_call"]) for a in (part[0], part[-1])]
                per_iter = (t1 - t0) / (k1 - k0)
                print(f"batch {B}, torque limits {'as bounds' if bounds else 'as dense rows'}: "
                      + ", ".join(f"{a['iters']} iterations {a['solve_us_per_call']:.1f} us "
                                  f"(solved {a['solved_fraction']:.3f})" for a in part)
                      + f"; per iteration {per_iter:.1f} us per call ({per_iter / B:.4f} us per robot), "
                      f"fixed part {t0 - k0 * per_iter:.1f} us per call")
    if args.warm_iters:
        dt = 0.01  # one control period later
        p_next = build_b(st_big.replace(joint_positions=st_big.joint_positions + dt * st_big.joint_velocities,
                                        base_position=st_big.base_position + dt * st_big.base_velocity[:, :3]))
        st_next = st_big.replace(joint_positions=st_big.joint_positions + dt * st_big.joint_velocities,
                                 base_position=st_big.base_position + dt * st_big.base_velocity[:, :3])
        p_next = build_b(st_next)
        warm = jax.jit(jax.vmap(lambda q: solve_with(q, args.iters).warm))(p)
        for k in args.warm_iters:
            solve_w = jax.jit(jax.vmap(lambda q, w, k=k: solve_with(q, k, w).status))
            t = _median_time(solve_w, (p_next, warm), args.repeats)
            status = np.asarray(solve_w(p_next, warm))
            # the whole warm-started controller step: model quantities, building the QP, solving it
            step_w = jax.jit(jax.vmap(lambda s, w, k=k: step(s, w, k)))
            t_step = _median_time(step_w, (st_next, warm), args.repeats)
            used = np.asarray(step_w(st_next, warm)[2])
            warm_rows.append(dict(batch=B, iters=k, solve_us_per_call=1e6 * t, solve_us_per_robot=1e6 * t / B,
                                  solved_fraction=float(np.mean(status == QP.SOLVED)),
                                  step_us_per_call=1e6 * t_step, step_us_per_robot=1e6 * t_step / B,
                                  used_fraction=float(np.mean(used))))
            report()
            print(f"batch {B}, warm-started one control period later, {k} iterations: {1e6 * t:.1f} us per call, "
                  f"{1e6 * t / B:.3f} us per robot, solved {int(np.sum(status == QP.SOLVED))}/{B}; whole step "
                  f"{1e6 * t_step / B:.3f} us per robot, solution used {int(np.sum(used))}/{B}")
    out = report()
    print(f"wrote {args.out}")
    return out


if __name__ == "__main__":
    main()
