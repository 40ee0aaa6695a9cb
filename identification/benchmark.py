"""Benchmark of the inertial identification on a simulated 10,000-sample dataset.

    python -m identification.benchmark [--samples 10000] [--trajectories 10] [--held-out 2]
                                       [--blocks ft] [--out results/inertial_benchmark.json]

1. The plant: iCubGazeboV2_5 on a pole with its inertial parameters perturbed from CAD
   (masses +-20 %, CoMs 1-2 cm, inertias +-30 %, :func:`identification.excitation.perturb_parameters`).
2. ``--trajectories`` random Fourier excitations (5 harmonics of 0.2 Hz, within the joint limits)
   plus ``--held-out`` more, simulated in one batched MJX call at 1 kHz and recorded at 100 Hz,
   so that the fitting set has ``--samples`` samples; the noise of
   :class:`identification.excitation.NoiseModel` is added (F/T 0.5 N / 0.02 N m; encoders
   5e-4 rad, 5e-3 rad/s, 0.05 rad/s^2).
3. Timings, each with the compilation apart (a second, warm call): the regressor statistics
   (one chunked pass over the samples), ordinary least squares, the optax fit in base
   coordinates, the physically consistent fit; iterations to convergence.
4. Held-out F/T prediction error (RMS over the held-out trajectories, per force and torque
   axis) of CAD, of each fit and of the plant's own parameters on the same noisy data (the
   *noise floor*), with the ratios to that floor and to the F/T noise.
5. Contact-wrench estimation error (the estimator of §3.2, open loop), with the CAD, the
   identified (physically consistent) and the true model, from noisy F/T readings, random
   wrenches on both feet and both forearms: (a) MuJoCo C, floating robot with the plant's
   parameters at random states and random motor torques (the cases of
   ``experiments.estimation_noise``: accelerations up to hundreds of rad/s^2 on the light
   distal links, far beyond the excitation); (b) the pole plant at held-out samples of the
   excitation (the motion identified on), readings from MuJoCo C's ``mj_inverse``.

Prints a table and writes JSON. Run it on a GPU machine the same way (the MJX simulation and
the statistics pass are the parts that profit).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

# XLA:CPU with its multi-threaded Eigen pool dead-locked here in the batched MJX simulation
# (every thread waiting inside jaxlib's LAPACK kernels, jax 0.10.2; the stall the dynamics
# benchmark reports for large CPU batches): run the CPU parts single-threaded, as the tests do.
# Only CPU computations are affected; set XLA_FLAGS yourself to override.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from wbc_jax._jsonfile import write_report  # noqa: E402


def _log(msg):
    print(f"[benchmark] {msg}", file=sys.stderr, flush=True)


def _timed(fn, *args, **kw):
    t0 = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0


def contact_estimation_errors(robot, true_pi, models, cases=200, noise=None, seed=0, wrench_scale=20.0):
    """RMS force (N) and torque (N m) error of the estimated contact wrenches on both feet and
    both forearms, per model (``{name: (n_bodies, 10)}``), on MuJoCo C cases of the floating
    robot with the plant's parameters ``true_pi`` (contacts off, only the applied wrenches act)."""
    from identification.base_parameters import joint_limits
    from identification.excitation import NoiseModel
    from wbc_jax import RobotState
    from wbc_jax import estimation as E
    from wbc_jax.robot import mujoco_inertials_from_parameters

    noise = NoiseModel() if noise is None else noise
    m = robot.mj_model.__copy__()
    for b, (mass, c, quat, inertia) in enumerate(mujoco_inertials_from_parameters(true_pi), start=1):
        m.body_mass[b], m.body_ipos[b], m.body_iquat[b], m.body_inertia[b] = mass, c, quat, inertia
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    bodies = ("l_foot", "r_foot", "l_forearm", "r_forearm")
    bids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies]
    # the contact points: fixed points of each link (the CAD CoMs, as a skin would locate them)
    contacts = [E.Contact(b, tuple(robot.mj_model.body_ipos[i])) for b, i in zip(bodies, bids)]
    rng = np.random.default_rng(seed)
    lo, hi = joint_limits(robot)
    d = mujoco.MjData(m)
    S, A, FT, W = [], [], [], []
    for _ in range(cases):
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        s = RobotState(rng.normal(size=3), quat, rng.uniform(lo, hi), 0.5 * rng.normal(size=6),
                       rng.normal(size=robot.n_joints))
        qpos, qvel = s.to_mujoco(robot)
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = np.asarray(qpos), np.asarray(qvel)
        d.ctrl[:] = 5 * rng.normal(size=m.nu)
        w = wrench_scale * rng.normal(size=(len(bodies), 6)) * np.array([1, 1, 1, 0.05, 0.05, 0.05])
        xf = np.zeros((m.nbody, 6))
        mujoco.mj_kinematics(m, d)  # xfrc_applied acts at the plant's body CoM: move each wrench there
        for k, i in enumerate(bids):
            R = d.xmat[i].reshape(3, 3)
            p_contact = d.xpos[i] + R @ np.asarray(contacts[k].position)
            f, tq = w[k, :3], w[k, 3:]
            xf[i] = np.concatenate([f, tq + np.cross(p_contact - d.xipos[i], f)])
        d.xfrc_applied[:] = xf
        mujoco.mj_forward(m, d)
        Rb = np.asarray(s.base_rotation)
        nudot = d.qacc.copy()
        nudot[3:6] = Rb @ nudot[3:6]
        S.append(s), A.append(nudot), FT.append(E.ft_from_mujoco(robot, d)), W.append(w)
    st = jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *S)
    acc = jnp.asarray(np.stack(A))
    ft = np.stack(FT) + noise.ft_std() * rng.standard_normal((cases, len(robot.ft_sensors), 6))
    W = np.stack(W)

    @jax.jit
    def estimate(r, st, acc, ft):
        # lax.map, not vmap: a vmapped estimator batches its SVDs, and XLA:CPU's batched LAPACK
        # SVD dead-locked here at 200 cases (jax 0.10.2; the stall the dynamics benchmark notes)
        return jax.lax.map(lambda c: E.estimate_external_wrenches(r, c[0], c[1], c[2], contacts).wrenches,
                           (st, acc, ft))

    out = {}
    for name, pi in models.items():
        est = np.asarray(estimate(robot.with_inertial_parameters(jnp.asarray(pi)), st, acc, jnp.asarray(ft)))
        out[name] = {"force_rms_N": float(np.sqrt(np.mean((est[..., :3] - W[..., :3]) ** 2))),
                     "torque_rms_Nm": float(np.sqrt(np.mean((est[..., 3:] - W[..., 3:]) ** 2)))}
    return out


