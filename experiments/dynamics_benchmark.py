"""Dynamics demo and benchmark on the default robot (the iCub).

Times ``jit(vmap(bundle))`` where the bundle is what a whole-body controller needs at every
step: mass matrix + bias forces + the two sole Jacobians + centroidal momentum matrix
(:func:`wbc_jax.dynamics.whole_body_bundle`, a ``WholeBodyBundle``), against ``mjx.forward`` of
the same model with contacts disabled, side by side in one run, at several batch sizes. Compile
time is reported apart from run time. Prints a table and writes JSON. Also reported: the
per-stage split (kinematics / M / h / Jacobians, each timed alone with the stages it needs;
``--no-split`` skips it) and the number of top-level compiled ops (on a GPU, kernel launches) of each
program. ``--profile BATCH`` lists the bundle's compiled ops by device time (from a
``jax.profiler`` trace); ``--ablations BATCH`` times the bundle with each design choice of the
dynamics core undone (see :mod:`wbc_jax.dynamics._stages`).

    python -m experiments.dynamics_benchmark [--robot NAME_OR_PATH] [--batch 1 64 1024 8192]
        [--profile 8192] [--ablations 8192]
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax._jsonfile import write_report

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


def _kernel_counts(compiled):
    """Top-level operations of the compiled module's entry computation (on a GPU each fusion
    and custom call is one kernel launch): ``{op: count}`` for the kinds that matter here."""
    import re
    from collections import Counter

    try:
        text = compiled.as_text()
    except Exception:  # noqa: BLE001 - not every backend prints its module
        return {}
    entry = text[text.index("ENTRY"):]
    ops = Counter()
    for line in entry.splitlines()[1:]:
        if line.startswith("}"):
            break
        m = re.match(r"\s*(?:ROOT )?%?[\w.\-]+ = .*? ([a-z][\w\-]*)\(", line)
        if m:
            ops[m.group(1)] += 1
    keep = ("fusion", "custom-call", "gather", "scatter", "while", "dot", "copy", "transpose")
    return {k: ops[k] for k in keep if ops[k]}


def _kernel_profile(fn, args, reps=10, top=25):
    """Device time per call of each compiled op (GPU: each kernel), from a ``jax.profiler``
    trace: ``(total_s, [(seconds_per_call, launches_per_call, name), ...])`` largest first."""
    import glob
    import tempfile
    from collections import Counter

    compiled = jax.jit(fn).lower(*args).compile()
    for _ in range(3):
        jax.block_until_ready(compiled(*args))
    tmp = tempfile.mkdtemp()
    with jax.profiler.trace(tmp):
        for _ in range(reps):
            jax.block_until_ready(compiled(*args))
    data = jax.profiler.ProfileData.from_file(glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True)[0])
    dur, cnt = Counter(), Counter()
    for plane in data.planes:
        if plane.name.startswith("/device:GPU"):
            lines = {ln.name: ln for ln in plane.lines}
            chosen = [lines["XLA Ops"]] if "XLA Ops" in lines else [max(plane.lines, key=lambda ln: len(list(ln.events)))]
        elif plane.name == "/host:CPU" and jax.devices()[0].platform == "cpu":
            chosen = [ln for ln in plane.lines if ln.name.startswith("tf_XLA")]
        else:
            continue
        for ln in chosen:
            for ev in ln.events:
                if "ThreadpoolListener" in ev.name or "ThunkExecutor" in ev.name or ev.name.startswith("end:"):
                    continue
                dur[ev.name] += ev.duration_ns * 1e-9 / reps
                cnt[ev.name] += 1
    return sum(dur.values()), [(t, cnt[k] / reps, k) for k, t in dur.most_common(top)]


def _ablations():
    """Variants of the dynamics core that undo one design choice each, for ``--ablations``:
    ``{name: (module, attribute, replacement)}`` patched into :mod:`wbc_jax.dynamics._stages`
    while the variant is compiled."""
    from wbc_jax.dynamics import _stages as S

    def gather_rows(x, idx):  # a gather instead of slices (batch axis moves behind the rows)
        return jnp.take(x, jnp.asarray(idx), axis=0)

    def right_matmul(T, x):  # the static matrix on the left: batch in the middle of the result
        return jnp.matmul(jnp.asarray(T, x.dtype), x, precision=S.HIGHEST)

    return {"no materialization barriers": (S, "_materialize", lambda x: x),
            "gathers instead of slices": (S, "_rows", gather_rows),
            "tree products T @ x": (S, "tree_matmul", right_matmul)}


def _stage_functions(robot, frames=("l_sole", "r_sole")):
    """The bundle's parts, each with the stages it needs, for the per-stage split."""
    from wbc_jax.dynamics import _stages as S, frames as F, rigid_body as RB

    fids = [robot.frame_id(f) for f in frames]

    def kinematics(r, st):
        s = S.stages(r, st)
        return s.xpos, s.xmat, s.cdof, s.cdof_dot, s.cvel, s.cinert

    return {
        "kinematics": kinematics,
        "M": lambda r, st: RB._mass_matrix(r, S.stages(r, st, velocity=False)),
        "h": lambda r, st: RB._rne(r, S.stages(r, st)),
        "J": lambda r, st: [F._frame_jacobian(r, S.stages(r, st, velocity=False), f) for f in fids],
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="iCubGazeboV2_5", help="icub-models name, URDF or generated MJCF path")
    ap.add_argument("--batch", type=int, nargs="+", default=None,
                    help="batch sizes (default 1 64 1024 8192, plus 32768 65536 on a GPU)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--out", default="results/dynamics_benchmark.json")
    ap.add_argument("--no-peer", action="store_true", help="skip mjx.forward")
    ap.add_argument("--profile", type=int, default=None, metavar="BATCH",
                    help="after the table, list the bundle's compiled ops (GPU kernels) by device time at this batch")
    ap.add_argument("--ablations", type=int, default=None, metavar="BATCH",
                    help="time the bundle at this batch with each design choice of the dynamics core undone")
    ap.add_argument("--no-split", action="store_true",
                    help="skip the per-stage split (kinematics / M / h / Jacobians, each timed with the stages it needs)")
    ap.add_argument("--no-estimation", action="store_true", help="skip the estimation benchmark")
    ap.add_argument("--no-single", action="store_true", help="skip the unbatched single-call timings")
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
    stages = {} if args.no_split else _stage_functions(robot)
    # Unbatched single call (what a 1 kHz controller on one robot pays): with the robot as a
    # jit argument (its ~125 array leaves are flattened at every call) and closed over, as
    # in a compiled control loop.
    one = jax.tree_util.tree_map(lambda x: x[0], _random_states(robot, 1, rng, dtype))
    single_us = closed_us = None  # --no-single
    if not args.no_single:
        _, t_single, _ = _time(D.whole_body_bundle, (robot, one), repeats * 20)
        _, t_closed, _ = _time(lambda st: D.whole_body_bundle(robot, st), (one,), repeats * 20)
        single_us, closed_us = t_single * 1e6, t_closed * 1e6
        print(f"single unbatched bundle call: {single_us:.1f} us (robot as argument), "
              f"{closed_us:.1f} us (robot closed over)")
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
                peak_bandwidth_bytes_per_s=bw, single_call_us=single_us,
                single_call_closed_over_us=closed_us)
    for n in batches:
        st = _random_states(robot, n, rng, dtype)
        c_b, t_b, comp_b = _time(bundle, (robot, st), repeats)
        row = dict(batch=n, bundle_compile_s=c_b, bundle_run_s=t_b, bundle_samples_per_s=n / t_b,
                   bundle_ops=_kernel_counts(comp_b))
        if not args.no_peer:
            qpos, qvel = jax.vmap(lambda x: x.to_mujoco(robot))(st)
            try:
                c_f, t_f, comp_f = _time(peer, (mx, qpos, qvel), repeats)
                row.update(forward_compile_s=c_f, forward_run_s=t_f, forward_samples_per_s=n / t_f, ratio=t_f / t_b,
                           forward_ops=_kernel_counts(comp_f))
            except Exception as e:  # e.g. an XLA compiler failure of the peer at this batch size
                row.update(forward_error=str(e).splitlines()[0][:300])
                print(f"mjx.forward failed at batch {n}: {row['forward_error']}")
        if bw:
            row["roofline_fraction"] = (n / t_b) * bytes_per_sample / bw
        if not args.no_split:
            row["split_run_s"] = {name: _time(lambda r, x, f=f: jax.vmap(f, in_axes=(None, 0))(r, x), (robot, st),
                                              repeats)[1] for name, f in stages.items()}
        rows.append(row)
        print(f"{n:>7} | {c_b:>16.2f} | {t_b * 1e3:>13.3f} | {n / t_b:>16.4g} | "
              f"{row.get('forward_compile_s', float('nan')):>21.2f} | {row.get('forward_run_s', float('nan')) * 1e3:>14.3f} | "
              f"{row.get('forward_samples_per_s', float('nan')):>17.4g} | {row.get('ratio', float('nan')):>6.2f} | "
              f"{row.get('roofline_fraction', float('nan')):>8.2%}", flush=True)
        write_report(results_path, dict(meta, results=rows))
    if not args.no_split:
        print("per-stage split, run ms (each part timed alone with the stages it needs; "
              "'kinematics' = positions, motion subspaces, velocities, inertias):")
        print(f"{'batch':>7} | " + " | ".join(f"{k:>10}" for k in stages) + f" | {'bundle':>10}")
        for row in rows:
            print(f"{row['batch']:>7} | " + " | ".join(f"{row['split_run_s'][k] * 1e3:>10.3f}" for k in stages)
                  + f" | {row['bundle_run_s'] * 1e3:>10.3f}")
    print("compiled entry-computation ops (GPU: one kernel per fusion/custom-call): "
          + "; ".join(f"batch {r['batch']}: bundle {r['bundle_ops']}" + (f", mjx.forward {r['forward_ops']}"
                                                                          if 'forward_ops' in r else "") for r in rows))
    if args.profile:
        st = _random_states(robot, args.profile, rng, dtype)
        total, ops = _kernel_profile(bundle, (robot, st))
        print(f"bundle at batch {args.profile}: {total * 1e3:.3f} ms device time per call in its ops; largest:")
        for t, k, name in ops:
            print(f"  {t * 1e6:9.1f} us  x{k:<4.0f} {name[:100]}")
        meta["profile"] = dict(batch=args.profile, device_time_s=total,
                               ops=[dict(name=n, time_s=t, count=k) for t, k, n in ops])
        write_report(results_path, dict(meta, results=rows))
    if args.ablations:
        st = _random_states(robot, args.ablations, rng, dtype)
        base = _time(bundle, (robot, st), repeats)[1]
        abl = {"as built": base}
        for name, (mod, attr, repl) in _ablations().items():
            orig = getattr(mod, attr)
            setattr(mod, attr, repl)
            try:
                abl[name] = _time(bundle, (robot, st), repeats)[1]
            finally:
                setattr(mod, attr, orig)
        print(f"ablations of the dynamics core, bundle at batch {args.ablations} (run ms): "
              + "; ".join(f"{k} {v * 1e3:.3f}" for k, v in abl.items()))
        meta["ablations"] = dict(batch=args.ablations, run_s=abl)
        write_report(results_path, dict(meta, results=rows))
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
            write_report(results_path, dict(meta, results=rows, estimation=est_rows))
    print(f"wrote {results_path}")
    return rows


if __name__ == "__main__":
    main()
