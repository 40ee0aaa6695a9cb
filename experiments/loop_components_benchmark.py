"""Where the closed loop's time goes: the plant step, the controller step, and the SVDs.

    python -m experiments.loop_components_benchmark [--batches 1,4096] [--float32]
        [--cases plant_step,control_step,svd_18x50] [--qr-unroll 1,0] [--cost-analysis]
        [--out results/loop_components.json]

Times, each as a ``lax.scan`` compiled apart and run on a fixed standing state of the iCub,
at every batch size (``vmap``):

* ``plant_step``: one MJX ``step`` of the flat scene (contacts, constraint solver);
* ``plant_step_warp``: the same step with MJX's MuJoCo Warp implementation (float32, needs
  ``warp-lang``; recorded as an error where it is missing);
* ``control_step``: one controller step of the double-support experiment
  (``wbc_jax.control.Controller.step``: model quantities, force distribution, prioritized
  TSID);
* ``svd_<rows>x<cols>_<algorithm>``: one thin SVD of the sizes the controller decomposes
  (TSID levels, force distribution) with each algorithm of ``jax.lax.linalg.SvdAlgorithm``
  (those the backend lacks are reported as errors);
* ``pinv_<rows>x<cols>``: the controller's pseudo-inverse of that size
  (:func:`wbc_jax.control.tsid.pinv`: off the CPU, a matrix with a side above 32 goes through
  a Householder QR to its small side before the SVD; on the CPU, LAPACK's SVD directly).

``--qr-unroll U,...`` times ``control_step`` and the ``pinv_*`` cases once for each ``unroll`` of
the Householder QR's loops (:data:`wbc_jax.control.tsid.HOUSEHOLDER_UNROLL`; 1: loops, 0: fully
unrolled, k: k iterations at a time); every row records its ``qr_unroll``. It changes nothing on
the CPU, where the QR path is not taken.

``--cost-analysis`` adds to each row XLA's own estimate for one vmapped call of the case
(compiled apart, no scan): ``xla_flops_per_robot`` and ``xla_bytes_per_robot``. XLA counts the
body of a ``while`` loop once whatever its trip count, so for the plant step (MJX's constraint
solver iterates) they are those of one solver iteration and a lower bound.

Prints milliseconds per call and per robot, writes JSON (after every case).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax._jsonfile import write_report

N_REPEAT = 20


def _time(fn, *args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    t_compile = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    return t_compile, (time.perf_counter() - t0) / N_REPEAT


def _repeat(f):
    """``x -> f`` applied ``N_REPEAT`` times in a scan (its output fed back where shapes allow)."""
    def run(x):
        def body(c, _):
            return f(c), None
        return jax.lax.scan(body, x, None, length=N_REPEAT)[0]
    return run


SVD_SIZES = ((18, 50), (32, 62), (6, 12))


def case_names():
    """The names of the timed cases, in order."""
    algorithms = [a.name.lower() for a in jax.lax.linalg.SvdAlgorithm if a.name != "DEFAULT"]
    return (["plant_step", "plant_step_warp", "control_step"] + [f"svd_{r}x{c}_{a}" for r, c in SVD_SIZES
                                              for a in ["default"] + algorithms]
            + [f"pinv_{r}x{c}" for r, c in SVD_SIZES])


def selected_cases(prefixes):
    """The case names that start with one of ``prefixes`` (all for ``None``); ``ValueError``
    naming a prefix that selects none."""
    names = case_names()
    if not prefixes:
        return names
    unknown = [c for c in prefixes if not any(n.startswith(c) for n in names)]
    if unknown:
        raise ValueError(f"--cases: {', '.join(unknown)} select no case; the cases are {', '.join(names)}")
    return [n for n in names if any(n.startswith(c) for c in prefixes)]


def run(args):
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    import mujoco
    from mujoco import mjx

    import wbc_jax
    from wbc_jax.sim import LoopConfig, make_plant, plant_data, plant_for_worlds
    from wbc_jax.control.controller import Controller, ControllerState, Observation, default_params
    from wbc_jax.sim import warp_unavailable
    from wbc_jax.control import sole_polygons
    from wbc_jax import RobotState
    from wbc_jax.control import tsid as TSID
    from wbc_jax.control.tsid import pinv

    unroll0 = TSID.HOUSEHOLDER_UNROLL

    dtype = jnp.float32 if args.float32 else jnp.float64
    robot = wbc_jax.load_robot(args.robot, scene="flat").astype(dtype)
    plant = make_plant(robot.mj_model)
    _, centres = sole_polygons(robot)
    qpos0 = robot.mj_model.key_qpos[0]
    params = default_params(robot, qpos0[7:], dtype=dtype)
    cfg = LoopConfig()
    m = plant.mjx_model
    # the standing state from MuJoCo C (its forward pass; no MJX forward to compile), in the
    # dtypes and shapes of MJX's own data
    mjd = mujoco.MjData(plant.mj_model)
    mjd.qpos[:] = qpos0
    mujoco.mj_forward(plant.mj_model, mjd)
    d0 = jax.tree_util.tree_map(lambda a, b: jnp.asarray(a, b.dtype), mjx.put_data(plant.mj_model, mjd),
                                mjx.make_data(m))
    state0 = RobotState.from_mujoco(robot, d0.qpos, d0.qvel)
    com0 = jnp.asarray(np.asarray(d0.subtree_com[1]), dtype)
    tau0 = jnp.zeros(robot.n_joints, dtype)
    controller = Controller(robot, jnp.asarray(centres, dtype), jnp.zeros((2, 3), dtype), cfg)

    def plant_step(d):
        return mjx.step(m, d.replace(ctrl=tau0.astype(d.qpos.dtype)))

    warp_plant = None
    if "plant_step_warp" in selected_cases(args.cases) and not warp_unavailable() and args.float32:
        warp_plant = make_plant(plant.mj_model, "warp")

    def warp_case(batch):
        """(the warp plant step, the batch's initial data): the data are sized for ``batch``
        worlds, and the first of the repeated steps evaluates the standing state."""
        if not args.float32:
            return "float32 only (MuJoCo Warp has no float64)", None
        if warp_plant is None:
            return warp_unavailable(), None
        wp_plant = plant_for_worlds(warp_plant, batch)
        mw = wp_plant.mjx_model
        q = jnp.asarray(qpos0, jnp.float32)
        dw = jax.jit(jax.vmap(lambda _: plant_data(wp_plant).replace(qpos=q)))(jnp.arange(batch))
        return (lambda d: mjx.step(mw, d.replace(ctrl=jnp.zeros_like(d.ctrl)))), dw

    def control_step(tau):
        # the state depends on the carried torques, so nothing is hoisted out of the scan
        state = state0.replace(joint_positions=state0.joint_positions + 1e-9 * tau)
        out, _, _ = controller.step(params, ControllerState(jnp.asarray(2), com0, state0.joint_positions),
                                    Observation(state, jnp.asarray(0.5, dtype), jnp.zeros(2, bool)))
        return out

    rng = np.random.default_rng(0)
    # TSID levels of double support (x = (nudot, f): 38 + 12 columns): constraints 18 rows,
    # posture 32 rows; four contacts: 62 columns; the distribution: 6 x 12
    mats = {f"{r}x{c}": jnp.asarray(rng.standard_normal((r, c)), dtype) for r, c in SVD_SIZES}
    wanted = selected_cases(args.cases)
    algorithms = [a for a in jax.lax.linalg.SvdAlgorithm if a.name != "DEFAULT"]
    rows = []
    for batch in args.batches:
        tile = lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x))  # noqa: E731
        cases = {"plant_step": (plant_step, jax.tree_util.tree_map(tile, d0)),
                 "control_step": (control_step, tile(tau0))}
        if "plant_step_warp" in wanted:
            cases["plant_step_warp"] = warp_case(batch)
        for name, a in mats.items():
            for alg in [None] + algorithms:
                def f(x, alg=alg):
                    s = jax.lax.linalg.svd(x, full_matrices=False, compute_uv=True, algorithm=alg)[1]
                    return x + 1e-9 * s.sum()
                cases[f"svd_{name}_{alg.name.lower() if alg else 'default'}"] = (f, tile(a))

            def g(x):
                return x + 1e-9 * pinv(x, jnp.asarray(1e-6, x.dtype)).T
            cases[f"pinv_{name}"] = (g, tile(a))
        cases = {n: v for n, v in cases.items() if n in wanted}
        for name, (f, x) in cases.items():
            unrolls = args.qr_unroll if name == "control_step" or name.startswith("pinv_") else args.qr_unroll[:1]
            for unroll in unrolls:
                TSID.HOUSEHOLDER_UNROLL = unroll  # read when _time traces f
                try:
                    if isinstance(f, str):  # a case that cannot run here: the reason
                        row = dict(batch=batch, case=name, qr_unroll=unroll, error=f)
                    else:
                        try:
                            t_compile, t = _time(jax.vmap(_repeat(f)), x)
                            row = dict(batch=batch, case=name, qr_unroll=unroll, compile_s=t_compile,
                                       ms_per_call=1e3 * t, us_per_robot=1e6 * t / batch)
                        except Exception as e:  # an algorithm the backend lacks
                            row = dict(batch=batch, case=name, qr_unroll=unroll,
                                       error=f"{type(e).__name__}: {str(e)[:200]}")
                    if args.cost_analysis and "error" not in row:
                        try:
                            ca = jax.jit(jax.vmap(f)).lower(x).compile().cost_analysis()
                            ca = (ca[0] if isinstance(ca, (list, tuple)) else ca) or {}
                            row.update(xla_flops_per_robot=float(ca.get("flops", np.nan)) / batch,
                                       xla_bytes_per_robot=float(ca.get("bytes accessed", np.nan)) / batch)
                        except Exception as e:  # the timing stands; say why the estimate is missing
                            row["xla_error"] = f"{type(e).__name__}: {str(e)[:200]}"
                finally:  # also when interrupted: the module setting is not left changed
                    TSID.HOUSEHOLDER_UNROLL = unroll0
                rows.append(row)
                msg = (f"{row['ms_per_call']:10.3f} ms/call {row['us_per_robot']:10.2f} us/robot"
                       if "error" not in row else row["error"][:80])
                print(f"batch {batch:6d} {name:28s} unroll {unroll:<3d} {msg}", flush=True)
                # rewritten after every case, so a run stopped by a time limit keeps what it measured
                result = dict(precision="float32" if args.float32 else "float64", rows=rows,
                              device=jax.devices()[0].device_kind, jax=jax.__version__, mujoco=mujoco.__version__)
                out = write_report(args.out, result)
    print(f"wrote {out}")
    return result


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="iCubGazeboV2_5", help="icub-models name or generated MJCF path")
    ap.add_argument("--batches", type=lambda s: [int(x) for x in s.split(",")], default=[1, 4096])
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--cases", type=lambda s: [c for c in s.split(",") if c], default=None,
                    help="time only these comma-separated cases (a name, or a prefix such as svd_18x50)")
    ap.add_argument("--qr-unroll", type=lambda s: [int(x) for x in s.split(",")], default=[1],
                    help="unroll values of the Householder QR's loops to time the controller with (0: full)")
    ap.add_argument("--cost-analysis", action="store_true",
                    help="add XLA's flop and byte estimates of one vmapped call to each row")
    ap.add_argument("--out", default="results/loop_components.json")
    args = ap.parse_args(argv)
    if not args.qr_unroll or min(args.qr_unroll) < 0:
        ap.error(f"--qr-unroll takes counts >= 0 (0: fully unrolled), got {args.qr_unroll}")
    try:
        selected_cases(args.cases)
    except ValueError as e:
        ap.error(str(e))
    return run(args)


if __name__ == "__main__":
    main()