def contact_estimation_on_trajectories(robot, plant, held, models, cases=200, noise=None, seed=0,
                                       wrench_scale=20.0):
    """As :func:`contact_estimation_errors`, at samples of the held-out excitation (the motion the
    model was identified on): the pole plant's F/T readings from MuJoCo C's ``mj_inverse`` at the
    recorded state and acceleration with random wrenches on both feet and both forearms."""
    from identification.excitation import NoiseModel
    from wbc_jax import RobotState
    from wbc_jax import estimation as E

    noise = NoiseModel() if noise is None else noise
    m, fr = plant.mj_model, plant.fixed_robot
    d = mujoco.MjData(m)
    perm = [robot.joint_names.index(j) for j in fr.joint_names]
    order = [fr.ft_sensor_names.index(s) for s in robot.ft_sensor_names]
    bodies = ("l_foot", "r_foot", "l_forearm", "r_forearm")
    bids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies]
    contacts = [E.Contact(b, tuple(robot.mj_model.body_ipos[mujoco.mj_name2id(robot.mj_model, mujoco.mjtObj.mjOBJ_BODY,
                                                                                 b)])) for b in bodies]
    rng = np.random.default_rng(seed)
    rows = rng.choice(held.n_samples, size=min(cases, held.n_samples), replace=False)
    FT, W = [], []
    for k in rows:
        d.qpos[:], d.qvel[:] = held.joint_positions[k][perm], held.joint_velocities[k][perm]
        d.qacc[:] = held.joint_accelerations[k][perm]
        mujoco.mj_kinematics(m, d)
        w = wrench_scale * rng.normal(size=(len(bodies), 6)) * np.array([1, 1, 1, 0.05, 0.05, 0.05])
        d.xfrc_applied[:] = 0.0
        for j, i in enumerate(bids):
            p_contact = d.xpos[i] + d.xmat[i].reshape(3, 3) @ np.asarray(contacts[j].position)
            d.xfrc_applied[i] = np.concatenate([w[j, :3], w[j, 3:] + np.cross(p_contact - d.xipos[i], w[j, :3])])
        mujoco.mj_inverse(m, d)
        FT.append(E.ft_from_mujoco(fr, d)[order]), W.append(w)
    n = len(rows)
    T = lambda x: jnp.asarray(np.asarray(x)[rows])  # noqa: E731
    st = RobotState(T(held.base_position), T(held.base_quaternion), T(held.joint_positions), T(held.base_velocity),
                    T(held.joint_velocities))
    acc = jnp.concatenate([T(held.base_acceleration), T(held.joint_accelerations)], 1)
    ft = np.stack(FT) + noise.ft_std() * rng.standard_normal((n, len(robot.ft_sensors), 6))
    W = np.stack(W)

    @jax.jit
    def estimate(r, st, acc, ft):
        return jax.lax.map(lambda c: E.estimate_external_wrenches(r, c[0], c[1], c[2], contacts).wrenches,
                           (st, acc, ft))

    out = {}
    for name, pi in models.items():
        est = np.asarray(estimate(robot.with_inertial_parameters(jnp.asarray(pi)), st, acc, jnp.asarray(ft)))
        out[name] = {"force_rms_N": float(np.sqrt(np.mean((est[..., :3] - W[..., :3]) ** 2))),
                     "torque_rms_Nm": float(np.sqrt(np.mean((est[..., 3:] - W[..., 3:]) ** 2)))}
    return out


