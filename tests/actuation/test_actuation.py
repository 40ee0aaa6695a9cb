"""Motor model (eq. 3), torque controller (eq. 4), coupled torso (eq. 5-6), actuation layer, parameter files."""

import json
import typing

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from wbc_jax import actuation
from wbc_jax.errors import ShapeError, UnknownNameError

COEFS = actuation.COEFFICIENT_NAMES


def random_coeffs(rng, m, dtype=jnp.float64):
    """Positive, asymmetric coefficients of iCub-like magnitude."""
    kt = rng.uniform(0.01, 0.05, m)
    return actuation.MotorCoefficients.create(kt, kt * rng.uniform(0.3, 2.0, m), kt * rng.uniform(0.3, 2.0, m),
                                      kt * rng.uniform(0.2, 2.0, m), kt * rng.uniform(0.2, 2.0, m), dtype=dtype)


@pytest.fixture(scope="module")
def tr(icub):
    return actuation.robot_transmission(icub)


# --- eq. 5-6 ------------------------------------------------------------------------------------

ICUB_PULLEYS = (0.022, 0.04)  # r, R of models/icub.toml's torso coupling


@pytest.mark.parametrize("r,R", [ICUB_PULLEYS, (0.01, 0.05), (0.03, 0.02)])
def test_torso_inverse_transpose_is_eq6(r, R):
    T = np.asarray(actuation.torso_coupling(r, R))
    eq5 = np.array([[r / R, r / (2 * R), r / (2 * R)], [0, 0.5, 0.5], [0, -0.5, 0.5]])
    eq6 = np.array([[R / r, 0, 0], [-1, 1, 1], [0, -1, 1]])  # T^-T as printed in the paper
    np.testing.assert_allclose(T, eq5, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.inv(T).T, eq6, rtol=1e-13, atol=1e-13)


def test_robot_transmission_places_eq6_by_name(icub, tr):
    """In the robot's joint order the torso block is eq. 6 permuted; motors take the slots of eq. 5's joints."""
    (name, mechanism, joints, motors, params), = icub.couplings
    assert (name, mechanism, joints, motors) == ("torso", "differential3", ("torso_yaw", "torso_roll", "torso_pitch"),
                                                 ("0B4M0", "0B3M0", "0B3M1"))
    assert set(joints) <= set(icub.joint_names)
    for j, mname in zip(joints, motors):
        assert tr.motor_names[icub.joint_index(j)] == mname
    r, R = params["r"], params["R"]
    assert (r, R) == ICUB_PULLEYS
    eq6 = np.array([[R / r, 0, 0], [-1, 1, 1], [0, -1, 1]])
    Tmt = np.asarray(tr.T_inv).T  # tau_q = Tmt @ tau_theta
    for a, j in enumerate(joints):
        for b, mname in enumerate(motors):
            assert Tmt[icub.joint_index(j), tr.motor_index(mname)] == pytest.approx(eq6[a, b], abs=1e-13)
    others = [i for i, j in enumerate(icub.joint_names) if j not in joints]
    np.testing.assert_array_equal(np.asarray(tr.T)[np.ix_(others, others)], np.eye(len(others)))
    assert [tr.motor_names[i] for i in others] == [icub.joint_names[i] for i in others]
    # eq. 6 read as torques: a yaw motor torque tau_0 gives tau_yaw = (R/r) tau_0 and tau_roll = -tau_0
    tau_theta = np.zeros(tr.n)
    tau_theta[tr.motor_index("0B4M0")] = 1.0
    tau_q = np.asarray(tr.joint_torque(tau_theta))
    assert tau_q[icub.joint_index("torso_yaw")] == pytest.approx(R / r)
    assert tau_q[icub.joint_index("torso_roll")] == pytest.approx(-1.0)
    assert tau_q[icub.joint_index("torso_pitch")] == pytest.approx(0.0, abs=1e-15)


