"""Every dynamics quantity against MuJoCo C, after the explicit change of velocity representation."""

import mujoco
import numpy as np
import pytest

from tests.conftest import assert_rel, evaluate, jitted as D, mixed_T, mj_data_at, random_state

N_STATES = 8


@pytest.fixture(scope="module")
def cases(icub):
    rng = np.random.default_rng(0)
    out = []
    for _ in range(N_STATES):
        s = random_state(icub, rng)
        nudot = rng.normal(size=icub.nv)
        out.append((s, nudot, evaluate(icub, s, nudot)))
    return out


def test_mass_matrix_matches_mj_fullM(icub, cases):
    m = icub.mj_model
    for s, _, r in cases:
        d = mj_data_at(icub, s)
        Mmj = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, Mmj)
        Mmj -= np.diag(m.dof_armature)
        T = mixed_T(icub, s)
        assert_rel(r["M"], T.T @ Mmj @ T, 1e-9)


def test_bias_gravity_and_inverse_dynamics_match_mj_rne(icub, cases):
    m = icub.mj_model
    for s, nudot, r in cases:
        d = mj_data_at(icub, s)
        T = mixed_T(icub, s)
        assert_rel(r["h"], T.T @ d.qfrc_bias, 1e-9)
        d.qacc[:] = T @ nudot  # d/dt Tinv contributes nothing (see wbc_jax.robot.robot)
        out = np.zeros(m.nv)
        mujoco.mj_rne(m, d, 1, out)
        assert_rel(r["ID"], T.T @ out, 1e-9)
        d.qvel[:] = 0
        mujoco.mj_comVel(m, d)  # mj_rne reads cvel
        mujoco.mj_rne(m, d, 0, out)
        assert_rel(D.generalized_gravity(icub, s), T.T @ out, 1e-9)


def _check_site(m, d, T, name, pos, rot, J, Jdnu):
    """A site's pose, mixed Jacobian and ``Jdot nu`` against mj_jacSite / mj_jacDot."""
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
    assert_rel(pos, d.site_xpos[sid], 1e-12)
    assert_rel(rot, d.site_xmat[sid].reshape(3, 3), 1e-12)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, sid)
    assert_rel(J, np.vstack([jp, jr]) @ T, 1e-9)
    mujoco.mj_jacDot(m, d, jp, jr, d.site_xpos[sid], m.site_bodyid[sid])
    assert_rel(Jdnu, np.vstack([jp, jr]) @ d.qvel, 1e-9)


def test_frame_kinematics_match_mj_jac_and_mj_jacDot(icub, cases):
    m = icub.mj_model
    for s, _, r in cases:
        d = mj_data_at(icub, s)
        T = mixed_T(icub, s)
        for f, (pos, rot, J, Jdnu) in r["frames"].items():
            _check_site(m, d, T, f, pos, rot, J, Jdnu)


def test_com_and_centroidal_momentum_match_subtree_quantities(icub, cases):
    m = icub.mj_model
    for s, _, r in cases:
        d = mj_data_at(icub, s)
        mujoco.mj_subtreeVel(m, d)
        mass = m.body_subtreemass[1]
        assert_rel(r["mass"], mass, 1e-12)
        assert_rel(r["com"], d.subtree_com[1], 1e-12)
        assert_rel(r["hG"][:3], mass * d.subtree_linvel[1], 1e-9)
        assert_rel(r["hG"][3:], d.subtree_angmom[1], 1e-9)
        assert_rel(np.asarray(r["Jcom"]) @ np.asarray(s.generalized_velocity()), d.subtree_linvel[1], 1e-9)