def run(samples=10000, trajectories=10, held_out=2, blocks=("ft",), seed=0, record_every=10, contact_cases=200,
        robot_name="iCubGazeboV2_5", simulator="mjx"):
    jax.config.update("jax_enable_x64", True)
    import wbc_jax
    from identification import base_parameters as BP
    from identification import excitation as X
    from identification import inertial as I

    I.limit_blas_threads(1)

    robot = wbc_jax.load_robot(robot_name)
    cad = np.asarray(robot.inertial_params)
    true = X.perturb_parameters(cad, seed=seed + 1)
    plant = X.pole_plant(robot_name, true)
    dt = float(plant.mj_model.opt.timestep) * record_every
    per = int(np.ceil(samples / trajectories))
    duration = per * dt
    ex = [X.random_fourier_excitation(robot, seed=seed * 1000 + k) for k in range(trajectories + held_out)]
    if simulator == "mjx":
        _log(f"simulating {len(ex)} trajectories of {duration:.1f} s in MJX")
        ex = X.within_torque_limits(plant, ex, duration)
        ds, t_sim = _timed(X.simulate_excitation, plant, ex, duration, record_every)
    elif simulator == "prescribed":
        _log(f"inverse dynamics (MuJoCo C) along {len(ex)} prescribed trajectories of {duration:.1f} s")
        ds, t_sim = _timed(X.prescribed_motion_dataset, plant, ex, duration, record_every)
    else:
        raise ValueError(f"simulator {simulator!r}: 'mjx' or 'prescribed'")
    _log(f"simulated in {t_sim:.1f} s; fitting")
    noise = X.NoiseModel()
    noisy = X.add_noise(ds, noise, seed=seed + 2)
    n_fit = per * trajectories
    train, held = noisy.select(slice(0, samples)), noisy.select(slice(n_fit, None))
    res = {"device": {"platform": jax.devices()[0].platform, "kind": jax.devices()[0].device_kind,
                      "machine": platform.machine(), "jax": jax.__version__, "mujoco": mujoco.__version__},
           "dataset": {"samples": train.n_samples, "held_out_samples": held.n_samples, "trajectories": trajectories,
                       "held_out_trajectories": held_out, "record_rate_hz": 1.0 / dt, "duration_s": duration,
                       "condition": "fixed (pole)", "blocks": list(blocks), "simulator": simulator,
                       "noise": {k: float(v) for k, v in noise.__dict__.items()},
                       "simulation_wall_s_incl_compile": t_sim}}
    data, t_prep = _timed(I.prepare_dataset, robot, train, blocks=blocks, noise=noise)
    base, t_base = _timed(BP.base_parameters, robot, data.blocks, data.condition, data.base_pose)
    stats, t_stats = _timed(I.regressor_statistics, robot, data)
    _log(f"statistics in {t_stats:.1f} s")
    ls, t_ls = _timed(I.fit_least_squares, stats, base)
    x0 = base.project(cad)
    gd, t_gd_first = _timed(I.fit_base_gradient, stats, base, x0=x0)
    gd, t_gd = _timed(I.fit_base_gradient, stats, base, x0=x0)
    ph, t_ph_first = _timed(I.fit_physical, stats, cad)
    ph, t_ph = _timed(I.fit_physical, stats, cad)
    _log(f"fits done (physical {t_ph:.1f} s warm); held-out errors and contact estimation")
    res["base_parameters"] = {"n_base": base.n_base, "n_parameters": base.n_parameters, "wall_s": t_base}
    res["timing"] = {
        "prepare_s": t_prep,
        "statistics": {"wall_s": stats.wall_s, "compile_s_first_chunk": stats.compile_s,
                       "samples_per_s_after_compile": train.n_samples / max(stats.wall_s - stats.compile_s, 1e-9)},
        "least_squares": {"wall_s": t_ls},
        "gradient_base": {"wall_s_warm": t_gd, "wall_s_first_call": t_gd_first, "iterations": gd.iterations,
                          "converged": gd.converged},
        "physical": {"wall_s_warm": t_ph, "wall_s_first_call": t_ph_first, "iterations": ph.iterations,
                     "preconditioner_refreshes": ph.refreshes, "converged": ph.converged},
    }
    res["agreement"] = {"gradient_vs_least_squares_rel": float(np.linalg.norm(gd.pi_b - ls.pi_b) /
                                                               np.linalg.norm(ls.pi_b)),
                        "physical_vs_least_squares_base_rel": float(
                            np.linalg.norm(base.project(ph.parameters) - ls.pi_b) / np.linalg.norm(ls.pi_b)),
                        "least_squares_vs_true_base_rel": float(np.linalg.norm(ls.pi_b - base.project(true)) /
                                                                np.linalg.norm(base.project(true))),
                        "excitation_condition_number": ls.condition_number}
    hd = I.prepare_dataset(robot, held, blocks=("ft",), noise=noise)
    models = {"cad": cad, "least_squares": base.representative(ls.pi_b, cad),
              "gradient": base.representative(gd.pi_b, cad), "physical": ph.parameters, "true": true}
    rms = {k: I.residual_rms(robot, v, hd) for k, v in models.items()}
    floor = rms["true"]
    res["held_out_ft"] = {k: {"ft_force_rms_N": v["ft_force"], "ft_torque_rms_Nm": v["ft_torque"],
                              "force_vs_floor": v["ft_force"] / floor["ft_force"],
                              "torque_vs_floor": v["ft_torque"] / floor["ft_torque"],
                              "force_vs_ft_noise": v["ft_force"] / noise.ft_force,
                              "torque_vs_ft_noise": v["ft_torque"] / noise.ft_torque} for k, v in rms.items()}
    if contact_cases:
        three = {"cad": cad, "identified": ph.parameters, "true": true}
        res["contact_wrench_estimation"] = {
            "random_states": contact_estimation_errors(robot, true, three, cases=contact_cases, noise=noise,
                                                       seed=seed + 3),
            # exact kinematics of the held-out samples, noisy F/T readings
            "held_out_excitation": contact_estimation_on_trajectories(robot, plant, ds.select(slice(n_fit, None)),
                                                                      three, contact_cases, noise, seed + 4)}
    return res