def test_power_is_conserved_and_maps_invert(tr):
    rng = np.random.default_rng(0)
    qdot = rng.normal(size=(7, tr.n))
    tau_theta = rng.normal(size=(7, tr.n))
    thetadot = tr.motor_velocity(qdot)
    tau_q = tr.joint_torque(tau_theta)
    np.testing.assert_allclose(np.sum(qdot * np.asarray(tau_q), -1), np.sum(np.asarray(thetadot) * tau_theta, -1),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(tr.joint_velocity(thetadot), qdot, rtol=0, atol=1e-13)
    np.testing.assert_allclose(tr.motor_torque(tau_q), tau_theta, rtol=0, atol=1e-13)
    # and with T^T tau_q for arbitrary joint torques (the other direction of eq. 6)
    tq = rng.normal(size=tr.n)
    np.testing.assert_allclose(qdot @ tq, np.asarray(thetadot) @ np.asarray(tr.motor_torque(tq)), rtol=1e-12)


def test_torso_coupling_gradient_closed_form():
    """d/dr (T^-T)[0, 0] = d/dr (R / r) = -R / r^2; d/dR = 1 / r (autodiff through the inverse)."""
    f = lambda r, R: jnp.linalg.inv(actuation.torso_coupling(r, R)).T[0, 0]  # noqa: E731
    r, R = 0.022, 0.04
    gr, gR = jax.grad(f, argnums=(0, 1))(r, R)
    assert gr == pytest.approx(-R / r ** 2, rel=1e-12)
    assert gR == pytest.approx(1 / r, rel=1e-12)


def test_transmission_errors(icub, tr):
    with pytest.raises(actuation.CouplingError, match="torso_yaw"):
        actuation.robot_transmission([j for j in icub.joint_names if j != "torso_yaw"], couplings=icub.couplings)
    with pytest.raises(actuation.CouplingError, match=r"log or select all of"):
        tr.restrict(["torso_pitch", "torso_roll", "r_knee"])
    with pytest.raises(UnknownNameError, match="no_such_joint"):
        tr.restrict(["no_such_joint"])
    with pytest.raises(ShapeError, match=r"\(\.\.\., 32\)"):
        tr.motor_velocity(np.zeros(5))
    with pytest.raises(UnknownNameError, match="motor"):
        tr.motor_index("torso_yaw")
    sub = tr.restrict(["r_knee", "torso_yaw", "torso_roll", "torso_pitch"])
    assert sub.motor_names == ("r_knee", "0B4M0", "0B3M0", "0B3M1")
    np.testing.assert_allclose(np.asarray(sub.T)[1:, 1:], np.asarray(actuation.torso_coupling(*ICUB_PULLEYS)), atol=1e-15)


# --- eq. 3 --------------------------------------------------------------------------------------

def test_eq3_by_hand():
    c = actuation.MotorCoefficients.create(2.0, 0.3, 0.5, 0.7, 1.1)
    tau = 1.5
    assert float(actuation.motor_voltage(c, tau, 2.0)) == pytest.approx(2 * 1.5 + 0.3 * 2 + 0.7)
    assert float(actuation.motor_voltage(c, tau, -2.0)) == pytest.approx(2 * 1.5 + 0.5 * -2 - 1.1)
    assert float(actuation.motor_voltage(c, tau, 0.0)) == pytest.approx(2 * 1.5)
    # eq. 4's smoothing: tanh(k_s thd) in place of sign
    assert float(actuation.motor_voltage(c, tau, -0.01, k_s=50.0)) == pytest.approx(3.0 - 0.005 - 1.1 * np.tanh(0.5))


@pytest.mark.parametrize("k_s", [None, 30.0])
def test_inverse_motor_model_inverts_forward(k_s):
    rng = np.random.default_rng(1)
    c = random_coeffs(rng, 6)
    tau = rng.normal(size=(50, 6)) * 10
    thd = rng.normal(size=(50, 6))
    thd[:5] = 0.0  # the sign at zero
    V = actuation.motor_voltage(c, tau, thd, k_s)
    np.testing.assert_allclose(actuation.motor_torque(c, V, thd, k_s), tau, rtol=1e-12, atol=1e-12)
    V2 = rng.uniform(-1, 1, size=(50, 6))
    np.testing.assert_allclose(actuation.motor_voltage(c, actuation.motor_torque(c, V2, thd, k_s), thd, k_s), V2, atol=1e-13)


def test_regressor_is_linear_form():
    rng = np.random.default_rng(2)
    c = random_coeffs(rng, 4)
    tau, thd = rng.normal(size=(30, 4)), rng.normal(size=(30, 4))
    Phi = actuation.motor_regressor(tau, thd)
    np.testing.assert_allclose(jnp.einsum("tmi,mi->tm", Phi, c.to_array()), actuation.motor_voltage(c, tau, thd),
                               rtol=1e-13, atol=1e-14)


def _fd_grad(f, x, h=1e-6):
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = h
        g[idx] = (f(x + e) - f(x - e)) / (2 * h)
    return g


@pytest.mark.parametrize("k_s", [None, 40.0])
def test_gradients_wrt_coefficients_match_finite_differences(k_s):
    rng = np.random.default_rng(3)
    c = random_coeffs(rng, 3)
    x0 = np.asarray(c.to_array())
    tau, thd, V = rng.normal(size=(20, 3)) * 5, rng.normal(size=(20, 3)) * 0.3, rng.uniform(-0.5, 0.5, (20, 3))
    w = rng.normal(size=(20, 3))

    def fwd(x):
        return jnp.sum(w * actuation.motor_voltage(actuation.MotorCoefficients.from_array(x), tau, thd, k_s))

    def inv(x):
        return jnp.sum(w * actuation.motor_torque(actuation.MotorCoefficients.from_array(x), V, thd, k_s))

    for f in (fwd, inv):
        g = np.asarray(jax.grad(f)(jnp.asarray(x0)))
        g_fd = _fd_grad(lambda x: float(f(jnp.asarray(x))), x0)
        np.testing.assert_allclose(g, g_fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(g_fd)))
    # eq. 3 is linear: its gradient is the regressor
    g = jax.grad(lambda cc: jnp.sum(actuation.motor_voltage(cc, tau[0], thd[0], k_s)))(c)
    np.testing.assert_allclose(g.to_array(), actuation.motor_regressor(tau[0], thd[0], k_s), rtol=1e-14, atol=1e-15)


