"""``wbc-jax bench dynamics|closed-loop|identification|loop-components``: the benchmarks, each
forwarded to its module's ``main`` and writing its JSON and ``run.json`` into ``--out``."""

from __future__ import annotations

from wbc_jax_cli.common import (EXIT_USAGE, CliError, Parser, add_common, add_robot, apply_device_and_precision,
                                call_main, check_robot, check_with, epilog, out_dir, positive, run_recorded)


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


def register(sub):
    """Add ``bench`` and its benchmarks to the subcommands ``sub`` of ``wbc-jax``."""
    pb = sub.add_parser("bench", help="benchmarks: dynamics, closed loop, identification, loop components",
                        description="Benchmarks; each writes its JSON and run.json into --out.")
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
