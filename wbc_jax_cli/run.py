"""``wbc-jax run double-support|four-contacts|counterexample|actuation-study|estimation-noise|
identified-model-study|qp-vs-analytic|qp-force-reg|tune``: the paper's experiments and the
project's studies, each into its own output folder.

Every job prints a short summary of its headline results and, last, ``results in <out dir>``;
the folder holds them all (``metrics.json`` or the study's JSON, plots, logs, ``run.json``).
"""

from __future__ import annotations

import json
import sys

from wbc_jax_cli.common import (EXIT_FAILED, EXIT_INPUT, EXIT_OK, EXIT_USAGE, CliError, Parser, add_common,
                                add_progress, add_robot, apply_device_and_precision, check_file,
                                check_robot, check_with, epilog, finite, forward_job, options, out_dir, positive,
                                run_recorded)

# --- the summary of a closed-loop run -----------------------------------------------------------------

def _mm(v):
    return f"{1e3 * v:.3g} mm"


#: (label, metrics key, format, text for a null value or None to leave the line out): the
#: headline metrics of double-support and four-contacts, in this order, those the run has.
SUMMARY_ROWS = (
    ("CoM error RMS", "com_rms_error_m", lambda v: ", ".join(f"{a} {_mm(x)}" for a, x in zip("xyz", v)), None),
    ("min CoP margin", "min_cop_margin_m", lambda v: _mm(v) + " (> 0: inside the soles)", None),
    ("fell", "fell", lambda v: "yes" if v else "no", None),
    ("TSID ok", "tsid_ok_fraction", lambda v: f"{100 * v:.4g} % of the control steps", None),
    ("FSM states visited", "fsm_states_visited", lambda v: " -> ".join(f"S{s}" for s in v), None),
    ("arm force error", "arm_force_rel_error", lambda v: f"{100 * v:.3g} % of f_d (worst, regulated window)",
     "not measured (see arms_never_touched)"),
    ("feet CoP shift", "feet_cop_shift_m", _mm, None),
    ("torque estimation RMS", "torque_estimation_rms_Nm", lambda v: f"{v:.3g} N m", None),
)


def summary_lines(metrics: dict) -> list[str]:
    """A few lines with the headline metrics of a closed-loop run (the keys it has)."""
    rows = []
    for label, key, fmt, null in SUMMARY_ROWS:
        if key not in metrics or (metrics[key] is None and null is None):
            continue
        rows.append((label, null if metrics[key] is None else fmt(metrics[key])))
    if all(k in metrics for k in ("duration_s", "batch", "sim_seconds_per_wall_second", "compile_s")):
        rows.append(("simulated", f"{metrics['duration_s']:g} s x {metrics['batch']} robot(s), "
                                  f"{metrics['sim_seconds_per_wall_second']:.3g} simulated s per wall s "
                                  f"(compiled in {metrics['compile_s']:.3g} s)"))
    width = max((len(label) for label, _ in rows), default=0)
    return [f"{label:<{width}}  {text}" for label, text in rows]


# --- the jobs ----------------------------------------------------------------------------------------

def _check_actuation_options(args):
    if args.actuation != "motor":
        given = [o for o, v in (("--motor-params", args.motor_params), ("--true-motor-params", args.true_motor_params))
                 if v is not None]
        if args.delay_compensation:
            given.append("--delay-compensation")
        if given:
            raise CliError(f"{', '.join(given)} only apply with --actuation motor", EXIT_USAGE)
    for opt, v in (("--motor-params", args.motor_params), ("--true-motor-params", args.true_motor_params)):
        if v is not None:
            check_file(v, f"{opt} file")
    if args.torque_ks != "plant":
        try:
            float(args.torque_ks)
        except ValueError:
            raise CliError(f"--torque-ks must be 'plant' or a number, got {args.torque_ks!r}", EXIT_USAGE) from None


def _closed_loop_job(module, args, argv):
    check_robot(args.robot)
    positive(args, "batch", "duration", "render_frames")
    positive(args, "gif_frames", "ft_noise", allow_zero=("gif_frames", "ft_noise"))
    _check_actuation_options(args)
    check_with(module.check_arguments, args)  # the experiment's own options
    apply_device_and_precision(args)
    out = out_dir(args.out)
    args.float32 = args.precision == "float32"
    args.progress = False if args.no_progress else None
    args.print_metrics = False  # summary_lines instead of the whole metrics.json

    def job():
        try:
            metrics = module.run(args)
        except SystemExit as e:  # a bad parameter file is reported by the experiment as SystemExit("error: ...")
            if isinstance(e.code, str):
                raise CliError(e.code.removeprefix("error: "), EXIT_INPUT) from None
            raise
        for line in summary_lines(metrics):
            print(line)
        print(f"results in {out}")
        fell = bool(metrics.get("fell"))
        if fell:
            print("the robot fell (metrics.json: fell = true)", file=sys.stderr)
        return (EXIT_FAILED if fell else EXIT_OK), {"metrics": "metrics.json", "fell": fell}

    return run_recorded(out, argv, args, job)