def test_nominal_coefficients(tr):
    c = actuation.nominal_coefficients(tr)
    x = np.asarray(c.to_array())
    assert x.shape == (tr.n, 5) and np.all(x > 0)
    stall = 1 / x[:, 0]
    knee, wrist = tr.motor_index("r_knee"), tr.motor_index("r_wrist_pitch")
    assert stall[knee] > stall[wrist]
    with pytest.raises(UnknownNameError, match="gripper"):
        actuation.nominal_coefficients(["gripper"], table=tr.nominal_table)
    true = actuation.perturbed_coefficients(c, jax.random.PRNGKey(0), 0.3)
    ratio = np.asarray(true.to_array()) / x
    assert np.all((ratio >= 0.7) & (ratio <= 1.3)) and np.any(np.abs(ratio - 1) > 0.1)
    assert np.any(np.asarray(true.kcp) != np.asarray(true.kcn))


# --- eq. 4 --------------------------------------------------------------------------------------

def _gains(m, **kw):
    return actuation.TorqueControlGains.create(m, **kw)


def test_feedforward_inverts_plant_through_coupling(tr):
    """Zero error, zero integral, the plant = the controller's model: the joints get tau_d exactly."""
    rng = np.random.default_rng(4)
    c = random_coeffs(rng, tr.n)
    gains = _gains(tr.n, v_max=1e6)
    tau_d, qdot = rng.normal(size=tr.n) * 5, rng.normal(size=tr.n) * 0.2
    V, st = actuation.actuation_command(tr, c, gains, actuation.init_torque_control_state(tr.n), tau_d, tau_d, qdot, 0.01)
    thd = tr.motor_velocity(qdot)
    np.testing.assert_allclose(V, actuation.motor_voltage(c, tr.motor_torque(tau_d), thd, gains.k_s), rtol=1e-13)
    np.testing.assert_array_equal(st.integral, 0.0)
    tau = actuation.plant_joint_torque(tr, c, V, qdot, k_s=gains.k_s)
    np.testing.assert_allclose(tau, tau_d, rtol=1e-12, atol=1e-12)


