"""The generated iCub model: structure, F/T sensors, locking, collision geometry, scenes, other robots."""

import importlib.util
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

from wbc_jax.robot.generate import generate
import wbc_jax
from tests.conftest import assert_rel, jitted as D, random_state
from wbc_jax import RobotState

FT = ("l_leg_ft", "r_leg_ft", "l_foot_ft", "r_foot_ft", "l_arm_ft", "r_arm_ft")


def test_icub_structure(icub):
    m = icub.mj_model
    assert icub.floating_base and icub.n_joints == 32 and icub.nv == 38
    assert set(icub.ft_sensor_names) == set(FT)
    for f in ("l_sole", "r_sole", "l_hand", "r_hand", "root_link", "l_sole_contact"):
        assert f in icub.frame_names
    assert m.nu == 32 and list(m.actuator_trntype) == [0] * 32
    assert_rel(float(D.total_mass(icub)), 33.0616727, 1e-9)  # the URDF's link masses
    # the URDF's joint damping is kept for the plant
    assert m.dof_damping[6:].min() > 0


def test_ft_joints_keep_both_sides_as_bodies(icub):
    m = icub.mj_model
    for s in icub.ft_sensors:
        p = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, s.parent_body)
        c = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, s.child_body)
        assert p >= 0 and c >= 0 and m.body_parentid[c] == p and m.body_jntnum[c] == 0
    urdf = {s.name: s for s in icub.ft_sensors}
    assert {urdf[n].urdf_frame for n in ("l_leg_ft", "r_foot_ft")} == {"sensor"}
    assert {urdf[n].urdf_frame for n in ("l_arm_ft", "r_arm_ft")} == {"child"}
    assert all(s.measure_direction == "child_to_parent" and s.sign == -1.0 for s in icub.ft_sensors)


def test_ft_reading_convention_against_static_mujoco():
    """Fixed base at rest: each leg/foot sensor reads the wrench the child side (and what hangs
    below it) exerts on the parent side: its weight, at the sensor frame, sensor axes."""
    robot = wbc_jax.load_robot("iCubGazeboV2_5", floating_base=False, scene="none")
    m = robot.mj_model
    d = mujoco.MjData(m)
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    d.qpos[:] = lo + (hi - lo) * np.random.default_rng(0).uniform(0.3, 0.7, m.nq)  # inside the limits
    mujoco.mj_forward(m, d)
    d.ctrl[:] = d.qfrc_bias  # gravity compensation: the robot is in static equilibrium
    mujoco.mj_forward(m, d)
    assert np.abs(d.qacc).max() < 1e-9
    for s in robot.ft_sensors:
        c = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, s.child_body)
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s.frame)
        mass = m.body_subtreemass[c]
        weight = mass * m.opt.gravity
        R, p = d.site_xmat[sid].reshape(3, 3), d.site_xpos[sid]
        expected = np.concatenate([R.T @ weight, R.T @ np.cross(d.subtree_com[c] - p, weight)])
        reading = s.sign * np.concatenate([d.sensordata[s.force_adr:s.force_adr + 3],
                                           d.sensordata[s.torque_adr:s.torque_adr + 3]])
        assert_rel(reading, expected, 1e-9)


SMALL_URDF = """<robot name="arm">
  <link name="base"><inertial><mass value="2"/><inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial></link>
  <link name="upper"><inertial><origin xyz="0 0 0.1"/><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <link name="ft_child"><inertial><origin xyz="0.02 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>
  <link name="ft_child2"><inertial><mass value="0.2"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>
  <link name="tool"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="upper"/><origin xyz="0 0 0.3"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="10" velocity="1"/></joint>
  <joint name="ft1" type="fixed"><parent link="upper"/><child link="ft_child"/><origin xyz="0 0 0.2" rpy="0 0 0.5"/></joint>
  <joint name="ft2" type="fixed"><parent link="ft_child"/><child link="ft_child2"/><origin xyz="0.1 0 0" rpy="0.3 0 0"/></joint>
  <joint name="tool_joint" type="fixed"><parent link="ft_child2"/><child link="tool"/><origin xyz="0.05 0 0"/></joint>
  <sensor name="s1" type="force_torque"><parent joint="ft1"/><force_torque><frame>sensor</frame>
    <measure_direction>parent_to_child</measure_direction></force_torque><origin xyz="0.01 0 0" rpy="0 0.2 0"/></sensor>
  <sensor name="s2" type="force_torque"><parent joint="ft2"/><force_torque><frame>child</frame>
    <measure_direction>child_to_parent</measure_direction></force_torque><origin xyz="0.5 0 0" rpy="1 0 0"/></sensor>
</robot>"""


