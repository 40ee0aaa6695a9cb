"""Contact-wrench and joint-torque estimation against MuJoCo C's own F/T sensors."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import wbc_jax
from tests.conftest import assert_rel, random_state
from wbc_jax import estimation
from wbc_jax.errors import ShapeError, UnknownNameError

BODIES = ("l_foot", "r_foot", "l_hand", "r_forearm")


@pytest.fixture(scope="module")
def plant(icub):
    """The iCub's MuJoCo model with contacts and joint limits off: only known wrenches act."""
    m = mujoco.MjModel.from_xml_string(open(icub.info.source).read()) if icub.info.source.endswith(".xml") else None
    m = icub.mj_model.__copy__() if m is None else m
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    return m


def simulate(robot, m, state, wrenches, rng):
    """MuJoCo C forward dynamics with random motor torques and xfrc_applied at body CoMs."""
    d = mujoco.MjData(m)
    qpos, qvel = state.to_mujoco(robot)
    d.qpos[:], d.qvel[:] = np.asarray(qpos), np.asarray(qvel)
    d.ctrl[:] = 5 * rng.normal(size=m.nu)
    for b, w in wrenches.items():
        d.xfrc_applied[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b)] = w
    mujoco.mj_forward(m, d)
    T = np.eye(m.nv)
    T[3:6, 3:6] = np.asarray(state.base_rotation).T
    nudot = np.linalg.solve(T, d.qacc)
    return d, nudot


def com_contact(m, body, kind="wrench", normal=None):
    return estimation.Contact(body, tuple(m.body_ipos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)]), kind, normal)


_jit_cache = {}


def jitted(name, robot, contacts, **kw):
    key = (name, robot.info, tuple(contacts), tuple(sorted(kw.items())))
    if key not in _jit_cache:
        fn = getattr(estimation, name)
        if name == "predict_ft":  # (state, nudot, wrenches)
            f = lambda s, a, w: fn(robot, s, a, contacts, w, **kw)  # noqa: E731
        elif name == "internal_wrenches":  # (state, nudot, ft, wrenches)
            f = lambda s, a, ft, w: fn(robot, s, a, ft, contacts, w, **kw)  # noqa: E731
        else:  # (state, nudot, ft)
            f = lambda s, a, ft: fn(robot, s, a, ft, contacts, **kw)  # noqa: E731
        _jit_cache[key] = jax.jit(f)
    return _jit_cache[key]


def test_partition_has_the_seven_icub_subtrees(icub):
    part = estimation.subtree_partition(icub)
    assert part.n == 7
    assert set(part.names) == {"root_link", "l_hip_3", "r_hip_3", "l_foot", "r_foot", "l_upper_arm", "r_upper_arm"}
    sizes = {n: len(part.members(k)) for k, n in enumerate(part.names)}
    assert sizes["l_foot"] == 1 and sizes["l_hip_3"] == 5 and sizes["l_upper_arm"] == 5
    assert sum(sizes.values()) == len(icub.body_names)
    for s, c, p in zip(icub.ft_sensors, part.ft_child_side, part.ft_parent_side):
        assert c != p