def test_pi_closed_form():
    m, dt, kp, ki = 3, 0.01, 0.4, 7.0
    rng = np.random.default_rng(5)
    c = random_coeffs(rng, m)
    g = _gains(m, kp=kp, ki=ki, integral_limit=1e9, v_max=1e9)
    tau_d, thd, err = rng.normal(size=m), rng.normal(size=m), np.array([0.3, -0.2, 0.05])
    st = actuation.init_torque_control_state(m)
    for k in range(1, 6):
        V, st = actuation.torque_control_step(c, g, st, tau_d, tau_d + err, thd, dt)
        np.testing.assert_allclose(st.integral, k * err * dt, rtol=1e-13)
        ff = np.asarray(actuation.friction_voltage(c, thd, g.k_s))
        np.testing.assert_allclose(V, np.asarray(c.kt) * (tau_d - kp * err - ki * k * err * dt) + ff, rtol=1e-12)


def test_anti_windup():
    m, dt = 1, 0.01
    c = actuation.MotorCoefficients.create([0.02], [0.0], [0.0], [0.0], [0.0])
    g = _gains(m, kp=0.0, ki=10.0, integral_limit=1e9, v_max=0.5)
    st = actuation.init_torque_control_state(m)
    # desired 20 N m (V = 0.4, unsaturated); estimate 40 N m below: the integral drives V down to -0.5
    tau_d, tau_hat = np.array([20.0]), np.array([-20.0])
    hist = []
    for _ in range(40):
        V, st = actuation.torque_control_step(c, g, st, tau_d, tau_hat, np.zeros(1), dt)
        hist.append((float(V[0]), float(st.integral[0])))
    Vs, Is = np.array(hist).T
    sat = np.flatnonzero(Vs >= 0.5 - 1e-15)
    assert sat.size > 0 and Vs.max() == pytest.approx(0.5)
    # the command reaches the limit when kt (tau_d - ki I) = 0.5, i.e. I = (20 - 25) / 10 = -0.5 N m s; the
    # integral overshoots that by at most one increment (40 N m x dt) and then stays put while saturated
    assert -0.5 - 40 * dt <= Is.min() < -0.5
    np.testing.assert_array_equal(Is[sat[0]:], Is[sat[0]])
    # the error reverses: the integral moves at once (no wound-up store to unwind)
    V, st2 = actuation.torque_control_step(c, g, st, tau_d, np.array([60.0]), np.zeros(1), dt)
    assert float(st2.integral[0]) == pytest.approx(Is[-1] + 40.0 * dt)
    # the clamp |ki I| <= integral_limit
    g2 = _gains(m, kp=0.0, ki=10.0, integral_limit=2.0, v_max=1e9)
    st = actuation.init_torque_control_state(m)
    for _ in range(100):
        _, st = actuation.torque_control_step(c, g2, st, tau_d, tau_hat, np.zeros(1), dt)
    assert float(st.integral[0]) == pytest.approx(-0.2)


def _static_loop(c_model, c_true, gains, tau_d, thd, n_steps, dt=0.01):
    """Torque loop with a one-period delay: tau_hat(k) = the plant torque of V(k-1), in a lax.scan."""

    def step(carry, _):
        st, tau_hat = carry
        V, st = actuation.torque_control_step(c_model, gains, st, tau_d, tau_hat, thd, dt)
        tau = actuation.motor_torque(c_true, V, thd)  # plant: eq. 3 with the exact sign
        return (st, tau), tau

    init = (actuation.init_torque_control_state(tau_d.shape[0], tau_d.dtype), jnp.zeros_like(tau_d))
    _, taus = jax.jit(lambda: jax.lax.scan(step, init, None, length=n_steps))()
    return taus