def _run_double_support(args, argv):
    from experiments import double_support

    return _closed_loop_job(double_support, args, argv)


def _run_four_contacts(args, argv):
    from experiments import four_contacts

    return _closed_loop_job(four_contacts, args, argv)


def _run_counterexample(args, argv):
    positive(args, "n_taus")
    if args.n_taus < 3:
        raise CliError("--n-taus must be >= 3 (a sweep needs a flat and a tipping torque)", EXIT_USAGE)
    apply_device_and_precision(args)
    out = out_dir(args.out)

    def job():
        from experiments import counterexample as C

        C.main(["--out", str(out), "--n-taus", str(args.n_taus)] + (["--no-plot"] if args.no_plot else []))
        m = json.loads((out / "metrics.json").read_text())
        ok = bool(m["gcop_inside_support_hull"] and m["sim_feet_tip_inward_above_bound"])
        print(f"results in {out}")
        if not ok:
            print("the counterexample's checks failed (metrics.json)", file=sys.stderr)
        return (EXIT_OK if ok else EXIT_FAILED), {"metrics": "metrics.json"}

    return run_recorded(out, argv, args, job)


def _run_actuation_study(args, argv):
    check_robot(args.robot)
    positive(args, "duration", "log_duration")
    from experiments.double_support import check_arguments

    check_with(check_arguments, args)  # as `python -m experiments.actuation_study` checks its options
    apply_device_and_precision(args)
    out = out_dir(args.out)

    def job():
        from experiments import actuation_study

        extra = sum((["--" + k.replace("_", "-"), str(v)] for k, v in (
            ("duration", args.duration), ("log_duration", args.log_duration), ("ft_noise", args.ft_noise))
            if v is not None), [])
        actuation_study.main(["--out", str(out), "--robot", args.robot, "--true-motor-seed", str(args.seed)] + extra)
        print(f"results in {out}")
        return EXIT_OK, {}

    return run_recorded(out, argv, args, job)


def _run_estimation_noise(args, argv):
    positive(args, "cases")
    positive(args, "sigma_force", "sigma_torque", allow_zero=("sigma_force", "sigma_torque"))
    apply_device_and_precision(args)
    out = out_dir(args.out)

    def job():
        from experiments import estimation_noise

        res = estimation_noise.run(args.cases, args.sigma_force, args.sigma_torque, seed=args.seed)
        (out / "metrics.json").write_text(json.dumps(res, indent=2) + "\n")
        print(f"force error median {res['force_error_N']['median']:.3g} N (p95 {res['force_error_N']['p95']:.3g}), "
              f"torque error median {res['torque_error_Nm']['median']:.3g} N m, joint-torque error median "
              f"{res['joint_torque_error_Nm']['median']:.3g} N m over {res['cases']} cases")
        print(f"results in {out}")
        return EXIT_OK, {"metrics": "metrics.json"}

    return run_recorded(out, argv, args, job)


def _run_identified_model_study(args, argv):
    check_robot(args.robot)
    positive(args, "samples")
    positive(args, "contact_cases", allow_zero=("contact_cases",))
    from experiments.double_support import check_duration

    check_with(check_duration, args.duration)
    apply_device_and_precision(args)
    out = out_dir(args.out)

    fwd = options(args, "robot", "samples", "duration", "seed", "contact_cases") + ["--out", str(out)]
    return run_recorded(out, argv, args, forward_job("experiments.identified_model_study", fwd, out,
                                                     "closed_loop_study.json"))


QP_VS_ANALYTIC_CONTROLLERS = ("analytic", "qp")


