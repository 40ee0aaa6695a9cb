"""The closed loop in MJX at a short horizon: batched over controller gains, consistent with a
single rollout, the robot stands, and bad input is caught."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wbc_jax
from experiments.closed_loop import LoopConfig, default_params, make_plant, rollout
from experiments.double_support import sole_polygons
from wbc_jax.control import ControlError, MomentumGains, check_task_set
from wbc_jax.errors import ShapeError

BATCH, CHUNK = 16, 8  # vmapped chunks of 8 in sequence: one vmap over 64+ rollouts stalls XLA:CPU (jax 0.10)


@pytest.fixture(scope="module")
def setup():
    robot = wbc_jax.load_robot("iCubGazeboV2_5", scene="flat")
    plant = make_plant(robot.mj_model)
    _, centres = sole_polygons(robot)
    qpos0 = robot.mj_model.key_qpos[0]
    cfg = LoopConfig(duration=0.05, settle=0.0)
    return robot, plant, centres, qpos0, cfg


def test_batched_rollout_over_gains(setup):
    robot, plant, centres, qpos0, cfg = setup
    base = default_params(robot, qpos0[7:])
    scale = jnp.linspace(0.5, 2.0, BATCH)
    params = jax.vmap(lambda s: base.__class__(**{**base.__dict__, "posture_kp": base.posture_kp * s,
                                                  "com_amplitude": base.com_amplitude * s}))(scale)
    keys = jax.random.split(jax.random.PRNGKey(0), BATCH)
    def one(p, k):  # (lax.map's chunking cannot reshape the empty arm logs of a two-contact run)
        return {n: v for n, v in rollout(robot, plant, p, cfg, qpos0, k, sole_centres=centres).items() if v.size}

    run = jax.jit(lambda P, K: jax.lax.map(lambda a: one(*a), (P, K), batch_size=CHUNK))
    logs = run(params, keys)
    tau = np.asarray(logs["tau"])
    assert tau.shape == (BATCH, cfg.n_control, robot.n_joints) and np.all(np.isfinite(tau))
    assert np.all(np.asarray(logs["tsid_ok"])) and np.all(np.asarray(logs["dist_ok"]))
    # standing: the base barely moves and the feet carry the weight
    h = np.asarray(logs["base_height"])
    assert np.max(np.abs(h - h[:, :1])) < 0.01
    fz = np.asarray(logs["foot_wrench_world"])[:, -1, :, 2].sum(-1)
    weight = 9.81 * float(wbc_jax.dynamics.total_mass(robot))
    assert np.all(np.abs(fz - weight) < 0.1 * weight)
    # different gains give different torques; each robot's rollout is its own: the same robots in
    # another order (robot 0 in the other vmapped chunk and lane) give the same logs, permuted.
    # (That a lax.map rollout equals the unbatched one: tests/test_sweep.py, metrics vs full logs.)
    assert np.ptp(tau[:, -1, 0]) > 0
    perm = np.roll(np.arange(BATCH), CHUNK + 3)
    again = run(jax.tree_util.tree_map(lambda x: x[perm], params), keys[perm])  # same shapes: no recompile
    np.testing.assert_allclose(np.asarray(again["tau"]), tau[perm], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(again["base_height"]), h[perm], rtol=1e-9, atol=1e-9)


def test_bad_controller_input_is_caught_at_build_time(setup):
    robot = setup[0]
    with pytest.raises(ShapeError, match="kp_com"):
        MomentumGains.create(kp_com=np.ones(4), kd_momentum=np.ones(6))
    with pytest.raises(ControlError, match="S3"):
        check_task_set({"left_foot": "l_sole_contact", "right_foot": "r_sole_contact"}, robot)


# The four-contact FSM and arm-force regulation: tests/test_cli.py, the `run four-contacts` example.