def test_pi_removes_model_error_in_closed_loop():
    rng = np.random.default_rng(6)
    m = 4
    true = random_coeffs(rng, m)
    model = true.scaled(jnp.asarray([1.3, 0.7, 1.3, 0.7]))
    tau_d = jnp.asarray(rng.normal(size=m) * 5)
    thd = jnp.asarray([0.4, -0.3, 0.2, -0.5])
    # feed-forward only: tau = (kt_m / kt_t) tau_d + (f_m - f_t) / kt_t, the closed form of the model error
    taus = _static_loop(model, true, _gains(m, kp=0.0, ki=0.0, k_s=1e4, v_max=1e6), tau_d, thd, 5)
    fm = actuation.friction_voltage(model, thd, 1e4)
    ft = actuation.friction_voltage(true, thd)
    expected = model.kt / true.kt * tau_d + (fm - ft) / true.kt
    np.testing.assert_allclose(taus[-1], expected, rtol=1e-9)
    assert np.max(np.abs(np.asarray(expected - tau_d))) > 0.5
    # with the PI of eq. 4 the error vanishes
    taus = _static_loop(model, true, _gains(m, v_max=1e6), tau_d, thd, 600)
    np.testing.assert_allclose(taus[-1], tau_d, rtol=0, atol=1e-9)


class _Layer(typing.NamedTuple):
    """The transmission, the torque-control gains and the control period, with the actuation
    functions' arguments filled in (a pytree: it passes through jit)."""

    transmission: object
    gains: object
    dt: object

    @staticmethod
    def create(tr, dt=0.01, gains=None, dtype=jnp.float64):
        gains = gains if gains is not None else actuation.TorqueControlGains.create(tr.n, dtype=dtype)
        return _Layer(tr.astype(dtype), gains.astype(dtype), jnp.asarray(dt, dtype))

    def init_state(self):
        return actuation.init_torque_control_state(self.transmission.n, self.transmission.T.dtype)

    def command(self, coeffs, state, tau_d, tau_hat, qdot):
        return actuation.actuation_command(self.transmission, coeffs, self.gains, state, tau_d, tau_hat, qdot, self.dt)

    def plant(self, true_coeffs, voltage, qdot, k_s=None):
        return actuation.plant_joint_torque(self.transmission, true_coeffs, voltage, qdot, k_s, self.gains.v_max)


def test_layer_closed_loop_through_the_coupling(tr):
    """Joint-level loop, torque estimate one period old, plant with the true (asymmetric) coefficients and
    the exact sign, controller with coefficients 30 % off: the PI on the motor side brings every joint
    torque, the coupled torso included, to tau_d; without PI the offset is the closed form of the model
    error mapped through T^-T."""
    rng = np.random.default_rng(12)
    true = actuation.perturbed_coefficients(actuation.nominal_coefficients(tr), jax.random.PRNGKey(2))
    model = true.scaled(1.3)
    tau_d = jnp.asarray(rng.uniform(-0.2, 0.2, tr.n) / np.asarray(true.kt))  # within 20 % of the stall torques
    qdot = jnp.asarray(rng.choice([-1.0, 1.0], tr.n) * rng.uniform(0.1, 0.5, tr.n))

    def run(layer, n_steps):
        def step(carry, _):
            st, tau_hat = carry
            V, st = layer.command(model, st, tau_d, tau_hat, qdot)
            tau = layer.plant(true, V, qdot)
            return (st, tau), tau

        (_, _), taus = jax.lax.scan(step, (layer.init_state(), jnp.zeros(tr.n)), None, length=n_steps)
        return taus

    ff = _Layer.create(tr, gains=actuation.TorqueControlGains.create(tr.n, kp=0.0, ki=0.0, k_s=1e4))
    taus = jax.jit(run, static_argnums=1)(ff, 3)
    thd = tr.motor_velocity(qdot)
    tau_m = (model.kt * tr.motor_torque(tau_d) + actuation.friction_voltage(model, thd, 1e4) - actuation.friction_voltage(true, thd))
    expected = tr.joint_torque(tau_m / true.kt)
    np.testing.assert_allclose(taus[-1], expected, rtol=1e-9, atol=1e-9)
    assert np.max(np.abs(np.asarray(expected - tau_d))) > 1.0
    pi = _Layer.create(tr)
    taus = jax.jit(run, static_argnums=1)(pi, 600)
    np.testing.assert_allclose(taus[-1], tau_d, rtol=0, atol=1e-9)