def test_ft_frame_and_direction_normalization(tmp_path):
    path = tmp_path / "arm.urdf"
    path.write_text(SMALL_URDF)
    r = wbc_jax.load_robot(path, floating_base=False, scene="none")
    m = r.mj_model
    s1, s2 = r.ft_sensors
    assert (s1.sign, s2.sign) == (1.0, -1.0)
    site1 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ft/s1")
    site2 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ft/s2")
    assert m.site_bodyid[site1] == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ft_child")
    assert_rel(m.site_pos[site1], [0.01, 0, 0], 1e-12)  # frame=sensor: the <origin> in the child frame
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, m.site_quat[site1])
    assert_rel(R.reshape(3, 3)[[0, 2]][:, [0, 2]], [[np.cos(0.2), np.sin(0.2)], [-np.sin(0.2), np.cos(0.2)]], 1e-12)
    assert_rel(m.site_pos[site2], [0, 0, 0], 1e-12)  # frame=child: the child link frame, origin ignored
    assert_rel(m.site_quat[site2], [1, 0, 0, 0], 1e-12)
    # the tool frame is fused into ft_child2 and kept as a site
    tool = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
    assert m.site_bodyid[tool] == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ft_child2")
    assert_rel(m.site_pos[tool], [0.05, 0, 0], 1e-12)


def test_locked_joints_equal_the_full_model_with_those_joints_still(icub):
    locked = wbc_jax.load_robot("iCubGazeboV2_5", locked_joints=("neck", "wrists"))
    assert locked.n_joints == 23 and not set(locked.joint_names) & {"neck_pitch", "l_wrist_yaw"}
    assert_rel(float(D.total_mass(locked)), float(D.total_mass(icub)), 1e-12)
    s = random_state(locked, np.random.default_rng(2))
    keep = [icub.joint_index(j) for j in locked.joint_names]
    q = np.zeros(icub.n_joints)
    qd = np.zeros(icub.n_joints)
    q[keep], qd[keep] = s.joint_positions, s.joint_velocities
    full = s.replace(joint_positions=q, joint_velocities=qd)
    idx = list(range(6)) + [6 + k for k in keep]
    Mh = jax.jit(lambda r, x: (D.mass_matrix(r, x), D.bias_forces(r, x)))  # (one compilation per model)
    (M_l, h_l), (M_f, h_f) = Mh(locked, s), Mh(icub, full)
    assert_rel(M_l, np.asarray(M_f)[np.ix_(idx, idx)], 1e-9)
    assert_rel(h_l, np.asarray(h_f)[idx], 1e-9)


def test_sole_boxes_lie_on_the_contact_frames_and_robot_stands_on_the_floor(icub):
    m = icub.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home"))
    mujoco.mj_forward(m, d)
    heights = []
    for side in ("l", "r"):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{side}_sole_box")
        s = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{side}_sole_contact")
        R = d.site_xmat[s].reshape(3, 3)
        local = R.T @ (d.geom_xpos[g] - d.site_xpos[s])
        assert abs(local[2] - m.geom_size[g][2]) < 1e-9  # bottom face in the contact plane
        heights.append(d.site_xpos[s][2])
        assert 0.05 < 2 * m.geom_size[g][1] < 0.12 and 0.15 < 2 * m.geom_size[g][0] < 0.25  # iCub feet
    # standing on the floor in the (bent-legged) home posture: the lower sole at z = 0; the other
    # above it by what the URDF's legs differ (their links differ by about 0.1 mm, which the
    # knee bend turns into about 21 um of height), as our own kinematics gives it
    assert abs(min(heights)) < 1e-9
    st = RobotState.from_mujoco(icub, d.qpos, d.qvel)
    z = [float(np.asarray(D.frame_pose(icub, st, f"{side}_sole"))[2, 3]) for side in ("l", "r")]
    assert abs((heights[0] - heights[1]) - (z[0] - z[1])) < 1e-9
    assert 0 < max(heights) < 5e-5
    # a short simulation standing still: the feet touch the floor and nothing else does
    mujoco.mj_step(m, d, 5)
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, c.geom2 if c.geom1 == floor else c.geom1)
             for c in d.contact[:d.ncon]}
    assert names == {"l_sole_box", "r_sole_box"}


