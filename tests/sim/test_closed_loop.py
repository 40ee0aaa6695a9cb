"""Bad controller input is caught when the loop is built; the rollout's program holds one copy of
MJX's forward pass and of the controller (what keeps its compilation short).

Where the closed loop itself is tested: batches of rollouts against single rollouts, over
controller gains, model errors and noise (tests/experiments/test_sweep.py: every rollout of a sharded,
chunked sweep against the same rollout alone); lanes of a vmapped batch independent of each
other, the motors, the estimator and the fallbacks in the loop (tests/sim/test_closed_loop_actuation.py);
the two experiments of the paper, the four-contact FSM and the arm-force regulation
(tests/cli/test_cli.py, the `run double-support` and `run four-contacts` examples)."""

import jax
import numpy as np
import pytest

import wbc_jax
from wbc_jax.control import ControlError, MomentumGains, check_task_set
from wbc_jax.errors import ShapeError

pytestmark = pytest.mark.slow  # closed loops / examples: in the full suite, not in -m 'not slow'


@pytest.fixture(scope="module")
def robot():
    return wbc_jax.load_robot("iCubGazeboV2_5", scene="flat")


def test_bad_controller_input_is_caught_at_build_time(robot):
    with pytest.raises(ShapeError, match="kp_com"):
        MomentumGains.create(kp_com=np.ones(4), kd_momentum=np.ones(6))
    with pytest.raises(ControlError, match="S3"):
        check_task_set({"left_foot": "l_sole_contact", "right_foot": "r_sole_contact"}, robot)


def test_rollout_traces_forward_and_controller_once(monkeypatch):
    """Tracing a rollout calls MJX's forward pass once (inside the plant step: the initial state
    is evaluated by the scan's first iteration) and the controller twice (the scan body, traced
    once: no weakly typed carry makes lax.scan retrace it, and jax.eval_shape of a period for the
    carried log); the first logged period is the one starting at t = 0."""
    from mujoco.mjx._src import forward as mjx_forward

    from experiments.double_support import setup
    from wbc_jax.sim import loop

    calls = {"forward": 0, "control": 0}

    def counted(name, fn):
        def wrapper(*a, **k):
            calls[name] += 1
            return fn(*a, **k)
        return wrapper

    from mujoco import mjx

    monkeypatch.setattr(mjx_forward, "forward", counted("forward", mjx_forward.forward))  # as mjx.step calls it
    monkeypatch.setattr(mjx, "forward", counted("forward", mjx.forward))  # as the public function
    monkeypatch.setattr(loop.Controller, "step", counted("control", loop.Controller.step))
    e = setup(duration=0.03)
    cfg = loop.LoopConfig(duration=0.03, settle=0.0)
    out = jax.eval_shape(lambda key: loop.rollout(e["robot"], e["plant"], e["params"], cfg, e["qpos0"], key,
                                                sole_centres=e["centres"]), jax.random.PRNGKey(0))
    assert calls == {"forward": 1, "control": 2}
    assert out["t"].shape == (cfg.n_control,) == (3,) and out["qpos"].shape == (3, e["plant"].mjx_model.nq)


def test_arm_force_metrics_of_the_four_contact_run():
    """The regulation error from 1 s after each arm's contact, both arms' worst; not measurable
    (None) when an arm never touched, which is then named, or when no 1 s window follows."""
    from experiments.four_contacts import arm_force_metrics
    from wbc_jax.control import fsm as FSM

    t = np.arange(400) * 0.01
    fsm = np.full(400, FSM.S2)
    fsm[100:150] = FSM.S3  # right arm first (S3: the right arm's task), both from 1.5 s
    fsm[150:] = FSM.S5
    fn = np.zeros((400, 2))
    fn[100:, 1], fn[150:, 0] = 2.5, 1.8
    fn[390, 0] = 1.4  # the left arm's worst: |1.4 - 2| / 2 = 0.3, inside its window (from 2.5 s)
    fn[120, 1] = 0.0  # the right arm's dip before its window (from 2.0 s) is not counted
    worst, mean_f, t_contact, never = arm_force_metrics(t, fsm, fn, 2.0)
    assert worst == pytest.approx(0.3) and never == []
    assert t_contact == pytest.approx(dict(r=1.0, l=1.5))
    assert mean_f["r"] == pytest.approx(2.5) and mean_f["l"] == pytest.approx((149 * 1.8 + 1.4) / 150)
    fsm_r = np.where(fsm == FSM.S5, FSM.S3, fsm)  # the left arm never touched
    worst, mean_f, t_contact, never = arm_force_metrics(t, fsm_r, fn, 2.0)
    assert worst is None and never == ["l"] and set(t_contact) == {"r"} and set(mean_f) == {"r"}
    worst, _, t_contact, never = arm_force_metrics(t[:200], fsm[:200], fn[:200], 2.0)  # ends at 1.99 s
    assert worst is None and never == [] and set(t_contact) == {"l", "r"}



