"""Closed-loop torque control through the motors: how well must the motor coefficients be known?

    python -m experiments.actuation_study --out DIR [--duration 21.5] [--true-motor-seed 0]
                                          [--true-motor-spread 0.3] [--log-duration 60]
                                          [--velocity-noise 0.01] [--torque-noise-frac 0.01]
                                          [--ft-noise 0] [--ft-noise-torque T]

The double-support experiment of :mod:`experiments.double_support` (CoM sinusoid of eq. 18)
with the motor plant (:class:`wbc_jax.actuation.MotorActuation`): the plant's *true*
coefficients are the nominal ones times independent factors uniform in ``[1 - spread,
1 + spread]`` (seeded; written to ``DIR/true_motor_parameters.json``), the plant's Coulomb
sign is smoothed by :func:`wbc_jax.actuation.stable_plant_k_s`, and the controller's eq. 4
uses that same smoothing (so the coefficients are its only motor-model error). One batched
rollout runs the rows, each with other controller coefficients:

* ``a_true``: the true coefficients;
* ``b_nominal``: the nominal ones (each off the true one by up to ``spread``);
* ``b_true_x1.3`` / ``b_true_x0.7``: every true coefficient 30 % too high / too low;
* ``c_fitted``: fitted by :mod:`identification.motors` from a simulated log of the same
  true plant (``DIR/motor_log.npz``): the velocity sweeps of
  :func:`identification.motors.velocity_sweep` (0.05 to 1.5 rad/s, both directions, every
  motor, ``--log-duration`` s at 100 Hz) under a torque excitation of 30 % of each motor's
  stall torque, the plant's own sign smoothing, white noise of ``--velocity-noise`` rad/s on
  the joint velocities and ``--torque-noise-frac`` times the stall torque (N m) on the joint
  torques; least squares with the torque-noise bias correction
  (:func:`identification.motors.fit_motor_log`), written to ``DIR/fitted_motor_parameters.json`` and loaded
  back through :func:`wbc_jax.actuation.make_motor_actuation`.

``--diagnostics`` adds rows that take the true coefficients apart from one change each, to
see what limits the torque tracking: ``d_true_plant_acceleration`` (the estimator fed the
plant's own accelerations instead of finite differences: no estimation error),
``d_true_friction_x0.98`` (the four friction coefficients 2 % low: a slight
under-compensation), ``d_true_k_s_50`` (eq. 4's sign smoothing at the
:class:`~wbc_jax.actuation.TorqueControlGains` default of 50 s/rad instead of the plant's).

Writes ``DIR/actuation_study.json`` (per row: the metrics of
:func:`experiments.double_support.evaluate`, among them ``torque_tracking_rms_Nm``,
``torque_estimation_rms_Nm`` and ``com_rms_error_m``, and the relative error of the
controller's coefficients against the true ones) and ``DIR/actuation_study.md`` (the table),
and ``DIR/logs.npz`` (per row, time first: ``t``, ``com``, ``com_des``, ``tau``,
``tau_applied``, ``tau_hat``, ``voltage``, ``base_height``).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax._jsonfile import write_report

ROWS = ("a_true", "b_nominal", "b_true_x1.3", "b_true_x0.7", "c_fitted")
DIAGNOSTIC_ROWS = ("d_true_plant_acceleration", "d_true_friction_x0.98", "d_true_k_s_50")
LABELS = {"a_true": "(a) true coefficients", "b_nominal": "(b) nominal (true = nominal x U[0.7, 1.3])",
          "b_true_x1.3": "(b) every coefficient 30 % too high", "b_true_x0.7": "(b) every coefficient 30 % too low",
          "c_fitted": "(c) fitted from a simulated log",
          "d_true_plant_acceleration": "(d) true, estimator fed the plant's accelerations",
          "d_true_friction_x0.98": "(d) true kt, friction coefficients 2 % low",
          "d_true_k_s_50": "(d) true, eq. 4 sign smoothing k_s = 50 s/rad"}
LOG_KEYS = ("t", "com", "com_des", "tau", "tau_applied", "tau_hat", "voltage", "base_height")


def simulated_fit(out: Path, robot, tr, true, plant_k_s, *, log_duration=60.0, velocity_noise=0.01,
                  torque_noise_frac=0.01, seed=0):
    """Simulate the excitation log of the true plant, fit it, write ``motor_log.npz`` and
    ``fitted_motor_parameters.json`` to ``out``; returns ``(params_path, fit, noise)``."""
    from identification import motors as IM
    from wbc_jax.actuation import nominal_coefficients

    stall = 1.0 / np.asarray(nominal_coefficients(tr).kt)
    t, thd = IM.velocity_sweep(log_duration, 0.01, tr.n)
    tau = IM.torque_excitation(t, 0.3 * stall, seed=seed + 1)
    sigma_tau = torque_noise_frac * stall  # per slot: joint i and motor i share it
    k_s = np.asarray(plant_k_s, np.float64)
    log = IM.simulate_log(tr, true, t, thd, tau, velocity_noise_std=velocity_noise, torque_noise_std=sigma_tau,
                          seed=seed + 2, k_s=k_s)
    log_path = IM.save_log(out / "motor_log.npz", log)
    log = IM.load_log(log_path)
    fit = IM.fit_motor_log(log, tr, k_s=k_s, torque_noise_std=sigma_tau)
    noise = {"velocity_std_rad_s": velocity_noise, "torque_std_frac_of_stall": torque_noise_frac,
             "torque_std_N_m": dict(zip(tr.joint_names, sigma_tau.tolist())), "samples": int(t.size),
             "duration_s": log_duration, "sign_smoothing_k_s": k_s.tolist()}
    params = IM.write_parameters(out / "fitted_motor_parameters.json", fit, robot.name, tr,
                                 extra={"log": str(log_path), "torque_noise_std": "bias-corrected", "noise": noise})
    return params, fit, noise


def coefficient_error(coeffs, true):
    """Relative error of every coefficient against the true one: ``{"median": .., "max": ..}``."""
    err = np.abs(np.asarray(coeffs.to_array()) - np.asarray(true.to_array())) / np.abs(np.asarray(true.to_array()))
    return {"median": float(np.median(err)), "max": float(np.max(err))}


def markdown_table(rows: dict) -> str:
    lines = ["| row | controller coefficients vs true (median / max rel. error) | torque tracking RMS [N m] "
             "| torque estimation RMS [N m] | CoM RMS x, y, z [mm] | min CoP margin [mm] | fell |",
             "|---|---|---:|---:|---|---:|---|"]
    for name, r in rows.items():
        ce = r["coefficient_error"]
        com = ", ".join(f"{1e3 * v:.3f}" for v in r["com_rms_error_m"])
        lines.append(f"| {LABELS.get(name, name)} | {100 * ce['median']:.1f} % / {100 * ce['max']:.1f} % | "
                     f"{r['torque_tracking_rms_Nm']:.4f} | {r['torque_estimation_rms_Nm']:.4f} | {com} | "
                     f"{1e3 * r['min_cop_margin_m']:.1f} | {r['fell']} |")
    return "\n".join(lines)


def rows_fn(e):
    """The study's batched rollout: ``fn(acts)`` runs the double-support setup ``e``
    (:func:`experiments.double_support.setup`) once per row of ``acts``, a
    :class:`~wbc_jax.actuation.MotorActuation` whose array leaves are stacked along a first
    axis, every row with the same F/T noise draws (``PRNGKey(0)``), and returns the logs of
    :func:`wbc_jax.sim.rollout`, the row first. ``jax.jit(rows_fn(e))`` compiles the program
    the study runs."""
    from wbc_jax.sim import rollout

    robot, plant, params, cfg, qpos0, centres = (e[k] for k in ("robot", "plant", "params", "cfg", "qpos0", "centres"))
    key = jax.random.PRNGKey(0)

    def one(act):
        return rollout(robot, plant, params, cfg, qpos0, key, actuation=act, sole_centres=centres)

    return jax.vmap(one)


def run(args):
    jax.config.update("jax_enable_x64", True)
    from wbc_jax.sim import compile_and_run
    from wbc_jax.actuation import make_motor_actuation, true_motor_coefficients
    from experiments.double_support import evaluate, setup
    from wbc_jax.actuation import MotorCoefficients, robot_transmission, nominal_coefficients, save_motor_parameters

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    e = setup(args.robot, duration=args.duration, ft_noise=args.ft_noise, ft_noise_torque=args.ft_noise_torque)
    robot, plant, params, cfg, qpos0, centres = (e[k] for k in ("robot", "plant", "params", "cfg", "qpos0", "centres"))
    tr = robot_transmission(robot)
    true = true_motor_coefficients(tr, args.true_motor_seed, args.true_motor_spread)
    base = make_motor_actuation(robot, plant, cfg, None, true, sole_centres=centres, qpos=qpos0)
    save_motor_parameters(out / "true_motor_parameters.json", robot, tr, true, transmission=tr,
                          extra={"true_plant": {"seed": args.true_motor_seed, "spread": args.true_motor_spread},
                                 "plant_k_s": np.asarray(base.plant_k_s).tolist()})
    params_path, fit, noise = simulated_fit(out, robot, tr, true, base.plant_k_s, log_duration=args.log_duration,
                                            velocity_noise=args.velocity_noise,
                                            torque_noise_frac=args.torque_noise_frac, seed=args.true_motor_seed)
    fitted = make_motor_actuation(robot, plant, cfg, params_path, true, sole_centres=centres, qpos=qpos0).coeffs
    coeffs = {"a_true": true, "b_nominal": nominal_coefficients(tr), "b_true_x1.3": true.scaled(1.3),
              "b_true_x0.7": true.scaled(0.7), "c_fitted": fitted, "d_true_plant_acceleration": true,
              "d_true_friction_x0.98": MotorCoefficients(true.kt, 0.98 * true.kvp, 0.98 * true.kvn, 0.98 * true.kcp,
                                                         0.98 * true.kcn),
              "d_true_k_s_50": true}
    acts = {r: base.replace(coeffs=coeffs[r]) for r in coeffs}
    acts["d_true_plant_acceleration"] = acts["a_true"].replace(plant_acceleration=jnp.asarray(1.0))
    acts["d_true_k_s_50"] = acts["a_true"].replace(gains=dataclasses.replace(base.gains,
                                                                             k_s=jnp.full_like(base.gains.k_s, 50.0)))
    names = ROWS + (DIAGNOSTIC_ROWS if args.diagnostics else ())
    acts = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[acts[r] for r in names])
    t0 = time.perf_counter()
    logs, t_compile, t_run = compile_and_run(rows_fn(e), acts)
    logs = jax.tree_util.tree_map(np.asarray, logs)
    rows = {}
    for i, name in enumerate(names):
        ev, _ = evaluate({k: v[i] for k, v in logs.items()}, cfg, e["polygons"], robot.joint_names)
        rows[name] = dict(coefficient_error=coefficient_error(coeffs[name], true), **ev)
    doc = dict(rows=rows, labels=LABELS, true_motor_seed=args.true_motor_seed,
               true_motor_spread=args.true_motor_spread, duration_s=cfg.duration,
               ft_noise=[float(x) for x in np.asarray(params.ft_noise)], fit_noise=noise,
               fit_max_rel_diff_least_squares_vs_gradient=fit.other_method_max_rel_diff,
               fit_identified_all=bool(fit.identified.all()),
               plant_k_s=dict(zip(tr.motor_names, np.asarray(base.plant_k_s).tolist())),
               torque_control_gains={k: np.asarray(getattr(base.gains, k)).tolist()[0]
                                     for k in ("kp", "ki", "integral_limit", "v_max")},
               control_rate_hz=1.0 / cfg.control_dt, sim_rate_hz=1.0 / cfg.sim_dt, compile_s=t_compile, run_s=t_run,
               wall_s=time.perf_counter() - t0, batch=len(names), device=jax.devices()[0].device_kind,
               jax=jax.__version__)
    write_report(out / "actuation_study.json", doc)
    table = markdown_table(rows)
    (out / "actuation_study.md").write_text(table + "\n")
    np.savez_compressed(out / "logs.npz", rows=np.asarray(names), **{k: logs[k] for k in LOG_KEYS})
    print(table)
    return doc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/actuation_study")
    ap.add_argument("--robot", default="iCubGazeboV2_5")
    ap.add_argument("--duration", type=float, default=1.0 + 3 / 0.15 + 0.5)
    ap.add_argument("--true-motor-seed", type=int, default=0)
    ap.add_argument("--true-motor-spread", type=float, default=0.3)
    ap.add_argument("--log-duration", type=float, default=60.0, help="s of simulated excitation log")
    ap.add_argument("--velocity-noise", type=float, default=0.01, help="rad/s std on the logged joint velocities")
    ap.add_argument("--torque-noise-frac", type=float, default=0.01,
                    help="std of the logged joint-torque noise, as a fraction of each motor's stall torque")
    ap.add_argument("--ft-noise", type=float, default=0.0, help="F/T force noise std in the closed loop (N)")
    ap.add_argument("--ft-noise-torque", type=float, default=None, help="F/T torque noise std (N m)")
    ap.add_argument("--diagnostics", action="store_true", help="add the diagnostic rows (see the module doc)")
    from experiments.double_support import parse_args_checked

    return run(parse_args_checked(ap, argv))


if __name__ == "__main__":
    main()