@pytest.mark.slow
def test_recovers_applied_wrenches_torques_and_ft_readings(icub, plant):
    rng = np.random.default_rng(0)
    contacts = [com_contact(plant, b) for b in BODIES]
    for _ in range(3):
        s = random_state(icub, rng)
        applied = {b: 10 * rng.normal(size=6) for b in BODIES}
        d, nudot = simulate(icub, plant, s, applied, rng)
        ft = estimation.ft_from_mujoco(icub, d)
        est = jitted("estimate_external_wrenches", icub, contacts)(s, nudot, ft)
        assert not np.any(est.underdetermined) and bool(est.valid)
        for b, w in zip(BODIES, np.asarray(est.wrenches)):
            assert_rel(w, applied[b], 1e-6)
        assert np.max(est.residuals) < 1e-8
        tau = jitted("estimate_joint_torques", icub, contacts)(s, nudot, ft)
        assert_rel(tau, (d.qfrc_actuator + d.qfrc_passive)[6:], 1e-6)
        pred = jitted("predict_ft", icub, contacts)(s, nudot, np.stack([applied[b] for b in BODIES]))
        assert_rel(pred, ft, 1e-9)
        # virtual F/T sensors: at an F/T child body the internal wrench is the measurement
        W = jitted("internal_wrenches", icub, contacts)(s, nudot, ft, est.wrenches)
        fs = icub.ft_sensors[0]
        b = icub.body_names.index(fs.child_body)
        site = mujoco.mj_name2id(plant, mujoco.mjtObj.mjOBJ_SITE, fs.frame)
        R, p = d.site_xmat[site].reshape(3, 3), d.site_xpos[site]
        w = np.asarray(W[b])
        w_site = np.concatenate([R.T @ w[:3], R.T @ (w[3:] + np.cross(d.xpos[b + 1] - p, w[:3]))])
        assert_rel(fs.sign * w_site, ft[0], 1e-9)


def test_force_and_force_norm_contacts(icub, plant):
    rng = np.random.default_rng(1)
    s = random_state(icub, rng)
    n_local = np.array([0.0, 0.0, 1.0])
    d0 = mujoco.MjData(plant)
    qpos, _ = s.to_mujoco(icub)
    d0.qpos[:] = np.asarray(qpos)
    mujoco.mj_kinematics(plant, d0)
    lf = mujoco.mj_name2id(plant, mujoco.mjtObj.mjOBJ_BODY, "l_foot")
    n_world = d0.xmat[lf].reshape(3, 3) @ n_local
    applied = {"l_foot": np.concatenate([35.0 * n_world, np.zeros(3)]),
               "r_foot": np.concatenate([rng.normal(size=3) * 20, np.zeros(3)])}
    d, nudot = simulate(icub, plant, s, applied, rng)
    contacts = [com_contact(plant, "l_foot", "force_norm", tuple(n_local)), com_contact(plant, "r_foot", "force")]
    est = jitted("estimate_external_wrenches", icub, contacts)(s, nudot, estimation.ft_from_mujoco(icub, d))
    assert_rel(est.wrenches[0], applied["l_foot"], 1e-6)
    assert_rel(est.wrenches[1], applied["r_foot"], 1e-6)
    assert not np.any(est.underdetermined)


@pytest.mark.slow
def test_underdetermined_subtrees_get_min_norm_solution_and_flag(icub, plant):
    rng = np.random.default_rng(2)
    s = random_state(icub, rng)
    applied = {"l_hand": 5 * rng.normal(size=6)}
    d, nudot = simulate(icub, plant, s, applied, rng)
    ft = estimation.ft_from_mujoco(icub, d)
    # two full wrenches on one arm side: 12 unknowns for 6 equations
    contacts = [com_contact(plant, "l_hand"), com_contact(plant, "l_forearm")]
    est = jitted("estimate_external_wrenches", icub, contacts)(s, nudot, ft)
    part = estimation.subtree_partition(icub)
    k = part.names.index("l_upper_arm")
    assert bool(est.underdetermined[k]) and int(np.sum(est.underdetermined)) == 1
    assert np.all(np.isfinite(est.wrenches)) and est.residuals[k] < 1e-8
    # it is the minimum-norm solution: compare with numpy's lstsq on the same equations
    W = np.asarray(est.wrenches)
    sol = np.concatenate([W[0], W[1]])
    p = [np.asarray(d.xipos[mujoco.mj_name2id(plant, mujoco.mjtObj.mjOBJ_BODY, b)]) for b in ("l_hand", "l_forearm")]
    S = lambda v: np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])  # noqa: E731
    A = np.hstack([np.block([[np.eye(3), np.zeros((3, 3))], [S(pi), np.eye(3)]]) for pi in p])
    b = A @ np.concatenate([applied["l_hand"], np.zeros(6)])
    assert_rel(sol, np.linalg.lstsq(A, b, rcond=None)[0], 1e-6)
    # weighted: a large weight on the forearm pushes the estimate onto the hand
    estw = jitted("estimate_external_wrenches", icub, contacts, weights=(1.0, 1e8))(s, nudot, ft)
    assert_rel(estw.wrenches[0], applied["l_hand"], 1e-5)
    # two pure forces: 6 unknowns but rank 5 (the component along the line joining them)
    contacts2 = [com_contact(plant, "l_hand", "force"), com_contact(plant, "l_forearm", "force")]
    est2 = jitted("estimate_external_wrenches", icub, contacts2)(s, nudot, ft)
    assert bool(est2.underdetermined[k]) and np.all(np.isfinite(est2.wrenches))


