"""TALOS, the second robot, through the same library: wrench estimation from its F/T sensors
against MuJoCo C's contact forces, and the paper's first experiment in the closed loop.

Nothing here is TALOS-specific but the robot's name: its contacts, F/T sensors and home
posture come from ``models/talos.toml``.
"""

import dataclasses

import jax
import mujoco
import numpy as np
import pytest

import wbc_jax
from experiments import double_support
from wbc_jax import estimation

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def talos():
    return wbc_jax.load_robot("talos", scene="flat")


def _sole_contact_wrenches(m, d, geoms):
    """``[force; torque]`` (2, 6) on each sole box from MuJoCo C's contacts, about each
    contact's own point summed into world axes about the world origin."""
    out = np.zeros((len(geoms), 6))
    frc = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        mujoco.mj_contactForce(m, d, i, frc)
        f_world = c.frame.reshape(3, 3).T @ frc[:3]  # on geom2, world axes
        for k, g in enumerate(geoms):
            sign = 1.0 if c.geom2 == g else (-1.0 if c.geom1 == g else 0.0)
            out[k, :3] += sign * f_world
            out[k, 3:] += sign * np.cross(c.pos, f_world)
    return out


def test_description_gives_what_the_controller_needs(talos):
    assert [c.name for c in talos.contacts_of_kind("foot")] == ["l_sole_contact", "r_sole_contact"]
    assert set(talos.ft_sensor_names) == {"left_ankle_ft", "right_ankle_ft", "left_wrist_ft", "right_wrist_ft"}
    m = talos.mj_model
    # generated standing on the ground at its home posture (SRDF half_sitting): the soles' lowest
    # corners at z = 0
    d = mujoco.MjData(m)
    d.qpos[:] = m.key_qpos[0]
    mujoco.mj_kinematics(m, d)
    for c in talos.contacts_of_kind("foot"):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, c.geoms[0])
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * m.geom_size[g]
        z = (d.geom_xpos[g] + corners @ d.geom_xmat[g].reshape(3, 3).T)[:, 2]
        assert abs(z.min()) < 1e-3


def test_wrench_estimation_matches_the_plant_contact_forces(talos):
    """Standing at home on both feet in MuJoCo C (soles 2 mm into the ground, random motor torques), the feet's
    contact wrenches estimated from the four F/T readings and the true accelerations equal the
    sum of MuJoCo's contact forces on each sole box."""
    m = talos.mj_model
    rng = np.random.default_rng(3)
    feet = talos.contacts_of_kind("foot")
    geoms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, c.geoms[0]) for c in feet]
    contacts = [estimation.Contact(c.name, (0.0, 0.0, 0.0)) for c in feet]
    est_fn = jax.jit(lambda s, a, ft: estimation.estimate_external_wrenches(talos, s, a, ft, contacts))
    checked = 0
    for _ in range(3):
        d = mujoco.MjData(m)
        d.qpos[:] = m.key_qpos[0]
        d.qpos[2] -= 0.002  # 2 mm into the ground: both soles in contact
        d.ctrl[:] = 2.0 * rng.normal(size=m.nu)
        mujoco.mj_forward(m, d)
        assert d.ncon >= 8  # both soles on the ground
        state = wbc_jax.RobotState.from_mujoco(talos, d.qpos, d.qvel)
        R = np.asarray(state.base_rotation)
        nudot = np.concatenate([d.qacc[:3], R @ d.qacc[3:6], d.qacc[6:]])
        est = est_fn(state, nudot, estimation.ft_from_mujoco(talos, d))
        assert bool(est.valid) and not np.any(est.underdetermined)
        true = _sole_contact_wrenches(m, d, geoms)
        for k, c in enumerate(feet):
            site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, c.name)
            p = d.site_xpos[site]
            w_true = np.concatenate([true[k, :3], true[k, 3:] - np.cross(p, true[k, :3])])  # about the contact point
            w_est = np.asarray(est.wrenches[k])
            assert true[k, 2] > 50.0  # each foot carries part of the robot's 886 N
            np.testing.assert_allclose(w_est, w_true, rtol=0, atol=1e-6 * np.abs(w_true).max())
            checked += 1
    assert checked == 6


def test_double_support_closed_loop_holds_talos_and_tracks_the_com(talos):
    """The paper's first experiment (§4.4) with the same controller, gains and code as the
    iCub's: TALOS stands on both feet while its CoM follows a lateral sinusoid, float64. It
    does not fall, its CoM follows the reference to a few millimetres, the feet's CoPs stay
    inside the soles and their forces inside the friction cones."""
    e = double_support.setup("talos", duration=1.6, com_amplitude=double_support.scaled_com_amplitude(talos))
    e["cfg"] = dataclasses.replace(e["cfg"], settle=0.3)
    cfg = e["cfg"]
    logs = jax.jit(lambda k: wbc_jax.sim.rollout(e["robot"], e["plant"], e["params"], cfg, e["qpos0"], k,
                                                 sole_centres=e["centres"]))(jax.random.PRNGKey(0))
    logs = jax.tree_util.tree_map(np.asarray, logs)
    t = logs["t"]
    moving = t >= cfg.settle
    assert np.ptp(logs["com_des"][moving, 1]) > 0.02  # the reference moved by several cm
    m, cop = double_support.evaluate(logs, cfg, e["polygons"], e["robot"].joint_names)
    m.update(double_support.contact_quality(logs, e["polygons"], e["centres"], 1.0))
    assert not m["fell"]
    assert max(m["com_rms_error_m"]) < 5e-3
    # The commanded CoPs stay 1 cm inside the soles. The plant's CoP (from the contact forces at
    # the end of each control period) too, except for isolated single samples where MuJoCo's
    # soft-contact solver puts a transient internal force between the two feet (the wrench of
    # one foot jumps for one period while the torques do not change; measured: one sample of
    # 320, at the sole border): a foot that tips keeps its CoP at the border, so no foot may
    # stay there for two periods, and none goes outside by more than the contacts' softness.
    assert m["min_commanded_cop_margin_m"] > 0.01
    margins = np.stack([double_support.polygon_margin(e["polygons"][k], cop[:, k]) for k in range(2)], -1)
    near_border = margins < 0.01
    assert np.all(margins > -1e-3), margins.min()
    assert not np.any(near_border[1:] & near_border[:-1]), np.argwhere(near_border)
    assert np.mean(near_border) < 0.01
    assert m["max_friction_cone_ratio"] < 0.5
    assert np.all(logs["tsid_ok"]) and np.all(logs["dist_ok"])
