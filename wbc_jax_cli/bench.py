"""``wbc-jax bench dynamics|closed-loop|identification|loop-components|qp|qp-float32-accuracy|
sweep-baseline|report``: the benchmarks, each forwarded to its module's ``main`` and writing its
JSON and ``run.json`` into ``--out``; ``report`` prints (and writes) the Markdown table of
``bench dynamics`` results."""

from __future__ import annotations

from wbc_jax_cli.common import (EXIT_INPUT, EXIT_OK, EXIT_USAGE, CliError, Parser, add_common, add_device, add_robot,
                                apply_device_and_precision, call_main, check_file, check_robot, check_with, counts,
                                epilog, finite, options, out_dir, out_file, positive, record_beside,
                                run_recorded)


def _bench_dynamics(args, argv):
    check_robot(args.robot)
    if any(b < 1 for b in args.batch):
        raise CliError("--batch sizes must be >= 1", EXIT_USAGE)
    apply_device_and_precision(args)
    out = out_dir(args.out)

    def job():
        from experiments import dynamics_benchmark

        fwd = ["--robot", args.robot, "--batch", *map(str, args.batch), "--dtype", args.precision,
               "--out", str(out / "dynamics_benchmark.json")]
        if args.repeats:
            fwd += ["--repeats", str(args.repeats)]
        for flag in ("no_peer", "no_split", "no_estimation", "no_single"):
            if getattr(args, flag):
                fwd.append("--" + flag.replace("_", "-"))
        return call_main(dynamics_benchmark.main, fwd), {"results": "dynamics_benchmark.json"}

    return run_recorded(out, argv, args, job)


def _bench_closed_loop(args, argv):
    check_robot(args.robot)
    positive(args, "duration")
    apply_device_and_precision(args)
    out = out_dir(args.out)

    def job():
        from experiments import closed_loop_benchmark

        fwd = ["--experiment", args.experiment.replace("-", "_"), "--robot", args.robot,
               "--batches", ",".join(map(str, args.batch)), "--duration", str(args.duration),
               "--chunk", str(args.chunk), "--out", str(out / "closed_loop_benchmark.json")]
        if args.precision == "float32":
            fwd.append("--float32")
        if args.stages:
            fwd.append("--stages")
        return call_main(closed_loop_benchmark.main, fwd), {"results": "closed_loop_benchmark.json"}

    return run_recorded(out, argv, args, job)


def _bench_identification(args, argv):
    check_robot(args.robot)
    positive(args, "samples", "trajectories")
    apply_device_and_precision(args)
    out = out_dir(args.out)

    def job():
        from identification import benchmark

        fwd = ["--robot", args.robot, "--samples", str(args.samples), "--trajectories", str(args.trajectories),
               "--held-out", str(args.held_out), "--contact-cases", str(args.contact_cases), "--seed", str(args.seed),
               "--simulator", args.simulator, "--out", str(out / "inertial_benchmark.json")]
        return call_main(benchmark.main, fwd), {"results": "inertial_benchmark.json"}

    return run_recorded(out, argv, args, job)


def _bench_loop_components(args, argv):
    check_robot(args.robot)
    from experiments import loop_components_benchmark

    cases = [c for c in (args.cases or "").split(",") if c]
    check_with(loop_components_benchmark.selected_cases, cases)
    apply_device_and_precision(args)
    out = out_dir(args.out)

    def job():
        fwd = ["--robot", args.robot, "--batches", ",".join(map(str, args.batch)),
               "--out", str(out / "loop_components.json")] + (["--cases", ",".join(cases)] if cases else [])
        if args.precision == "float32":
            fwd.append("--float32")
        return call_main(loop_components_benchmark.main, fwd), {"results": "loop_components.json"}

    return run_recorded(out, argv, args, job)


def _bench_qp(args, argv):
    check_robot(args.robot)
    counts(args, "batch", "ablate_iters", "warm_iters")
    positive(args, "iters", "repeats")
    if args.ablate_bounds and not args.ablate_iters:
        raise CliError("--ablate-bounds repeats the iteration ablation: it needs --ablate-iters", EXIT_USAGE)
    apply_device_and_precision(args)
    out = out_dir(args.out)

    def job():
        from experiments import qp_benchmark

        fwd = options(args, "robot", "batch", "iters", "repeats", "feet", "ablate_iters", "ablate_bounds", "warm_iters",
                      "proxqp")
        fwd += ["--out", str(out / "qp_benchmark.json")] + (["--float32"] if args.precision == "float32" else [])
        return call_main(qp_benchmark.main, fwd), {"results": "qp_benchmark.json"}

    return run_recorded(out, argv, args, job)