def test_posture_metrics_name_the_worst_joint_and_the_limits_reached(robot):
    """Posture error against the logged reference, over the window only; the joints that reach a
    range limit of the plant model, with the first time they did."""
    from experiments.double_support import posture_metrics

    mj, names = robot.mj_model, list(robot.joint_names)
    ranges = np.array([mj.jnt_range[mj.joint(k).id] for k in names])
    n, T = len(names), 50
    t = np.arange(T) * 0.01
    q_des = np.tile(ranges.mean(1), (T, 1))  # mid-range: no joint near a limit
    q = q_des.copy()
    q[10:, names.index("l_elbow")] += 0.2  # the window's worst joint
    tp = names.index("torso_pitch")
    q[5, tp] += 0.3  # before the window: not counted in the errors (and within the range)
    q[30:, tp] = q_des[30:, tp] = ranges[tp, 0]  # at its lower limit from 0.30 s, its reference too
    out = posture_metrics(dict(q=q, q_des=q_des, t=t), t >= 0.1, mj, names)
    assert out["max_posture_error_joint"] == "l_elbow" and out["max_posture_error_rad"] == pytest.approx(0.2)
    assert out["posture_rms_error_rad"] == pytest.approx(np.sqrt(0.2 ** 2 / n))
    assert out["joints_at_limit"] == {"torso_pitch": pytest.approx(0.30)}
    still = posture_metrics(dict(q=q_des[:10], q_des=q_des[:10], t=t[:10]), np.zeros(10, bool), mj, names)
    assert still["posture_rms_error_rad"] is None and still["joints_at_limit"] == {}


def test_home_posture_bends_the_knees_and_stands_on_the_floor(robot):
    """The iCub's home keyframe is the description's [home]: knees at -0.4 rad, hip and ankle
    pitch at +0.2 and -0.2 (0.47 rad from the knee's stretched stop), the feet flat, one sole on
    the floor and the other 21 um above it (the two legs of the model differ), and the
    controller's posture stiffness of its [controller] table."""
    import mujoco

    m = robot.mj_model
    q0 = m.key_qpos[0]
    adr = {m.joint(j).name: m.jnt_qposadr[j] for j in range(m.njnt)}
    for side in "lr":
        legs = (q0[adr[f"{side}_hip_pitch"]], q0[adr[f"{side}_knee"]], q0[adr[f"{side}_ankle_pitch"]])
        assert legs == (0.2, -0.4, -0.2)
        assert m.jnt_range[m.joint(f"{side}_knee").id, 1] - q0[adr[f"{side}_knee"]] > 0.45
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    mujoco.mj_forward(m, d)
    feet = [m.body(f).id for f in ("l_foot", "r_foot")]
    np.testing.assert_allclose(np.abs(d.xmat[feet][:, 8]), 1.0, atol=1e-12)  # foot z axes vertical: flat feet
    soles = [g for g in range(m.ngeom) if m.geom_bodyid[g] in feet and m.geom_contype[g]]
    floor = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE]
    gap = [mujoco.mj_geomDistance(m, d, g, floor[0], 0.1, None) for g in soles]
    assert abs(min(gap)) < 1e-12 and max(gap) < 2.5e-5  # the lower sole on the floor; the legs differ by 21 um
    assert robot.controller_defaults == {"posture_kp": 300.0}


def test_bent_knee_posture_keeps_the_feet_where_they_stood(robot):
    """The crouch from the home posture moves only the base and the joints of the description's
    [crouch] table (knee -b, hip and ankle pitch +b/2 and -b/2), keeps both feet's world poses
    (forward kinematics of MuJoCo C) to the legs' own asymmetry, and so the soles on the ground;
    a negative bend stretches the legs (-0.4: straight knees); a bend that leaves a joint's range
    is refused, naming the joint, and so is any bend for a robot without a [crouch] table."""
    import mujoco

    from experiments.double_support import bent_knee_posture
    from wbc_jax.errors import ModelError

    m = robot.mj_model
    q0 = m.key_qpos[0].copy()
    adr = {m.joint(j).name: m.jnt_qposadr[j] for j in range(m.njnt)}
    for bend in (0.4, -0.4):
        q = bent_knee_posture(robot, q0, bend)
        expected = q0.copy()
        for side in "lr":
            for joint, factor in (("hip_pitch", 0.5), ("knee", -1.0), ("ankle_pitch", -0.5)):
                expected[adr[f"{side}_{joint}"]] += factor * bend
        np.testing.assert_allclose(q[7:], expected[7:], atol=1e-15)
        np.testing.assert_array_equal(q[3:7], q0[3:7])
        assert (q[2] - q0[2]) * np.sign(bend) < -5e-3  # the base comes down as the legs crouch, up as they stretch
        d0, d1 = mujoco.MjData(m), mujoco.MjData(m)
        d0.qpos[:], d1.qpos[:] = q0, q
        for d in (d0, d1):
            mujoco.mj_forward(m, d)
        feet = [m.body(f).id for f in ("l_foot", "r_foot")]
        moved = d1.xpos[feet] - d0.xpos[feet]
        np.testing.assert_allclose(moved.mean(axis=0), 0.0, atol=1e-12)  # the base shift is the mean
        np.testing.assert_allclose(moved, 0.0, atol=1.2e-5)  # the legs' own difference, 21 um between them
        np.testing.assert_allclose(d1.xmat[feet], d0.xmat[feet], atol=1e-12)
        soles = [g for g in range(m.ngeom) if m.geom_bodyid[g] in feet and m.geom_contype[g]]
        floor = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE]
        assert len(soles) == 2 and len(floor) == 1
        gap = [[mujoco.mj_geomDistance(m, d, g, floor[0], 0.1, None) for g in soles] for d in (d0, d1)]
        np.testing.assert_allclose(gap[0], [0.0, 2.1e-5], atol=1e-7)  # the home posture stands on the floor
        np.testing.assert_allclose(gap[1], gap[0], atol=1.2e-5)  # and so does the crouched one
    np.testing.assert_array_equal(q[[adr["l_knee"], adr["r_knee"]]], 0.0)  # -0.4: the straight legs
    np.testing.assert_array_equal(bent_knee_posture(robot, q0, 0.0), q0)
    with pytest.raises(ModelError, match="l_ankle_pitch"):
        bent_knee_posture(robot, q0, 1.0)  # the ankle's range ends at -0.61 rad
    with pytest.raises(ModelError, match="finite"):
        bent_knee_posture(robot, q0, float("nan"))
    import dataclasses

    bare = dataclasses.replace(robot, info=dataclasses.replace(robot.info, crouch=()))
    with pytest.raises(ModelError, match=r"no \[crouch\]"):
        bent_knee_posture(bare, q0, 0.1)