def _run_qp_vs_analytic(args, argv):
    check_robot(args.robot)
    finite(args, "amplitude", "frequency", "friction", "duration")
    positive(args, "frequency", "friction")
    positive(args, "amplitude", allow_zero=("amplitude",))
    from experiments.double_support import check_duration, check_qp_iters

    check_with(check_duration, args.duration)
    check_with(check_qp_iters, args.qp_iters)
    ctrls = args.controllers.split(",")
    bad = [c for c in ctrls if c not in QP_VS_ANALYTIC_CONTROLLERS]
    if bad or len(set(ctrls)) != len(ctrls):
        raise CliError(f"--controllers {args.controllers!r}: a comma-separated list of distinct controllers among "
                       f"{', '.join(QP_VS_ANALYTIC_CONTROLLERS)}", EXIT_USAGE)
    if args.qp_iters is not None and "qp" not in ctrls:
        raise CliError("--qp-iters sets the QP controller's iterations: it needs qp in --controllers", EXIT_USAGE)
    apply_device_and_precision(args)
    out = out_dir(args.out)

    fwd = options(args, "robot", "amplitude", "frequency", "friction", "duration", "controllers", "qp_iters")
    fwd += ["--out", str(out)]
    return run_recorded(out, argv, args, forward_job("experiments.qp_vs_analytic", fwd, out, "qp_vs_analytic.json"))


def _run_qp_force_reg(args, argv):
    finite(args, "duration")
    if not args.duration > 1.0:
        raise CliError(f"--duration must exceed the 1 s settling, got {args.duration:g}", EXIT_USAGE)
    from wbc_jax.control.qp_tsid import QPTSIDWeights

    for v in args.values:
        try:
            QPTSIDWeights.check(args.weight, v)
        except ValueError as e:
            raise CliError(f"--values: {e}", EXIT_USAGE) from None
    apply_device_and_precision(args)
    out = out_dir(args.out)

    fwd = options(args, "values", "duration", "weight", "precision") + ["--out", str(out)]
    return run_recorded(out, argv, args, forward_job("experiments.qp_force_reg", fwd, out,
                                                     f"qp_{args.weight}_{args.precision}.json"))


def _run_tune(args, argv):
    check_robot(args.robot)
    finite(args, "duration", "fd_duration", "lr", "clip")
    positive(args, "duration", "fd_duration", "batch", "heldout", "steps", "lr", "clip")
    apply_device_and_precision(args)
    out = out_dir(args.out)

    fwd = options(args, "robot", "duration", "fd_duration", "batch", "heldout", "steps", "lr", "clip")
    fwd += ["--out", str(out)] + (["--float32"] if args.precision == "float32" else [])
    return run_recorded(out, argv, args, forward_job("experiments.tune", fwd, out, "tune.json"))


# --- the parser --------------------------------------------------------------------------------------

