"""Gradient-based tuning of the controller gains through the closed loop (MJX plant).

    python -m experiments.tune --out DIR [--duration 1.5] [--batch 8] [--heldout 16] [--steps 30]
        [--lr 0.05] [--clip 1.0] [--robot NAME_OR_XML] [--float32] [--fd-duration 0.05]

The gains ``theta = log([com_omega, com_damping_ratio, angular_damping, posture_kp,
posture_damping_ratio])`` (log-parametrized: positive, scale-free steps) start from the
paper-style hand gains of :func:`wbc_jax.control.default_params` (8 rad/s, 1, 10 1/s,
30 1/s^2, 1). The loss of one rollout of the double-support experiment (ideal actuation) is

    L = mean_t |c(t) - c_d(t)|^2 / (1 cm)^2  +  w * mean_t sum_feet softplus((m_0 - margin) / s)

with ``margin`` each foot's CoP margin to its sole border (plant contact forces), ``m_0 = 2 cm``,
``s = 2 mm`` (a smooth hinge: next to no penalty well inside, linear outside) and ``w = 0.1``; the
terms are running sums in the scan carry (:class:`LossReducer`). The training loss averages
``--batch`` randomized controller models (every mass scaled by ``1 + U[-0.2, 0.2]``, whole-body
CoM shifted by ``U[-1, 1] cm`` in x and y; ``experiments.sweep_loop``), the held-out loss
``--heldout`` other draws. Optimizer: ``optax.chain(optax.clip_by_global_norm(clip),
optax.adam(lr))``: the gradient norm is clipped (default 1.0) because a rollout near a
contact change can give a large gradient; the reported gradient norms say how often it bit.

Gradients through MJX contacts: MJX iterates its constraint solver in a ``lax.while_loop``
(until the tolerance or ``opt.iterations``), which reverse mode cannot differentiate, and one
iteration alone (``opt.iterations = 1``) lets the plant diverge for some of the randomized
models. The *training* plant therefore runs the solver as a ``lax.scan`` of
``SOLVER_ITERATIONS = 4`` iterations (:func:`scan_solver`: MJX's own scan-based loop, no-ops
after convergence) with 8 line-search iterations; its soft contacts are a smooth function of the
state, the contact *set* is fixed (sole boxes on the plane, distance-based activation), and the
TSID pseudo-inverse has its own JVP (:func:`wbc_jax.control.tsid.pinv`). The held-out losses
are reported on that plant and on the model's own solver settings (forward only, ``while_loop``
to the tolerance), so the tuned gains are also judged on a plant they were not trained on. The
gradient is checked against central finite differences of the same loss on a short horizon
(``--fd-duration``), per gain and along a random direction; the agreement is written to the
JSON. Smoothing: the softplus CoP hinge and the capped solver; nothing else.

Writes ``DIR/tune.json``: the gains before and after, the training curve, the held-out loss
before and after (mean and per model), the FD check, device and jax version.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax._jsonfile import write_report

GAINS = ("com_omega", "com_damping_ratio", "angular_damping", "posture_kp", "posture_damping_ratio")
HAND_GAINS = (8.0, 1.0, 10.0, 30.0, 1.0)  # the sweep's defaults (posture_kp: see hand_gains)
COM_SCALE = 0.01
MARGIN_0, MARGIN_S = 0.02, 0.002
SOLVER_ITERATIONS = 4  # constraint-solver iterations of the differentiated plant (see scan_solver)


@dataclasses.dataclass(frozen=True)
class LossReducer:
    """Running sums of the tuning loss's terms over the control steps."""

    polygons: tuple
    dtype: object

    def init(self):
        z = jnp.zeros((), self.dtype)
        return dict(com=z, cop=z, n=z)

    def update(self, a, log):
        from experiments.sweep_loop import foot_cop_margins

        err = log["com"] - log["com_des"]
        margin, _, _ = foot_cop_margins(log, self.polygons)
        hinge = jax.nn.softplus((MARGIN_0 - margin) / MARGIN_S)
        return dict(com=a["com"] + jnp.sum(err ** 2) / COM_SCALE ** 2, cop=a["cop"] + jnp.sum(hinge), n=a["n"] + 1.0)

    def finalize(self, a):
        return dict(com=a["com"] / a["n"], cop=a["cop"] / a["n"])


def hand_gains(robot) -> tuple:
    """The gains the tuning starts from: :data:`HAND_GAINS`, with the posture stiffness of the
    robot's description (``[controller] posture_kp``) where it gives one."""
    from experiments.sweep_loop import parameters_for

    g = dict(zip(GAINS, HAND_GAINS))
    g["posture_kp"] = float(parameters_for(robot)["posture_kp"].default)
    return tuple(g[k] for k in GAINS)