def _bench_qp_float32_accuracy(args, argv):
    check_robot(args.robot)
    positive(args, "batch", "iters", "chunk")
    positive(args, "seed", allow_zero=("seed",))
    from wbc_jax.control.qp_tsid import QPTSIDWeights

    for option, name in (("--force-reg", "force_reg"), ("--internal-force-reg", "internal_force_reg")):
        if getattr(args, name) is not None:
            try:
                QPTSIDWeights.check(name, getattr(args, name))
            except ValueError as e:
                raise CliError(f"{option}: {e}", EXIT_USAGE) from None
    apply_device_and_precision(args)
    out = out_dir(args.out)

    def job():
        from experiments import qp_float32_accuracy

        fwd = options(args, "robot", "batch", "iters", "chunk", "seed", "force_reg", "internal_force_reg", "feet")
        fwd += ["--out", str(out / "qp_float32_accuracy.json")]
        return call_main(qp_float32_accuracy.main, fwd), {"results": "qp_float32_accuracy.json"}

    return run_recorded(out, argv, args, job)


def _bench_sweep_baseline(args, argv):
    positive(args, "size", "rollouts", "duration")
    finite(args, "duration")
    if args.design != "default":
        check_file(args.design, "design file")
    if args.robot is not None:
        check_robot(args.robot)
    from experiments.sweep import check_knee_bend, load_design, normalize_design
    from wbc_jax.errors import WbcError

    try:  # the design checked before anything is written, as wbc-jax sweep does
        check_knee_bend(normalize_design(load_design(args.design), size=args.size, duration=args.duration,
                                         robot=args.robot))
    except WbcError as e:
        raise CliError(str(e), EXIT_INPUT) from None
    out = out_dir(args.out)

    def job():
        from experiments import sweep_baseline

        fwd = options(args, "design", "rollouts", "size", "duration", "robot")
        fwd += ["--out", str(out / "sweep_baseline.json")]
        return call_main(sweep_baseline.main, fwd), {"results": "sweep_baseline.json"}

    return run_recorded(out, argv, args, job)


def _bench_report(args, argv):
    import json

    from experiments import report

    tables = []
    for f in args.files:
        path = check_file(f, "benchmark JSON")
        try:
            tables.append(report.dynamics_table(json.loads(path.read_text())))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise CliError(f"{path}: not valid JSON ({e})", EXIT_INPUT) from None
        except (KeyError, TypeError, ValueError) as e:
            raise CliError(f"{path}: not a report of wbc-jax bench dynamics ({type(e).__name__}: {e})",
                           EXIT_INPUT) from None
    text = "\n\n".join(tables) + "\n"
    if args.out is None:
        print(text, end="")
        return EXIT_OK
    out = out_file(args.out)
    folder, rec = record_beside(out)

    def job():
        out.write_text(text)
        print(text, end="")
        print(f"wrote {out}")
        return EXIT_OK, {"written": out.name}

    return run_recorded(folder, argv, args, job, record_name=rec)


def _add_robot_and_feet(p):
    """``--robot`` and ``--feet`` of the QP benchmarks."""
    add_robot(p)
    p.add_argument("--feet", nargs=2, default=None, metavar="FRAME",
                   help="the two foot contacts (default: the robot description's foot contacts)")