def test_controller_float32_vmap_and_no_retrace():
    rng = np.random.default_rng(7)
    m, B = 5, 8
    c = random_coeffs(rng, m)
    g = _gains(m)
    tau_d, tau_hat = rng.normal(size=(B, m)) * 3, rng.normal(size=(B, m)) * 3
    thd, integ = rng.normal(size=(B, m)) * 0.1, rng.normal(size=(B, m)) * 0.01
    traces = []

    def f(c, g, integ, tau_d, tau_hat, thd):
        traces.append(1)
        return jax.vmap(lambda i, a, b, v: actuation.torque_control_step(c, g, actuation.TorqueControlState(i), a, b, v, 0.01))(
            integ, tau_d, tau_hat, thd)

    fj = jax.jit(f)
    V64, st64 = fj(c, g, integ, tau_d, tau_hat, thd)
    fj(c, g, integ + 1e-3, tau_d * 0.5, tau_hat, thd)
    assert len(traces) == 1
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    V32, st32 = fj(c.astype(jnp.float32), g.astype(jnp.float32), *map(f32, (integ, tau_d, tau_hat, thd)))
    assert V32.dtype == jnp.float32 and st32.integral.dtype == jnp.float32
    np.testing.assert_allclose(V32, V64, rtol=2e-5, atol=2e-6)
    for b in range(B):
        Vb, _ = actuation.torque_control_step(c, g, actuation.TorqueControlState(integ[b]), tau_d[b], tau_hat[b], thd[b], 0.01)
        np.testing.assert_allclose(V64[b], Vb, rtol=1e-14)


def test_controller_gradient_matches_finite_differences():
    rng = np.random.default_rng(8)
    m = 3
    c = random_coeffs(rng, m)
    g = _gains(m, v_max=1e6)
    tau_d, tau_hat, thd = rng.normal(size=m), rng.normal(size=m), rng.normal(size=m) * 0.05
    st = actuation.TorqueControlState(jnp.asarray(rng.normal(size=m) * 0.01))

    def f(x):
        V, _ = actuation.torque_control_step(actuation.MotorCoefficients.from_array(x), g, st, tau_d, tau_hat, thd, 0.01)
        return jnp.sum(V * jnp.arange(1.0, m + 1))

    x0 = np.asarray(c.to_array())
    np.testing.assert_allclose(jax.grad(f)(jnp.asarray(x0)), _fd_grad(lambda x: float(f(jnp.asarray(x))), x0),
                               rtol=1e-6, atol=1e-9)


# --- the layer ------------------------------------------------------------------------------------

