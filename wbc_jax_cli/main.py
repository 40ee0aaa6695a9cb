"""``wbc-jax``: one command line for every job of the toolkit.

    wbc-jax models list|build|inspect       robot models (URDF + description -> MJX-ready MJCF)
    wbc-jax run double-support              paper §4.4, first experiment (CoM sinusoid on two feet)
    wbc-jax run four-contacts               paper §4.4, second experiment (feet + forearms on a table)
    wbc-jax run counterexample              Appendix B: global CoP inside while both feet tip
    wbc-jax run actuation-study             motor coefficients in the closed loop (eq. 3-4)
    wbc-jax run estimation-noise            external-wrench estimation under F/T noise
    wbc-jax sweep                           a batched parameter sweep from a design file
    wbc-jax identify simulate-dataset|inertial|simulate-log|motors
    wbc-jax bench dynamics|closed-loop|identification|loop-components
    wbc-jax render RUN_DIR                  filmstrip PNG and GIF of a saved rollout

Every job writes into its own output folder (``--out``): its results (``metrics.json`` or the
job's JSON and files), its plots, and ``run.json`` (:mod:`wbc_jax.runinfo`: the argv, every
resolved option, the code version and git commit, the devices and library versions), so any
figure can be traced back to the command that made it. Jobs that write one file (``identify``)
write ``<file stem>.run.json`` beside it.

Exit codes: 0 success; 1 the job ran but failed (the robot fell, a check of the experiment
failed, an unexpected error); 2 usage error (unknown option, bad or contradictory values);
3 bad input data (unknown robot, missing or malformed dataset, log or parameter file); 4 the
environment cannot run the job (output folder not writable, no GPU for ``--device gpu``, no
OpenGL for ``render``, a module that is not installed); 130 interrupted. Errors are one line
on stderr (``WBC_JAX_DEBUG=1`` adds the traceback of unexpected errors).
"""

from __future__ import annotations

import argparse
import os
import sys
import textwrap
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INPUT, EXIT_ENV, EXIT_INTERRUPTED = 0, 1, 2, 3, 4, 130
EXIT_CODES_TEXT = ("exit codes: 0 ok; 1 the job failed (robot fell, check failed); 2 usage error; "
                   "3 bad input data (robot, dataset, log, parameter file); 4 environment (output folder "
                   "not writable, no GPU, no OpenGL, module missing); 130 interrupted")
PROG = "wbc-jax"


class CliError(Exception):
    """A one-line error with its exit code."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit code 2) and examples kept as written."""

    def __init__(self, *a, **kw):
        kw.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*a, **kw)

    def error(self, message):
        raise CliError(f"{self.prog}: {message} (see {self.prog} --help)", EXIT_USAGE)


def _epilog(example: str, more: str = "") -> str:
    text = "example:\n  " + example + "\n"
    if more:
        text += "\n" + textwrap.fill(more, 92) + "\n"
    return text + "\n" + textwrap.fill(EXIT_CODES_TEXT, 92)


# --- shared option groups ---------------------------------------------------------------------------

def _add_robot(p, default="iCubGazeboV2_5", required=False):
    kw = {"required": True} if required else {"default": default}
    p.add_argument("--robot", **kw, help="robot name (wbc-jax models list) or a generated .xml / .urdf path"
                   + ("" if required else f" (default {default})"))


def _add_common(p, out_default, *, batch=True, seed=True, precisions=("float32", "float64"), default_precision=None):
    p.add_argument("--out", default=out_default, help=f"output folder (default {out_default})")
    if batch:
        p.add_argument("--batch", type=int, default=1, help="robots simulated at once (default 1)")
    if seed:
        p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--precision", choices=("float32", "float64"), default=default_precision or precisions[-1],
                   help=f"floating-point precision (default {default_precision or precisions[-1]}"
                        + ("" if len(precisions) == 2 else f"; this job supports {', '.join(precisions)} only") + ")")
    p.set_defaults(_precisions=precisions)
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto",
                   help="JAX device (default auto: a GPU when there is one)")


def _add_progress(p):
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar and no host callback in the compiled loop (e.g. for timing on a GPU)")


# --- checks done before anything heavy is imported ---------------------------------------------------

def _check_robot(name: str) -> str:
    p = Path(name)
    if p.suffix.lower() in (".xml", ".mjcf", ".urdf"):
        if not p.is_file():
            raise CliError(f"robot model file not found: {p}", EXIT_INPUT)
        return name
    from wbc_jax.errors import ModelError
    from wbc_jax.robot.description import find_description

    try:
        desc = find_description(name)
        names = desc.robot_names()
    except ModelError as e:
        raise CliError(f"unknown robot {name!r}: {e}; pass a generated model file "
                       "(wbc-jax models build writes models/build/<robot>_<scene>.xml)", EXIT_INPUT) from None
    except KeyError as e:
        raise CliError(f"{e} (or a generated .xml / .urdf path)", EXIT_INPUT) from None
    if name not in names and name != desc.name:
        raise CliError(f"unknown robot {name!r}; known: {', '.join(names)} (or a generated .xml / .urdf path)",
                       EXIT_INPUT)
    return name


