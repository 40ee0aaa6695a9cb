"""Closing the loop with an identified model: CAD, identified and true controller models on the
same (perturbed) plant.

    python -m experiments.identified_model_study [--robot iCubGazeboV2_5] [--samples 4000]
                                                   [--duration 21.5] [--seed 0] [--out DIR]

1. The plant's inertial parameters are perturbed from CAD as in :mod:`identification.benchmark`
   (masses +-20 %, CoMs 1-2 cm, inertias +-30 %, per body; :func:`identification.excitation.perturb_parameters`
   with ``seed + 1``).
2. Pole excitation of that plant in MJX (``--samples`` records at 100 Hz), noisy readings
   (:class:`identification.excitation.NoiseModel`), and two physically consistent fits
   (:func:`identification.inertial.identify`): from the six F/T sensors alone (the iCub's own
   measurement) and from the F/T sensors plus the base wrench (the pole's, or the feet's contact
   wrenches when balancing). Each is written as a parameter file in ``DIR`` and loaded back with
   ``wbc_jax.load_robot(NAME, parameters=FILE)``: the reuse path a user takes.
3. The double-support experiment of §4.4 (:mod:`experiments.double_support`, ideal torque
   actuation) on the perturbed plant with each controller model in turn: CAD, the two
   identified ones and the true one (its controller gains ``K_p^com = m omega^2`` use the
   model's own mass). Reported: the CoM RMS tracking error, the CoP margin and the posture
   (:func:`experiments.double_support.posture_metrics`: error against its reference, joints that
   reached a limit).
4. The open-loop contact-wrench estimation error (the estimator of §3.2) of the same models
   from noisy F/T readings (:func:`identification.benchmark.contact_estimation_errors`).

Writes ``DIR/closed_loop_study.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402


def _log(msg):
    print(f"[closed-loop study] {msg}", file=sys.stderr, flush=True)


def plant_with_parameters(mj_model, pi):
    """A copy of ``mj_model`` whose bodies carry the inertial parameters ``pi`` (n_bodies, 10)."""
    from wbc_jax.robot import mujoco_inertials_from_parameters

    m = mj_model.__copy__()
    for b, (mass, c, quat, inertia) in enumerate(mujoco_inertials_from_parameters(pi), start=1):
        m.body_mass[b], m.body_ipos[b], m.body_iquat[b], m.body_inertia[b] = mass, c, quat, inertia
    return m


def identify_models(robot_name, robot, true, samples, seed, out: Path, trajectories=8, held_out=2):
    """Simulate the pole excitation of the true plant (``trajectories`` to fit, ``held_out``
    more), fit, write the parameter files; returns ``{label: path}``, the fit diagnostics, the
    noise model, the pole plant and the noise-free held-out samples."""
    from identification import excitation as X
    from identification import inertial as I
    from wbc_jax.robot import parameter_file as PF

    plant = X.pole_plant(robot_name, true)
    record_every = 10
    dt = float(plant.mj_model.opt.timestep) * record_every
    per = int(np.ceil(samples / trajectories))
    ex = [X.random_fourier_excitation(robot, seed=seed * 1000 + k) for k in range(trajectories + held_out)]
    t0 = time.perf_counter()
    ex = X.within_torque_limits(plant, ex, per * dt)
    ds = X.simulate_excitation(plant, ex, per * dt, record_every)
    _log(f"simulated {ds.n_samples} samples in {time.perf_counter() - t0:.1f} s")
    noise = X.NoiseModel()
    n_fit = per * trajectories
    held = ds.select(slice(n_fit, None))
    noisy = X.add_noise(ds, noise, seed=seed + 2).select(slice(0, n_fit))
    files, diag = {}, {}
    for label, blocks in (("identified_ft", ("ft",)), ("identified_ft_base", ("ft", "base_wrench"))):
        t0 = time.perf_counter()
        fit = I.identify(robot, noisy, method="physical", blocks=blocks, noise=noise)
        wall = time.perf_counter() - t0
        path = out / f"{label}.json"
        PF.save_inertial_parameters(path, robot, fit.parameters, extra={"blocks": list(blocks), "samples": noisy.n_samples})
        files[label] = path
        diag[label] = {"blocks": list(blocks), "wall_s": wall, "n_base_parameters": fit.diagnostics["n_base_parameters"],
                       "physically_consistent_bodies": fit.diagnostics["physically_consistent_bodies"]}
        _log(f"{label}: {diag[label]}")
    path = out / "true.json"
    PF.save_inertial_parameters(path, robot, true, extra={"note": "the plant's parameters (perturbed CAD)"})
    files["true"] = path
    return files, diag, noise, plant, held


def run(robot_name="iCubGazeboV2_5", samples=4000, duration=1.0 + 3 / 0.15 + 0.5, seed=0, out="results/closed_loop_study",
        contact_cases=200):
    jax.config.update("jax_enable_x64", True)
    import wbc_jax
    from experiments import double_support as DS
    from wbc_jax.control.controller import default_params
    from wbc_jax.sim import make_plant, rollout
    from identification import excitation as X
    from identification import inertial as I
    from identification.benchmark import contact_estimation_errors, contact_estimation_on_trajectories
    from wbc_jax.dynamics import total_mass

    I.limit_blas_threads(1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cad_robot = wbc_jax.load_robot(robot_name)
    cad = np.asarray(cad_robot.inertial_params)
    true = X.perturb_parameters(cad, seed=seed + 1)
    files, fit_diag, noise, pole, held = identify_models(robot_name, cad_robot, true, samples, seed, out)

    e = DS.setup(robot_name, duration=duration)
    cfg, qpos0, centres, polys = e["cfg"], e["qpos0"], e["centres"], e["polygons"]
    plant = make_plant(plant_with_parameters(e["robot"].mj_model, true))
    models = {"cad": cad_robot}
    for label, path in files.items():
        # the same static model as the CAD robot (robot metadata compares by content): the
        # rollout compiles once for all four
        models[label] = wbc_jax.load_robot(robot_name, parameters=path)

    @jax.jit
    def one(robot, params, key):
        return rollout(robot, plant, params, cfg, qpos0, key, sole_centres=centres)

    res = {"device": {"platform": jax.devices()[0].platform, "kind": jax.devices()[0].device_kind,
                      "machine": platform.machine(), "jax": jax.__version__, "mujoco": mujoco.__version__},
           "plant": {"perturbation": "masses +-20 %, CoMs 1-2 cm, inertias +-30 % per body", "seed": seed + 1,
                     "mass_kg": float(true[:, 0].sum()), "cad_mass_kg": float(cad[:, 0].sum())},
           "identification": {"samples": samples, "fits": fit_diag,
                              "noise": {k: float(v) for k, v in noise.__dict__.items()}},
           "files": {k: str(v) for k, v in files.items()}, "duration_s": duration, "rows": {}}
    key = jax.random.PRNGKey(seed)
    for label, robot in models.items():
        params = default_params(robot, qpos0[7:], dtype=jnp.float64)
        t0 = time.perf_counter()
        logs = jax.tree_util.tree_map(np.asarray, one(robot, params, key))
        wall = time.perf_counter() - t0
        ev, _ = DS.evaluate(logs, cfg, polys, robot.joint_names)
        pi = np.asarray(robot.inertial_params)
        res["rows"][label] = {
            "com_rms_error_m": ev["com_rms_error_m"], "com_rms_error_norm_m": float(np.linalg.norm(ev["com_rms_error_m"])),
            "min_cop_margin_m": ev["min_cop_margin_m"], "fell": ev["fell"], "tsid_ok_fraction": ev["tsid_ok_fraction"],
            "model_mass_kg": float(total_mass(robot)), "max_rel_parameter_error_vs_true": float(
                np.max(np.abs(pi - true)) / np.max(np.abs(true))), "wall_s": wall,
            **DS.posture_metrics(logs, DS.evaluation_window(logs["t"], cfg), plant.mj_model, robot.joint_names)}
        _log(f"{label}: CoM RMS {res['rows'][label]['com_rms_error_norm_m']:.2e} m ({wall:.1f} s)")
    if contact_cases:
        pis = {k: np.asarray(r.inertial_params) for k, r in models.items()}
        wide = contact_estimation_errors(cad_robot, true, pis, cases=contact_cases, noise=noise, seed=seed + 3)
        near = contact_estimation_on_trajectories(cad_robot, pole, held, pis, contact_cases, noise, seed + 4)
        for label in models:
            res["rows"][label]["contact_wrench_estimation"] = {"held_out_excitation": near[label],
                                                               "random_states": wide[label]}
    (out / "closed_loop_study.json").write_text(json.dumps(res, indent=2) + "\n")
    return res


def _posture(row) -> str:
    if "posture_rms_error_rad" not in row:
        return "-"
    return (f"{row['posture_rms_error_rad']:.3f} / {row['max_posture_error_rad']:.3f}; "
            f"{len(row['joints_at_limit'])}")


def table(res) -> str:
    lines = [f"plant mass {res['plant']['mass_kg']:.3f} kg (CAD {res['plant']['cad_mass_kg']:.3f} kg); "
             f"{res['identification']['samples']} noisy pole samples; double support {res['duration_s']:.1f} s; "
             f"{res['device']['kind']}", "",
             "| controller model | model mass kg | CoM RMS error mm [x, y, z] | norm mm | min CoP margin mm | "
             "posture RMS / max (rad); joints at a limit | "
             "contact force / torque RMS, held-out excitation (N, N m) | same, wide random states |",
             "|---|---:|---|---:|---:|---|---:|---:|"]
    for k, r in res["rows"].items():
        cw = r.get("contact_wrench_estimation", {})
        near, wide = cw.get("held_out_excitation", {}), cw.get("random_states", {})
        c = ", ".join(f"{1e3 * x:.2f}" for x in r["com_rms_error_m"])
        lines.append(f"| {k} | {r['model_mass_kg']:.3f} | [{c}] | {1e3 * r['com_rms_error_norm_m']:.2f} | "
                     f"{1e3 * r['min_cop_margin_m']:.1f} | {_posture(r)} | {near.get('force_rms_N', np.nan):.3f} / "
                     f"{near.get('torque_rms_Nm', np.nan):.4f} | {wide.get('force_rms_N', np.nan):.3f} / "
                     f"{wide.get('torque_rms_Nm', np.nan):.4f} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m identification.closed_loop_study", description=__doc__.split("\n\n")[0])
    ap.add_argument("--robot", default="iCubGazeboV2_5", help="icub-models name or generated floating-base MJCF path")
    ap.add_argument("--samples", type=int, default=4000, help="pole excitation samples to identify from")
    ap.add_argument("--duration", type=float, default=1.0 + 3 / 0.15 + 0.5, help="double-support seconds")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--contact-cases", type=int, default=200)
    ap.add_argument("--out", default="results/closed_loop_study")
    a = ap.parse_args(argv)
    res = run(a.robot, a.samples, a.duration, a.seed, a.out, a.contact_cases)
    print(table(res))
    print(f"wrote {Path(a.out) / 'closed_loop_study.json'}")


if __name__ == "__main__":
    main()