def register(sub):
    """Add ``run`` and its experiments to the subcommands ``sub`` of ``wbc-jax``."""
    pr = sub.add_parser("run", help="the paper's experiments and the project's studies",
                        description="Run an experiment; each writes metrics.json, plots, logs and run.json "
                                    "into --out.")
    rs = pr.add_subparsers(dest="experiment", metavar="EXPERIMENT", parser_class=Parser)
    from experiments import double_support, four_contacts

    p = rs.add_parser("double-support", help="§4.4 first experiment: CoM sinusoid on both feet (Fig. 7-8)",
                      description="Paper §4.4, first experiment: the iCub balances on both feet while its CoM "
                                  "follows a 0.02 m, 0.15 Hz sinusoid (eq. 18) sideways; MJX plant at 1 kHz, "
                                  "controller at 100 Hz.",
                      epilog=epilog("wbc-jax run double-support --out results/double_support",
                                    "Writes OUT/metrics.json, OUT/double_support.png (Fig. 7-8 analogues), "
                                    "OUT/logs.npz, OUT/scene.mjb, OUT/filmstrip.png and OUT/rollout.gif (batch 1, "
                                    "unless --no-render) and OUT/run.json. Exit 1 if the robot fell."))
    add_robot(p)
    add_common(p, "results/double_support")
    add_progress(p)
    double_support.add_arguments(p)
    p.set_defaults(func=_run_double_support)
    p = rs.add_parser("four-contacts", help="§4.4 second experiment: feet and forearms on a table (Fig. 9-10)",
                      description="Paper §4.4, second experiment: the iCub lowers its arms onto a table; the skin "
                                  "drives the FSM S1-S5 and the arm contacts are force-regulated (f_d).",
                      epilog=epilog("wbc-jax run four-contacts --out results/four_contacts",
                                    "Writes OUT/metrics.json, OUT/four_contacts.png (Fig. 9-10 analogues), "
                                    "OUT/logs.npz, OUT/scene.mjb, OUT/filmstrip.png and OUT/rollout.gif (batch 1, "
                                    "unless --no-render) and OUT/run.json. Runs in float64. Exit 1 if the robot "
                                    "fell."))
    add_robot(p)
    add_common(p, "results/four_contacts", precisions=("float64",))
    add_progress(p)
    four_contacts.add_arguments(p)
    p.set_defaults(func=_run_four_contacts)
    p = rs.add_parser("counterexample", help="Appendix B: the global CoP stays inside while both feet tip",
                      description="The counterexample of Appendix B: statics, pivoting dynamics and an MJX "
                                  "sweep of the two-feet linkage; the bound tau = m g l / 6.",
                      epilog=epilog("wbc-jax run counterexample --out results/counterexample",
                                    "Writes OUT/metrics.json, OUT/counterexample.png and OUT/run.json. Runs in "
                                    "float64. Exit 1 if a check fails (GCoP outside the hull, feet not tipping "
                                    "inward)."))
    p.add_argument("--n-taus", type=int, default=41, help="batch size of each MJX sweep (default 41)")
    p.add_argument("--no-plot", action="store_true", help="do not draw OUT/counterexample.png (metrics only)")
    add_common(p, "results/counterexample", batch=False, seed=False, precisions=("float64",))
    p.set_defaults(func=_run_counterexample)
    p = rs.add_parser("actuation-study", help="closed-loop torque control through the motors: how well must "
                                              "the motor coefficients be known",
                      description="The double-support experiment through the motor model (eq. 3-4) with true, "
                                  "nominal, wrong and fitted controller coefficients, in one batched rollout.",
                      epilog=epilog("wbc-jax run actuation-study --out results/actuation_study",
                                    "Writes OUT/actuation_study.json (and .md), the motor parameter files, the "
                                    "simulated motor log and OUT/run.json; --seed is the seed of the plant's true "
                                    "coefficients."))
    add_robot(p)
    add_common(p, "results/actuation_study", batch=False, precisions=("float64",))
    p.add_argument("--duration", type=float, default=None, help="simulated seconds (default 21.5)")
    p.add_argument("--log-duration", type=float, default=None, help="s of simulated excitation log (default 60)")
    p.add_argument("--ft-noise", type=float, default=None, help="F/T force noise std (N)")
    p.set_defaults(func=_run_actuation_study)
    p = rs.add_parser("estimation-noise", help="external-wrench estimation error under F/T noise",
                      description="External-wrench and joint-torque estimation error under F/T noise over random "
                                  "MuJoCo cases (wrenches on both feet and both forearms).",
                      epilog=epilog("wbc-jax run estimation-noise --cases 200 --out results/estimation_noise"))
    p.add_argument("--cases", type=int, default=1000,
                   help="random cases (robot state, motor torques, wrenches on both feet and forearms) estimated "
                        "in one batch (default 1000)")
    p.add_argument("--sigma-force", type=float, default=0.5, help="F/T force noise std, N")
    p.add_argument("--sigma-torque", type=float, default=0.02, help="F/T torque noise std, N m")
    add_common(p, "results/estimation_noise", batch=False, precisions=("float64",))
    p.set_defaults(func=_run_estimation_noise)
    p = rs.add_parser("identified-model-study", help="the closed loop with CAD, identified and true controller "
                                                     "models on one perturbed plant",
                      description="Identify the inertial parameters of a perturbed plant from simulated pole "
                                  "excitation (F/T only, F/T and base wrench), then run the double-support "
                                  "experiment with the CAD, identified and true models as the controller's, and "
                                  "the contact-wrench estimation with each (experiments.identified_model_study).",
                      epilog=epilog("wbc-jax run identified-model-study --samples 2000 --duration 5 --out "
                                    "results/identified_model_study",
                                    "Writes OUT/closed_loop_study.json, the parameter files OUT/identified_ft.json, "
                                    "OUT/identified_ft_base.json, OUT/true.json and OUT/run.json; prints a table. "
                                    "--seed: the plant's perturbation from seed + 1, excitation k from 1000 seed + "
                                    "k, noise from seed + 2."))
    add_robot(p)
    p.add_argument("--samples", type=int, default=4000,
                   help="pole excitation samples (100 Hz) to identify from (default 4000)")
    p.add_argument("--duration", type=float, default=21.5, help="simulated seconds of double support (default 21.5)")
    p.add_argument("--contact-cases", type=int, default=200,
                   help="cases of the contact-wrench estimation check (default 200; 0: no check)")
    add_common(p, "results/identified_model_study", batch=False, precisions=("float64",))
    p.set_defaults(func=_run_identified_model_study)
    p = rs.add_parser("qp-vs-analytic", help="a low-friction, large-amplitude case the analytic controller cannot "
                                             "handle and the QP controller can",
                      description="Double support with a large lateral CoM sinusoid (A = 0.06 m) on a low-friction "
                                  "floor (mu = 0.3), with the analytic and the QP controller on the same plant, "
                                  "references and horizon (experiments.qp_vs_analytic).",
                      epilog=epilog("wbc-jax run qp-vs-analytic --out results/qp_vs_analytic",
                                    "Writes OUT/qp_vs_analytic.json (per controller: CoP margins, friction-cone "
                                    "ratios, fall time, 0.5 s windows), OUT/logs_<controller>.npz and OUT/run.json. "
                                    "Runs in float64."))
    add_robot(p)
    p.add_argument("--amplitude", type=float, default=0.06, help="CoM sinusoid amplitude, m (default 0.06)")
    p.add_argument("--frequency", type=float, default=0.15, help="CoM sinusoid frequency, Hz (default 0.15)")
    p.add_argument("--friction", type=float, default=0.3,
                   help="friction coefficient of every plant geom and of the QP's cones (default 0.3)")
    p.add_argument("--duration", type=float, default=3.0,
                   help="simulated seconds (default 3: 1 s settling and the sinusoid's first peak)")
    p.add_argument("--controllers", default="analytic,qp", help="comma-separated controllers run (default analytic,qp)")
    p.add_argument("--qp-iters", type=int, default=None,
                   help="interior-point iterations of the QP controller per control step (default: the loop's 25)")
    add_common(p, "results/qp_vs_analytic", batch=False, seed=False, precisions=("float64",))
    p.set_defaults(func=_run_qp_vs_analytic)
    p = rs.add_parser("qp-force-reg", help="the QP controller's force regularization weight in the closed loop",
                      description="One closed-loop rollout of the QP controller per value of the force "
                                  "regularization weight w_f (or of the internal-wrench weight w_i), in one vmap, "
                                  "in three cases: the paper's sinusoid, low friction, four contacts "
                                  "(experiments.qp_force_reg). Runs on iCubGazeboV2_5.",
                      epilog=epilog("wbc-jax run qp-force-reg --values 1e-4 1e-2 --out results/qp_force_reg",
                                    "Writes OUT/qp_<weight>_<precision>.json, the torque logs OUT/tau_*.npz and "
                                    "OUT/run.json; once both precisions ran into OUT, the float32 run also reports "
                                    "its torques' distance from the float64 ones."))
    p.add_argument("--values", type=float, nargs="+", default=[1e-4, 1e-3, 1e-2],
                   help="values of the weight, one rollout each (default 1e-4 1e-3 1e-2)")
    p.add_argument("--weight", choices=("force_reg", "internal_force_reg"), default="force_reg",
                   help="the weight the values set: force_reg (w_f, default) or internal_force_reg (w_i)")
    p.add_argument("--duration", type=float, default=4.0, help="simulated seconds of the paper case (> 1; default 4)")
    add_common(p, "results/qp_force_reg", batch=False, seed=False)
    p.set_defaults(func=_run_qp_force_reg)
    p = rs.add_parser("tune", help="gradient tuning of the controller gains through the closed loop",
                      description="Tune five controller gains (log-parametrized) by jax.grad through the closed loop "
                                  "(MJX plant) of CoM tracking and a CoP-margin hinge, averaged over randomized "
                                  "controller models, with optax Adam; held-out models before and after, and the "
                                  "gradient checked against central differences (experiments.tune).",
                      epilog=epilog("wbc-jax run tune --duration 0.3 --batch 2 --heldout 2 --steps 4 --out "
                                    "results/tune",
                                    "Writes OUT/tune.json (gains before and after, training curve, held-out losses, "
                                    "the finite-difference check) and OUT/run.json. Reverse mode through the MJX "
                                    "loop compiles for minutes on a CPU."))
    add_robot(p)
    p.add_argument("--duration", type=float, default=1.5, help="simulated seconds per training rollout (default 1.5)")
    p.add_argument("--fd-duration", type=float, default=0.05,
                   help="simulated seconds of the finite-difference check (default 0.05)")
    p.add_argument("--batch", type=int, default=8, help="randomized controller models of the training loss (default 8)")
    p.add_argument("--heldout", type=int, default=16, help="held-out randomized models (default 16)")
    p.add_argument("--steps", type=int, default=30, help="optimizer steps (default 30)")
    p.add_argument("--lr", type=float, default=0.05, help="Adam learning rate (default 0.05)")
    p.add_argument("--clip", type=float, default=1.0, help="gradient clipping by global norm (default 1.0)")
    add_common(p, "results/tune", batch=False, seed=False)
    p.set_defaults(func=_run_tune)