def _check_file(path, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise CliError(f"{what} not found: {p}", EXIT_INPUT)
    return p


def _positive(args, *names, allow_zero=()):
    for n in names:
        v = getattr(args, n, None)
        if v is None:
            continue
        if v < 0 or (v == 0 and n not in allow_zero):
            raise CliError(f"--{n.replace('_', '-')} must be {'>= 0' if n in allow_zero else '> 0'}, got {v}",
                           EXIT_USAGE)


def _apply_device_and_precision(args):
    """Select the JAX platform (before the first computation of this process) and the precision."""
    prec = getattr(args, "precision", None)
    if prec is not None and prec not in getattr(args, "_precisions", (prec,)):
        raise CliError(f"--precision {prec} is not supported by this job (it runs in "
                       f"{', '.join(args._precisions)})", EXIT_USAGE)
    device = getattr(args, "device", "auto")
    import jax

    if device != "auto":
        want = "cpu" if device == "cpu" else "gpu"
        try:
            from jax._src import xla_bridge

            started = xla_bridge.backends_are_initialized()
        except (ImportError, AttributeError):
            started = True
        if not started:
            jax.config.update("jax_platforms", "cpu" if device == "cpu" else "cuda")
        try:
            devs = jax.devices()
        except Exception as e:  # noqa: BLE001 - RuntimeError, or an AssertionError inside jax (0.10)
            why = str(e).splitlines()[0] if str(e) else "no backend"
            raise CliError(f"--device {device}: no {want.upper()} here ({why})", EXIT_ENV) from None
        if devs[0].platform != want:
            raise CliError(f"--device {device}: no {want.upper()} here (JAX runs on {devs[0].platform})", EXIT_ENV)
    if prec == "float64":
        jax.config.update("jax_enable_x64", True)


def _record(out_dir, argv, args):
    from wbc_jax.runinfo import RunRecord

    opts = {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "func"}
    return RunRecord(out_dir, argv, opts).start()


def _out_dir(path) -> Path:
    from wbc_jax.runinfo import OutputError, prepare_output_dir

    try:
        return prepare_output_dir(path)
    except OutputError as e:
        raise CliError(str(e), EXIT_ENV) from e


def _out_file(path) -> Path:
    from wbc_jax.runinfo import OutputError, prepare_output_file

    try:
        return prepare_output_file(path)
    except OutputError as e:
        raise CliError(str(e), EXIT_ENV) from e


def _run_recorded(out_dir, argv, args, job, record_name="run.json"):
    """Run ``job()`` (returns ``(exit_code, extra dict)``) with the run record of ``out_dir``."""
    from wbc_jax.runinfo import RunRecord

    opts = {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "func"}
    rec = RunRecord(out_dir, argv, opts, name=record_name).start()
    try:
        code, extra = job()
    except CliError as e:
        rec.finish(e.code, error=str(e))
        raise
    except BaseException as e:
        rec.finish(EXIT_INTERRUPTED if isinstance(e, KeyboardInterrupt) else EXIT_FAILED,
                   error=f"{type(e).__name__}: {e}")
        raise
    rec.finish(code, **(extra or {}))
    return code


# --- models ------------------------------------------------------------------------------------------

def _models_list(args, argv):
    from wbc_jax.errors import ModelError
    from wbc_jax.robot.description import all_descriptions

    for d in all_descriptions():
        try:
            names = d.robot_names()
        except ModelError as e:
            raise CliError(str(e), EXIT_ENV) from None
        for n in names:
            print(n)
    return EXIT_OK


def _models_build(args, argv):
    from wbc_jax.robot.generate import SCENES

    robots = [_check_robot(args.robot)]
    out = _out_dir(args.out)

    def job():
        from wbc_jax.robot.generate import generate

        written = []
        scenes = SCENES if args.scene == "all" else (args.scene,)
        for r in robots:
            for sc in scenes:
                xml = generate(r, scene=sc, locked_joints=args.lock or None)
                stem = Path(r).stem
                path = out / f"{stem}{'' if sc == 'none' else '_' + sc}.xml"
                path.write_text(xml)
                written.append(path.name)
                print(f"wrote {path}")
        return EXIT_OK, {"written": written}

    return _run_recorded(out, argv, args, job)


def inspect_robot(robot) -> dict:
    """Joints, frames, F/T sensors, F/T sub-trees and mass of a loaded robot (a JSON-able dict)."""
    import mujoco
    import numpy as np

    from wbc_jax.dynamics import total_mass
    from wbc_jax.estimation.subtrees import subtree_partition

    m = robot.mj_model
    joints = []
    for name in robot.joint_names:
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        joints.append({"name": name, "limits_rad": m.jnt_range[j].tolist() if m.jnt_limited[j] else None,
                       "damping": float(m.dof_damping[m.jnt_dofadr[j]])})
    part = subtree_partition(robot)
    body = lambda b: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(b))  # noqa: E731
    subtrees = []
    for k, name in enumerate(part.names):
        members = part.members(k)
        subtrees.append({"root": name, "bodies": [body(b) for b in members],
                         "mass_kg": float(np.sum(m.body_mass[members]))})
    return {"name": robot.name, "floating_base": bool(robot.floating_base), "nv": int(robot.nv),
            "n_joints": int(robot.n_joints), "mass_kg": float(np.asarray(total_mass(robot))),
            "joints": joints, "bodies": list(robot.body_names), "frames": list(robot.frame_names),
            "ft_sensors": [{"name": s.name, "frame": s.frame, "parent_body": s.parent_body,
                            "child_body": s.child_body, "measure_direction": s.measure_direction}
                           for s in robot.ft_sensors],
            "subtrees": subtrees}