def register(sub):
    """Add ``bench`` and its benchmarks to the subcommands ``sub`` of ``wbc-jax``."""
    pb = sub.add_parser("bench", help="benchmarks: dynamics, closed loop, identification, loop components, the QP "
                                      "controller, the MuJoCo C baseline of a sweep",
                        description="Benchmarks; each writes its JSON and run.json into --out (report prints "
                                    "the Markdown tables of bench dynamics results).")
    bs = pb.add_subparsers(dest="bench", metavar="BENCHMARK", parser_class=Parser)
    p = bs.add_parser("dynamics", help="jit(vmap(whole_body_bundle)) against mjx.forward",
                      description="Time the whole-body bundle (M, h, sole Jacobians, centroidal matrix) against "
                                  "mjx.forward at several batch sizes, compilation apart; batched estimation.",
                      epilog=epilog("wbc-jax bench dynamics --batch 1 64 --out results/bench_dynamics"))
    add_robot(p)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 64, 1024, 8192], help="batch sizes")
    p.add_argument("--repeats", type=int, default=None,
                   help="timed calls per measurement, the median kept (default 20 on a GPU, 5 on a CPU; the "
                        "single-call timings make 20 times as many)")
    p.add_argument("--no-peer", action="store_true", help="skip mjx.forward")
    p.add_argument("--no-split", action="store_true", help="skip the per-stage split")
    p.add_argument("--no-estimation", action="store_true", help="skip the estimation benchmark")
    p.add_argument("--no-single", action="store_true", help="skip the unbatched single-call timings")
    add_common(p, "results/bench_dynamics", batch=False, seed=False, default_precision="float32")
    p.set_defaults(func=_bench_dynamics)
    p = bs.add_parser("closed-loop", help="closed-loop throughput (simulated s per wall s)",
                      description="Closed-loop throughput at several batch sizes, every robot with its own gains.",
                      epilog=epilog("wbc-jax bench closed-loop --batch 1 8 --duration 0.5 --chunk 8 --out "
                                    "results/bench_closed_loop"))
    add_robot(p)
    p.add_argument("--experiment", choices=("double-support", "four-contacts"), default="double-support",
                   help="the closed loop timed: double-support (gains spread over the batch) or four-contacts "
                        "(arm force f_d spread over [1, 3] N) (default double-support)")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 4096], help="batch sizes")
    p.add_argument("--duration", type=float, default=2.0, help="simulated seconds per rollout (default 2)")
    p.add_argument("--chunk", type=int, default=0, help="robots per sequential vmapped chunk (0: whole batch)")
    p.add_argument("--stages", action="store_true",
                   help="split the largest batch's time per control period into the loop's stages (plant, "
                        "sensors, estimation, controller, actuation, bookkeeping), each timed apart")
    add_common(p, "results/bench_closed_loop", batch=False, seed=False)
    p.set_defaults(func=_bench_closed_loop)
    p = bs.add_parser("identification", help="inertial identification on a simulated dataset",
                      description="The inertial identification benchmark: simulated dataset, fits, held-out "
                                  "error, contact-wrench estimation with the identified model.",
                      epilog=epilog("wbc-jax bench identification --samples 2000 --trajectories 4 --out "
                                    "results/bench_identification"))
    add_robot(p)
    p.add_argument("--samples", type=int, default=10000,
                   help="samples (100 Hz) of the fitting set, shared by its trajectories (default 10000)")
    p.add_argument("--trajectories", type=int, default=10, help="fitting excitation trajectories (default 10)")
    p.add_argument("--held-out", type=int, default=2,
                   help="held-out trajectories, for the F/T prediction error (default 2)")
    p.add_argument("--contact-cases", type=int, default=200,
                   help="cases of the contact-wrench estimation check, at random states and at held-out samples "
                        "(default 200; 0: no check)")
    p.add_argument("--simulator", choices=("mjx", "prescribed"), default="mjx",
                   help="mjx (default): the plant tracks the excitation in MJX; prescribed: the exact excitation "
                        "motion, F/T from MuJoCo C inverse dynamics (no compilation)")
    add_common(p, "results/bench_identification", batch=False, precisions=("float64",))
    p.set_defaults(func=_bench_identification)
    p = bs.add_parser("loop-components", help="where the closed loop's time goes (plant, controller, SVDs)",
                      description="Time the plant step, the controller step and the SVDs of the controller.",
                      epilog=epilog("wbc-jax bench loop-components --batch 1 --out results/bench_loop_components"))
    add_robot(p)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 4096], help="batch sizes")
    p.add_argument("--cases", default=None, help="comma-separated cases (names or prefixes: plant_step, "
                   "control_step, svd_18x50, ...); default all")
    add_common(p, "results/bench_loop_components", batch=False, seed=False)
    p.set_defaults(func=_bench_loop_components)
    p = bs.add_parser("qp", help="the QP controller: per-step solve time at batch 1, per-robot throughput",
                      description="Time the two-foot QP-TSID at random states near the home posture: the solve "
                                  "alone and the whole controller step (model quantities, building the QP, "
                                  "solving it), unbatched and jit(vmap) at several batch sizes "
                                  "(experiments.qp_benchmark).",
                      epilog=epilog("wbc-jax bench qp --batch 1 16 --out results/bench_qp",
                                    "Writes OUT/qp_benchmark.json (rewritten after every measurement) and "
                                    "OUT/run.json."))
    _add_robot_and_feet(p)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 4, 16, 64, 256, 1024, 4096],
                   help="batch sizes (default 1 4 16 64 256 1024 4096)")
    p.add_argument("--iters", type=int, default=30, help="interior-point iterations per solve (default 30)")
    p.add_argument("--repeats", type=int, default=20,
                   help="timed calls per measurement, the median kept (default 20; 100 for the unbatched calls)")
    p.add_argument("--ablate-iters", type=int, nargs="+", default=[], metavar="K",
                   help="also time the solve at the largest batch with K iterations (fixed part and cost per "
                        "iteration)")
    p.add_argument("--ablate-bounds", action="store_true",
                   help="repeat the iteration ablation with the torque limits as dense rows")
    p.add_argument("--warm-iters", type=int, nargs="+", default=[], metavar="K",
                   help="time, at the largest batch, warm-started solves and steps one control period later "
                        "with K iterations (default: the closed loop's own count, 25)")
    p.add_argument("--proxqp", action="store_true",
                   help="also time one robot's controller step (F/T estimation, QP-TSID warm-started) against the "
                        "same step with the QP solved by ProxQP (proxsuite)")
    add_common(p, "results/bench_qp", batch=False, seed=False)
    p.set_defaults(func=_bench_qp)
    p = bs.add_parser("qp-float32-accuracy", help="how far the QP controller's float32 torques are from float64",
                      description="Solve the benchmark's QP-TSID problems in float64, rounded to float32 and built "
                                  "in float32; torque, acceleration and force errors, cost excess, constraint "
                                  "residuals (experiments.qp_float32_accuracy). Runs both precisions.",
                      epilog=epilog("wbc-jax bench qp-float32-accuracy --batch 16 --out "
                                    "results/bench_qp_float32_accuracy",
                                    "Writes OUT/qp_float32_accuracy.json and OUT/run.json."))
    _add_robot_and_feet(p)
    p.add_argument("--batch", type=int, default=64, help="random problems solved (default 64)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the random states (default: the batch size, as in bench qp)")
    p.add_argument("--iters", type=int, default=30, help="interior-point iterations per solve (default 30)")
    p.add_argument("--chunk", type=int, default=16, help="problems per vmapped chunk (default 16)")
    p.add_argument("--force-reg", type=float, default=None,
                   help="the force regularization weight w_f (> 0; default QPTSIDWeights' 1e-4)")
    p.add_argument("--internal-force-reg", type=float, default=None,
                   help="the weight w_i of the feet's internal wrench (>= 0; default QPTSIDWeights' 0)")
    p.add_argument("--out", default="results/bench_qp_float32_accuracy",
                   help="output folder (default results/bench_qp_float32_accuracy)")
    add_device(p)
    p.set_defaults(func=_bench_qp_float32_accuracy)
    p = bs.add_parser("sweep-baseline", help="the MuJoCo C Python loop baseline of a sweep (robot-s per wall-s)",
                      description="The first rollouts of a sweep design one after the other in a plain Python "
                                  "loop over MuJoCo C mj_step on the CPU, with the same controller jitted once "
                                  "(experiments.sweep_baseline): robot-seconds per wall-second and the "
                                  "constraint-solver iterations per plant step.",
                      epilog=epilog("wbc-jax bench sweep-baseline --design default --size 8 --rollouts 2 --duration "
                                    "2 --out results/bench_sweep_baseline",
                                    "Writes OUT/sweep_baseline.json and OUT/run.json. Runs on the CPU, in the "
                                    "design's precision (wbc-jax sweep --baseline-rollouts R adds the same to a "
                                    "sweep's summary)."))
    p.add_argument("--design", default="default", help="'default' or a design JSON file (as for wbc-jax sweep)")
    p.add_argument("--size", type=int, default=None, help="rollouts of the design (default: the design's)")
    p.add_argument("--rollouts", type=int, default=2, help="rollouts run, the first of the design (default 2)")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds per rollout (default: the design's)")
    p.add_argument("--robot", default=None,
                   help="robot name (wbc-jax models list) or a generated .xml / .urdf path (default: the design's)")
    p.add_argument("--out", default="results/bench_sweep_baseline",
                   help="output folder (default results/bench_sweep_baseline)")
    p.set_defaults(func=_bench_sweep_baseline)
    p = bs.add_parser("report", help="the Markdown table of bench dynamics results",
                      description="Format the JSON of wbc-jax bench dynamics (dynamics_benchmark.json) as Markdown "
                                  "tables, as in docs/results (experiments.report).",
                      epilog=epilog("wbc-jax bench report experiments/measured/h100-2026-12-22/"
                                    "dynamics_benchmark_h100.json",
                                    "Prints the tables; with --out FILE.md also writes them there and "
                                    "<stem>.run.json beside it."))
    p.add_argument("files", nargs="+", metavar="FILE", help="JSON written by wbc-jax bench dynamics")
    p.add_argument("--out", default=None, help="also write the tables to this Markdown file")
    p.set_defaults(func=_bench_report)
