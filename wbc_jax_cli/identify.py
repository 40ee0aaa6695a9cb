"""``wbc-jax identify simulate-dataset|inertial|simulate-log|motors``: inertial parameters from a
dataset, motor coefficients from a log, and simulated datasets and logs to try them on. Each job
writes one file and ``<file stem>.run.json`` beside it; all run in float64."""

from __future__ import annotations

from wbc_jax_cli.common import (EXIT_INPUT, EXIT_OK, EXIT_USAGE, CliError, Parser, add_device, add_robot,
                                apply_device_and_precision, call_main, check_file, check_robot, epilog, out_file,
                                positive, record_beside, run_recorded)


def _prepared(args):
    """Device and precision applied; ``(out, folder, record name)``: the output file (its folder
    created) and the run record written beside it."""
    apply_device_and_precision(args)
    out = out_file(args.out)
    folder, rec = record_beside(out)
    return out, folder, rec


def _forwarded(main, fwd, data, out):
    """``(exit code, record)`` of a module's ``main`` on the forwarded options; its status 2 (bad
    input data, its one-line message printed) becomes ``EXIT_INPUT`` naming ``data``."""
    code = call_main(main, fwd)
    if code == 2:
        return EXIT_INPUT, {"error": f"bad input data ({data})"}
    return code, {"parameters": out.name}


def _identify_simulate_dataset(args, argv):
    check_robot(args.robot)
    positive(args, "duration", "trajectories", "record_every")
    positive(args, "held_out", allow_zero=("held_out",))
    out, folder, rec = _prepared(args)

    def job():
        import json

        import numpy as np

        import wbc_jax
        from identification import excitation as X
        from identification import inertial as I

        I.limit_blas_threads(1)
        robot = wbc_jax.load_robot(args.robot)
        cad = np.asarray(robot.inertial_params)
        true = X.perturb_parameters(cad, seed=args.seed + 1)
        plant = X.pole_plant(args.robot, true)
        n = args.trajectories + args.held_out
        ex = [X.random_fourier_excitation(robot, seed=args.seed * 1000 + k) for k in range(n)]
        from wbc_jax.progress import Phase

        if args.simulator == "mjx":
            with Phase(f"simulating {n} excitation trajectories of {args.duration:g} s (MJX, compile included)"):
                ex = X.within_torque_limits(plant, ex, args.duration)
                ds = X.simulate_excitation(plant, ex, args.duration, args.record_every)
        else:
            with Phase(f"inverse dynamics along {n} prescribed trajectories of {args.duration:g} s (MuJoCo C)"):
                ds = prescribed_motion_dataset(plant, ex, args.duration, args.record_every)
        noisy = X.add_noise(ds, X.NoiseModel(), seed=args.seed + 2) if not args.noise_free else ds
        per = ds.n_samples // n
        fit_part = noisy.select(slice(0, per * args.trajectories))
        I.save_dataset(out, fit_part)
        written = {"dataset": out.name}
        if args.held_out:
            held = out.with_name(out.stem + "_heldout.npz")
            I.save_dataset(held, noisy.select(slice(per * args.trajectories, None)))
            written["held_out"] = held.name
        truth = out.with_name(out.stem + "_truth.json")
        truth.write_text(json.dumps({"robot": robot.name, "body_names": list(robot.body_names),
                                     "true_inertial_params": np.asarray(true).tolist(),
                                     "cad_inertial_params": cad.tolist(),
                                     "perturbation": "identification.excitation.perturb_parameters(cad, seed + 1)",
                                     "noise": None if args.noise_free else vars(X.NoiseModel())}) + "\n")
        written["truth"] = truth.name
        print(f"wrote {out} ({fit_part.n_samples} samples)" + (f", {written.get('held_out')}" if args.held_out
                                                               else "") + f", {truth.name}")
        return EXIT_OK, {"written": written}

    return run_recorded(folder, argv, args, job, record_name=rec)


def prescribed_motion_dataset(plant, excitations, duration, record_every=10, gap=1.0):
    """:func:`identification.excitation.prescribed_motion_dataset`; a too short ``--duration`` is
    a usage error."""
    from identification import excitation as X

    try:
        return X.prescribed_motion_dataset(plant, excitations, duration, record_every, gap)
    except ValueError as e:
        raise CliError(f"--duration: {e}", EXIT_USAGE) from None


