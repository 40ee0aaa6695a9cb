"""``stop_at_fall``: a fallen rollout stops simulating (parked plant, frozen metrics).

Two rollouts of the double-support experiment (float64, ideal actuation, 0.6 s): one pushed
sideways by 32 N s at 0.02 s (it tips over), one not pushed (it stands). The in-loop metrics
with ``stop_at_fall`` are checked against the reducer folded over the full logs of the same
rollouts without it: the standing rollout's over every control period, the fallen one's up to
and including the period of its fall. Both come from one compiled rollout (``with_logs``),
vmapped over four rows: the two rollouts with the stop (their metrics) and without it (their
logs), the stop a traced flag per row. The MuJoCo C baseline stops at the fall too and counts
the same simulated time.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from wbc_jax.errors import DesignError

from experiments import sweep
from experiments.sweep_loop import METRICS, PARAMETERS, rollout_inputs
from wbc_jax.sim import rollout

pytestmark = pytest.mark.slow  # closed loops / examples: in the full suite, not in -m 'not slow'

# N s sideways on the base at 0.02 s: the first rollout falls (near 0.35 s), the second stands (the iCub's
# bent-legged home posture and posture stiffness of 300 s^-2 stand 16 N s, and fall after 0.55 s at 20)
PUSHES = (32.0, 0.0)
DURATION = 0.6


def _design(stop):
    d = dict(sweep.DEFAULT_DESIGN, dtype="float64", duration=DURATION, settle=0.05, actuation="ideal", size=2,
             parameters={"push_impulse": list(PUSHES)}, fixed={"push_time": 0.02, "push_direction": 90.0})
    if stop:
        d["stop_at_fall"] = True
    return sweep.normalize_design(d)


@pytest.fixture(scope="module")
def runs():
    from wbc_jax.sim import FAST_COMPILE_OPTIONS

    d_stop = _design(True)
    table = sweep.expand_design(d_stop)
    P = {k: jnp.asarray(table[k]) for k in PARAMETERS}
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(d_stop["seed"]), i))(jnp.arange(2))
    b_stop = sweep._base(d_stop)  # (the design's stop_at_fall acts through the reducer's stops only)

    def both(p, k, stop):
        """The metrics (the stop as the traced flag ``stop``) and the logs of one rollout."""
        args, kwargs, reducer = rollout_inputs(b_stop, p, k)
        return rollout(*args, **kwargs, reducer=dataclasses.replace(reducer, stops=stop), with_logs=True)

    two = lambda x: jnp.concatenate([x, x])  # noqa: E731 - rows 0, 1 with the stop; 2, 3 without
    P4, keys4 = jax.tree_util.tree_map(two, P), two(keys)
    stop4 = jnp.asarray([True, True, False, False])
    f = jax.jit(jax.vmap(both)).lower(P4, keys4, stop4).compile(compiler_options=FAST_COMPILE_OPTIONS)
    metrics4, logs4 = jax.tree_util.tree_map(np.asarray, f(P4, keys4, stop4))
    metrics = {k: v[:2] for k, v in metrics4.items()}
    logs = {k: v[2:] for k, v in logs4.items()}
    fold = jax.jit(functools.partial(_fold_traced, b_stop))  # (one compilation for every row and horizon)
    return dict(d=d_stop, table=table, P=P, keys=keys, base=b_stop, metrics=metrics, logs=logs, fold=fold)


def _fold_traced(base, p, key, logs, n):
    """The reducer of the rollout folded over its first ``n`` logged control periods (traced)."""
    _, _, reducer = rollout_inputs(base, p, key)

    def body(k, acc):
        new = reducer.update(acc, jax.tree_util.tree_map(lambda x: x[k], logs))
        return jax.tree_util.tree_map(lambda a, b: jnp.where(k < n, a, b), new, acc)

    T = jax.tree_util.tree_leaves(logs)[0].shape[0]
    return reducer.finalize(jax.lax.fori_loop(0, T, body, reducer.init()))


def _fold(runs, r, logs, n):
    """The reducer of rollout ``r`` folded over the first ``n`` control periods of ``logs``."""
    p, key = _row(runs["P"], r), runs["keys"][r]
    return jax.tree_util.tree_map(np.asarray, runs["fold"](p, key, jax.tree_util.tree_map(jnp.asarray, logs), n))


def _row(tree, r):
    return jax.tree_util.tree_map(lambda x: x[r], tree)


def test_with_logs_needs_a_reducer():
    with pytest.raises(ValueError, match="with_logs returns a reducer's result"):
        rollout(None, None, None, None, None, None, with_logs=True)


def test_design_key_is_checked_and_absent_when_false():
    assert "stop_at_fall" not in sweep.normalize_design(sweep.DEFAULT_DESIGN)  # older designs keep their hash
    assert sweep.design_hash(sweep.normalize_design(dict(sweep.DEFAULT_DESIGN, stop_at_fall=False))) == \
        sweep.design_hash(sweep.normalize_design(sweep.DEFAULT_DESIGN))
    assert sweep.design_hash(_design(True)) != sweep.design_hash(_design(False))
    with pytest.raises(DesignError, match="stop_at_fall"):
        sweep.normalize_design(dict(sweep.DEFAULT_DESIGN, stop_at_fall="yes"))


def test_parked_state_has_no_contact_and_no_constraint(runs):
    """What a stopped rollout's plant steps start from: MuJoCo C finds no contact and no
    constraint row there (so the batched solver has nothing to iterate on for it)."""
    from wbc_jax.sim import PARK_HEIGHT

    m = runs["base"]["plant"].mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = runs["base"]["qpos0"]
    for _ in range(50):  # (the initial posture is a hair above the ground: let it touch down)
        mujoco.mj_step(m, d)
    assert d.ncon > 0 and d.nefc > 0  # the soles on the ground
    d.qpos[:] = runs["base"]["qpos0"]
    d.qpos[2] += PARK_HEIGHT
    d.qvel[:] = 0
    mujoco.mj_forward(m, d)
    assert d.ncon == 0 and d.nefc == 0


def test_standing_rollout_is_unchanged_and_fallen_one_stops_at_its_fall(runs):
    met, logs, base = runs["metrics"], runs["logs"], runs["base"]
    n = logs["t"].shape[1]
    assert n == round(DURATION / base["cfg"].control_dt)
    stand, fall = PUSHES.index(0.0), PUSHES.index(32.0)
    # the standing rollout: the metrics of the whole run
    assert not met["fell"][stand]
    full = _fold(runs, stand, _row(logs, stand), n)
    for k in METRICS:
        np.testing.assert_allclose(met[k][stand], full[k], rtol=1e-9, atol=1e-12, err_msg=k)
    # the fallen rollout: the metrics up to its fall
    assert met["fell"][fall]
    t_fall = float(met["fall_time_s"][fall])
    k_fall = round(t_fall / base["cfg"].control_dt)  # periods 0 .. k_fall - 1 were simulated
    assert 0 < k_fall < n - 5
    lf = _row(logs, fall)
    h = lf["base_height"]
    assert h[k_fall - 1] < h[0] - 0.1 <= h[k_fall - 2]  # the full run falls at the same period
    upto = _fold(runs, fall, lf, k_fall)
    after = _fold(runs, fall, lf, n)
    for k in METRICS:
        np.testing.assert_allclose(met[k][fall], upto[k], rtol=1e-9, atol=1e-12, err_msg=k)
    assert after["fall_time_s"] == pytest.approx(t_fall)
    # the run without the stop goes on falling: its metrics are not those at the fall
    changed = [k for k in METRICS if not np.allclose(after[k], upto[k], rtol=1e-6, equal_nan=True)]
    assert changed


def test_summary_counts_the_simulated_seconds(runs):
    cols = dict(runs["metrics"], index=np.arange(2))
    sim = sweep.simulated_seconds(runs["d"], cols)
    fall = PUSHES.index(32.0)
    np.testing.assert_allclose(sim, [runs["metrics"]["fall_time_s"][fall], DURATION] if fall == 0 else
                               [DURATION, runs["metrics"]["fall_time_s"][fall]])
    np.testing.assert_allclose(sweep.simulated_seconds(_design(False), cols), [DURATION, DURATION])


def test_mujoco_c_baseline_stops_at_the_fall(runs):
    from experiments.sweep_baseline import run_baseline

    d = runs["d"]
    out = run_baseline(d, runs["table"], 2, log=lambda *a: None)
    sims = [r["simulated_s"] for r in out["rollouts"]]
    fell = [r["fell"] for r in out["rollouts"]]
    stand, fall = PUSHES.index(0.0), PUSHES.index(32.0)
    assert fell[fall] and not fell[stand]
    assert sims[stand] == pytest.approx(DURATION)
    # MuJoCo C's plant tips over as MJX's does (the time of a tipping fall is sensitive to the
    # plant's numerics: within a few control periods), and the loop stopped at the period of
    # its fall: the base just below the criterion (0.1 m under its first-period height), far
    # above where a fallen iCub lies
    dt = runs["base"]["cfg"].control_dt
    assert abs(sims[fall] - runs["metrics"]["fall_time_s"][fall]) <= 5 * dt + 1e-9
    h0 = float(runs["logs"]["base_height"][fall, 0])
    assert h0 - 0.15 < out["rollouts"][fall]["final_base_height"] < h0 - 0.1
    assert out["simulated_robot_seconds"] == pytest.approx(sum(sims))
    assert out["robot_seconds_per_wall_second"] == pytest.approx(sum(sims) / out["wall_s"])


# the recycled queue: the two rollouts above, five times in this order, through two slots (slot
# swaps at a fall and at the duration, a slot left idle at the end of the queue)
QUEUE = (0, 1, 1, 0, 0)  # rows of the design: 0 pushed (falls), 1 not pushed (stands)


@pytest.fixture(scope="module")
def recycled(runs):
    from wbc_jax.sim import FAST_COMPILE_OPTIONS
    from wbc_jax.sim.recycle import recycled_rollouts
    from experiments.sweep_loop import rollout_kwargs

    base, seed = runs["base"], runs["d"]["seed"]
    rows = jnp.asarray(QUEUE)
    P = jax.tree_util.tree_map(lambda x: x[rows], runs["P"])

    def queue(P, idx):
        make = lambda p, i: rollout_kwargs(base, p, jax.random.fold_in(jax.random.PRNGKey(seed), i))  # noqa: E731
        return recycled_rollouts(make, P, idx, slots=2)

    f = jax.jit(queue).lower(P, rows).compile(compiler_options=FAST_COMPILE_OPTIONS)
    return jax.tree_util.tree_map(np.asarray, f(P, rows))


def test_recycled_slots_give_each_rollout_its_own_result(runs, recycled):
    """Every rollout of the queue has the metrics of the same rollout run alone in the batch
    with the stop (same outcome, the same fall time, the other metrics to 1e-9)."""
    met = runs["metrics"]
    for q, r in enumerate(QUEUE):
        assert recycled["fell"][q] == met["fell"][r] and recycled["success"][q] == met["success"][r]
        np.testing.assert_array_equal(recycled["fall_time_s"][q], met["fall_time_s"][r])
        for k in METRICS:
            np.testing.assert_allclose(recycled[k][q], met[k][r], rtol=1e-9, atol=1e-12, err_msg=f"{k} of {q}")
    assert recycled["fell"].tolist() == [True, False, False, True, True]


def test_recycled_rollouts_refuse_bad_arguments():
    from wbc_jax.sim.recycle import recycled_rollouts

    with pytest.raises(ValueError, match="slots and swap_every must be >= 1"):
        recycled_rollouts(None, {}, jnp.zeros(3, jnp.int32), slots=0)
    with pytest.raises(ValueError, match="no rollout to run"):
        recycled_rollouts(None, {}, jnp.zeros(0, jnp.int32), slots=2)