def _models_inspect(args, argv):
    import json

    _check_robot(args.robot)
    if args.out:
        _out_file(args.out)
    import wbc_jax

    robot = wbc_jax.load_robot(args.robot)
    info = inspect_robot(robot)
    if args.out:
        Path(args.out).write_text(json.dumps(info, indent=2) + "\n")
    print(f"robot {info['name']}: {info['n_joints']} joints, nv = {info['nv']}, mass {info['mass_kg']:.4f} kg, "
          f"{len(info['bodies'])} bodies, {len(info['frames'])} frames")
    print("joints: " + ", ".join(j["name"] for j in info["joints"]))
    print("F/T sensors: " + ", ".join(f"{s['name']} ({s['parent_body']} | {s['child_body']})"
                                      for s in info["ft_sensors"]))
    print(f"sub-trees at the F/T sensors ({len(info['subtrees'])}):")
    for s in info["subtrees"]:
        print(f"  {s['root']}: {len(s['bodies'])} bodies, {s['mass_kg']:.3f} kg")
    print("frames: " + ", ".join(info["frames"]))
    if args.out:
        print(f"wrote {args.out}")
    return EXIT_OK


# --- run ---------------------------------------------------------------------------------------------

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
            _check_file(v, f"{opt} file")
    if args.torque_ks != "plant":
        try:
            float(args.torque_ks)
        except ValueError:
            raise CliError(f"--torque-ks must be 'plant' or a number, got {args.torque_ks!r}", EXIT_USAGE) from None


def _closed_loop_job(module, args, argv):
    _check_robot(args.robot)
    _positive(args, "batch", "duration", "render_frames")
    _positive(args, "gif_frames", "ft_noise", allow_zero=("gif_frames", "ft_noise"))
    _check_actuation_options(args)
    _check_with(module.check_arguments, args)  # the experiment's own options
    _apply_device_and_precision(args)
    out = _out_dir(args.out)
    args.float32 = args.precision == "float32"
    args.progress = False if args.no_progress else None

    def job():
        try:
            metrics = module.run(args)
        except SystemExit as e:  # a bad parameter file is reported by the experiment as SystemExit("error: ...")
            if isinstance(e.code, str):
                raise CliError(e.code.removeprefix("error: "), EXIT_INPUT) from None
            raise
        fell = bool(metrics.get("fell"))
        if fell:
            print("the robot fell (metrics.json: fell = true)", file=sys.stderr)
        return (EXIT_FAILED if fell else EXIT_OK), {"metrics": "metrics.json", "fell": fell}

    return _run_recorded(out, argv, args, job)


def _run_double_support(args, argv):
    from experiments import double_support

    return _closed_loop_job(double_support, args, argv)


def _run_four_contacts(args, argv):
    from experiments import four_contacts

    return _closed_loop_job(four_contacts, args, argv)


def _run_counterexample(args, argv):
    _positive(args, "n_taus")
    if args.n_taus < 3:
        raise CliError("--n-taus must be >= 3 (a sweep needs a flat and a tipping torque)", EXIT_USAGE)
    _apply_device_and_precision(args)
    out = _out_dir(args.out)

    def job():
        import json

        from experiments import counterexample as C

        C.main(["--out", str(out), "--n-taus", str(args.n_taus)] + (["--no-plot"] if args.no_plot else []))
        m = json.loads((out / "metrics.json").read_text())
        ok = bool(m["gcop_inside_support_hull"] and m["sim_feet_tip_inward_above_bound"])
        if not ok:
            print("the counterexample's checks failed (metrics.json)", file=sys.stderr)
        return (EXIT_OK if ok else EXIT_FAILED), {"metrics": "metrics.json"}

    return _run_recorded(out, argv, args, job)


def _check_with(check, *args):
    """``check(*args)``'s ``ValueError`` as a usage error."""
    try:
        check(*args)
    except ValueError as e:
        raise CliError(str(e), EXIT_USAGE) from None


def _run_actuation_study(args, argv):
    _check_robot(args.robot)
    _positive(args, "duration", "log_duration")
    from experiments.double_support import check_arguments

    _check_with(check_arguments, args)  # as `python -m experiments.actuation_study` checks its options
    _apply_device_and_precision(args)
    out = _out_dir(args.out)

    def job():
        from experiments import actuation_study

        extra = sum((["--" + k.replace("_", "-"), str(v)] for k, v in (
            ("duration", args.duration), ("log_duration", args.log_duration), ("ft_noise", args.ft_noise))
            if v is not None), [])
        actuation_study.main(["--out", str(out), "--robot", args.robot, "--true-motor-seed", str(args.seed)] + extra)
        return EXIT_OK, {}

    return _run_recorded(out, argv, args, job)


def _run_estimation_noise(args, argv):
    _positive(args, "cases")
    _positive(args, "sigma_force", "sigma_torque", allow_zero=("sigma_force", "sigma_torque"))
    _apply_device_and_precision(args)
    out = _out_dir(args.out)

    def job():
        import json

        from experiments import estimation_noise

        res = estimation_noise.run(args.cases, args.sigma_force, args.sigma_torque, seed=args.seed)
        (out / "metrics.json").write_text(json.dumps(res, indent=2) + "\n")
        print(f"force error median {res['force_error_N']['median']:.3g} N; wrote {out / 'metrics.json'}")
        return EXIT_OK, {"metrics": "metrics.json"}

    return _run_recorded(out, argv, args, job)


# --- sweep -------------------------------------------------------------------------------------------

SWEEP_HELP = """usage: wbc-jax sweep [--design default|FILE] [--size N] [--out DIR] [...]

Run a batched parameter sweep of the closed loop from a design (forwarded to
python -m experiments.sweep; its own --help lists every option). The sweep writes
DIR/summary.json and its chunk files; wbc-jax adds DIR/run.json.
"""