def test_table_scene_puts_a_table_under_the_forearms():
    m = mujoco.MjModel.from_xml_string(generate(scene="table"))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    t = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    top = d.geom_xpos[t][2] + m.geom_size[t][2]
    for side in ("l", "r"):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{side}_forearm_capsule")
        R = d.geom_xmat[g].reshape(3, 3)
        ends = d.geom_xpos[g] + np.array([[0, 0, -1], [0, 0, 1]]) * m.geom_size[g][1] @ R.T
        low = ends[:, 2].min() - m.geom_size[g][0]
        assert 0.0 < low - top < 0.02
    assert 0.3 < top < 0.8
    # standing at home, nothing touches the table (the feet stand under its near edge)
    touching = {tuple(sorted(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in (c.geom1, c.geom2)))
                for c in d.contact[:d.ncon]}
    assert touching <= {("floor", "l_sole_box"), ("floor", "r_sole_box")}
    for side in ("l", "r"):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{side}_sole_box")
        assert mujoco.mj_geomDistance(m, d, g, t, 1.0, None) > 0.05


def test_other_icub_variants_load():
    for name in ("iCubGazeboV2_7", "iCubGenova04"):
        r = wbc_jax.load_robot(name)
        assert r.n_joints >= 29 and len(r.ft_sensor_names) == 6


def _g1_urdf():
    spec = importlib.util.find_spec("cmeel")
    if spec is None:
        pytest.fail("example-robot-data (a test dependency) is not installed")
    root = Path(spec.origin).parent.parent / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
    return root / "g1_description" / "urdf" / "g1_29dof_rev_1_0.urdf"


def test_another_real_humanoid_through_the_same_path():
    """The Unitree G1 URDF from example-robot-data: same loader, same checks against MuJoCo C."""
    from tests.conftest import evaluate, mixed_T, mj_data_at

    r = wbc_jax.load_robot(_g1_urdf())
    assert r.floating_base and r.n_joints == 29
    s = random_state(r, np.random.default_rng(4))
    nudot = np.random.default_rng(5).normal(size=r.nv)
    out = evaluate(r, s, nudot)
    m = r.mj_model
    d = mj_data_at(r, s)
    Mmj = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, Mmj)
    T = mixed_T(r, s)
    assert_rel(out["M"], T.T @ (Mmj - np.diag(m.dof_armature)) @ T, 1e-9)
    assert_rel(out["h"], T.T @ d.qfrc_bias, 1e-9)
    assert_rel(np.asarray(out["Y"]) @ np.asarray(r.inertial_params).ravel(), out["ID"], 1e-10)


def test_generated_mjcf_round_trips_through_a_file(tmp_path, icub):
    path = tmp_path / "icub.xml"
    path.write_text(generate())
    r = wbc_jax.load_robot(path)
    assert r.joint_names == icub.joint_names and r.ft_sensor_names == icub.ft_sensor_names
    s = RobotState.zero(r)
    assert_rel(D.mass_matrix(r, s), D.mass_matrix(icub, RobotState.zero(icub)), 1e-12)


def test_the_same_model_loaded_twice_is_the_same_static_argument(icub):
    """Robot metadata compares by content: a second load of the same model (or a robot with
    other inertial parameters) reuses the compiled function; another model does not."""
    import jax

    again = wbc_jax.load_robot("iCubGazeboV2_5")
    assert again.info == icub.info and hash(again.info) == hash(icub.info)
    traces = []

    @jax.jit
    def mass(r):
        traces.append(1)
        return r.inertial_params[:, 0].sum()

    mass(icub), mass(again), mass(again.with_inertial_parameters(2.0 * again.inertial_params))
    assert len(traces) == 1
    table = wbc_jax.load_robot("iCubGazeboV2_5", scene="table")
    assert table.info != icub.info
    mass(table)
    assert len(traces) == 2
