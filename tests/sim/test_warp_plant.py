"""The MuJoCo Warp plant (``make_plant(..., "warp")``) on the CPU, through Warp's own compiler:
its steps against MuJoCo C, its contact wrenches against the JAX plant's contact sums, its
overflow flag, and a short closed loop against the same loop on the JAX plant."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from wbc_jax.sim import contact_wrenches, make_plant, plant_data, plant_for_worlds, plant_overflow, warp_unavailable

pytestmark = [pytest.mark.skipif(warp_unavailable() is not None, reason=str(warp_unavailable())), pytest.mark.slow]

N_STEPS = 40


def _home_clear_of_the_floor(m):
    """The home keyframe raised by 10 um. The generator puts its lower sole at exactly zero
    distance from the floor, where the rounding of float32 decides whether that sole's contacts
    are active in the first step: from there float32 stepping (Warp and MJX's JAX implementation
    alike) and MuJoCo C's float64 separate by 2e-4 rad within 40 steps, 10 um above by 2e-7."""
    q = np.array(m.key_qpos[0], np.float64)
    q[2] += 1e-5
    return q


def _straight_legs(robot, m):
    """The home keyframe with the legs straightened (``knee_bend`` -0.4 through the iCub's
    ``[crouch]``): the knees rest on their stops and the soles stand 10.5 um above the floor.
    Without torques the bent legs fold at the knees; over 0.12 s the slippery robot then sits
    down, a fall over which float32 and float64 part by 1e-3 rad."""
    from experiments.double_support import bent_knee_posture

    return np.asarray(bent_knee_posture(robot, m.key_qpos[0], -0.4), np.float64)


@pytest.fixture(scope="module")
def scene():
    import wbc_jax

    robot = wbc_jax.load_robot("iCubGazeboV2_5", scene="flat")
    return robot, robot.mj_model


def _groups(plant):
    return [(g,) for g in plant.foot_geoms] + list(plant.arm_geoms)


def _warp_run(plant, q0, ctrls):
    """``N_STEPS`` warp steps of ``len(ctrls)`` worlds in one vmap, each world with its torques."""
    m = plant.mjx_model
    q = jnp.asarray(q0, jnp.float32)
    d = jax.vmap(lambda _: plant_data(plant).replace(qpos=q))(jnp.arange(len(ctrls)))

    groups = _groups(plant)

    def one(dd, c):  # the step, its overflow flag and the wrenches on the feet and the arms
        dd = mjx.step(m, dd.replace(ctrl=c))
        return dd, (plant_overflow(plant, dd), contact_wrenches(plant, dd, groups))

    def body(d, _):
        return jax.vmap(one)(d, ctrls)

    d, (overflow, wrenches) = jax.jit(lambda d: jax.lax.scan(body, d, None, length=N_STEPS))(d)
    return d, overflow, wrenches[-1]


def _c_wrenches(m, md, groups):
    """MuJoCo C's contact wrenches on the geom groups, [force; torque about the origin] in world
    axes, from ``mj_contactForce`` (the force on geom2; negated for geom1)."""
    out = np.zeros((len(groups), 6))
    f6 = np.zeros(6)
    for i in range(md.ncon):
        c = md.contact[i]
        mujoco.mj_contactForce(m, md, i, f6)
        fw = c.frame.reshape(3, 3).T @ f6[:3]
        w = np.concatenate([fw, np.cross(c.pos, fw)])
        for k, grp in enumerate(groups):
            out[k] += w if c.geom2 in grp else (-w if c.geom1 in grp else 0.0)
    return out


def test_warp_steps_and_wrenches_match_mujoco_c(scene):
    robot, m = scene
    q0 = _home_clear_of_the_floor(m)
    rng = np.random.default_rng(3)
    ctrls = jnp.asarray(rng.normal(scale=2.0, size=(2, m.nu)), jnp.float32)  # one torque vector per world
    plant = make_plant(m, "warp", worlds=2)
    assert plant.impl == "warp" and plant.contacts == 32 and plant.worlds == 2
    d, overflow, wrenches = _warp_run(plant, q0, ctrls)
    assert not np.any(np.asarray(overflow))
    groups = _groups(plant)
    for w in range(2):
        md = mujoco.MjData(m)
        md.qpos[:] = q0
        md.ctrl[:] = np.asarray(ctrls[w], np.float64)
        for _ in range(N_STEPS):
            mujoco.mj_step(m, md)
        # float32 against MuJoCo C's float64, 40 steps of a robot standing on 8 contacts
        np.testing.assert_allclose(np.asarray(d.qpos[w]), md.qpos, atol=2e-5)
        np.testing.assert_allclose(np.asarray(d.qvel[w]), md.qvel, atol=2e-3)
        # both hold the contact forces of the last step's start state (mj_step's forward pass)
        wc = _c_wrenches(m, md, groups)
        ww = np.asarray(wrenches[w])
        assert wc[0, 2] > 50 and wc[1, 2] > 50 and np.all(wc[2:] == 0)  # both feet carry the robot
        # the warp wrenches come from the feet's cfrc_ext, MuJoCo C's from its contact list
        np.testing.assert_allclose(ww, wc, atol=1e-3 * np.abs(wc).max())