def _identify_inertial(args, argv):
    check_file(args.data, "dataset")
    check_robot(args.robot)
    out, folder, rec = _prepared(args)

    def job():
        from identification import inertial as I

        fwd = ["--data", str(args.data), "--robot", args.robot, "--out", str(out), "--method", args.method]
        if args.blocks:
            fwd += ["--blocks", args.blocks]
        if args.condition != "auto":
            fwd += ["--condition", args.condition]
        if args.drop_nonfinite:
            fwd.append("--drop-nonfinite")
        return _forwarded(I.main, fwd, args.data, out)

    return run_recorded(folder, argv, args, job, record_name=rec)


def _identify_simulate_log(args, argv):
    check_robot(args.robot)
    positive(args, "duration", "velocity_noise", "torque_noise_frac", allow_zero=("velocity_noise",
                                                                                  "torque_noise_frac"))
    out, folder, rec = _prepared(args)

    def job():
        import jax
        import numpy as np

        import wbc_jax
        from identification import motors as IM
        from wbc_jax import actuation as A

        robot = wbc_jax.load_robot(args.robot)
        tr = IM.transmission_for_robot(robot)
        nominal = A.nominal_coefficients(tr)
        true = A.perturbed_coefficients(nominal, jax.random.PRNGKey(args.seed), args.spread)
        t, thd = IM.velocity_sweep(args.duration, 0.01, tr.n)
        stall = 1.0 / np.asarray(nominal.kt)
        tau = IM.torque_excitation(t, 0.3 * stall, seed=args.seed + 1)
        log = IM.simulate_log(tr, true, t, thd, tau, velocity_noise_std=args.velocity_noise,
                              torque_noise_std=args.torque_noise_frac * stall, seed=args.seed + 2)
        IM.save_log(out, log)
        truth = out.with_name(out.stem + "_truth.json")
        A.save_motor_parameters(truth, robot, tr, true, transmission=tr,
                                extra={"true_plant": {"seed": args.seed, "spread": args.spread}})
        print(f"wrote {out} ({len(t)} samples, {tr.n} motors) and {truth.name} (the true coefficients)")
        return EXIT_OK, {"written": {"log": out.name, "truth": truth.name}}

    return run_recorded(folder, argv, args, job, record_name=rec)


def _identify_motors(args, argv):
    check_file(args.log, "motor log")
    check_robot(args.robot)
    out, folder, rec = _prepared(args)

    def job():
        from identification import motors as IM

        fwd = ["--log", str(args.log), "--robot", args.robot, "--out", str(out), "--method", args.method,
               "--min-speed", str(args.min_speed)]
        if args.torque_noise_std is not None:
            fwd += ["--torque-noise-std", str(args.torque_noise_std)]
        if args.drop_nonfinite:
            fwd.append("--drop-nonfinite")
        return _forwarded(IM.main, fwd, args.log, out)

    return run_recorded(folder, argv, args, job, record_name=rec)


