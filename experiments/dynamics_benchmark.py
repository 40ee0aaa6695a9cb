"""Dynamics demo and benchmark on the default robot (the iCub).

Times ``jit(vmap(bundle))`` where the bundle is what a whole-body controller needs at every
step: mass matrix + bias forces + the two sole Jacobians + centroidal momentum matrix
(:func:`wbc_jax.dynamics.whole_body_bundle`), against ``mjx.forward`` of the same model with
contacts disabled, side by side in one run, at several batch sizes. Compile time is reported
apart from run time. Prints a table and writes JSON.

    python -m experiments.dynamics_benchmark [--robot NAME_OR_PATH] [--batch 1 64 1024 8192]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# Peak memory bandwidth (bytes/s) of known accelerators, for the roofline fraction.
BANDWIDTH = {"H100": 3.35e12, "H200": 4.8e12, "A100": 2.0e12}


def _random_states(robot, n, rng, dtype):
    from wbc_jax import RobotState

    m = robot.mj_model
    lo = np.where(m.jnt_limited[1:], m.jnt_range[1:, 0], -np.pi) if robot.floating_base else m.jnt_range[:, 0]
    hi = np.where(m.jnt_limited[1:], m.jnt_range[1:, 1], np.pi) if robot.floating_base else m.jnt_range[:, 1]
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    c = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return RobotState(c(rng.normal(size=(n, 3))), c(quat), c(rng.uniform(lo, hi, size=(n, len(lo)))),
                      c(rng.normal(size=(n, 6))), c(rng.normal(size=(n, len(lo)))))


def _time(fn, args, repeats):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, float(np.median(times)), compiled


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="iCubGazeboV2_5", help="icub-models name, URDF or generated MJCF path")
    ap.add_argument("--batch", type=int, nargs="+", default=None,
                    help="batch sizes (default 1 64 1024 8192, plus 32768 65536 on a GPU)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--out", default="results/dynamics_benchmark.json")
    ap.add_argument("--no-peer", action="store_true", help="skip mjx.forward")
    ap.add_argument("--no-estimation", action="store_true", help="skip the estimation benchmark")
    ap.add_argument("--estimation-batch", type=int, nargs="+", default=None,
                    help="batch sizes of the estimation benchmark (default: those of --batch; <= 64 on a CPU)")
    args = ap.parse_args(argv)
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import mujoco
    from mujoco import mjx

    import wbc_jax
    from wbc_jax import dynamics as D

    dev = jax.devices()[0]
    on_gpu = dev.platform == "gpu"
    batches = args.batch or ([1, 64, 1024, 8192, 32768, 65536] if on_gpu else [1, 64, 1024, 8192])
    repeats = args.repeats or (20 if on_gpu else 5)
    dtype = jnp.dtype(args.dtype)

    robot = wbc_jax.load_robot(args.robot).astype(dtype)
    s0 = wbc_jax.RobotState.zero(robot)
    print(f"robot {robot.name}: {robot.n_joints} joints, {len(robot.body_names)} bodies, nv = {robot.nv}, "
          f"mass {float(D.total_mass(robot)):.3f} kg, CoM at zero posture {np.round(np.asarray(D.com_position(robot, s0)), 4)}")
    print(f"F/T sensors: {', '.join(robot.ft_sensor_names)}")
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, mujoco {mujoco.__version__}, dtype {dtype}")

    def bundle(r, st):
        return jax.vmap(D.whole_body_bundle, in_axes=(None, 0))(r, st)

    # The peer: mjx.forward of the same MuJoCo model, contacts (and the constraint solver) off.
    mj = robot.mj_model.__copy__() if hasattr(robot.mj_model, "__copy__") else robot.mj_model
    mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    mx = jax.tree_util.tree_map(lambda x: x.astype(dtype) if isinstance(x, jax.Array) and
                                jnp.issubdtype(x.dtype, jnp.floating) else x, mjx.put_model(mj, impl="jax"))

    def peer(m, qpos, qvel):
        def one(qp, qv):
            d = mjx.make_data(m)
            d = d.replace(qpos=qp, qvel=qv, ctrl=jnp.zeros(m.nu, qp.dtype))
            return mjx.forward(m, d).qacc
        return jax.vmap(one)(qpos, qvel)

    out_floats = robot.nv * robot.nv + robot.nv + 2 * 6 * robot.nv + 6 * robot.nv
    bytes_per_sample = out_floats * dtype.itemsize
    bw = next((v for k, v in BANDWIDTH.items() if k in dev.device_kind), None)
    rng = np.random.default_rng(0)
    rows = []
    # Unbatched single call (what a 1 kHz controller on one robot pays): with the robot as a
    # jit argument (its ~125 array leaves are flattened at every call) and closed over, as
    # in a compiled control loop.
    one = jax.tree_util.tree_map(lambda x: x[0], _random_states(robot, 1, rng, dtype))
    _, t_single, _ = _time(D.whole_body_bundle, (robot, one), repeats * 20)
    _, t_closed, _ = _time(lambda st: D.whole_body_bundle(robot, st), (one,), repeats * 20)
    print(f"single unbatched bundle call: {t_single * 1e6:.1f} us (robot as argument), "
          f"{t_closed * 1e6:.1f} us (robot closed over)")
    header = f"{'batch':>7} | {'bundle compile s':>16} | {'bundle run ms':>13} | {'bundle samples/s':>16} | " \
             f"{'mjx.forward compile s':>21} | {'forward run ms':>14} | {'forward samples/s':>17} | {'ratio':>6} | {'roofline':>8}"
    print(header)
    print("-" * len(header))
    results_path = Path(args.out)
    results_path.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(robot=robot.name, nv=robot.nv, device=dev.device_kind, platform=dev.platform, jax=jax.__version__,
                mujoco=mujoco.__version__, dtype=str(dtype), python=platform.python_version(),
                bundle="mass_matrix + bias_forces + frame_jacobian(l_sole, r_sole) + centroidal_momentum_matrix",
                peer="mjx.forward, contacts and constraints disabled", bytes_out_per_sample=bytes_per_sample,
                peak_bandwidth_bytes_per_s=bw, single_call_us=t_single * 1e6,
                single_call_closed_over_us=t_closed * 1e6)
    for n in batches:
        st = _random_states(robot, n, rng, dtype)
        c_b, t_b, _ = _time(bundle, (robot, st), repeats)
        row = dict(batch=n, bundle_compile_s=c_b, bundle_run_s=t_b, bundle_samples_per_s=n / t_b)
        if not args.no_peer:
            qpos, qvel = jax.vmap(lambda x: x.to_mujoco(robot))(st)
            try:
                c_f, t_f, _ = _time(peer, (mx, qpos, qvel), repeats)
                row.update(forward_compile_s=c_f, forward_run_s=t_f, forward_samples_per_s=n / t_f, ratio=t_f / t_b)
            except Exception as e:  # e.g. an XLA compiler failure of the peer at this batch size
                row.update(forward_error=str(e).splitlines()[0][:300])
                print(f"mjx.forward failed at batch {n}: {row['forward_error']}")
        if bw:
            row["roofline_fraction"] = (n / t_b) * bytes_per_sample / bw
        rows.append(row)
        print(f"{n:>7} | {c_b:>16.2f} | {t_b * 1e3:>13.3f} | {n / t_b:>16.4g} | "
              f"{row.get('forward_compile_s', float('nan')):>21.2f} | {row.get('forward_run_s', float('nan')) * 1e3:>14.3f} | "
              f"{row.get('forward_samples_per_s', float('nan')):>17.4g} | {row.get('ratio', float('nan')):>6.2f} | "
              f"{row.get('roofline_fraction', float('nan')):>8.2%}", flush=True)
        results_path.write_text(json.dumps(dict(meta, results=rows), indent=2))
    # Batched external-wrench estimation: all six F/T sensors, four wrench contacts (both
    # soles and both forearms), one per sub-tree.
    if not args.no_estimation and robot.ft_sensors:
        from wbc_jax import estimation as E

        names = [c for c in ("l_sole_contact", "r_sole_contact", "l_forearm", "r_forearm") if c in robot.frame_names]
        contacts = [E.Contact(c, (0.0, 0.0, 0.0)) for c in names]

        def estimate(r, st, acc, ft):
            return jax.vmap(lambda x, a, f: E.estimate_external_wrenches(r, x, a, f, contacts).wrenches)(st, acc, ft)

        est_rows = []
        est_batches = args.estimation_batch or (batches if on_gpu else [b for b in batches if b <= 64])
        print(f"estimation ({len(robot.ft_sensors)} F/T sensors, {len(contacts)} contacts):")
        if not on_gpu and args.estimation_batch is None and len(est_batches) < len(batches):
            print("  (CPU: batches above 64 skipped by default: the compiled estimator stalls in XLA:CPU "
                  "at batch 1024 with jax 0.10.2; pass --estimation-batch to try)")
        for n in est_batches:
            st = _random_states(robot, n, rng, dtype)
            acc = jnp.asarray(rng.normal(size=(n, robot.nv)), dtype)
            ft = jnp.asarray(rng.normal(size=(n, len(robot.ft_sensors), 6)), dtype)
            c_e, t_e, _ = _time(estimate, (robot, st, acc, ft), repeats)
            est_rows.append(dict(batch=n, compile_s=c_e, run_s=t_e, samples_per_s=n / t_e))
            print(f"{n:>7} | compile {c_e:6.2f} s | run {t_e * 1e3:9.3f} ms | {n / t_e:10.4g} samples/s", flush=True)
            results_path.write_text(json.dumps(dict(meta, results=rows, estimation=est_rows), indent=2))
    print(f"wrote {results_path}")
    return rows


if __name__ == "__main__":
    main()
