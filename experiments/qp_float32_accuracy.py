"""How far the QP controller's float32 torques are from its float64 ones, and why.

    python -m experiments.qp_float32_accuracy [--robot NAME_OR_MJCF] [--batch 64] [--seed 64]
                                              [--chunk 16] [--force-reg W] [--internal-force-reg W]
                                              [--out results/qp_float32_accuracy.json]

The problems are those of :mod:`experiments.qp_benchmark` (the two-foot QP-TSID at random
states near the home posture; its batch-``B`` problems use seed ``B``). Each is solved
three ways, in vmapped chunks of ``--chunk`` (``jax.lax.map``; on the CPU a ``vmap`` over 64 or
more stalls in XLA:CPU, see the README):

* ``float64``: built and solved in float64 (the reference);
* ``rounded``: the float64 problem rounded to float32, solved in float32 (the solver's part
  of the error);
* ``float32``: robot, model quantities and problem in float32, solved in float32 (what a
  float32 rollout computes).

For each: the solved count; the torque error ``max |tau - tau_64| / max |tau_64|`` per problem
(median, 90th percentile, max); the acceleration and contact-force errors (each relative to
its own largest entry); and, for ``rounded``, the float64 cost of its solution against the
optimum, its largest inequality violation (rows normalized) and equality residual, with the
smallest eigenvalue of the cost Hessian. A tiny cost excess beside a large torque error means
the QP is nearly indifferent along a direction that moves the torques: with both feet in
contact, the internal force between them, regularized only by the small force weight
(``--force-reg``, ``w_f``) unless ``--internal-force-reg`` (``w_i``) weights it alone.
Printed, and the JSON at ``--out`` (device, jax version, every number).
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from wbc_jax._jsonfile import write_report


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="iCubGazeboV2_5", help="icub-models name, URDF or generated MJCF path")
    ap.add_argument("--feet", nargs=2, default=None,
                    help="the two foot contacts (default: the robot description's foot contacts)")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seed", type=int, default=None, help="default: the batch size (as in experiments.qp_benchmark)")
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--chunk", type=int, default=16, help="problems per vmapped chunk")
    ap.add_argument("--force-reg", type=float, default=None,
                    help="the force regularization weight w_f (default: QPTSIDWeights' 1e-4)")
    ap.add_argument("--internal-force-reg", type=float, default=None,
                    help="the weight w_i of the feet's internal wrench (default: QPTSIDWeights' 0)")
    ap.add_argument("--out", default="results/qp_float32_accuracy.json")
    args = ap.parse_args(argv)
    if args.batch < 1 or args.chunk < 1:
        ap.error(f"--batch and --chunk must be positive, got {args.batch} and {args.chunk}")
    jax.config.update("jax_enable_x64", True)
    from wbc_jax.control import qp_tsid as QT

    for option, name in (("--force-reg", "force_reg"), ("--internal-force-reg", "internal_force_reg")):
        if getattr(args, name) is not None:
            try:
                QT.QPTSIDWeights.check(name, getattr(args, name))
            except ValueError as e:
                ap.error(f"{option}: {e}")
    import jax.numpy as jnp

    import wbc_jax
    from wbc_jax.control import qp as QP

    from experiments.qp_benchmark import tsid_problems

    seed = args.batch if args.seed is None else args.seed
    robot64 = wbc_jax.load_robot(args.robot)
    nv = robot64.nv
    chunk = min(args.chunk, args.batch)

    def solve(p):
        r = QT.solve_qp_tsid(p, nv, iters=args.iters)
        return r.tau, r.qp.x, r.qp.status

    solve_all = jax.jit(lambda p: jax.lax.map(solve, p, batch_size=chunk))

    def problems(dtype):
        weights = {k: v for k, v in (("force_reg", args.force_reg), ("internal_force_reg", args.internal_force_reg))
                   if v is not None} or None
        states, _, build = tsid_problems(robot64.astype(dtype), args.feet, dtype, weights)
        return jax.jit(lambda s: jax.lax.map(build, s, batch_size=chunk))(states(args.batch, seed=seed))

    p64 = problems(jnp.float64)
    to32 = lambda a: a.astype(jnp.float32) if getattr(a, "dtype", None) == jnp.float64 else a  # noqa: E731
    runs = {"float64": solve_all(p64), "rounded": solve_all(jax.tree_util.tree_map(to32, p64)),
            "float32": solve_all(problems(jnp.float32))}
    tau64, x64, _ = (np.asarray(v, np.float64) for v in runs["float64"])

    def rel(a, ref):
        return np.max(np.abs(a - ref), axis=1) / np.maximum(np.max(np.abs(ref), axis=1), np.finfo(float).tiny)

    def stats(e):
        return dict(median=float(np.median(e)), p90=float(np.quantile(e, 0.9)), max=float(np.max(e)))

    H, g, A, b, C, d = (np.asarray(getattr(p64, k)) for k in ("H", "g", "A", "b", "C", "d"))

    def cost(x):
        return 0.5 * np.einsum("bi,bij,bj->b", x, H, x) + np.einsum("bi,bi->b", g, x)

    force_reg = float(QT.QPTSIDWeights().force_reg if args.force_reg is None else args.force_reg)
    w_i = float(QT.QPTSIDWeights().internal_force_reg if args.internal_force_reg is None else args.internal_force_reg)
    out = dict(robot=robot64.name, batch=args.batch, seed=seed, iters=args.iters, force_reg=force_reg,
               internal_force_reg=w_i,
               device=jax.devices()[0].device_kind, platform=jax.devices()[0].platform, jax=jax.__version__, runs={})
    print(f"robot {robot64.name}, {args.batch} problems (seed {seed}), {args.iters} iterations, w_f {force_reg:g}, w_i {w_i:g}; "
          f"device {out['device']}; jax {jax.__version__}")
    for name, (tau, x, status) in runs.items():
        tau, x, status = np.asarray(tau, np.float64), np.asarray(x, np.float64), np.asarray(status)
        row = dict(solved=int(np.sum(status == QP.SOLVED)))
        if name != "float64":
            row.update(tau_rel_err=stats(rel(tau, tau64)), acc_rel_err=stats(rel(x[:, :nv], x64[:, :nv])),
                       force_rel_err=stats(rel(x[:, nv:], x64[:, nv:])))
        if name == "rounded":
            on = np.isfinite(d)
            viol = np.where(on, (np.einsum("bij,bj->bi", C, x) - np.where(on, d, 0.0)) / np.linalg.norm(C, axis=2), 0)
            row.update(cost_rel_excess=stats((cost(x) - cost(x64)) / np.abs(cost(x64))),
                       max_ineq_violation=float(max(0.0, viol.max())),
                       max_eq_residual=float((np.abs(np.einsum("bij,bj->bi", A, x) - b)
                                              / np.linalg.norm(A, axis=2)).max()),
                       hessian_min_eig_median=float(np.median(np.linalg.eigvalsh(H)[:, 0])))
        out["runs"][name] = row
        line = f"{name:>8}: solved {row['solved']}/{args.batch}"
        if "tau_rel_err" in row:
            line += "; torque error median {median:.2e} p90 {p90:.2e} max {max:.2e}".format(**row["tau_rel_err"])
            line += "; accelerations {median:.2e}".format(**row["acc_rel_err"])
            line += "; forces {median:.2e} (medians)".format(**row["force_rel_err"])
        print(line)
        if "cost_rel_excess" in row:
            print(f"          cost excess median {row['cost_rel_excess']['median']:.2e} max "
                  f"{row['cost_rel_excess']['max']:.2e}; inequality violation {row['max_ineq_violation']:.2e}, "
                  f"equality residual {row['max_eq_residual']:.2e}; smallest Hessian eigenvalue (median) "
                  f"{row['hessian_min_eig_median']:.1e}")
    write_report(args.out, out)
    print(f"wrote {args.out}")
    return out


if __name__ == "__main__":
    main()
