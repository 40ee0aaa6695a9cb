"""Paper §4.4, first experiment: balancing on both feet while the CoM follows eq. 18.

    python -m experiments.double_support --out DIR [--duration 24] [--batch 1] [--mass-error 0.0]
                                         [--ft-noise 0.0] [--float32]

The CoM reference is ``x_d(t) = x_0 + A sin(2 pi f_r t)`` along the transverse (world y)
axis with A = 0.02 m, f_r = 0.15 Hz, starting after 1 s of settling; the posture is held at
the home posture. Writes ``DIR/metrics.json`` and ``DIR/double_support.png`` (the analogues of
the paper's Figures 7 and 8: feet forces and CoM over time; feet CoP within the foot outlines).

Metrics (evaluation window: 3 reference periods after settling, or what the run has):
``com_rms_error_m`` [x, y, z] RMS of CoM minus reference; ``min_cop_margin_m`` smallest signed
distance of either foot's CoP to its sole-polygon border over the whole run (positive inside,
from the plant's contact forces); ``max_friction_cone_violation`` largest
``|f_t| - mu f_n`` (N, 0 when inside) of either foot's net contact force; ``fell`` base
height dropped by more than 0.1 m; ``control_rate_hz``, ``sim_rate_hz``;
``sim_seconds_per_wall_second`` of the batched rollout after compilation; ``batch``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


def sole_polygons(robot):
    from wbc_jax.contacts import chebyshev_centre, sole_surface

    out, centres = [], []
    for side in ("l", "r"):
        s = sole_surface(robot, side)
        v = np.asarray(s.vertices)
        c, _ = chebyshev_centre(jnp.asarray(v))
        out.append(v)
        centres.append([float(c[0]), float(c[1]), 0.0])
    return out, np.asarray(centres)


def foot_cops(logs, mu=1.0):
    """Per-foot CoP (T, 2, 2) in the sole frames, normal forces (T, 2), cone violations (T, 2)."""
    W = np.asarray(logs["foot_wrench_world"])  # (T, 2, 6) about the world origin
    P = np.asarray(logs["sole_pos"])
    R = np.asarray(logs["sole_rot"]).reshape(P.shape[:-1] + (3, 3))
    f = W[..., :3]
    tau_o = W[..., 3:] - np.cross(P, f)  # about the sole-frame origin
    f_s = np.einsum("...ji,...j->...i", R, f)
    t_s = np.einsum("...ji,...j->...i", R, tau_o)
    fn = f_s[..., 2]
    safe = np.where(np.abs(fn) > 1e-9, fn, 1.0)
    cop = np.stack([-t_s[..., 1] / safe, t_s[..., 0] / safe], -1)
    viol = np.linalg.norm(f_s[..., :2], axis=-1) - mu * fn
    return cop, fn, viol


def polygon_margin(v, p):
    """Signed distance (positive inside) of points p (..., 2) to a CCW convex polygon v (k, 2)."""
    e = np.roll(v, -1, 0) - v
    nrm = np.stack([e[:, 1], -e[:, 0]], -1) / np.linalg.norm(e, axis=1, keepdims=True)  # outward
    d = np.einsum("kj,...kj->...k", nrm, p[..., None, :] - v)
    return -d.max(-1)


def run(args):
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    import wbc_jax
    from experiments.closed_loop import LoopConfig, compile_and_run, default_params, make_plant, rollout
    from wbc_jax.dynamics import total_mass

    dtype = jnp.float32 if args.float32 else jnp.float64
    robot = wbc_jax.load_robot(args.robot, scene="flat")
    plant = make_plant(robot.mj_model)
    if args.mass_error:
        robot = robot.with_inertial_parameters(robot.inertial_params * (1.0 + args.mass_error))
    robot = robot.astype(dtype)
    polys, centres = sole_polygons(robot)
    qpos0 = robot.mj_model.key_qpos[0]
    q_des = qpos0[7:]
    cfg = LoopConfig(duration=args.duration)
    params = default_params(robot, q_des, dtype=dtype, ft_noise=jnp.full(6, args.ft_noise, dtype))
    batch = args.batch
    keys = jax.random.split(jax.random.PRNGKey(0), batch)

    def one(key):
        return rollout(robot, plant, params, cfg, qpos0, key, sole_centres=centres)

    logs, t_compile, t_run = compile_and_run(jax.vmap(one), keys)
    logs = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], logs)  # robot 0 for the metrics
    t = logs["t"]
    period = 1.0 / 0.15
    window = (t >= cfg.settle) & (t <= cfg.settle + 3 * period)
    err = logs["com"] - logs["com_des"]
    com_rms = np.sqrt(np.mean(err[window] ** 2, axis=0))
    cop, fn_, viol = foot_cops(logs)
    margins = np.stack([polygon_margin(polys[k], cop[:, k]) for k in range(2)], -1)
    fell = bool(logs["base_height"].min() < logs["base_height"][0] - 0.1)
    metrics = dict(
        com_rms_error_m=com_rms.tolist(), min_cop_margin_m=float(margins.min()),
        max_friction_cone_violation=float(max(0.0, viol.max())), min_normal_force_N=float(fn_.min()), fell=fell,
        control_rate_hz=1.0 / cfg.control_dt, sim_rate_hz=1.0 / cfg.sim_dt, duration_s=cfg.duration,
        evaluation_window_s=[float(cfg.settle), float(min(t[-1], cfg.settle + 3 * period))],
        batch=batch, compile_s=t_compile, run_s=t_run, sim_seconds_per_wall_second=batch * cfg.duration / t_run,
        tsid_ok_fraction=float(np.mean(logs["tsid_ok"])), mass_error=args.mass_error, ft_noise=args.ft_noise,
        controller_mass_kg=float(total_mass(robot)), device=jax.devices()[0].device_kind, jax=jax.__version__,
        dtype=str(jnp.dtype(dtype)),
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    np.savez_compressed(out / "logs.npz", **{k: v for k, v in logs.items()})
    _plot(out / "double_support.png", t, logs, cop, polys)
    print(json.dumps(metrics, indent=2))
    return metrics


def _plot(path, t, logs, cop, polys):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: skipped the plot")
        return
    W = np.asarray(logs["foot_wrench_world"])
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.5))
    for k, name in enumerate(("left", "right")):
        ax[0].plot(t, W[:, k, 1], label=f"{name} foot f_y")
        ax[0].plot(t, W[:, k, 2], label=f"{name} foot f_z")
    ax[0].set(xlabel="t [s]", ylabel="contact force [N]", title="feet forces (cf. Fig. 7 top)")
    ax[0].legend(fontsize=7)
    ax[1].plot(t, logs["com"][:, 1], label="CoM y")
    ax[1].plot(t, logs["com_des"][:, 1], "--", label="reference y")
    ax[1].plot(t, logs["com"][:, 0] - logs["com"][0, 0] + logs["com"][0, 1], label="CoM x (shifted)")
    ax[1].set(xlabel="t [s]", ylabel="[m]", title="CoM (cf. Fig. 7 bottom)")
    ax[1].legend(fontsize=7)
    plot_feet_cop(ax[2], cop, polys, "feet CoP (cf. Fig. 8)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def plot_feet_cop(ax, cop, polys, title):
    """Both feet's CoP traces inside their sole outlines (sole frames, feet drawn apart)."""
    for k, name in enumerate(("left", "right")):
        v = np.vstack([polys[k], polys[k][:1]])
        off = 0.12 if k == 0 else -0.12
        ax.plot(v[:, 0], v[:, 1] + off, "k-")
        ax.plot(cop[:, k, 0], cop[:, k, 1] + off, ".", ms=2, label=f"{name} CoP")
    ax.set(aspect="equal", xlabel="sole x [m]", ylabel="sole y (offset) [m]", title=title)
    ax.legend(fontsize=7)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/double_support")
    ap.add_argument("--robot", default="iCubGazeboV2_5")
    ap.add_argument("--duration", type=float, default=1.0 + 3 / 0.15 + 0.5)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--mass-error", type=float, default=0.0, help="controller model masses scaled by 1 + this")
    ap.add_argument("--ft-noise", type=float, default=0.0, help="F/T noise std (N and Nm)")
    ap.add_argument("--float32", action="store_true")
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    main()