def _sweep(argv_rest, argv):
    import importlib

    try:
        sweep = importlib.import_module("experiments.sweep")
    except ModuleNotFoundError as e:
        if e.name in ("experiments.sweep", "experiments"):
            if any(a in ("-h", "--help") for a in argv_rest):
                print(SWEEP_HELP + "\n" + _epilog("wbc-jax sweep --design default --size 8 --out results/sweep"))
                return EXIT_OK
            raise CliError("wbc-jax sweep: this installation has no experiments.sweep module", EXIT_ENV) from None
        raise
    if any(a in ("-h", "--help") for a in argv_rest):
        print("wbc-jax sweep: forwards to python -m experiments.sweep\n\n"
              + _epilog("wbc-jax sweep --design default --size 8 --out results/sweep") + "\n")
        return _call_main(sweep.main, argv_rest)
    out = None
    for i, a in enumerate(argv_rest):
        if a == "--out" and i + 1 < len(argv_rest):
            out = argv_rest[i + 1]
        elif a.startswith("--out="):
            out = a.split("=", 1)[1]
    if "--design" in argv_rest:
        d = argv_rest[argv_rest.index("--design") + 1] if argv_rest.index("--design") + 1 < len(argv_rest) else None
        if d is not None and d != "default":
            _check_file(d, "design file")
    if out is None:
        return _call_main(sweep.main, argv_rest)
    out_dir = _out_dir(out)
    ns = argparse.Namespace(forwarded=list(argv_rest))
    return _run_recorded(out_dir, argv, ns, lambda: (_call_main(sweep.main, argv_rest), {}),
                         record_name="run.json")


def _call_main(fn, argv):
    """Call a module's ``main(argv)``; its return value or ``SystemExit`` code as an exit code."""
    try:
        r = fn(list(argv))
    except SystemExit as e:
        if isinstance(e.code, str):
            raise CliError(e.code.removeprefix("error: "), EXIT_INPUT) from None
        return int(e.code or 0)
    return int(r) if isinstance(r, int) and not isinstance(r, bool) else EXIT_OK


# --- identify ----------------------------------------------------------------------------------------

def _record_beside(out_file: Path) -> tuple[Path, str]:
    return out_file.parent, out_file.stem + ".run.json"


def _identify_simulate_dataset(args, argv):
    _check_robot(args.robot)
    _positive(args, "duration", "trajectories", "record_every")
    _positive(args, "held_out", allow_zero=("held_out",))
    _apply_device_and_precision(args)
    out = _out_file(args.out)
    folder, rec = _record_beside(out)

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

    return _run_recorded(folder, argv, args, job, record_name=rec)


def prescribed_motion_dataset(plant, excitations, duration, record_every=10, gap=1.0):
    """:func:`identification.excitation.prescribed_motion_dataset`; a too short ``--duration`` is
    a usage error."""
    from identification import excitation as X

    try:
        return X.prescribed_motion_dataset(plant, excitations, duration, record_every, gap)
    except ValueError as e:
        raise CliError(f"--duration: {e}", EXIT_USAGE) from None


def _identify_inertial(args, argv):
    _check_file(args.data, "dataset")
    _check_robot(args.robot)
    _apply_device_and_precision(args)
    out = _out_file(args.out)
    folder, rec = _record_beside(out)

    def job():
        from identification import inertial as I

        fwd = ["--data", str(args.data), "--robot", args.robot, "--out", str(out), "--method", args.method]
        if args.blocks:
            fwd += ["--blocks", args.blocks]
        if args.condition != "auto":
            fwd += ["--condition", args.condition]
        if args.drop_nonfinite:
            fwd.append("--drop-nonfinite")
        code = _call_main(I.main, fwd)
        if code == 2:  # the module's status for bad input (its one-line message is printed)
            return EXIT_INPUT, {"error": f"bad input data ({args.data})"}
        return code, {"parameters": out.name}

    return _run_recorded(folder, argv, args, job, record_name=rec)


def _identify_simulate_log(args, argv):
    _check_robot(args.robot)
    _positive(args, "duration", "velocity_noise", "torque_noise_frac", allow_zero=("velocity_noise",
                                                                                    "torque_noise_frac"))
    _apply_device_and_precision(args)
    out = _out_file(args.out)
    folder, rec = _record_beside(out)

    def job():
        import jax
        import numpy as np

        import wbc_jax
        from identification import motors as IM
        from wbc_jax import actuation as A

        robot = wbc_jax.load_robot(args.robot)
        tr = IM.transmission_for_robot(robot)
        nominal = A.nominal_coefficients(tr.motor_names)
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

    return _run_recorded(folder, argv, args, job, record_name=rec)


def _identify_motors(args, argv):
    _check_file(args.log, "motor log")
    _check_robot(args.robot)
    _apply_device_and_precision(args)
    out = _out_file(args.out)
    folder, rec = _record_beside(out)

    def job():
        from identification import motors as IM

        fwd = ["--log", str(args.log), "--robot", args.robot, "--out", str(out), "--method", args.method,
               "--min-speed", str(args.min_speed)]
        if args.torque_noise_std is not None:
            fwd += ["--torque-noise-std", str(args.torque_noise_std)]
        if args.drop_nonfinite:
            fwd.append("--drop-nonfinite")
        code = _call_main(IM.main, fwd)
        if code == 2:
            return EXIT_INPUT, {"error": f"bad input data ({args.log})"}
        return code, {"parameters": out.name}

    return _run_recorded(folder, argv, args, job, record_name=rec)


# --- bench -------------------------------------------------------------------------------------------