def test_qp_joint_limit_bounds_come_from_the_model_ranges_shrunk_by_the_margin(robot):
    """``LoopConfig(qp_joint_limits=T)``: bounds on each joint's acceleration that stop it
    ``JOINT_LIMIT_MARGIN`` inside its MuJoCo range within ``T`` s under constant acceleration
    (checked by integrating that acceleration), off by default; the cold-start warm start of the
    loop has the ``2 n`` extra rows."""
    import jax.numpy as jnp

    from wbc_jax.control.controller import (JOINT_LIMIT_MARGIN, Controller, Observation, _joint_acc_bounds,
                                            default_params, joint_ranges)
    from wbc_jax.sim import LoopConfig

    m, names = robot.mj_model, list(robot.joint_names)
    r = np.array([m.jnt_range[m.joint(k).id] for k in names])
    lo, hi = joint_ranges(robot, JOINT_LIMIT_MARGIN)
    np.testing.assert_allclose(lo, r[:, 0] + JOINT_LIMIT_MARGIN)
    np.testing.assert_allclose(hi, r[:, 1] - JOINT_LIMIT_MARGIN)
    rng = np.random.default_rng(0)
    q = rng.uniform(lo, hi)
    qd = rng.normal(size=len(names))
    state = wbc_jax.RobotState(base_position=jnp.zeros(3), base_quaternion=jnp.array([1.0, 0, 0, 0]),
                               joint_positions=jnp.asarray(q), base_velocity=jnp.zeros(6),
                               joint_velocities=jnp.asarray(qd))
    assert _joint_acc_bounds(robot, LoopConfig(controller="qp"), state, jnp.float64) is None
    T = 0.1
    a_lo, a_hi = (np.asarray(x) for x in _joint_acc_bounds(robot, LoopConfig(controller="qp", qp_joint_limits=T),
                                                            state, jnp.float64))
    np.testing.assert_allclose(q + qd * T + 0.5 * a_hi * T * T, hi, atol=1e-12)  # lands on the shrunk limit
    land_lo = q + qd * T + 0.5 * a_lo * T * T
    np.testing.assert_allclose(land_lo[a_lo < a_hi], lo[a_lo < a_hi], atol=1e-12)
    n = len(names)
    obs = Observation(state, jnp.zeros(()), jnp.zeros(2, bool))
    params = default_params(robot, q)
    w0 = Controller.create(robot, LoopConfig(controller="qp")).init(params, obs).warm
    w1 = Controller.create(robot, LoopConfig(controller="qp", qp_joint_limits=T)).init(params, obs).warm
    assert w1.z.shape[0] == w0.z.shape[0] + 2 * n


def test_plant_impl_is_an_enum_that_takes_its_values(icub):
    from wbc_jax.sim import PLANT_IMPLS, PlantImpl, make_plant

    for impl in ("jax", PlantImpl.JAX):
        p = make_plant(icub.mj_model, impl)
        assert p.impl is PlantImpl.JAX and p.impl == "jax" and f"{p.impl}" == "jax"
    assert PLANT_IMPLS == ("jax", "warp") and PlantImpl("warp") is PlantImpl.WARP
    with pytest.raises(ValueError, match="plant impl 3: one of jax, warp"):
        make_plant(icub.mj_model, 3)