def test_layer_plant_side(icub, tr):
    rng = np.random.default_rng(9)
    true = actuation.perturbed_coefficients(actuation.nominal_coefficients(tr), jax.random.PRNGKey(1))
    layer = _Layer.create(tr, dt=0.01)
    V = rng.uniform(-0.3, 0.3, tr.n)
    qvel = np.concatenate([rng.normal(size=6), rng.normal(size=tr.n) * 0.3])
    m = icub.mjx_model
    act = actuation.mjx_plant_actuation(tr, true, k_s=None, v_max=1.0)
    ctrl = jax.jit(act)(m, V, qvel)
    thd = np.asarray(tr.motor_velocity(qvel[6:]))
    tau_m = (V - np.asarray(actuation.friction_voltage(true, thd))) / np.asarray(true.kt)
    expected = np.asarray(tr.T_inv).T @ tau_m + np.asarray(m.dof_damping)[6:] * qvel[6:]
    np.testing.assert_allclose(ctrl, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(layer.plant(true, V, qvel[6:]), expected - np.asarray(m.dof_damping)[6:] * qvel[6:],
                               rtol=1e-12, atol=1e-12)
    # saturation of the amplifier
    big = layer.plant(true, 10 * np.ones(tr.n), np.zeros(tr.n))
    np.testing.assert_allclose(big, layer.plant(true, np.ones(tr.n), np.zeros(tr.n)), rtol=1e-14)
    # float32 end to end
    l32 = _Layer.create(tr, dt=0.01, dtype=jnp.float32)
    t32 = l32.plant(true.astype(jnp.float32), V.astype(np.float32), qvel[6:].astype(np.float32))
    assert t32.dtype == jnp.float32
    np.testing.assert_allclose(t32, layer.plant(true, V, qvel[6:]), rtol=1e-4, atol=1e-4)
    V32, _ = l32.command(true.astype(jnp.float32), l32.init_state(), np.ones(tr.n, np.float32),
                         np.zeros(tr.n, np.float32), np.zeros(tr.n, np.float32))
    assert V32.dtype == jnp.float32


def test_actuation_inputs_travel_through_jit_and_vmap(icub):
    """``ActuationInputs`` (what an actuation layer senses) is a frozen pytree; the sample fields
    are ``None`` (no leaves) unless the rollout fills them for a layer that uses them."""
    import dataclasses

    from wbc_jax import RobotState

    s = RobotState.zero(icub)
    obs = actuation.ActuationInputs(state=s, ft=jnp.ones((len(icub.ft_sensor_names), 6)), arm_active=jnp.zeros(2, bool))
    assert obs.sample_state is None and obs.sample_nudot is None
    assert len(jax.tree_util.tree_leaves(obs)) == 7  # the state's five arrays, ft, arm_active
    with pytest.raises(dataclasses.FrozenInstanceError):
        obs.ft = None
    full = obs.replace(sample_state=s, sample_nudot=jnp.arange(icub.nv, dtype=jnp.float64))
    assert len(jax.tree_util.tree_leaves(full)) == 7 + 5 + 1
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, 2 * x]), full)
    out = jax.jit(jax.vmap(lambda o: o.sample_nudot + jnp.sum(o.ft) + o.sample_state.joint_positions.sum()))(batch)
    np.testing.assert_array_equal(out, np.stack([np.arange(icub.nv) + obs.ft.size, 2 * np.arange(icub.nv) + 2 * obs.ft.size]))
    # the ideal layer passes the desired torque through, whatever it senses
    tau = jnp.linspace(-1.0, 1.0, icub.n_joints)
    layer = actuation.IdealActuation()
    V, carry, log = jax.jit(lambda o: layer.command(icub, layer.init(icub, s), tau, o, 0, None))(obs)
    np.testing.assert_array_equal(V, tau)
    assert carry == () and log == {}


def test_stable_plant_k_s_meets_its_bound(icub, tr):
    c = actuation.nominal_coefficients(tr)
    dt, alpha = 0.001, 0.5
    ks = actuation.stable_plant_k_s(icub.mj_model, tr, c, dt, alpha=alpha, k_s_max=1e9, k_s_min=0.0)
    m = icub.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    n = tr.n
    # effective motor inertia from MuJoCo's own M^-1 (mj_solveM on the motor directions)
    Tinv = np.asarray(tr.T_inv)
    inv_inertia = []
    for i in range(n):
        e = np.zeros(m.nv)
        e[m.nv - n:] = Tinv[i]  # generalized force of a unit motor torque... as a row of T^-1
        x = np.zeros(m.nv)
        mujoco.mj_solveM(m, d, x.reshape(1, -1), e.reshape(1, -1))
        inv_inertia.append(e @ x)
    inertia = 1 / np.array(inv_inertia)
    x = np.asarray(c.to_array())
    slope = (np.maximum(x[:, 1], x[:, 2]) + np.maximum(x[:, 3], x[:, 4]) * ks) / x[:, 0]
    np.testing.assert_allclose(dt * slope / inertia, alpha, rtol=1e-8)


# --- parameter files --------------------------------------------------------------------------------