def _bench_dynamics(args, argv):
    _check_robot(args.robot)
    if any(b < 1 for b in args.batch):
        raise CliError("--batch sizes must be >= 1", EXIT_USAGE)
    _apply_device_and_precision(args)
    out = _out_dir(args.out)

    def job():
        from experiments import dynamics_benchmark

        fwd = ["--robot", args.robot, "--batch", *map(str, args.batch), "--dtype", args.precision,
               "--out", str(out / "dynamics_benchmark.json")]
        if args.repeats:
            fwd += ["--repeats", str(args.repeats)]
        for flag in ("no_peer", "no_split", "no_estimation", "no_single"):
            if getattr(args, flag):
                fwd.append("--" + flag.replace("_", "-"))
        return _call_main(dynamics_benchmark.main, fwd), {"results": "dynamics_benchmark.json"}

    return _run_recorded(out, argv, args, job)


def _bench_closed_loop(args, argv):
    _check_robot(args.robot)
    _positive(args, "duration")
    _apply_device_and_precision(args)
    out = _out_dir(args.out)

    def job():
        from experiments import closed_loop_benchmark

        fwd = ["--experiment", args.experiment.replace("-", "_"), "--robot", args.robot,
               "--batches", ",".join(map(str, args.batch)), "--duration", str(args.duration),
               "--chunk", str(args.chunk), "--out", str(out / "closed_loop_benchmark.json")]
        if args.precision == "float32":
            fwd.append("--float32")
        return _call_main(closed_loop_benchmark.main, fwd), {"results": "closed_loop_benchmark.json"}

    return _run_recorded(out, argv, args, job)


def _bench_identification(args, argv):
    _check_robot(args.robot)
    _positive(args, "samples", "trajectories")
    _apply_device_and_precision(args)
    out = _out_dir(args.out)

    def job():
        from identification import benchmark

        fwd = ["--robot", args.robot, "--samples", str(args.samples), "--trajectories", str(args.trajectories),
               "--held-out", str(args.held_out), "--contact-cases", str(args.contact_cases), "--seed", str(args.seed),
               "--simulator", args.simulator, "--out", str(out / "inertial_benchmark.json")]
        return _call_main(benchmark.main, fwd), {"results": "inertial_benchmark.json"}

    return _run_recorded(out, argv, args, job)


def _bench_loop_components(args, argv):
    _check_robot(args.robot)
    from experiments import loop_components_benchmark

    cases = [c for c in (args.cases or "").split(",") if c]
    _check_with(loop_components_benchmark.selected_cases, cases)
    _apply_device_and_precision(args)
    out = _out_dir(args.out)

    def job():
        fwd = ["--robot", args.robot, "--batches", ",".join(map(str, args.batch)),
               "--out", str(out / "loop_components.json")] + (["--cases", ",".join(cases)] if cases else [])
        if args.precision == "float32":
            fwd.append("--float32")
        return _call_main(loop_components_benchmark.main, fwd), {"results": "loop_components.json"}

    return _run_recorded(out, argv, args, job)


# --- render ------------------------------------------------------------------------------------------

def _render(args, argv):
    from wbc_jax.render import RenderError, load_rollout, render_rollout

    _positive(args, "frames", "width", "height")
    _positive(args, "gif_frames", allow_zero=("gif_frames",))
    run_dir = Path(args.run_dir)
    try:
        load_rollout(run_dir)
    except RenderError as e:
        raise CliError(str(e), EXIT_INPUT) from e
    _out_dir(run_dir)
    try:
        res = render_rollout(run_dir, frames=args.frames, gif_frames=args.gif_frames, width=args.width,
                             height=args.height)
    except RenderError as e:
        raise CliError(str(e), EXIT_ENV) from e
    print(f"wrote {res['filmstrip']}" + (f" and {res['gif']}" if res["gif"] else "") + f" (OpenGL: {res['backend']})")
    return EXIT_OK