def register(sub):
    """Add ``identify`` and its actions to the subcommands ``sub`` of ``wbc-jax``."""
    pi = sub.add_parser("identify", help="inertial and motor identification (and simulated data to try them)",
                        description="Identification: inertial parameters from a dataset, motor coefficients "
                                    "from a log, and simulated datasets and logs to try them on.")
    is_ = pi.add_subparsers(dest="action", metavar="ACTION", parser_class=Parser)
    p = is_.add_parser("simulate-dataset", help="a simulated identification dataset (pole plant, Fourier "
                                                "excitation, sensor noise)",
                       description="Simulate an inertial-identification dataset: the robot on a pole with "
                                   "parameters perturbed from CAD, random Fourier excitations in MJX, F/T and "
                                   "encoder noise.",
                       epilog=epilog("wbc-jax identify simulate-dataset --robot iCubGazeboV2_5 --out "
                                     "results/id/data.npz",
                                     "Writes OUT (the fitting trajectories), OUT_heldout.npz, OUT_truth.json "
                                     "(true and CAD parameters) and OUT.run.json (stem of OUT)."))
    add_robot(p)
    p.add_argument("--out", required=True, help="dataset file (.npz)")
    p.add_argument("--trajectories", type=int, default=4, help="fitting trajectories (default 4)")
    p.add_argument("--held-out", type=int, default=2, help="held-out trajectories (default 2)")
    p.add_argument("--duration", type=float, default=2.5, help="s per trajectory (default 2.5)")
    p.add_argument("--record-every", type=int, default=10, help="plant steps per sample (default 10: 100 Hz)")
    p.add_argument("--noise-free", action="store_true",
                   help="store the exact simulated signals, without the F/T and encoder noise (truth file: "
                        "noise null)")
    p.add_argument("--simulator", choices=("mjx", "prescribed"), default="mjx",
                   help="mjx (default): the plant tracks the excitation in MJX (F/T, joint torques, base wrench); "
                        "prescribed: the exact excitation motion, F/T from MuJoCo C inverse dynamics (no compilation)")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed: true parameters from seed + 1, excitation k from 1000 seed + k, noise from "
                        "seed + 2 (default 0)")
    add_device(p)
    p.set_defaults(func=_identify_simulate_dataset, precision="float64", _precisions=("float64",))
    p = is_.add_parser("inertial", help="fit the inertial parameters from a dataset",
                       description="Fit the inertial parameters of a robot from a dataset (.npz, keys in "
                                   "identification.inertial): base parameters and a physically consistent fit.",
                       epilog=epilog("wbc-jax identify inertial --data results/id/data.npz --robot iCubGazeboV2_5 "
                                     "--out results/id/params.json",
                                     "Writes the parameter file (load it with wbc_jax.load_robot(name, "
                                     "parameters=FILE)) and <stem>.run.json beside it. A dataset to try: wbc-jax "
                                     "identify simulate-dataset."))
    p.add_argument("--data", required=True, help="dataset (.npz)")
    add_robot(p, required=True)
    p.add_argument("--out", required=True, help="output parameter file (.json)")
    p.add_argument("--method", choices=("physical", "base"), default="physical",
                   help="physical (default): log-Cholesky fit with a prior toward CAD; base: least-squares base "
                        "parameters completed by the full set closest to CAD (may be non-physical)")
    p.add_argument("--blocks", default=None, help="comma-separated measurement blocks (default: all in the data)")
    p.add_argument("--condition", choices=("auto", "fixed", "floating"), default="auto",
                   help="base condition of the data: auto (default: fixed if the base never moves), fixed (the "
                        "base at its mean pose) or floating")
    p.add_argument("--drop-nonfinite", action="store_true", help="drop rows with NaN/inf instead of failing")
    add_device(p)
    p.set_defaults(func=_identify_inertial, precision="float64", _precisions=("float64",))
    p = is_.add_parser("simulate-log", help="a simulated motor log (velocity sweeps through the true motor model)",
                       description="Simulate a motor-identification log: velocity sweeps of every motor through "
                                   "motor coefficients perturbed from the nominal ones, with sensor noise.",
                       epilog=epilog("wbc-jax identify simulate-log --robot iCubGazeboV2_5 --out "
                                     "results/id/motor_log.npz",
                                     "Writes OUT, OUT_truth.json (the true coefficients) and <stem>.run.json."))
    add_robot(p)
    p.add_argument("--out", required=True, help="log file (.npz)")
    p.add_argument("--duration", type=float, default=40.0, help="s of log at 100 Hz (default 40)")
    p.add_argument("--spread", type=float, default=0.3, help="true = nominal x U[1-spread, 1+spread]")
    p.add_argument("--velocity-noise", type=float, default=0.01, help="rad/s std (default 0.01)")
    p.add_argument("--torque-noise-frac", type=float, default=0.01, help="x stall torque, N m std (default 0.01)")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed: true coefficients from seed, torque excitation from seed + 1, noise from "
                        "seed + 2 (default 0)")
    add_device(p)
    p.set_defaults(func=_identify_simulate_log, precision="float64", _precisions=("float64",))
    p = is_.add_parser("motors", help="fit the motor coefficients of eq. 3 from a log",
                       description="Fit kt, kvp, kvn, kcp, kcn of every motor of a log (.npz, keys in "
                                   "identification.motors) by least squares; unidentifiable coefficients are "
                                   "reported, not invented.",
                       epilog=epilog("wbc-jax identify motors --log results/id/motor_log.npz --robot "
                                     "iCubGazeboV2_5 --out results/id/motor_params.json",
                                     "Writes the parameter file (--motor-params of run double-support) and "
                                     "<stem>.run.json beside it. A log to try: wbc-jax identify simulate-log."))
    p.add_argument("--log", required=True, help="motor log (.npz)")
    add_robot(p, required=True)
    p.add_argument("--out", required=True, help="output parameter file (.json)")
    p.add_argument("--method", choices=("least_squares", "gradient"), default="least_squares",
                   help="least_squares (default): the closed-form fit; gradient: the same loss minimized with "
                        "optax (L-BFGS)")
    p.add_argument("--min-speed", type=float, default=0.05, help="rad/s; slower samples are left out")
    p.add_argument("--torque-noise-std", type=float, default=None, help="N m; removes the noise bias of kt")
    p.add_argument("--drop-nonfinite", action="store_true", help="drop rows with NaN/inf instead of failing")
    add_device(p)
    p.set_defaults(func=_identify_motors, precision="float64", _precisions=("float64",))