def test_centroidal_momentum_matrix_sums_body_momenta(icub, cases):
    """A_G nu equals the sum over bodies of [m v_c; I w + (c_i - c) x m v_c] (mj_objectVelocity)."""
    m = icub.mj_model
    s, _, r = cases[0]
    d = mj_data_at(icub, s)
    c = d.subtree_com[1]
    P, L = np.zeros(3), np.zeros(3)
    for b in range(1, m.nbody):
        v = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, b, v, 0)
        R = d.ximat[b].reshape(3, 3)
        P += m.body_mass[b] * v[3:]
        L += R @ np.diag(m.body_inertia[b]) @ R.T @ v[:3] + np.cross(d.xipos[b] - c, m.body_mass[b] * v[3:])
    assert_rel(r["hG"], np.concatenate([P, L]), 1e-9)


MIXED_JOINTS_XML = """
<mujoco model="mixed_joints">
  <worldbody>
    <body name="base" pos="0.1 -0.2 1" quat="0.9 0.1 -0.2 0.3">
      {root_joint}
      <inertial pos="0.01 0.02 0.03" quat="0.8 0.2 0.1 0.3" mass="2" diaginertia="0.1 0.2 0.3"/>
      <body name="a" pos="0.1 0 0" quat="0.7 0.1 0.7 0">
        <joint name="a1" type="hinge" axis="0 1 0" pos="0.05 0 0.02" ref="0.3"/>
        <joint name="a2" type="slide" axis="1 1 0" ref="0.1"/>
        <joint name="a3" type="hinge" axis="1 0 0.5" pos="0 0.03 0"/>
        <inertial pos="0.02 0 0.1" quat="0.6 0 0.8 0" mass="0.7" diaginertia="0.01 0.02 0.025"/>
        <body name="b" pos="0 0.2 0">
          <joint name="b1" type="slide" axis="0 0 1"/>
          <inertial pos="0 0.05 0" mass="0.3" diaginertia="0.002 0.003 0.004"/>
          <site name="tip" pos="0.1 0 0.05" quat="0.5 0.5 0.5 0.5"/>
        </body>
      </body>
      <body name="c" pos="-0.1 0 0" quat="0.9 0 0 0.44">
        <inertial pos="0 0 -0.05" mass="0.5" diaginertia="0.004 0.004 0.002"/>
        <body name="d" pos="0 0 -0.1">
          <joint name="d1" type="hinge" axis="0 0 1" pos="0.01 0 0"/>
          <inertial pos="0 0.05 0" mass="0.4" diaginertia="0.003 0.001 0.003"/>
          <site name="dtip" pos="0 0.1 0"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.mark.parametrize("floating", [True, False])
def test_slides_hinge_anchors_and_multi_joint_bodies_match_mujoco(tmp_path, floating):
    """Joint features the iCub lacks: slides, hinges off the body origin, reference positions
    (``ref``), several joints in one body, a body without joints, fixed and floating base."""
    import wbc_jax

    path = tmp_path / "mixed_joints.xml"
    path.write_text(MIXED_JOINTS_XML.format(root_joint='<freejoint name="root"/>' if floating else ""))
    robot = wbc_jax.load_robot(path)
    assert robot.floating_base == floating and robot.n_joints == 5
    m = robot.mj_model
    rng = np.random.default_rng(3)
    for _ in range(3):
        s = random_state(robot, rng)
        nudot = rng.normal(size=robot.nv)
        r = evaluate(robot, s, nudot)
        d = mj_data_at(robot, s)
        T = mixed_T(robot, s)
        Mmj = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, Mmj)
        assert_rel(r["M"], T.T @ Mmj @ T, 1e-9)
        assert_rel(r["h"], T.T @ d.qfrc_bias, 1e-9)
        d.qacc[:] = T @ nudot
        out = np.zeros(m.nv)
        mujoco.mj_rne(m, d, 1, out)
        assert_rel(r["ID"], T.T @ out, 1e-9)
        assert_rel(np.asarray(r["Y"]) @ np.asarray(robot.inertial_params).ravel(), r["ID"], 1e-10)
        for f in ("tip", "dtip"):
            pos, rot, J, Jdnu = r["frames"][f]
            _check_site(m, d, T, f, pos, rot, J, Jdnu)
        if floating:
            mujoco.mj_subtreeVel(m, d)
            assert_rel(r["com"], d.subtree_com[1], 1e-12)
            assert_rel(r["hG"][3:], d.subtree_angmom[1], 1e-9)


def test_ball_joints_are_refused_with_the_joint_named(tmp_path):
    import wbc_jax
    from wbc_jax.errors import ModelError

    path = tmp_path / "ball.xml"
    path.write_text("<mujoco><worldbody><body name='a'><freejoint/><geom size='0.1'/><body name='b'>"
                    "<joint name='shoulder' type='ball'/><geom size='0.1'/></body></body></worldbody></mujoco>")
    with pytest.raises(ModelError, match="'shoulder' is a ball joint"):
        wbc_jax.load_robot(path)


def test_whole_body_bundle_holds_the_terms_checked_above(icub, cases):
    """``whole_body_bundle`` is a ``WholeBodyBundle`` pytree: M, h, the foot contacts' Jacobians
    stacked in the order of its static ``frames`` and A_G, the quantities checked against
    MuJoCo above; batched under ``vmap``; a frame it was not asked for is refused by name."""
    import jax

    from wbc_jax import dynamics
    from wbc_jax.errors import UnknownNameError

    bundle = jax.jit(dynamics.whole_body_bundle, static_argnums=2)
    for s, _, r in cases[:2]:
        b = bundle(icub, s)
        assert isinstance(b, dynamics.WholeBodyBundle) and b.frames == ("l_sole", "r_sole")
        assert b.J.shape == (2, 6, icub.nv)
        assert_rel(b.M, r["M"], 1e-12)
        assert_rel(b.h, r["h"], 1e-12)
        assert_rel(b.A_G, r["A_G"], 1e-10)
        for k, f in enumerate(b.frames):
            assert_rel(b.jacobian(f), r["frames"][f][2], 1e-12)
            np.testing.assert_array_equal(b.jacobian(f), b.J[k])
    s = cases[0][0]
    b = bundle(icub, s, ("r_hand", "chest"))
    assert b.frames == ("r_hand", "chest")
    assert_rel(b.J[0], cases[0][2]["frames"]["r_hand"][2], 1e-12)
    assert_rel(b.J[1], cases[0][2]["frames"]["chest"][2], 1e-12)
    with pytest.raises(UnknownNameError, match="'l_sole'"):
        b.jacobian("l_sole")
    batch = jax.tree_util.tree_map(lambda *x: np.stack(x), *[c[0] for c in cases[:3]])
    bb = jax.jit(jax.vmap(dynamics.whole_body_bundle, in_axes=(None, 0)))(icub, batch)
    assert bb.frames == ("l_sole", "r_sole") and bb.J.shape == (3, 2, 6, icub.nv) and bb.A_G.shape == (3, 6, icub.nv)
    for i, (s, _, r) in enumerate(cases[:3]):
        assert_rel(bb.jacobian("r_sole")[i], r["frames"]["r_sole"][2], 1e-12)
        assert_rel(bb.M[i], r["M"], 1e-12)


def test_whole_body_bundle_of_a_fixed_base_has_no_centroidal_matrix(tmp_path):
    import jax

    import wbc_jax
    from wbc_jax import dynamics

    path = tmp_path / "fixed.xml"
    path.write_text(MIXED_JOINTS_XML.format(root_joint=""))
    robot = wbc_jax.load_robot(path)
    s = random_state(robot, np.random.default_rng(5))
    b = dynamics.whole_body_bundle(robot, s)  # no description: no foot contacts, no frames
    assert b.frames == () and b.J.shape == (0, 6, robot.nv) and b.A_G is None
    assert len(jax.tree_util.tree_leaves(b)) == 3
    b = dynamics.whole_body_bundle(robot, s, ["tip"])
    assert b.frames == ("tip",) and b.A_G is None
    assert_rel(b.jacobian("tip"), D.frame_jacobian(robot, s, "tip"), 1e-12)
    assert_rel(b.M, D.mass_matrix(robot, s), 1e-12)