def test_overflow_is_flagged(scene):
    """Data sized for one world (32 contact slots), stepped as five standing robots (8 sole
    contacts each): the shared contact pool runs out, the flag says so (the sweep's
    ``plant_overflow`` metric), and a starved world sinks into the floor."""
    robot, m = scene
    plant = make_plant(m, "warp", worlds=1)
    ctrls = jnp.zeros((5, m.nu), jnp.float32)
    d, overflow, _ = _warp_run(plant, m.key_qpos[0], ctrls)
    assert np.asarray(overflow).any()
    d3, ov3, _ = _warp_run(plant_for_worlds(plant, 5), m.key_qpos[0], ctrls)
    assert not np.asarray(ov3).any()
    z, z3 = np.asarray(d.qpos[:, 2]), np.asarray(d3.qpos[:, 2])
    np.testing.assert_allclose(z3, z3[0], atol=1e-6)  # the same robot five times
    assert z.min() < z3[0] - 1e-3


def test_bad_impl_and_worlds(scene):
    _, m = scene
    with pytest.raises(ValueError, match="plant impl 'mjwarp'"):
        make_plant(m, "mjwarp")
    with pytest.raises(ValueError, match="worlds must be at least 1"):
        make_plant(m, "warp", worlds=0)
    assert plant_for_worlds(make_plant(m), 8).worlds == 1  # the JAX plant needs no sizing


def test_warp_design_errors():
    from experiments.sweep import normalize_design
    from wbc_jax.errors import DesignError

    with pytest.raises(DesignError, match="plant_impl 'mujoco'"):
        normalize_design({"plant_impl": "mujoco", "parameters": {"mass_error": [0.0]}}, size=1)
    with pytest.raises(DesignError, match="float32"):
        normalize_design({"plant_impl": "warp", "dtype": "float64", "parameters": {"mass_error": [0.0]}}, size=1)
    d = normalize_design({"parameters": {"mass_error": [0.0]}}, size=1)
    assert "plant_impl" not in d  # the jax plant leaves the design (and its hash) as before


def test_solver_iteration_limit_is_not_an_overflow(scene):
    """MuJoCo Warp flags a solver stopped at its iteration limit in the same bitmask as lost
    contacts; ``plant_overflow`` counts only the lost slots."""
    import copy

    from mujoco.mjx.third_party.mujoco_warp import OverflowType

    _, m = scene
    m1 = copy.deepcopy(m)
    m1.opt.iterations = 1
    m1.opt.ls_iterations = 1
    plant = make_plant(m1, "warp", worlds=2)
    ctrls = jnp.asarray(np.random.default_rng(0).normal(scale=20.0, size=(2, m.nu)), jnp.float32)
    q = jnp.asarray(m.key_qpos[0], jnp.float32)
    d = jax.vmap(lambda _: plant_data(plant).replace(qpos=q))(jnp.arange(2))

    def body(d, _):
        d = jax.vmap(lambda dd, c: mjx.step(plant.mjx_model, dd.replace(ctrl=c)))(d, ctrls)
        return d, (d._impl.overflow, jax.vmap(lambda dd: plant_overflow(plant, dd))(d))

    _, (raw, flags) = jax.jit(lambda d: jax.lax.scan(body, d, None, length=20))(d)
    limits = int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    assert np.any(np.asarray(raw) & limits)
    assert not np.asarray(flags).any()


def test_per_world_friction_and_push_match_mujoco_c(scene):
    """What a sweep varies per rollout reaches each warp world: the geoms' friction (a batched
    model field, as ``apply_parameters`` sets it) and a push on the base (``xfrc_applied``).
    Two worlds, friction 1.0 and 0.05, the same 150 N sideways push for 120 steps: each follows
    MuJoCo C run with its friction, and the low-friction robot's feet slide."""
    import copy

    robot, m = scene
    plant = make_plant(m, "warp", worlds=2)
    base = int(m.jnt_bodyid[0])
    mus = jnp.asarray([1.0, 0.05], jnp.float32)
    q0 = _straight_legs(robot, m)
    q = jnp.asarray(q0, jnp.float32)
    d = jax.vmap(lambda _: plant_data(plant).replace(qpos=q))(jnp.arange(2))

    def one(dd, mu):
        mm = plant.mjx_model
        mm = mm.replace(geom_friction=mm.geom_friction.at[:, 0].set(mu))
        xf = jnp.zeros_like(dd.xfrc_applied).at[base, 1].set(150.0)
        return mjx.step(mm, dd.replace(xfrc_applied=xf))

    n = 3 * N_STEPS
    d = jax.jit(lambda d: jax.lax.scan(lambda dd, _: (jax.vmap(one)(dd, mus), None), d, None, length=n)[0])(d)
    sole = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "l_sole_contact")
    md0 = mujoco.MjData(m)
    md0.qpos[:] = q0
    mujoco.mj_kinematics(m, md0)
    slide = np.abs(np.asarray(d.site_xpos[:, sole, 1]) - md0.site_xpos[sole, 1])
    for w, mu in enumerate([1.0, 0.05]):
        mc = copy.deepcopy(m)
        mc.geom_friction[:, 0] = mu
        md = mujoco.MjData(mc)
        md.qpos[:] = q0
        md.xfrc_applied[base, 1] = 150.0
        for _ in range(n):
            mujoco.mj_step(mc, md)
        # float32 against float64 over 0.12 s (observed 5e-7 sticking, 1e-5 sliding)
        np.testing.assert_allclose(np.asarray(d.qpos[w]), md.qpos, atol=1e-4, err_msg=f"friction {mu}")
    assert slide[0] < 2e-4 < 1e-3 < slide[1]  # the sticking sole stays, the slippery one slides