def test_parameter_file_round_trip_and_errors(tmp_path, tr):
    rng = np.random.default_rng(10)
    c = random_coeffs(rng, tr.n)
    x = np.asarray(c.to_array()).copy()
    knee = tr.motor_index("l_knee")
    x[knee, 2] = x[knee, 4] = np.nan
    why = {"l_knee": {"kvn": "never moves negative", "kcn": "never moves negative"}}
    p = actuation.save_motor_parameters(tmp_path / "p.json", "iCubGazeboV2_5", tr, x, unidentified=why, transmission=tr)
    doc = json.loads(p.read_text())
    assert doc["robot"] == "iCubGazeboV2_5" and doc["format_version"] == actuation.FORMAT_VERSION
    assert doc["motors"]["l_knee"]["kvn"] is None and doc["motors"]["l_knee"]["unidentified"]["kcn"]
    assert doc["transmission"]["torso"]["motors"] == ["0B4M0", "0B3M0", "0B3M1"]
    # unidentified, no fallback: the stored reason, not an invented value
    with pytest.raises(actuation.UnidentifiedCoefficientError, match="l_knee.*kvn.*never moves negative"):
        actuation.load_motor_parameters(p, "iCubGazeboV2_5", tr)
    fb = actuation.nominal_coefficients(tr)
    got, report = actuation.load_motor_parameters(p, "iCubGazeboV2_5", tr, fallback=fb, return_report=True)
    assert report == {"l_knee": ["kvn", "kcn"]}
    expected = np.where(np.isnan(x), np.asarray(fb.to_array()), x)
    np.testing.assert_array_equal(np.asarray(got.to_array()), expected)
    # another robot
    with pytest.raises(actuation.RobotMismatchError, match="'iCubGazeboV2_5', not 'iCubGenova04'"):
        actuation.load_motor_parameters(p, "iCubGenova04", tr, fallback=fb)
    # missing motors are listed
    sub = ["r_knee", "l_knee"]
    p2 = actuation.save_motor_parameters(tmp_path / "sub.json", "iCubGazeboV2_5", sub, x[[tr.motor_index(s) for s in sub]],
                                 unidentified={"l_knee": why["l_knee"]})
    with pytest.raises(actuation.MissingMotorsError, match="0B4M0") as e:
        actuation.load_motor_parameters(p2, "iCubGazeboV2_5", tr)
    assert len(e.value.missing) == tr.n - 2 and "r_knee" not in e.value.missing
    # another voltage unit, format, version, JSON
    with pytest.raises(actuation.ParameterFileError, match="voltage unit 'pwm_duty'.*'volt'"):
        actuation.load_motor_parameters(p, "iCubGazeboV2_5", tr, fallback=fb, voltage_unit="volt")
    bad = dict(doc, format_version=actuation.FORMAT_VERSION + 1)
    (tmp_path / "v.json").write_text(json.dumps(bad))
    with pytest.raises(actuation.ParameterFileError, match="newer"):
        actuation.read_motor_parameters(tmp_path / "v.json")
    (tmp_path / "j.json").write_text("{not json")
    with pytest.raises(actuation.ParameterFileError, match="not valid JSON"):
        actuation.read_motor_parameters(tmp_path / "j.json")
    with pytest.raises(actuation.ParameterFileError, match="not found"):
        actuation.read_motor_parameters(tmp_path / "none.json")
    neg = json.loads(p.read_text())
    neg["motors"]["r_knee"]["kt"] = -1.0
    (tmp_path / "n.json").write_text(json.dumps(neg))
    with pytest.raises(actuation.ParameterFileError, match="r_knee.*kt"):
        actuation.read_motor_parameters(tmp_path / "n.json")


def test_failed_save_keeps_existing_file(tmp_path, tr):
    rng = np.random.default_rng(11)
    c = random_coeffs(rng, tr.n)
    p = actuation.save_motor_parameters(tmp_path / "p.json", "iCubGazeboV2_5", tr, c)
    before = p.read_text()
    x = np.asarray(c.to_array()).copy()
    x[0, 1] = np.nan  # NaN without a reason
    with pytest.raises(actuation.ParameterFileError, match=f"{tr.motor_names[0]}.*kvp"):
        actuation.save_motor_parameters(p, "iCubGazeboV2_5", tr, x)
    assert p.read_text() == before
    assert [f.name for f in tmp_path.iterdir()] == ["p.json"]
    np.testing.assert_array_equal(actuation.load_motor_parameters(p, "iCubGazeboV2_5", tr).to_array(), c.to_array())
