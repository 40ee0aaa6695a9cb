"""A case the analytic controller cannot handle and the QP controller can: double support with
a large lateral CoM sinusoid on a low-friction floor.

    python -m experiments.qp_vs_analytic --out DIR [--amplitude 0.06] [--friction 0.3]
                                         [--frequency 0.15] [--duration 3.0]

The double-support experiment (:mod:`experiments.double_support`) with the CoM reference
``x_0 + A sin(2 pi f t)`` along world y, ``A = 0.06`` m (three times the paper's), and the
friction coefficient ``mu`` of every plant geom and of the QP controller's cones set to 0.3.
The analytic controller (eq. 16-17 then eq. 8-11) distributes the moment needed to shift the
CoM mostly as foot torques (its ``W`` penalizes torques only ten times more than forces), so
the commanded CoP of each foot follows the CoM and leaves the sole near the peak of the
sinusoid; the QP controller keeps every commanded CoP at least ``qp_cop_margin`` inside its
sole and every commanded force inside the inscribed friction pyramid, and shifts the weight
between the feet instead. Both controllers run the same plant, references and horizon
(default 3 s: 1 s of settling and the first peak of the sinusoid at 2.67 s; a short horizon
keeps the CPU run short).

Writes ``DIR/qp_vs_analytic.json``: for each controller the keys of
:mod:`experiments.double_support` (``min_cop_margin_m``, ``max_friction_cone_ratio``,
``max_commanded_friction_cone_ratio``, ``min_commanded_cop_margin_m``, ``fell``,
``com_rms_error_m``, ...), ``fall_time_s``, the contact keys over the steps before the fall
(``before_fall``: after a fall the numbers no longer describe balancing), the first times
the commanded CoP leaves a sole and a commanded force leaves the friction cone, the same
quantities per 0.5 s window (``windows``), and the settings; ``DIR/logs_{controller}.npz``
the logs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

from wbc_jax._jsonfile import write_report


def run_one(controller, args):
    import jax.numpy as jnp

    from wbc_jax.sim import compile_and_run, rollout
    from experiments.double_support import contact_quality, evaluate, setup, with_qp_iters

    e = setup(args.robot, duration=args.duration, controller=controller, friction=args.friction)
    if controller == "qp":
        e = with_qp_iters(e, args.qp_iters)
    p = e["params"]
    p = dataclasses.replace(p, com_amplitude=jnp.asarray(args.amplitude, p.q_des.dtype),
                            com_frequency=jnp.asarray(args.frequency, p.q_des.dtype))

    def one(key):
        return rollout(e["robot"], e["plant"], p, e["cfg"], e["qpos0"], key, sole_centres=e["centres"])

    logs, t_compile, t_run = compile_and_run(one, jax.random.PRNGKey(0))
    logs = jax.tree_util.tree_map(np.asarray, logs)
    ev, _ = evaluate(logs, e["cfg"], e["polygons"], e["robot"].joint_names)
    ev.pop("torque_tracking_rms_by_joint_Nm", None)
    ev.update(contact_quality(logs, e["polygons"], e["centres"], args.friction))
    ev.update(compile_s=t_compile, run_s=t_run)
    # before a fall (base 0.1 m below its start), when the numbers still describe balancing
    t, zb = logs["t"], logs["base_height"]
    fell_at = np.nonzero(zb < zb[0] - 0.1)[0]
    ev["fall_time_s"] = float(t[fell_at[0]]) if len(fell_at) else None
    end = int(fell_at[0]) if len(fell_at) else len(t)
    pre = jax.tree_util.tree_map(lambda x: x[:end], logs)
    ev["before_fall"] = contact_quality(pre, e["polygons"], e["centres"], args.friction)
    # first control step whose commanded CoP leaves a sole / commanded force leaves the cone
    first = {}
    for k in range(1, end + 1):
        cq = contact_quality(jax.tree_util.tree_map(lambda x: x[:k], logs), e["polygons"], e["centres"], args.friction)
        if "cop" not in first and cq["min_commanded_cop_margin_m"] < 0:
            first["cop"] = float(t[k - 1])
        if "cone" not in first and cq["max_commanded_friction_cone_ratio"] > 1:
            first["cone"] = float(t[k - 1])
        if len(first) == 2:
            break
    ev["first_commanded_cop_outside_sole_s"] = first.get("cop")
    ev["first_commanded_force_outside_cone_s"] = first.get("cone")
    # per 0.5 s window: the commanded and the plant's contact quality, the smaller normal force
    from experiments.double_support import foot_cops, polygon_margin

    cop, fn, _ = foot_cops(logs)
    plant_margin = np.stack([polygon_margin(e["polygons"][k], cop[:, k]) for k in range(2)], -1)
    windows = []
    for t0 in np.arange(0.0, float(t[-1]) + 1e-9, 0.5):
        w = (t >= t0) & (t < t0 + 0.5)
        if not w.any():
            continue
        cq = contact_quality(jax.tree_util.tree_map(lambda x: x[w], logs), e["polygons"], e["centres"], args.friction)
        on = fn[w] > 1.0
        windows.append(dict(t=[float(t0), float(t0 + 0.5)], min_foot_normal_force_N=float(fn[w].min()),
                            min_plant_cop_margin_m=float(np.min(np.where(on, plant_margin[w], np.inf))),
                            min_commanded_cop_margin_m=cq["min_commanded_cop_margin_m"],
                            max_commanded_friction_cone_ratio=cq["max_commanded_friction_cone_ratio"],
                            max_friction_cone_ratio=cq["max_friction_cone_ratio"]))
    ev["windows"] = windows
    return ev, logs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/qp_vs_analytic")
    ap.add_argument("--robot", default="iCubGazeboV2_5")
    ap.add_argument("--amplitude", type=float, default=0.06)
    ap.add_argument("--frequency", type=float, default=0.15)
    ap.add_argument("--friction", type=float, default=0.3)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--controllers", default="analytic,qp")
    ap.add_argument("--qp-iters", type=int, default=None,
                    help="interior-point iterations of the QP controller per control step (default: the loop's 25)")
    args = ap.parse_args(argv)
    from experiments.double_support import check_qp_iters

    try:
        check_qp_iters(args.qp_iters)
    except ValueError as e:
        ap.error(str(e))
    jax.config.update("jax_enable_x64", True)
    out = dict(settings=dict(amplitude_m=args.amplitude, frequency_hz=args.frequency, friction=args.friction,
                             duration_s=args.duration, axis="world y", robot=args.robot,
                             qp_iters=args.qp_iters),
               jax=jax.__version__, device=jax.devices()[0].device_kind)
    d = Path(args.out)
    d.mkdir(parents=True, exist_ok=True)
    for c in args.controllers.split(","):
        out[c], logs = run_one(c, args)
        np.savez_compressed(d / f"logs_{c}.npz", **logs)
        print(c, json.dumps(out[c], indent=1))
    write_report(d / "qp_vs_analytic.json", out)
    print(f"wrote {d / 'qp_vs_analytic.json'}")
    return out


if __name__ == "__main__":
    main()