# --- the parser --------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    top = _Parser(prog=PROG, description=__doc__.split("\n\n")[0] + "\n\n" + textwrap.dedent(
        __doc__.split("\n\n")[1]), epilog=textwrap.fill(EXIT_CODES_TEXT, 92))
    sub = top.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    # models
    pm = sub.add_parser("models", help="list, build and inspect robot models",
                        description="Robot models: the described robots, their generated MJCF, their structure.")
    ms = pm.add_subparsers(dest="action", metavar="ACTION", parser_class=_Parser)
    p = ms.add_parser("list", help="list the described robots", description="List the robots of the robot descriptions (models/*.toml).",
                      epilog=_epilog("wbc-jax models list"))
    p.set_defaults(func=_models_list)
    p = ms.add_parser("build", help="write the generated MJX-ready MJCF of a robot",
                      description="Generate the MJX-ready MJCF of a robot (free base, F/T sensors as MuJoCo "
                                  "sensors, collision geometry, a scene) and write it as a self-contained file.",
                      epilog=_epilog("wbc-jax models build --robot iCubGazeboV2_5 --scene table --out models/build",
                                     "Writes OUT/<robot>_<scene>.xml (loadable without icub-models: "
                                     "--robot OUT/<robot>_<scene>.xml) and OUT/run.json."))
    _add_robot(p)
    p.add_argument("--scene", choices=("flat", "table", "none", "all"), default="flat", help="default flat")
    p.add_argument("--lock", nargs="*", default=None, help="joints or groups (neck, wrists, torso) locked at 0")
    p.add_argument("--out", default="models/build", help="output folder (default models/build)")
    p.set_defaults(func=_models_build)
    p = ms.add_parser("inspect", help="joints, frames, F/T sensors, sub-trees and mass of a robot",
                      description="Print the joints, frames, F/T sensors, the sub-trees the F/T sensors cut the "
                                  "body tree into, and the mass of a robot; optionally as JSON.",
                      epilog=_epilog("wbc-jax models inspect --robot iCubGazeboV2_5 --out "
                                     "results/models/iCubGazeboV2_5.json"))
    _add_robot(p, required=True)
    p.add_argument("--out", default=None, help="also write the description as JSON to this file")
    p.set_defaults(func=_models_inspect)

    # run
    pr = sub.add_parser("run", help="the paper's experiments and the project's studies",
                        description="Run an experiment; each writes metrics.json, plots, logs and run.json "
                                    "into --out.")
    rs = pr.add_subparsers(dest="experiment", metavar="EXPERIMENT", parser_class=_Parser)
    from experiments import double_support, four_contacts

    p = rs.add_parser("double-support", help="§4.4 first experiment: CoM sinusoid on both feet (Fig. 7-8)",
                      description="Paper §4.4, first experiment: the iCub balances on both feet while its CoM "
                                  "follows a 0.02 m, 0.15 Hz sinusoid (eq. 18) sideways; MJX plant at 1 kHz, "
                                  "controller at 100 Hz.",
                      epilog=_epilog("wbc-jax run double-support --out results/double_support",
                                     "Writes OUT/metrics.json, OUT/double_support.png (Fig. 7-8 analogues), "
                                     "OUT/logs.npz, OUT/scene.mjb, OUT/filmstrip.png and OUT/rollout.gif (batch 1, "
                                     "unless --no-render) and OUT/run.json. Exit 1 if the robot fell."))
    _add_robot(p)
    _add_common(p, "results/double_support")
    _add_progress(p)
    double_support.add_arguments(p)
    p.set_defaults(func=_run_double_support)
    p = rs.add_parser("four-contacts", help="§4.4 second experiment: feet and forearms on a table (Fig. 9-10)",
                      description="Paper §4.4, second experiment: the iCub lowers its arms onto a table; the skin "
                                  "drives the FSM S1-S5 and the arm contacts are force-regulated (f_d).",
                      epilog=_epilog("wbc-jax run four-contacts --out results/four_contacts",
                                     "Writes OUT/metrics.json, OUT/four_contacts.png (Fig. 9-10 analogues), "
                                     "OUT/logs.npz, OUT/scene.mjb, OUT/filmstrip.png and OUT/rollout.gif (batch 1, "
                                     "unless --no-render) and OUT/run.json. Runs in float64. Exit 1 if the robot "
                                     "fell."))
    _add_robot(p)
    _add_common(p, "results/four_contacts", precisions=("float64",))
    _add_progress(p)
    four_contacts.add_arguments(p)
    p.set_defaults(func=_run_four_contacts)
    p = rs.add_parser("counterexample", help="Appendix B: the global CoP stays inside while both feet tip",
                      description="The counterexample of Appendix B: statics, pivoting dynamics and an MJX "
                                  "sweep of the two-feet linkage; the bound tau = m g l / 6.",
                      epilog=_epilog("wbc-jax run counterexample --out results/counterexample",
                                     "Writes OUT/metrics.json, OUT/counterexample.png and OUT/run.json. Runs in "
                                     "float64. Exit 1 if a check fails (GCoP outside the hull, feet not tipping "
                                     "inward)."))
    p.add_argument("--n-taus", type=int, default=41, help="batch size of each MJX sweep (default 41)")
    p.add_argument("--no-plot", action="store_true")
    _add_common(p, "results/counterexample", batch=False, seed=False, precisions=("float64",))
    p.set_defaults(func=_run_counterexample)
    p = rs.add_parser("actuation-study", help="closed-loop torque control through the motors: how well must "
                                              "the motor coefficients be known",
                      description="The double-support experiment through the motor model (eq. 3-4) with true, "
                                  "nominal, wrong and fitted controller coefficients, in one batched rollout.",
                      epilog=_epilog("wbc-jax run actuation-study --out results/actuation_study",
                                     "Writes OUT/actuation_study.json (and .md), the motor parameter files, the "
                                     "simulated motor log and OUT/run.json; --seed is the seed of the plant's true "
                                     "coefficients."))
    _add_robot(p)
    _add_common(p, "results/actuation_study", batch=False, precisions=("float64",))
    p.add_argument("--duration", type=float, default=None, help="simulated seconds (default 21.5)")
    p.add_argument("--log-duration", type=float, default=None, help="s of simulated excitation log (default 60)")
    p.add_argument("--ft-noise", type=float, default=None, help="F/T force noise std (N)")
    p.set_defaults(func=_run_actuation_study)
    p = rs.add_parser("estimation-noise", help="external-wrench estimation error under F/T noise",
                      description="External-wrench and joint-torque estimation error under F/T noise over random "
                                  "MuJoCo cases (wrenches on both feet and both forearms).",
                      epilog=_epilog("wbc-jax run estimation-noise --cases 200 --out results/estimation_noise"))
    p.add_argument("--cases", type=int, default=1000)
    p.add_argument("--sigma-force", type=float, default=0.5, help="F/T force noise std, N")
    p.add_argument("--sigma-torque", type=float, default=0.02, help="F/T torque noise std, N m")
    _add_common(p, "results/estimation_noise", batch=False, precisions=("float64",))
    p.set_defaults(func=_run_estimation_noise)

    # sweep: parsed by experiments.sweep itself
    sub.add_parser("sweep", help="a batched parameter sweep from a design file (experiments.sweep)",
                   add_help=False)

    # identify
    pi = sub.add_parser("identify", help="inertial and motor identification (and simulated data to try them)",
                        description="Identification: inertial parameters from a dataset, motor coefficients "
                                    "from a log, and simulated datasets and logs to try them on.")
    is_ = pi.add_subparsers(dest="action", metavar="ACTION", parser_class=_Parser)
    p = is_.add_parser("simulate-dataset", help="a simulated identification dataset (pole plant, Fourier "
                                                "excitation, sensor noise)",
                       description="Simulate an inertial-identification dataset: the robot on a pole with "
                                   "parameters perturbed from CAD, random Fourier excitations in MJX, F/T and "
                                   "encoder noise.",
                       epilog=_epilog("wbc-jax identify simulate-dataset --robot iCubGazeboV2_5 --out "
                                      "results/id/data.npz",
                                      "Writes OUT (the fitting trajectories), OUT_heldout.npz, OUT_truth.json "
                                      "(true and CAD parameters) and OUT.run.json (stem of OUT)."))
    _add_robot(p)
    p.add_argument("--out", required=True, help="dataset file (.npz)")
    p.add_argument("--trajectories", type=int, default=4, help="fitting trajectories (default 4)")
    p.add_argument("--held-out", type=int, default=2, help="held-out trajectories (default 2)")
    p.add_argument("--duration", type=float, default=2.5, help="s per trajectory (default 2.5)")
    p.add_argument("--record-every", type=int, default=10, help="plant steps per sample (default 10: 100 Hz)")
    p.add_argument("--noise-free", action="store_true")
    p.add_argument("--simulator", choices=("mjx", "prescribed"), default="mjx",
                   help="mjx (default): the plant tracks the excitation in MJX (F/T, joint torques, base wrench); "
                        "prescribed: the exact excitation motion, F/T from MuJoCo C inverse dynamics (no compilation)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto")
    p.set_defaults(func=_identify_simulate_dataset, precision="float64", _precisions=("float64",))
    p = is_.add_parser("inertial", help="fit the inertial parameters from a dataset",
                       description="Fit the inertial parameters of a robot from a dataset (.npz, keys in "
                                   "identification.inertial): base parameters and a physically consistent fit.",
                       epilog=_epilog("wbc-jax identify inertial --data results/id/data.npz --robot iCubGazeboV2_5 "
                                      "--out results/id/params.json",
                                      "Writes the parameter file (load it with wbc_jax.load_robot(name, "
                                      "parameters=FILE)) and <stem>.run.json beside it. A dataset to try: wbc-jax "
                                      "identify simulate-dataset."))
    p.add_argument("--data", required=True, help="dataset (.npz)")
    _add_robot(p, required=True)
    p.add_argument("--out", required=True, help="output parameter file (.json)")
    p.add_argument("--method", choices=("physical", "base"), default="physical")
    p.add_argument("--blocks", default=None, help="comma-separated measurement blocks (default: all in the data)")
    p.add_argument("--condition", choices=("auto", "fixed", "floating"), default="auto")
    p.add_argument("--drop-nonfinite", action="store_true")
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto")
    p.set_defaults(func=_identify_inertial, precision="float64", _precisions=("float64",))
    p = is_.add_parser("simulate-log", help="a simulated motor log (velocity sweeps through the true motor model)",
                       description="Simulate a motor-identification log: velocity sweeps of every motor through "
                                   "motor coefficients perturbed from the nominal ones, with sensor noise.",
                       epilog=_epilog("wbc-jax identify simulate-log --robot iCubGazeboV2_5 --out "
                                      "results/id/motor_log.npz",
                                      "Writes OUT, OUT_truth.json (the true coefficients) and <stem>.run.json."))
    _add_robot(p)
    p.add_argument("--out", required=True, help="log file (.npz)")
    p.add_argument("--duration", type=float, default=40.0, help="s of log at 100 Hz (default 40)")
    p.add_argument("--spread", type=float, default=0.3, help="true = nominal x U[1-spread, 1+spread]")
    p.add_argument("--velocity-noise", type=float, default=0.01, help="rad/s std (default 0.01)")
    p.add_argument("--torque-noise-frac", type=float, default=0.01, help="x stall torque, N m std (default 0.01)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto")
    p.set_defaults(func=_identify_simulate_log, precision="float64", _precisions=("float64",))
    p = is_.add_parser("motors", help="fit the motor coefficients of eq. 3 from a log",
                       description="Fit kt, kvp, kvn, kcp, kcn of every motor of a log (.npz, keys in "
                                   "identification.motors) by least squares; unidentifiable coefficients are "
                                   "reported, not invented.",
                       epilog=_epilog("wbc-jax identify motors --log results/id/motor_log.npz --robot "
                                      "iCubGazeboV2_5 --out results/id/motor_params.json",
                                      "Writes the parameter file (--motor-params of run double-support) and "
                                      "<stem>.run.json beside it. A log to try: wbc-jax identify simulate-log."))
    p.add_argument("--log", required=True, help="motor log (.npz)")
    _add_robot(p, required=True)
    p.add_argument("--out", required=True, help="output parameter file (.json)")
    p.add_argument("--method", choices=("least_squares", "gradient"), default="least_squares")
    p.add_argument("--min-speed", type=float, default=0.05, help="rad/s; slower samples are left out")
    p.add_argument("--torque-noise-std", type=float, default=None, help="N m; removes the noise bias of kt")
    p.add_argument("--drop-nonfinite", action="store_true")
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto")
    p.set_defaults(func=_identify_motors, precision="float64", _precisions=("float64",))

    # bench
    pb = sub.add_parser("bench", help="benchmarks: dynamics, closed loop, identification, loop components",
                        description="Benchmarks; each writes its JSON and run.json into --out.")
    bs = pb.add_subparsers(dest="bench", metavar="BENCHMARK", parser_class=_Parser)
    p = bs.add_parser("dynamics", help="jit(vmap(whole_body_bundle)) against mjx.forward",
                      description="Time the whole-body bundle (M, h, sole Jacobians, centroidal matrix) against "
                                  "mjx.forward at several batch sizes, compilation apart; batched estimation.",
                      epilog=_epilog("wbc-jax bench dynamics --batch 1 64 --out results/bench_dynamics"))
    _add_robot(p)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 64, 1024, 8192], help="batch sizes")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--no-peer", action="store_true", help="skip mjx.forward")
    p.add_argument("--no-split", action="store_true", help="skip the per-stage split")
    p.add_argument("--no-estimation", action="store_true", help="skip the estimation benchmark")
    p.add_argument("--no-single", action="store_true", help="skip the unbatched single-call timings")
    _add_common(p, "results/bench_dynamics", batch=False, seed=False, default_precision="float32")
    p.set_defaults(func=_bench_dynamics)
    p = bs.add_parser("closed-loop", help="closed-loop throughput (simulated s per wall s)",
                      description="Closed-loop throughput at several batch sizes, every robot with its own gains.",
                      epilog=_epilog("wbc-jax bench closed-loop --batch 1 8 --duration 0.5 --chunk 8 --out "
                                     "results/bench_closed_loop"))
    _add_robot(p)
    p.add_argument("--experiment", choices=("double-support", "four-contacts"), default="double-support")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 4096], help="batch sizes")
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--chunk", type=int, default=0, help="robots per sequential vmapped chunk (0: whole batch)")
    _add_common(p, "results/bench_closed_loop", batch=False, seed=False)
    p.set_defaults(func=_bench_closed_loop)
    p = bs.add_parser("identification", help="inertial identification on a simulated dataset",
                      description="The inertial identification benchmark: simulated dataset, fits, held-out "
                                  "error, contact-wrench estimation with the identified model.",
                      epilog=_epilog("wbc-jax bench identification --samples 2000 --trajectories 4 --out "
                                     "results/bench_identification"))
    _add_robot(p)
    p.add_argument("--samples", type=int, default=10000)
    p.add_argument("--trajectories", type=int, default=10)
    p.add_argument("--held-out", type=int, default=2)
    p.add_argument("--contact-cases", type=int, default=200)
    p.add_argument("--simulator", choices=("mjx", "prescribed"), default="mjx",
                   help="mjx (default): the plant tracks the excitation in MJX; prescribed: the exact excitation "
                        "motion, F/T from MuJoCo C inverse dynamics (no compilation)")
    _add_common(p, "results/bench_identification", batch=False, precisions=("float64",))
    p.set_defaults(func=_bench_identification)
    p = bs.add_parser("loop-components", help="where the closed loop's time goes (plant, controller, SVDs)",
                      description="Time the plant step, the controller step and the SVDs of the controller.",
                      epilog=_epilog("wbc-jax bench loop-components --batch 1 --out results/bench_loop_components"))
    _add_robot(p)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 4096], help="batch sizes")
    p.add_argument("--cases", default=None, help="comma-separated cases (names or prefixes: plant_step, "
                   "control_step, svd_18x50, ...); default all")
    _add_common(p, "results/bench_loop_components", batch=False, seed=False)
    p.set_defaults(func=_bench_loop_components)

    # render
    p = sub.add_parser("render", help="filmstrip PNG and GIF of a saved rollout",
                       description="Render a saved rollout (a run folder of run double-support / four-contacts): "
                                   "a filmstrip PNG and a GIF with the contact forces and CoPs drawn; headless "
                                   "(EGL, else OSMesa; MUJOCO_GL to choose).",
                       epilog=_epilog("wbc-jax render results/four_contacts --frames 6",
                                      "Writes RUN_DIR/filmstrip.png and RUN_DIR/rollout.gif."))
    p.add_argument("run_dir", help="run folder holding scene.mjb and logs.npz")
    p.add_argument("--frames", type=int, default=6, help="frames of the filmstrip (default 6)")
    p.add_argument("--gif-frames", type=int, default=60, help="frames of the GIF (0: no GIF; default 60)")
    p.add_argument("--width", type=int, default=360)
    p.add_argument("--height", type=int, default=480)
    p.set_defaults(func=_render)
    return top


def _dispatch(argv):
    if argv and argv[0] == "sweep":
        return _sweep(argv[1:], argv)
    parser = build_parser()
    if not argv:
        parser.print_help()
        return EXIT_USAGE
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):  # a group without its action
        group = parser._subparsers._group_actions[0].choices[argv[0]]
        choices = sorted(group._subparsers._group_actions[0].choices) if group._subparsers else []
        raise CliError(f"{PROG} {argv[0]}: give one of {', '.join(choices)} (see {PROG} {argv[0]} --help)",
                       EXIT_USAGE)
    return args.func(args, argv)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return int(_dispatch(argv) or 0)
    except SystemExit as e:  # --help (code 0)
        return int(e.code or 0) if not isinstance(e.code, str) else EXIT_FAILED
    except CliError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:  # noqa: BLE001 - one line unless asked for the traceback
        from wbc_jax.errors import WbcError

        if os.environ.get("WBC_JAX_DEBUG"):
            raise
        if isinstance(e, WbcError):
            print(f"error: {e}".splitlines()[0], file=sys.stderr)
            return EXIT_INPUT
        print(f"error: {type(e).__name__}: {e}".splitlines()[0] + " (WBC_JAX_DEBUG=1 for the traceback)",
              file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
