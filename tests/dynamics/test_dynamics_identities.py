"""Physical identities, gradients against finite differences, batching and retracing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from tests.conftest import assert_rel, evaluate, jitted as D, random_state
from wbc_jax import RobotState
from wbc_jax.spatial import quat_integrate


@pytest.fixture(scope="module")
def case(icub):
    rng = np.random.default_rng(7)
    s = random_state(icub, rng)
    nudot = rng.normal(size=icub.nv)
    return s, nudot, evaluate(icub, s, nudot)


def test_mass_matrix_symmetric_positive_definite(case):
    M = np.asarray(case[2]["M"])
    assert_rel(M, M.T, 1e-14)
    assert np.linalg.eigvalsh(M).min() > 1e-6


def test_inverse_then_forward_dynamics_round_trip(icub, case):
    s, nudot, r = case
    assert_rel(r["FD"], nudot, 1e-8)
    # with the base wrench supplied as an external wrench at the base frame, FD recovers nudot
    base_wrench = {"root_link": r["ID"][:6]}
    tau = r["ID"][6:]
    assert_rel(D.forward_dynamics(icub, s, tau, base_wrench), nudot, 1e-8)
    assert_rel(D.inverse_dynamics(icub, s, nudot, base_wrench)[:6], np.zeros(6), 1e-9, atol_scale=1.0)


def test_regressor_times_parameters_is_inverse_dynamics(icub, case):
    _, _, r = case
    Y = np.asarray(r["Y"])
    assert Y.shape == (icub.nv, 10 * len(icub.body_names))
    assert_rel(Y @ np.asarray(icub.inertial_params).ravel(), r["ID"], 1e-10)


def test_free_fall_centroidal_momentum_rate_is_gravity(icub, case):
    """With no torque and no contact, A_G nudot + Adot_G nu = [m g; 0]."""
    s, _, r = case
    nudot = D.forward_dynamics(icub, s, jnp.zeros(icub.n_joints))
    rate = np.asarray(r["A_G"]) @ np.asarray(nudot) + np.asarray(r["hGdot_bias"])
    assert_rel(rate, np.array([0, 0, -9.81 * float(r["mass"]), 0, 0, 0]), 1e-9)


def _advance(s, dt, nudot=None):
    """State after dt with constant nudot (exact for positions to first order in dt)."""
    nu = s.generalized_velocity() + (0 if nudot is None else dt * nudot)
    return RobotState(s.base_position + dt * s.base_velocity[:3], quat_integrate(s.base_quaternion, s.base_velocity[3:], dt),
                      s.joint_positions + dt * s.joint_velocities, nu[:6], nu[6:])


def test_kinetic_energy_rate_equals_power(icub, case):
    """d/dt (1/2 nu^T M nu) = nu^T (S tau - g) along forward dynamics (central differences)."""
    s, _, _ = case
    tau = jnp.asarray(np.random.default_rng(3).normal(size=icub.n_joints))
    nudot = D.forward_dynamics(icub, s, tau)
    dt = 1e-6

    def ke(x):
        nu = x.generalized_velocity()
        return 0.5 * nu @ D.mass_matrix(icub, x) @ nu

    rate = (ke(_advance(s, dt, nudot)) - ke(_advance(s, -dt, nudot))) / (2 * dt)
    nu = s.generalized_velocity()
    power = nu[6:] @ tau - nu @ D.generalized_gravity(icub, s)
    assert abs(float(rate - power)) < 1e-6 * max(1.0, abs(float(power)))


@pytest.mark.slow
def test_jacobian_derivative_matches_finite_difference(icub, case):
    s, _, _ = case
    dt = 1e-6
    nu = s.generalized_velocity()
    for f in ("l_sole", "r_hand"):
        fd = (D.frame_jacobian(icub, _advance(s, dt), f) - D.frame_jacobian(icub, _advance(s, -dt), f)) @ nu / (2 * dt)
        assert_rel(D.frame_bias_acceleration(icub, s, f), fd, 1e-6)


def test_centroidal_bias_matches_finite_difference(icub, case):
    s, _, r = case
    dt = 1e-6
    nu = s.generalized_velocity()
    fd = (D.centroidal_momentum_matrix(icub, _advance(s, dt)) - D.centroidal_momentum_matrix(icub, _advance(s, -dt))) @ nu
    assert_rel(r["hGdot_bias"], fd / (2 * dt), 1e-6)


@pytest.mark.slow
def test_gradients_match_finite_differences(icub, case):
    s, nudot, _ = case
    w = jnp.asarray(np.random.default_rng(5).normal(size=icub.nv))

    def f_q(q):
        x = s.replace(joint_positions=q)
        return w @ D.bias_forces(icub, x) + jnp.sum(D.frame_pose(icub, x, "l_sole")[:3, 3])

    # one mode per argument, each against central differences: forward mode in q (how Jacobians in
    # q are taken), reverse mode in the inertial parameters (how identification takes gradients)
    check_grads(jax.jit(f_q), (s.joint_positions,), order=1, modes=("fwd",), eps=1e-6, atol=1e-5, rtol=1e-5)

    def f_pi(pi):
        rb = icub.with_inertial_parameters(pi)
        return w @ D.inverse_dynamics(rb, s, nudot) + jnp.sum(D.com_position(rb, s))

    # bodies with equal principal moments (r_hip_3: 0.01 I) are included: no eigendecomposition
    check_grads(jax.jit(f_pi), (icub.inertial_params,), order=1, modes=("rev",), eps=1e-6, atol=1e-5, rtol=1e-5)


def test_vmap_matches_single_calls_and_jit_does_not_retrace(icub):
    rng = np.random.default_rng(11)
    states = [random_state(icub, rng) for _ in range(3)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
    traces = []
    from wbc_jax import dynamics

    def g(robot, st):
        traces.append(1)
        return jax.vmap(dynamics.mass_matrix, in_axes=(None, 0))(robot, st)

    gj = jax.jit(g)
    Mb = gj(icub, batch)
    for i, s in enumerate(states):
        assert_rel(Mb[i], D.mass_matrix(icub, s), 1e-12)
    batch2 = jax.tree_util.tree_map(lambda x: x + 0.01, batch)
    gj(icub, batch2)
    gj(icub.with_inertial_parameters(icub.inertial_params * 1.1), batch2)
    assert len(traces) == 1