def model_rows(n, seed, dtype):
    """``n`` randomized controller models (parameter rows of :data:`experiments.sweep_loop.PARAMETERS`)."""
    from experiments.sweep_loop import PARAMETERS

    rng = np.random.default_rng(seed)
    rows = {k: np.full(n, v.default if not isinstance(v.default, str) else 0.0) for k, v in PARAMETERS.items()}
    rows["ft_noise_torque"] = rows["ft_noise"]
    rows["mass_error"] = rng.uniform(-0.2, 0.2, n)
    rows["com_shift_x"] = rng.uniform(-0.01, 0.01, n)
    rows["com_shift_y"] = rng.uniform(-0.01, 0.01, n)
    return {k: jnp.asarray(v, dtype) for k, v in rows.items()}


def make_loss(base, cop_weight=0.1):
    """``loss(theta, rows, keys) -> (mean loss, per-model losses)`` (traced; rows batched)."""
    from wbc_jax.sim import rollout
    from experiments.sweep_loop import rollout_inputs

    w = cop_weight
    reducer = LossReducer(tuple(base["polygons_j"]), base["dtype"])

    def one(theta, p, key):
        g = jnp.exp(theta)
        p = dict(p, **{k: g[i] for i, k in enumerate(GAINS)})
        args, kwargs, _ = rollout_inputs(base, p, key)
        r = rollout(*args, **kwargs, reducer=reducer)
        return r["com"] + w * r["cop"]

    def loss(theta, rows, keys):
        per = jax.vmap(one, in_axes=(None, 0, 0))(theta, rows, keys)
        return jnp.mean(per), per

    return loss


def fd_check(loss, theta, rows, keys, eps=1e-3, seed=0):
    """Gradient of ``loss`` at ``theta`` vs central differences (per gain and along a random
    direction); returns a dict with both and the relative errors."""
    jitted = jax.jit(jax.value_and_grad(lambda th: loss(th, rows, keys)[0]))

    def vg(th):
        with scan_solver():
            return jitted(th)

    (l0, g) = vg(theta)
    g = np.asarray(g)
    fd = []
    f = lambda th: float(vg(th)[0])  # noqa: E731 (one compiled function for both)
    n = theta.shape[0]
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps
        fd.append((f(theta + e) - f(theta - e)) / (2 * eps))
    fd = np.asarray(fd)
    v = np.random.default_rng(seed).normal(size=n)
    v /= np.linalg.norm(v)
    fd_dir = (f(theta + eps * v) - f(theta - eps * v)) / (2 * eps)
    rel = np.abs(g - fd) / np.maximum(np.abs(fd), 1e-3 * np.max(np.abs(fd)) + 1e-12)
    return dict(loss=float(l0), grad=g.tolist(), fd=fd.tolist(), eps=eps, rel_error=rel.tolist(),
                max_rel_error=float(rel.max()), direction=v.tolist(), grad_dot_direction=float(g @ v),
                fd_direction=float(fd_dir),
                direction_rel_error=float(abs(g @ v - fd_dir) / max(abs(fd_dir), 1e-12)))


def tune_base(robot, duration, dtype, settle=0.25, solver_ls_iterations=8):
    """The double-support base experiment (ideal actuation); ``solver_ls_iterations`` replaces
    the plant's line-search limit (``None``: the model's own)."""
    from experiments.sweep_loop import BaseSpec, make_base

    return make_base(BaseSpec(experiment="double_support", robot=robot, duration=duration, actuation="ideal",
                              dtype=str(jnp.dtype(dtype)), settle=settle,
                              solver_ls_iterations=int(solver_ls_iterations or 0)))


@contextlib.contextmanager
def scan_solver(max_iter=SOLVER_ITERATIONS):
    """While tracing inside this context, MJX's constraint solver iterates in a ``lax.scan``
    of ``max_iter`` steps (its own scan-based loop, the one it uses for the line search:
    iterations after convergence are no-ops) instead of a ``lax.while_loop``, which reverse-mode
    differentiation cannot go through. Only the solver module's loop is replaced; everything
    else traced in the context is unchanged."""
    from mujoco.mjx._src import solver as mjx_solver

    real = mjx_solver.jax

    class _Lax:
        def __getattr__(self, name):
            return getattr(real.lax, name)

        @staticmethod
        def while_loop(cond, body, init):
            return mjx_solver._while_loop_scan(cond, body, init, max_iter)

    class _Jax:
        lax = _Lax()

        def __getattr__(self, name):
            return getattr(real, name)

    mjx_solver.jax = _Jax()
    try:
        yield
    finally:
        mjx_solver.jax = real


