"""Tests of wbc_jax.control.Controller, the whole-body controller as a library object.

References: the physics of the step (the commanded torques, with the feet held, give the
commanded centroidal momentum rate: M nudot + h = S^T tau + Jc^T f, Jc nudot = -Jdot nu, and
d/dt(A_G nu) = total external wrench), the same step called one robot at a time (for vmap),
the uncompiled step (for jit), central finite differences (for grad), and the description
(missing contacts are errors naming them).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import random_state
from wbc_jax import dynamics
from wbc_jax.control import (S2, ControlError, Controller, ControllerConfig, ControllerLog, ControllerState,
                             Observation, default_params)
from wbc_jax.control import qp_tsid
from wbc_jax.errors import ShapeError, UnknownNameError


@pytest.fixture(scope="module")
def setup(icub):
    rng = np.random.default_rng(11)
    ctrl = Controller.create(icub)
    q_home = jnp.asarray(icub.mj_model.key_qpos[0][7:])
    params = default_params(icub, q_home)
    states = [random_state(icub, rng, base_speed=0.3, joint_speed=0.3) for _ in range(3)]
    obs = [Observation(s, jnp.asarray(2.0 + 0.3 * k), jnp.zeros(2, bool)) for k, s in enumerate(states)]
    cstates = [ctrl.init(params, o) for o in obs]
    # a controller already in double support (S2), its CoM reference centred elsewhere
    cstates = [ControllerState(jnp.asarray(S2, jnp.int32), c.com0 + jnp.asarray([0.0, 0.01, -0.005]), c.q_hold)
               for c in cstates]
    step = jax.jit(ctrl.step)
    return dict(robot=icub, ctrl=ctrl, params=params, obs=obs, cstates=cstates, step=step)


def test_controller_is_a_pytree_with_static_config(setup):
    ctrl = setup["ctrl"]
    leaves, tree = jax.tree_util.tree_flatten(ctrl)
    back = jax.tree_util.tree_unflatten(tree, leaves)
    assert back.config == ctrl.config and back.robot.info is ctrl.robot.info
    np.testing.assert_array_equal(back.sole_centres, ctrl.sole_centres)
    for x in (setup["cstates"][0], setup["obs"][0], setup["params"]):
        leaves, tree = jax.tree_util.tree_flatten(x)
        assert len(leaves) > 0 and type(jax.tree_util.tree_unflatten(tree, leaves)) is type(x)


@pytest.mark.slow
def test_step_gives_the_commanded_momentum_rate(setup):
    """Physics of one double-support step: the torques, through the constrained forward
    dynamics of the controller's own model, produce the eq. 13 momentum rate the controller
    asked for (the distribution is exact with both feet down), and jit changes nothing."""
    robot, ctrl, params = setup["robot"], setup["ctrl"], setup["params"]
    from wbc_jax.control import momentum

    for k, (o, c) in enumerate(zip(setup["obs"], setup["cstates"])):
        tau, nxt, log = setup["step"](params, c, o)
        if k == 0:  # the step is the same function without jit (run once: eager execution is slow)
            tau_eager, _, _ = ctrl.step(params, c, o)
            np.testing.assert_allclose(tau, tau_eager, rtol=1e-10, atol=1e-9)
        assert isinstance(log, ControllerLog) and log.qp_status is None
        assert bool(log.tsid_ok) and bool(log.dist_ok) and int(nxt.fsm) == S2
        st = o.state
        feet = [c_.name for c_ in robot.contacts_of_kind("foot")]
        q = dynamics.controller_quantities(robot, st, feet)
        nu = st.generalized_velocity()
        local = jnp.einsum("kji,kj->ki", q.rotation, log.contact_points - q.position)
        np.testing.assert_allclose(local, ctrl.sole_centres, atol=1e-12)  # the points lie on the soles
        # the contact points of the step (log.contact_points, rigidly on the soles): their
        # Jacobians and bias accelerations from the frames' (a moving foot's points have
        # centripetal accelerations, so the points, not the frame origins, are held)
        Jc, Jdn = [], []
        for k in range(2):
            fq = q.frame(feet[k])
            r = np.asarray(log.contact_points[k] - fq.position)
            Sr = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
            w = fq.J[3:] @ nu
            Jc.append(jnp.concatenate([fq.J[:3] - Sr @ fq.J[3:], fq.J[3:]]))
            Jdn.append(jnp.concatenate([fq.Jdot_nu[:3] + jnp.cross(fq.Jdot_nu[3:], r) + jnp.cross(w, jnp.cross(w, r)),
                                        fq.Jdot_nu[3:]]))
        Jc, Jdn = jnp.concatenate(Jc), jnp.concatenate(Jdn)
        n = robot.n_joints
        S = jnp.concatenate([jnp.zeros((n, 6)), jnp.eye(n)], 1)
        # constrained dynamics: [M -Jc^T; Jc 0] [nudot; f] = [S^T tau - h; -Jdot nu]
        K = jnp.block([[q.M, -Jc.T], [Jc, jnp.zeros((12, 12))]])
        sol = jnp.linalg.solve(K, jnp.concatenate([S.T @ tau - q.h, -Jdn]))
        nudot = sol[:robot.nv]
        hdot = q.A_G @ nudot + dynamics.centroidal_bias(robot, st)
        t_m = jnp.maximum(o.t - ctrl.config.settle, 0.0)
        xd, xd_dot, xd_ddot = momentum.com_sinusoid(t_m, c.com0, params.com_amplitude, params.com_frequency,
                                                    params.com_axis)
        mass = dynamics.total_mass(robot)
        want = momentum.momentum_rate_reference(mass, q.com, q.A_G @ nu, xd, xd_dot, xd_ddot, params.momentum)
        np.testing.assert_allclose(hdot, want, rtol=1e-6, atol=1e-6 * (1 + float(jnp.max(jnp.abs(want)))))
        np.testing.assert_allclose(log.com, q.com, rtol=1e-12)


def test_vmap_over_observations_and_states_equals_single_steps(setup):
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    batched = jax.jit(jax.vmap(setup["ctrl"].step, in_axes=(None, 0, 0)))
    tau_b, nxt_b, log_b = batched(setup["params"], stack(setup["cstates"]), stack(setup["obs"]))
    assert tau_b.shape == (3, setup["robot"].n_joints)
    for k, (o, c) in enumerate(zip(setup["obs"], setup["cstates"])):
        tau, nxt, log = setup["step"](setup["params"], c, o)
        np.testing.assert_allclose(tau_b[k], tau, rtol=1e-9, atol=1e-8)
        np.testing.assert_allclose(log_b.f_star[k], log.f_star, rtol=1e-9, atol=1e-8)
        assert int(nxt_b.fsm[k]) == int(nxt.fsm)


@pytest.mark.slow
def test_grad_of_the_torques_with_respect_to_the_gains_matches_finite_differences(setup):
    robot, ctrl, params = setup["robot"], setup["ctrl"], setup["params"]
    o, c = setup["obs"][1], setup["cstates"][1]
    w = jnp.asarray(np.random.default_rng(2).normal(size=robot.n_joints))

    def loss(kp, amplitude):
        p = dataclasses.replace(params, posture_kp=params.posture_kp * kp, com_amplitude=amplitude)
        return jnp.dot(w, ctrl.step(p, c, o)[0])

    g = jax.jit(jax.grad(loss, argnums=(0, 1)))(jnp.asarray(1.0), jnp.asarray(0.02))
    f = jax.jit(loss)
    for i, (x0, eps) in enumerate(((1.0, 1e-5), (0.02, 1e-6))):
        args = [jnp.asarray(1.0), jnp.asarray(0.02)]
        args[i] = jnp.asarray(x0 + eps)
        up = float(f(*args))
        args[i] = jnp.asarray(x0 - eps)
        fd = (up - float(f(*args))) / (2 * eps)
        assert abs(float(g[i]) - fd) <= 1e-5 * (1 + abs(fd)), (i, float(g[i]), fd)
        assert abs(fd) > 1e-3  # the gain and the amplitude both move the torques


def test_controller_refuses_a_robot_without_the_contacts_it_needs(setup, monkeypatch):
    robot = setup["robot"]
    feet = robot.contacts_of_kind("foot")
    monkeypatch.setattr(type(robot), "contacts_of_kind", lambda self, kind: feet[:1] if kind == "foot" else ())
    with pytest.raises(ControlError, match="two foot contacts.*l_sole_contact"):
        Controller.create(robot)
    with pytest.raises(ControlError, match="two foot contacts"):
        Controller.create(robot, ControllerConfig(arms=True))


def test_quantities_and_qp_problem_name_what_is_wrong(setup):
    robot = setup["robot"]
    q = dynamics.controller_quantities(robot, setup["obs"][0].state, ("l_sole_contact",))
    assert q.frame("l_sole_contact").J.shape == (6, robot.nv)
    with pytest.raises(UnknownNameError, match="r_sole_contact"):
        q.frame("r_sole_contact")
    with pytest.raises(ShapeError, match="QPContacts"):
        qp_tsid.build_qp_tsid(q.M, q.h, dict(Jc=q.J), None, None)


def test_posture_stiffness_is_the_description_s_unless_given(icub):
    """The iCub's description sets posture_kp 300 1/s^2; an explicit value replaces it, with the
    critical damping 2 sqrt(kp); a value that is not a finite number > 0 is refused by name."""
    q = jnp.asarray(icub.mj_model.key_qpos[0][7:])
    assert icub.controller_defaults["posture_kp"] == 300.0
    p = default_params(icub, q)
    np.testing.assert_array_equal(p.posture_kp, 300.0)
    np.testing.assert_allclose(p.posture_kd, 2 * np.sqrt(300.0), rtol=1e-15)
    p = default_params(icub, q, posture_kp=30.0)
    np.testing.assert_array_equal(p.posture_kp, 30.0)
    np.testing.assert_allclose(p.posture_kd, 2 * np.sqrt(30.0), rtol=1e-15)
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="posture_kp must be a finite stiffness > 0"):
            default_params(icub, q, posture_kp=bad)