def test_kinematics_from_an_imu_give_the_same_estimate(icub, plant):
    rng = np.random.default_rng(3)
    s = random_state(icub, rng)
    applied = {"r_foot": 10 * rng.normal(size=6)}
    d, nudot = simulate(icub, plant, s, applied, rng)
    mujoco.mj_rnePostConstraint(plant, d)
    imu = "root_link_ems_gyro_eb5"
    sid = mujoco.mj_name2id(plant, mujoco.mjtObj.mjOBJ_SITE, imu)
    vel, acc = np.zeros(6), np.zeros(6)
    mujoco.mj_objectVelocity(plant, d, mujoco.mjtObj.mjOBJ_SITE, sid, vel, 1)
    mujoco.mj_objectAcceleration(plant, d, mujoco.mjtObj.mjOBJ_SITE, sid, acc, 1)  # includes -gravity
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, d.site_xmat[sid])
    s_imu, nudot_imu = estimation.kinematics_from_imu(icub, imu, quat, vel[:3], acc[:3], acc[3:], s.joint_positions,
                                             s.joint_velocities, nudot[6:])
    contacts = [com_contact(plant, "r_foot")]
    est = jitted("estimate_external_wrenches", icub, contacts)(s_imu, nudot_imu, estimation.ft_from_mujoco(icub, d))
    assert_rel(est.wrenches[0], applied["r_foot"], 1e-6)


def test_bad_input(icub, plant):
    s = wbc_jax.RobotState.zero(icub)
    ft = np.zeros((6, 6))
    with pytest.raises(UnknownNameError, match="unknown frame 'l_fot'"):
        estimation.estimate_external_wrenches(icub, s, jnp.zeros(38), ft, [estimation.Contact("l_fot", (0, 0, 0))])
    with pytest.raises(ValueError, match="kind must be one of"):
        estimation.Contact("l_foot", (0, 0, 0), "torque")
    with pytest.raises(ValueError, match="needs a normal"):
        estimation.Contact("l_foot", (0, 0, 0), "force_norm")
    with pytest.raises(ShapeError, match=r"ft_measurements must have shape \(6, 6\)"):
        estimation.estimate_external_wrenches(icub, s, jnp.zeros(38), np.zeros((5, 6)), [])
    bad = ft.copy()
    bad[3, 2] = np.nan
    with pytest.raises(estimation.MeasurementError, match="r_foot_ft"):
        estimation.estimate_external_wrenches(icub, s, jnp.zeros(38), bad, [])
    contacts = [com_contact(plant, "l_foot")]
    est = jitted("estimate_external_wrenches", icub, contacts)(s, jnp.zeros(38), bad)  # inside jit: flag
    assert not bool(est.valid) and np.all(np.isfinite(est.wrenches))
    with pytest.raises(UnknownNameError, match="unknown frame 'nowhere'"):
        estimation.kinematics_from_imu(icub, "nowhere", np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3), np.zeros(3),
                              np.zeros(32), np.zeros(32), np.zeros(32))