def run(args):
    import optax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float32 if args.float32 else jnp.float64
    hand = hand_gains(args.robot)
    res = dict(gains=list(GAINS), hand_gains=list(hand), device=jax.devices()[0].device_kind,
               jax=jax.__version__, dtype=str(jnp.dtype(dtype)), duration_s=args.duration, batch=args.batch,
               heldout=args.heldout, clip_by_global_norm=args.clip, lr=args.lr, steps=args.steps)
    theta0 = jnp.log(jnp.asarray(hand, dtype))
    train = model_rows(args.batch, 1, dtype)
    # 1. finite-difference check on a short horizon
    fb = tune_base(args.robot, args.fd_duration, dtype, settle=0.0)
    t0 = time.perf_counter()
    rows = model_rows(1, 100, dtype)
    keys = jax.random.split(jax.random.PRNGKey(100), 1)
    res["fd_check"] = dict(fd_check(make_loss(fb), theta0, rows, keys, eps=1e-4), duration_s=args.fd_duration,
                           n_models=1, wall_s=time.perf_counter() - t0)
    print("FD check:", json.dumps({k: res["fd_check"][k] for k in ("grad", "fd", "max_rel_error",
                                                                   "direction_rel_error")}), flush=True)
    # 2. tuning
    base = tune_base(args.robot, args.duration, dtype)
    loss = make_loss(base)
    tkeys = jax.random.split(jax.random.PRNGKey(1), args.batch)
    held = model_rows(args.heldout, 2, dtype)
    hkeys = jax.random.split(jax.random.PRNGKey(2), args.heldout)
    vg_j = jax.jit(jax.value_and_grad(lambda th, r, k: loss(th, r, k)[0]))
    ev_j = jax.jit(lambda th, r, k: loss(th, r, k))

    def vg(*a):
        with scan_solver():
            return vg_j(*a)

    def evaluate(th, r, k):
        """Held-out loss on the training plant: through the compiled gradient function when the
        shapes match (one compilation less), else its own."""
        with scan_solver():
            if r["mass_error"].shape == train["mass_error"].shape:
                return vg_j(th, r, k)[0], None
            return ev_j(th, r, k)

    t0 = time.perf_counter()
    before, before_per = evaluate(theta0, held, hkeys)
    res["compile_and_heldout_s"] = time.perf_counter() - t0
    opt = optax.chain(optax.clip_by_global_norm(args.clip), optax.adam(args.lr))
    state = opt.init(theta0)
    theta, curve = theta0, []
    best = (np.inf, theta0)
    t0 = time.perf_counter()
    for it in range(args.steps):
        lv, g = vg(theta, train, tkeys)
        gn = float(jnp.linalg.norm(g))
        if not np.isfinite(float(lv)) or not np.isfinite(gn):
            curve.append(dict(step=it, loss=float(lv), grad_norm=gn, skipped=True))
            print(f"step {it}: non-finite loss/gradient, skipped", flush=True)
            continue
        if float(lv) < best[0]:
            best = (float(lv), theta)
        upd, state = opt.update(g, state, theta)
        theta = optax.apply_updates(theta, upd)
        curve.append(dict(step=it, loss=float(lv), grad_norm=gn, clipped=gn > args.clip,
                          gains=np.exp(np.asarray(theta)).tolist()))
        print(f"step {it:3d}  loss {float(lv):.5f}  |g| {gn:.3g}  gains {np.round(np.exp(np.asarray(theta)), 3)}",
              flush=True)
    lv, _ = vg(theta, train, tkeys)
    if float(lv) < best[0]:
        best = (float(lv), theta)
    theta = best[1]
    res["train_s"] = time.perf_counter() - t0
    after, after_per = evaluate(theta, held, hkeys)
    full = make_loss(tune_base(args.robot, args.duration, dtype, solver_ls_iterations=None))
    ev_full = jax.jit(lambda th, r, k: full(th, r, k))
    fb_before, fb_before_per = ev_full(theta0, held, hkeys)
    fb_after, fb_after_per = ev_full(theta, held, hkeys)
    res.update(heldout_full_solver_loss_before=float(fb_before), heldout_full_solver_loss_after=float(fb_after),
               heldout_full_solver_per_model_before=np.asarray(fb_before_per).tolist(),
               heldout_full_solver_per_model_after=np.asarray(fb_after_per).tolist(),
               heldout_improved_fraction=float(np.mean(np.asarray(fb_after_per) < np.asarray(fb_before_per))))
    res.update(curve=curve, tuned_gains=np.exp(np.asarray(theta)).tolist(),
               train_loss_before=curve[0]["loss"] if curve else None, train_loss_after=best[0],
               heldout_loss_before=float(before), heldout_loss_after=float(after),
               heldout_per_model_before=None if before_per is None else np.asarray(before_per).tolist(),
               heldout_per_model_after=None if after_per is None else np.asarray(after_per).tolist())
    out = Path(args.out)
    write_report(out / "tune.json", res, indent=1)
    print(json.dumps({k: res[k] for k in ("hand_gains", "tuned_gains", "heldout_loss_before", "heldout_loss_after",
                                          "heldout_improved_fraction", "heldout_full_solver_loss_before",
                                          "heldout_full_solver_loss_after")}, indent=1))
    print(f"wrote {out / 'tune.json'}")
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/tune")
    ap.add_argument("--robot", default="iCubGazeboV2_5")
    ap.add_argument("--duration", type=float, default=1.5)
    ap.add_argument("--fd-duration", type=float, default=0.05)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--heldout", type=int, default=16)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--clip", type=float, default=1.0)
    ap.add_argument("--float32", action="store_true")
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    main()
