"""The QP controller's force regularization weight ``w_f`` in the closed loop.

    python -m experiments.qp_force_reg --out DIR [--precision float64|float32]
                                       [--values 1e-4 1e-3 1e-2] [--duration 4.0]
                                       [--weight force_reg|internal_force_reg]

With both feet down, the QP-TSID's cost hardly depends on the internal force between the
feet: only ``w_f ||f||_W^2`` fixes it. With a small ``w_f`` a float32 solve lands elsewhere
along that direction than a float64 one, and its torques differ
(:mod:`experiments.qp_float32_accuracy`, ``--force-reg``); a large ``w_f`` also pulls the
total contact wrench away from the momentum task's and the CoPs toward the sole centres. This
runs the QP controller, one rollout per value of ``w_f`` in one ``vmap`` (the weights are
traced), in three cases:

* ``paper``: the paper's CoM sinusoid (A = 0.02 m, 0.15 Hz, world y), friction 1;
* ``low_friction``: the case of :mod:`experiments.qp_vs_analytic` (A = 0.06 m, friction 0.3),
  3 s (the first peak of the sinusoid at 2.67 s);
* ``four_contacts``: :mod:`experiments.four_contacts` (8 s, f_d = 2 N): the feet's force
  regularization pulls load onto the regulated arms, by about ``w_f f_foot / w_arm``.

``--weight internal_force_reg`` varies ``w_i`` instead (``w_f`` at its default): the weight
of the feet's internal wrench alone (:class:`wbc_jax.control.qp_tsid.QPTSIDWeights`), which
pins the split between the feet without moving the total wrench or the arm forces.

For each case and value: CoM RMS and mean error after the 1 s settling (mm, x/y/z), the
smallest plant and commanded CoP margins, the largest friction-cone ratios, the QP's solved
fraction, ``fell``; for ``four_contacts`` also ``arm_force_rel_error``, ``arms_never_touched``,
the mean plant and commanded arm normal forces over the regulated window. Writes
``DIR/qp_{weight}_{precision}.json`` (``weight``: ``force_reg`` or ``internal_force_reg``) and the
torque logs ``DIR/tau_{precision}_{case}.npz`` (``tau_internal_force_reg_{precision}_{case}.npz``
for ``w_i``); once both precisions are in ``DIR``, the float32 run also
reports how far its torques are from the float64 ones along the rollout
(``max_i |tau_32 - tau_64| / max_i |tau_64|`` per control step: median, 90th percentile,
max), which includes the plants' own float32 drift.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from wbc_jax._jsonfile import write_report

CASES = {"paper": dict(amplitude=0.02, friction=None, duration=None),
         "low_friction": dict(amplitude=0.06, friction=0.3, duration=3.0),
         "four_contacts": dict(amplitude=0.0, friction=None, duration=8.0)}


def run_case(case, values, duration, dtype, weight="force_reg"):
    """``(metrics per value, tau (len(values), T, n))`` of one case."""
    import jax.numpy as jnp

    from wbc_jax.sim import compile_and_run, rollout
    from experiments.double_support import contact_quality, run_metrics, setup
    from wbc_jax.control import qp_tsid as QT

    c = CASES[case]
    dur = c["duration"] or duration
    if case == "four_contacts":
        from experiments import four_contacts as FC

        e = FC.setup("iCubGazeboV2_5", duration=dur, controller="qp", dtype=dtype)
    else:
        e = setup("iCubGazeboV2_5", duration=dur, controller="qp", friction=c["friction"], dtype=dtype)
        amp = jnp.asarray(c["amplitude"], e["params"].q_des.dtype)
        e["params"] = dataclasses.replace(e["params"], com_amplitude=amp)
    p = e["params"]

    def one(w_f):
        pw = dataclasses.replace(p, qp_weights=QT.QPTSIDWeights.create(p.q_des.dtype, **{weight: w_f}))
        if case == "four_contacts":
            return FC.simulate(dict(e, params=pw), jax.random.PRNGKey(0))
        return rollout(e["robot"], e["plant"], pw, e["cfg"], e["qpos0"], jax.random.PRNGKey(0),
                       sole_centres=e["centres"])

    logs, t_compile, t_run = compile_and_run(jax.vmap(one), jnp.asarray(values, p.q_des.dtype))
    logs = jax.tree_util.tree_map(np.asarray, logs)
    mu = 1.0 if c["friction"] is None else c["friction"]
    rows = {}
    for i, w_f in enumerate(values):
        L = jax.tree_util.tree_map(lambda x: x[i], logs)
        cq = contact_quality(L, e["polygons"], e["centres"], mu)
        whole, _ = run_metrics(L, e["polygons"])
        after = L["t"] >= 1.0
        err = (L["com"][after] - L["com_des"][after]) * 1e3
        rows[f"{w_f:g}"] = dict(
            com_rms_after_settle_mm=np.sqrt(np.mean(err ** 2, axis=0)).tolist(),
            com_mean_error_after_settle_mm=err.mean(0).tolist(),
            **{k: whole[k] for k in ("min_cop_margin_m", "tsid_ok_fraction", "fell")},
            **{k: cq[k] for k in ("min_commanded_cop_margin_m", "max_friction_cone_ratio",
                                  "max_commanded_friction_cone_ratio")})
        if case == "four_contacts":
            f_d = float(p.arm_force)
            worst, mean_f, t_contact, never = FC.arm_force_metrics(L["t"], L["fsm"], L["arm_wrench_world"][..., 2], f_d)
            win = L["t"] >= (max(t_contact.values()) + 1.0 if t_contact else np.inf)
            rows[f"{w_f:g}"].update(arm_force_rel_error=worst, arms_never_touched=never, arm_force_desired_N=f_d,
                                    arm_force_N=mean_f, commanded_arm_normal_force_N=(
                                        L["f_star"][win, 2:, 2].mean(0).tolist() if win.any() else None))
    info = dict(amplitude_m=c["amplitude"], friction=mu, duration_s=dur, compile_s=t_compile, run_s=t_run)
    return dict(info, rows=rows), logs["tau"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/qp_force_reg")
    ap.add_argument("--precision", choices=("float64", "float32"), default="float64")
    ap.add_argument("--values", type=float, nargs="+", default=[1e-4, 1e-3, 1e-2])
    ap.add_argument("--duration", type=float, default=4.0, help="simulated s of the paper case")
    ap.add_argument("--weight", choices=("force_reg", "internal_force_reg"), default="force_reg",
                    help="the weight the values set: w_f (default) or w_i")
    args = ap.parse_args(argv)
    if not (np.isfinite(args.duration) and args.duration > 1.0):
        ap.error(f"--duration must exceed the 1 s settling, got {args.duration}")
    jax.config.update("jax_enable_x64", args.precision == "float64")
    from wbc_jax.control.qp_tsid import QPTSIDWeights

    try:
        for v in args.values:
            QPTSIDWeights.check(args.weight, v)
    except ValueError as e:
        ap.error(f"--values: {e}")
    import jax.numpy as jnp

    dtype = jnp.float64 if args.precision == "float64" else jnp.float32
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tag = "" if args.weight == "force_reg" else "internal_force_reg_"  # (the w_f files keep their names)
    doc = dict(precision=args.precision, weight=args.weight, values=args.values, device=jax.devices()[0].device_kind,
               jax=jax.__version__, cases={})
    for case in CASES:
        doc["cases"][case], tau = run_case(case, args.values, args.duration, dtype, args.weight)
        np.savez_compressed(out_dir / f"tau_{tag}{args.precision}_{case}.npz", tau=tau, values=np.asarray(args.values))
        other = out_dir / f"tau_{tag}{'float64' if args.precision == 'float32' else 'float32'}_{case}.npz"
        if other.is_file():
            with np.load(other) as z:
                if z["tau"].shape == tau.shape and np.allclose(z["values"], args.values):
                    a, b = np.asarray(z["tau"], np.float64), np.asarray(tau, np.float64)
                    r = np.max(np.abs(a - b), -1) / np.maximum(np.max(np.abs(a), -1), 1e-12)  # (values, T)
                    for i, w_f in enumerate(args.values):
                        doc["cases"][case]["rows"][f"{w_f:g}"]["tau_float32_vs_float64"] = dict(
                            median=float(np.median(r[i])), p90=float(np.percentile(r[i], 90)), max=float(r[i].max()))
        for v, row in doc["cases"][case]["rows"].items():
            cmp = row.get("tau_float32_vs_float64")
            print(f"{case:>12} {'w_f' if args.weight == 'force_reg' else 'w_i'} {v:>6}: CoM RMS (mm) " + " ".join(f"{x:.3f}" for x in row["com_rms_after_settle_mm"])
                  + f", mean z {row['com_mean_error_after_settle_mm'][2]:+.3f}; CoP margin plant "
                  f"{row['min_cop_margin_m'] * 1e3:.2f} mm, commanded {row['min_commanded_cop_margin_m'] * 1e3:.2f} mm; "
                  f"cone ratio {row['max_friction_cone_ratio']:.3f}; solved {row['tsid_ok_fraction']:.3f}"
                  + (f"; arm force error {row['arm_force_rel_error']:.2%}" if row.get("arm_force_rel_error") is not None
                     else f"; arms never touched: {row['arms_never_touched']}" if row.get("arms_never_touched") else "")
                  + (f"; tau 32 vs 64 median {cmp['median']:.2%} max {cmp['max']:.2%}" if cmp else ""), flush=True)
    doc["wall_s"] = time.perf_counter() - t0
    path = write_report(out_dir / f"qp_{args.weight}_{args.precision}.json", doc)
    print(f"wrote {path}")
    return doc


if __name__ == "__main__":
    main()