def table(res) -> str:
    t = res["timing"]
    d = res["device"]
    lines = [f"**{d['kind']}** ({d['platform']}), jax {d['jax']}, mujoco {d['mujoco']}, float64; "
             f"{res['dataset']['samples']} samples ({res['dataset']['trajectories']} trajectories of "
             f"{res['dataset']['duration_s']:.0f} s at {res['dataset']['record_rate_hz']:.0f} Hz), blocks "
             f"{'+'.join(res['dataset']['blocks'])}, {res['base_parameters']['n_base']} base parameters of "
             f"{res['base_parameters']['n_parameters']}", "",
             "| step | wall s | iterations | note |", "|---|---:|---:|---|",
             f"| regressor statistics (one pass) | {t['statistics']['wall_s']:.1f} | - | first chunk (compile) "
             f"{t['statistics']['compile_s_first_chunk']:.1f} s; {t['statistics']['samples_per_s_after_compile']:.0f} "
             f"samples/s after |",
             f"| least squares (SVD) | {t['least_squares']['wall_s']:.3f} | - | condition number "
             f"{res['agreement']['excitation_condition_number']:.3g} |",
             f"| optax L-BFGS, base coordinates | {t['gradient_base']['wall_s_warm']:.2f} | "
             f"{t['gradient_base']['iterations']} | first call {t['gradient_base']['wall_s_first_call']:.1f} s, "
             f"converged {t['gradient_base']['converged']}, vs LS "
             f"{res['agreement']['gradient_vs_least_squares_rel']:.1e} |",
             f"| optax L-BFGS, log-Cholesky (physical) | {t['physical']['wall_s_warm']:.2f} | "
             f"{t['physical']['iterations']} | {t['physical']['preconditioner_refreshes']} refreshes, first call "
             f"{t['physical']['wall_s_first_call']:.1f} s, converged {t['physical']['converged']} |", "",
             "| model | held-out F/T force RMS N | torque RMS N m | force / floor | torque / floor |",
             "|---|---:|---:|---:|---:|"]
    for k, v in res["held_out_ft"].items():
        lines.append(f"| {k} | {v['ft_force_rms_N']:.4f} | {v['ft_torque_rms_Nm']:.5f} | {v['force_vs_floor']:.4f} | "
                     f"{v['torque_vs_floor']:.4f} |")
    if "contact_wrench_estimation" in res:
        lines += ["", "| cases | estimator model | contact force RMS error N | contact torque RMS error N m |",
                  "|---|---|---:|---:|"]
        for case, rows in res["contact_wrench_estimation"].items():
            for k, v in rows.items():
                lines.append(f"| {case} | {k} | {v['force_rms_N']:.4f} | {v['torque_rms_Nm']:.5f} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m identification.benchmark", description=__doc__.split("\n\n")[0])
    ap.add_argument("--robot", default="iCubGazeboV2_5",
                    help="icub-models name or generated floating-base MJCF path (the pole plant fixes its root)")
    ap.add_argument("--samples", type=int, default=10000)
    ap.add_argument("--trajectories", type=int, default=10)
    ap.add_argument("--held-out", type=int, default=2)
    ap.add_argument("--blocks", default="ft", help="comma-separated measurement blocks to fit")
    ap.add_argument("--contact-cases", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--simulator", choices=("mjx", "prescribed"), default="mjx",
                    help="mjx (default): the plant tracks the excitation in MJX; prescribed: the exact excitation "
                         "motion, F/T from MuJoCo C inverse dynamics (no compilation; F/T blocks only)")
    ap.add_argument("--out", default="results/inertial_benchmark.json")
    a = ap.parse_args(argv)
    res = run(a.samples, a.trajectories, a.held_out, tuple(b for b in a.blocks.split(",") if b), a.seed,
              contact_cases=a.contact_cases, robot_name=a.robot, simulator=a.simulator)
    print(table(res))
    out = write_report(a.out, res)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
