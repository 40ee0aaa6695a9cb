"""Inertial identification: base parameters, recovery from MJX data, invariance of the estimators,
physically consistent fit, the dataset and parameter files, the command line, bad input."""

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from jax.test_util import check_grads

import wbc_jax
from identification import base_parameters
from identification import excitation
from identification import inertial as I
from wbc_jax.robot import parameter_file
from tests.conftest import random_state
from wbc_jax import dynamics
from wbc_jax import estimation

pytestmark = pytest.mark.slow  # closed loops / examples: in the full suite, not in -m 'not slow'

I.limit_blas_threads(1)  # OpenBLAS's spinning threads slow the QR updates badly on shared cores

ROBOT = "iCubGazeboV2_5"
DURATION, RECORD_EVERY, N_TRAJ = 2.5, 10, 8  # 8 trajectories of 250 samples: 4 to fit, 4 held out


# --- shared data (one MJX compilation for the module) ---------------------------------------------------

@pytest.fixture(scope="module")
def cad(icub):
    return np.asarray(icub.inertial_params)


@pytest.fixture(scope="module")
def sim(icub, cad):
    """The pole plant with parameters perturbed from CAD (masses +-20 %, CoMs 1-2 cm, inertias
    +-30 %) and 8 Fourier excitations simulated in one batched MJX call (noise-free)."""
    true = excitation.perturb_parameters(cad, seed=1)
    plant = excitation.pole_plant(ROBOT, true)
    ex = [excitation.random_fourier_excitation(icub, seed=s) for s in range(N_TRAJ)]
    ex = excitation.within_torque_limits(plant, ex, DURATION)
    ds = excitation.simulate_excitation(plant, ex, DURATION, RECORD_EVERY)
    half = ds.n_samples // 2
    return dict(true=true, plant=plant, excitations=ex, train=ds.select(slice(0, half)),
                held=ds.select(slice(half, None)))


@pytest.fixture(scope="module")
def prepared(icub, sim):
    """Noise-free training data with every block, and its regressor statistics."""
    data = I.prepare_dataset(icub, sim["train"])
    return data, I.regressor_statistics(icub, data)


def rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


# --- base parameters ----------------------------------------------------------------------------------------

EXPECTED = {"floating": {"inverse_dynamics": 234, "ft": 172, "base_wrench": 234, "estimator": 294},
            "fixed": {"inverse_dynamics": 221, "ft": 172, "base_wrench": 221, "estimator": 281}}


@pytest.mark.parametrize("condition", ["floating", "fixed"])
def test_icub_base_parameter_counts_and_structure(icub, condition):
    counts = {}
    for name in base_parameters.MEASUREMENT_SETS:
        b = base_parameters.base_parameters(icub, name, condition)
        counts[name] = b.n_base
        np.testing.assert_allclose(b.K[:, b.independent], np.eye(b.n_base), atol=1e-12)
        last, first_dropped = b.gap
        assert last > 1e-7 and first_dropped < 1e-12  # a clean rank decision
        # on fresh random states of the condition: Y = Y[:, idx] K and Y N = 0
        s, a = base_parameters.random_states(icub, 12, seed=99, condition=condition)
        Y = base_parameters.stacked_regressor(icub, s, a, base_parameters.available_blocks(icub))
        sel = np.concatenate([np.arange(sl.start, sl.stop) for blk, sl in
                              base_parameters.block_rows(icub, base_parameters.available_blocks(icub)).items() if blk in b.blocks])
        Y = Y[:, sel].reshape(-1, b.n_parameters)
        scale = np.abs(Y * b.scales).max()
        assert np.abs((Y - Y[:, b.independent] @ b.K) * b.scales).max() < 1e-9 * scale
        assert np.abs(Y @ b.null_space()).max() < 1e-9 * np.abs(Y).max()
    assert counts == EXPECTED[condition]
    # the F/T rows (from the base-wrench rows) against the derivative of the public F/T model
    states = base_parameters.random_states(icub, 2, seed=7, condition=condition)
    Yft = _jit_vmap(base_parameters.ft_regressor)(icub, *states)
    Yad = _jit_vmap(base_parameters.ft_regressor_autodiff)(icub, *states)
    assert np.abs(np.asarray(Yft) - np.asarray(Yad)).max() < 1e-11 * np.abs(np.asarray(Yad)).max()
    # Ayusawa et al.: the base-link (base-wrench) equations identify what the whole body does
    assert counts["base_wrench"] == counts["inverse_dynamics"]
    assert counts["estimator"] > max(counts["inverse_dynamics"], counts["ft"])


@functools.lru_cache(maxsize=None)
def _jit_vmap(fn):
    return jax.jit(jax.vmap(fn, in_axes=(None, 0, 0)))


def _write(tmp_path, name, body):
    p = tmp_path / f"{name}.xml"
    p.write_text(f"<mujoco model='{name}'><option gravity='0 0 -9.81'/><worldbody>{body}</worldbody></mujoco>")
    return wbc_jax.load_robot(p)


def test_base_parameters_of_small_models_match_theory(tmp_path):
    inertial = "<inertial pos='0.1 0.02 -0.03' mass='1.3' diaginertia='0.02 0.03 0.04'/>"
    # a pendulum about y through the body origin: only I_yy and the first moments in the x-z plane
    pend = _write(tmp_path, "pendulum", f"<body name='a'><joint name='j' type='hinge' axis='0 1 0'/>{inertial}</body>")
    b = base_parameters.base_parameters(pend, "joint_torques", "fixed", n_states=40)
    assert sorted(b.names()) == ["a.Iyy", "a.mcx", "a.mcz"]
    # two links, parallel y axes, the second hinge 0.3 m along x: six combinations (Khalil & Dombre),
    # among which I_yy1 + m_2 l^2 and m c_x1 + m_2 l
    two = _write(tmp_path, "double", f"<body name='a'><joint name='j1' type='hinge' axis='0 1 0'/>{inertial}"
                                     f"<body name='b' pos='0.3 0 0'><joint name='j2' type='hinge' axis='0 1 0'/>"
                                     f"{inertial}</body></body>")
    b2 = base_parameters.base_parameters(two, "joint_torques", "fixed", n_states=60)
    assert b2.n_base == 6
    names = base_parameters.parameter_names(two)

    def identifiable(combination):  # is the combination in the row space of K?
        v = np.zeros(len(names))
        for n, c in combination.items():
            v[names.index(n)] = c
        x, *_ = np.linalg.lstsq(b2.K.T, v, rcond=None)
        return np.linalg.norm(b2.K.T @ x - v) < 1e-9 * np.linalg.norm(v)

    for comb in ({"a.Iyy": 1, "b.m": 0.3 ** 2}, {"a.mcx": 1, "b.m": 0.3}, {"a.mcz": 1}, {"b.Iyy": 1}, {"b.mcx": 1},
                 {"b.mcz": 1}):
        assert identifiable(comb), comb
    for comb in ({"a.Iyy": 1}, {"b.m": 1}, {"a.mcx": 1}, {"b.Ixx": 1}, {"a.mcy": 1}):
        assert not identifiable(comb), comb
    # a free rigid body: its wrench (base_wrench) determines all ten parameters
    free = _write(tmp_path, "free", f"<body name='a'><freejoint/>{inertial}</body>")
    assert base_parameters.base_parameters(free, "base_wrench", "floating", n_states=40).n_base == 10


# --- simulated data ------------------------------------------------------------------------------------------

def test_pole_plant_from_a_generated_mjcf_equals_the_urdf_one(tmp_path, cad):
    """The pole plant built from a floating-base MJCF file (how it runs without icub-models)
    has the same dynamics and F/T readings as the one generated from the URDF."""
    from wbc_jax.robot.generate import generate

    path = tmp_path / "icub.xml"
    path.write_text(generate(ROBOT, scene="flat"))
    true = excitation.perturb_parameters(cad, seed=3)
    plants = [excitation.pole_plant(ROBOT, true), excitation.pole_plant(str(path), true)]
    out = []
    for p in plants:
        m = p.mj_model
        d = mujoco.MjData(m)
        d.qpos[:] = np.linspace(-0.3, 0.3, m.nq)
        d.qvel[:] = np.linspace(-1.0, 1.0, m.nv)
        mujoco.mj_forward(m, d)
        out.append((m.nq, m.body_pos[1].copy(), d.qfrc_bias.copy(), d.sensordata.copy()))
    assert out[0][0] == out[1][0] == 32
    for a, b in zip(out[0][1:], out[1][1:]):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    with pytest.raises(excitation.IdentificationError, match="free joint"):
        fixed = tmp_path / "fixed.xml"
        fixed.write_text(generate(ROBOT, floating_base=False, scene="none"))
        excitation.pole_plant(str(fixed))


def test_excitation_stays_within_limits_and_derivatives_match(icub):
    lo, hi = base_parameters.joint_limits(icub)
    t = np.linspace(0.0, 5.0, 5001)
    for seed in range(5):
        ex = excitation.random_fourier_excitation(icub, seed=seed, margin=0.05, max_velocity=2.0, max_acceleration=20.0)
        q, qd, qdd = ex.evaluate(t)
        assert np.all(q >= lo + 0.05 - 1e-12) and np.all(q <= hi - 0.05 + 1e-12)
        assert np.abs(qd).max() <= 2.0 + 1e-9 and np.abs(qdd).max() <= 20.0 + 1e-9
        assert np.abs(qd).max(0).min() > 0.05  # every joint moves
        np.testing.assert_allclose(np.gradient(q, t, axis=0)[1:-1], qd[1:-1], atol=2e-4)
        np.testing.assert_allclose(np.gradient(qd, t, axis=0)[1:-1], qdd[1:-1], atol=2e-3)


def test_excitations_are_kept_within_the_torque_limits(icub, sim):
    """The iCub's torso pitch (24 N m, its description) cannot lean the upper body as far as the
    random excitations ask on the pole (26 N m at the CAD model): the simulation refuses them,
    naming the joint, and within_torque_limits shrinks that joint's harmonics only (offsets and
    every other joint unchanged), after which the CAD feed-forward stays within every limit."""
    from wbc_jax.control.qp_tsid import torque_limits

    raw = [excitation.random_fourier_excitation(icub, seed=s) for s in range(N_TRAJ)]
    with pytest.raises(excitation.IdentificationError, match="torso_pitch: .* > limit 24 N m"):
        excitation.simulate_excitation(sim["plant"], raw, DURATION, RECORD_EVERY)
    shrunk = sim["excitations"]
    changed = set()
    for r, e in zip(raw, shrunk):
        np.testing.assert_array_equal(r.q0, e.q0)
        rows = np.flatnonzero(np.any(r.a != e.a, 1) | np.any(r.b != e.b, 1))
        changed.update(icub.joint_names[i] for i in rows)
        assert np.all(np.abs(e.a[rows]) <= np.abs(r.a[rows]))
    assert changed == {"torso_pitch"}, changed
    t = np.arange(int(DURATION / 1e-3)) * 1e-3
    fixed = sim["plant"].fixed_robot
    order = [icub.joint_names.index(j) for j in fixed.joint_names]
    lim = torque_limits(fixed)
    for e in shrunk[:2]:
        q, qd, qdd = (jnp.asarray(x[:, order]) for x in e.evaluate(t))
        tau = np.asarray(excitation._feedforward_fn(sim["plant"])(q[None], qd[None], qdd[None]))[0]
        assert np.all(np.abs(tau).max(0) <= lim)


def test_simulated_dataset_agrees_with_mujoco_c(icub, sim):
    """The MJX samples (state, acceleration, F/T) are consistent: MuJoCo C's mj_inverse at the
    recorded state and acceleration gives the recorded F/T readings and joint torques."""
    plant, ds = sim["plant"], sim["train"]
    m, fr = plant.mj_model, plant.fixed_robot
    d = mujoco.MjData(m)
    perm = [icub.joint_names.index(j) for j in fr.joint_names]
    order = [fr.ft_sensor_names.index(s) for s in icub.ft_sensor_names]
    for k in (3, 400, 999):
        d.qpos[:], d.qvel[:] = ds.joint_positions[k][perm], ds.joint_velocities[k][perm]
        d.qacc[:] = ds.joint_accelerations[k][perm]
        mujoco.mj_inverse(m, d)
        ft = estimation.ft_from_mujoco(fr, d)[order]
        assert np.abs(ft - ds.ft_measurements[k]).max() < 1e-9 * np.abs(ft).max()
        tau = d.qfrc_inverse + d.qfrc_passive  # rigid-body torques, without the joint damping
        assert np.abs(tau - ds.generalized_forces[k][6:][perm]).max() < 1e-9 * np.abs(tau).max()
    lo, hi = base_parameters.joint_limits(icub)
    assert np.all(ds.joint_positions >= lo) and np.all(ds.joint_positions <= hi)
    assert np.all(ds.base_velocity == 0) and np.ptp(ds.base_position, 0).max() == 0


# --- recovery -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("blocks", [None, ("ft",), ("base_wrench", "joint_torques")])
def test_noise_free_recovery_of_base_parameters(icub, sim, prepared, cad, blocks):
    """Plant perturbed from CAD; noise-free MJX data; pole condition. Least squares and optax
    both recover the plant's base parameters to 1e-6 relative and agree with each other."""
    data, stats = prepared
    if blocks is not None:  # two of the four trajectories
        data = I.prepare_dataset(icub, sim["train"].select(slice(0, 500)), blocks=blocks)
        stats = I.regressor_statistics(icub, data)
    assert data.condition == "fixed"
    base = base_parameters.base_parameters(icub, data.blocks, "fixed", data.base_pose)
    true_b = base.project(sim["true"])
    assert rel(base.project(cad), true_b) > 0.05  # the plant is far from CAD
    ls = I.fit_least_squares(stats, base)
    gd = I.fit_base_gradient(stats, base, x0=base.project(cad))
    assert rel(ls.pi_b, true_b) < 1e-6
    assert gd.converged and rel(gd.pi_b, true_b) < 1e-6
    assert rel(gd.pi_b, ls.pi_b) < 1e-6
    assert ls.condition_number < 1e4
    # the full set built from them reproduces the measurements through the public model
    full = base.representative(ls.pi_b, cad)
    pred = I.predict_measurements(icub, full, data)
    used = np.isfinite(data.row_std)
    assert np.abs(pred - data.y)[:, used].max() < 1e-6 * np.abs(data.y[:, used]).max()


def test_statistics_are_exact(icub, prepared, cad):
    """The QR statistic gives the whitened residual sum of squares of any parameters exactly."""
    data, stats = prepared
    pi = excitation.perturb_parameters(cad, seed=7)
    res = (data.y - I.predict_measurements(icub, pi, data)) / data.row_std
    assert stats.loss(pi) == pytest.approx(float(np.sum(res ** 2)), rel=1e-9)
    assert stats.n_rows == data.n_samples * 74


def test_known_contact_wrenches_enter_as_offsets(icub, sim, cad):
    """External wrenches measured by other means (e.g. force plates) on the pole robot: MuJoCo C
    F/T readings with the wrenches applied; fitting with them recovers the plant, ignoring them
    does not."""
    plant, ds = sim["plant"], sim["train"].select(slice(0, 300))
    m, fr = plant.mj_model, plant.fixed_robot
    d = mujoco.MjData(m)
    perm = [icub.joint_names.index(j) for j in fr.joint_names]
    order = [fr.ft_sensor_names.index(s) for s in icub.ft_sensor_names]
    frames = ("r_foot", "l_hand")  # frames at the origin of the bodies of the same name
    bids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f) for f in frames]
    rng = np.random.default_rng(2)
    T = ds.n_samples
    W = rng.normal(size=(T, 2, 6)) * np.array([20.0] * 3 + [1.0] * 3)
    ft = np.zeros((T, 6, 6))
    for k in range(T):
        d.qpos[:], d.qvel[:] = ds.joint_positions[k][perm], ds.joint_velocities[k][perm]
        d.qacc[:] = ds.joint_accelerations[k][perm]
        mujoco.mj_kinematics(m, d)
        d.xfrc_applied[:] = 0.0
        for j, b in enumerate(bids):  # xfrc_applied acts at the body CoM
            f, t = W[k, j, :3], W[k, j, 3:]
            d.xfrc_applied[b] = np.concatenate([f, t + np.cross(d.xpos[b] - d.xipos[b], f)])
        mujoco.mj_inverse(m, d)
        ft[k] = estimation.ft_from_mujoco(fr, d)[order]
    assert np.abs(ft - ds.ft_measurements).max() > 5.0  # the wrenches show in the readings
    with_w = dataclasses.replace(ds, ft_measurements=ft, generalized_forces=None, contact_frames=frames,
                                 contact_wrenches=W)
    data = I.prepare_dataset(icub, with_w)
    base = base_parameters.base_parameters(icub, ("ft",), "fixed", data.base_pose)
    ls = I.fit_least_squares(I.regressor_statistics(icub, data), base)
    assert rel(ls.pi_b, base.project(sim["true"])) < 1e-6
    ignored = I.prepare_dataset(icub, dataclasses.replace(with_w, contact_frames=None, contact_wrenches=None))
    ls2 = I.fit_least_squares(I.regressor_statistics(icub, ignored), base)
    assert rel(ls2.pi_b, base.project(sim["true"])) > 1e-2


# --- the estimators depend on the base parameters only ------------------------------------------------------

CONTACT_BODIES = ("l_foot", "r_foot", "l_forearm", "r_forearm")


@functools.lru_cache(maxsize=None)
def _estimators(contacts):
    @jax.jit
    def f(r, s, a, ft):
        est = estimation.estimate_external_wrenches(r, s, a, ft, contacts)
        return dict(wrenches=est.wrenches, residuals=est.residuals,
                    tau=estimation.estimate_joint_torques(r, s, a, ft, contacts), id=dynamics.inverse_dynamics(r, s, a),
                    ft=estimation.predict_ft(r, s, a), M=dynamics.mass_matrix(r, s))

    return f


def _outputs(robot, pi, cases, contacts):
    r = robot.with_inertial_parameters(jnp.asarray(pi))
    f = _estimators(tuple(contacts))
    return [jax.tree_util.tree_map(np.asarray, f(r, *c)) for c in cases]


def _close(x, y, tol=1e-8):
    return np.abs(x - y).max() <= tol * max(np.abs(y).max(), 1e-12)


def test_same_base_parameters_give_the_same_estimates(icub, cad):
    """Two full parameter sets with the same 'estimator' base parameters give identical contact
    wrenches, joint torques, inverse dynamics and mass matrices (paper §3.3.1); sets that share
    only the inverse-dynamics base parameters, or only the F/T ones, do not."""
    rng = np.random.default_rng(5)
    m = icub.mj_model
    contacts = [estimation.Contact(b, tuple(m.body_ipos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b)]))
                for b in CONTACT_BODIES]
    cases = [(random_state(icub, rng), jnp.asarray(rng.normal(size=icub.nv)), jnp.asarray(20 * rng.normal(size=(6, 6))))
             for _ in range(3)]
    ref = _outputs(icub, cad, cases, contacts)
    scale = np.abs(cad).reshape(-1) + base_parameters.parameter_scales(cad)

    def moved(name):
        b = base_parameters.base_parameters(icub, name, "floating")
        N = b.null_space()
        z = N @ rng.normal(size=N.shape[1])
        dz = z * 0.5 / np.max(np.abs(z) / scale)  # changes up to half of each parameter's size
        return cad + dz.reshape(cad.shape)

    pi_est = moved("estimator")
    assert np.abs(pi_est - cad).max() > 0.1  # genuinely different parameters
    for a, b in zip(_outputs(icub, pi_est, cases, contacts), ref):
        for k in ("wrenches", "tau", "id", "ft", "M"):
            assert _close(a[k], b[k]), k
    # sharing the inverse-dynamics base parameters: same inverse dynamics, other F/T predictions
    out = _outputs(icub, moved("inverse_dynamics"), cases, contacts)
    assert all(_close(a["id"], b["id"]) and _close(a["M"], b["M"]) for a, b in zip(out, ref))
    assert not all(_close(a["ft"], b["ft"], 1e-3) for a, b in zip(out, ref))
    # sharing the F/T base parameters: same F/T model and same contact wrenches on the limbs,
    # but other joint torques (the in-sub-tree projections are not F/T base parameters)
    out = _outputs(icub, moved("ft"), cases, contacts)
    assert all(_close(a["ft"], b["ft"]) and _close(a["wrenches"], b["wrenches"]) for a, b in zip(out, ref))
    assert not all(_close(a["tau"], b["tau"], 1e-3) for a, b in zip(out, ref))


# --- physically consistent fit ------------------------------------------------------------------------------

def _independent_consistency(pi):
    """Masses, and the principal moments about the CoM, computed here from scratch."""
    ok = []
    for p in np.asarray(pi).reshape(-1, 10):
        m, c = p[0], p[1:4] / p[0]
        Io = np.array([[p[4], p[5], p[6]], [p[5], p[7], p[8]], [p[6], p[8], p[9]]])
        Ic = Io - m * (c @ c * np.eye(3) - np.outer(c, c))
        w = np.linalg.eigvalsh(Ic)
        ok.append(m > 0 and w[0] > 0 and w[0] + w[1] >= w[2])
    return np.array(ok)


def test_log_cholesky_round_trip_and_gradients(cad):
    theta = I.log_cholesky_from_parameters(jnp.asarray(cad))
    np.testing.assert_allclose(np.asarray(I.parameters_from_log_cholesky(theta)), cad, rtol=1e-10, atol=1e-14)
    rng = np.random.default_rng(3)
    th = jnp.asarray(rng.normal(size=(5, 10)))
    assert _independent_consistency(I.parameters_from_log_cholesky(th)).all()  # any theta is physical
    with pytest.raises(I.IdentificationError, match="not strictly physically consistent"):
        bad = cad.copy()
        bad[3, 0] = -1.0
        I.log_cholesky_from_parameters(jnp.asarray(bad))
    # the objective's gradient against finite differences (both modes), on a small random problem
    p = 20
    Rd = jnp.asarray(rng.normal(size=(p + 1, p)))
    r = jnp.asarray(rng.normal(size=p + 1))
    th_ref = I.log_cholesky_from_parameters(jnp.asarray(cad[:2]))
    U0i = jnp.linalg.inv(I._U_from_theta(th_ref))
    ld0 = 2 * jnp.sum(th_ref[:, :4], -1)
    f = jax.jit(lambda t: I.physical_objective(t, Rd, r, U0i, ld0, 0.7, 50.0))
    check_grads(f, (th_ref + 0.1 * jnp.asarray(rng.normal(size=(2, 10))),), order=1, modes=("fwd", "rev"),
                              atol=1e-6, rtol=1e-6)
    assert float(jnp.sum(I.log_det_divergence(th_ref, U0i, ld0))) == pytest.approx(0.0, abs=1e-12)


def test_physical_fit_noise_free_is_optimal_and_consistent(icub, sim, prepared, cad):
    data, stats = prepared
    base = base_parameters.base_parameters(icub, data.blocks, "fixed", data.base_pose)
    true_b = base.project(sim["true"])
    fit = I.fit_physical(stats, cad, prior_weight=1.0)
    assert fit.converged and _independent_consistency(fit.parameters).all()
    # optimality in parameter space (the log-Cholesky map is a diffeomorphism): zero gradient
    p = stats.n_parameters
    theta_ref = I.log_cholesky_from_parameters(jnp.asarray(cad))
    U0i = jnp.linalg.inv(I._U_from_theta(theta_ref))
    ld0 = 2 * jnp.sum(theta_ref[:, :4], -1)

    def F(pi):
        th = I.log_cholesky_from_parameters(pi.reshape(-1, 10))
        return I.physical_objective(th, jnp.asarray(stats.R[:, :p]), jnp.asarray(stats.R[:, p]), U0i, ld0, 1.0,
                                    float(stats.n_rows))

    g_fit = np.asarray(jax.grad(F)(jnp.asarray(fit.parameters).reshape(-1)))
    g_cad = np.asarray(jax.grad(F)(jnp.asarray(cad).reshape(-1)))
    assert np.linalg.norm(g_fit) < 1e-6 * np.linalg.norm(g_cad)
    assert float(F(jnp.asarray(fit.parameters).reshape(-1))) <= float(F(jnp.asarray(sim["true"]).reshape(-1)))
    # the prior's pull on the base parameters is small, and vanishes with its weight
    err = rel(base.project(fit.parameters), true_b)
    assert err < 1e-2
    weak = I.fit_physical(stats, cad, prior_weight=1e-2)
    assert weak.converged and _independent_consistency(weak.parameters).all()
    assert rel(base.project(weak.parameters), true_b) < min(1e-3, err / 3)


@pytest.mark.parametrize("seed", [0, 1])
def test_noisy_fit_predicts_held_out_ft_at_the_noise_floor(icub, sim, cad, seed):
    """Realistic F/T and encoder noise (identification.excitation.NoiseModel): on held-out
    trajectories, the F/T prediction error of the fitted models is within 10 % of the noise
    floor (the error of the plant's own parameters on the same noisy data), far below CAD's;
    the physically consistent fit is physical for every body."""
    noise = excitation.NoiseModel()
    train = excitation.add_noise(sim["train"], noise, seed=10 + seed)
    held = excitation.add_noise(sim["held"], noise, seed=20 + seed)
    fit = I.identify(icub, train, method="physical", blocks=("ft",), noise=noise)
    assert _independent_consistency(fit.parameters).all()
    assert fit.physical.converged and fit.gradient.converged
    assert fit.diagnostics["gradient"]["rel_diff_vs_least_squares"] < 1e-6
    hd = I.prepare_dataset(icub, held, blocks=("ft",), noise=noise)
    base = fit.base

    def rms(pi):
        return I.residual_rms(icub, pi, hd)

    floor = rms(sim["true"])
    ls_full = base.representative(fit.least_squares.pi_b, cad)
    for pi in (fit.parameters, ls_full):
        got = rms(pi)
        for k in ("ft_force", "ft_torque"):
            assert got[k] <= 1.1 * floor[k], (k, got[k], floor[k])
    cad_err = rms(cad)
    assert cad_err["ft_force"] > 1.3 * floor["ft_force"] and cad_err["ft_torque"] > 1.3 * floor["ft_torque"]
    assert floor["ft_force"] == pytest.approx(noise.ft_force, rel=0.2)  # the floor is mostly the F/T noise


# --- files, the command line ---------------------------------------------------------------------------------

def test_command_line_and_load_robot(tmp_path, icub, sim, cad, capsys):
    path = I.save_dataset(tmp_path / "data.npz", sim["train"].select(slice(0, None, 3)))
    back = I.load_dataset(path)
    np.testing.assert_array_equal(back.ft_measurements, sim["train"].ft_measurements[::3])
    assert back.ft_sensor_names == tuple(icub.ft_sensor_names)
    out = tmp_path / "params.json"
    assert I.main(["--data", str(path), "--robot", ROBOT, "--out", str(out)]) == 0
    assert "physically consistent" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["robot"] == ROBOT and doc["format_version"] == parameter_file.FORMAT_VERSION
    assert set(doc["bodies"]) == set(icub.body_names) and set(doc["bodies"]["r_foot"]) == set(parameter_file.PARAMETER_NAMES)
    assert doc["identification"]["n_base_parameters"] == EXPECTED["fixed"]["estimator"]
    robot = wbc_jax.load_robot(ROBOT, parameters=out)
    pi = np.asarray(robot.inertial_params)
    assert _independent_consistency(pi).all()
    base = base_parameters.base_parameters(icub, "estimator", "fixed", sim["plant"].base_pose)
    assert rel(base.project(pi), base.project(sim["true"])) < 1e-2
    # the loaded robot is what the estimator uses
    s = wbc_jax.RobotState.zero(robot)
    assert not np.allclose(estimation.predict_ft(robot, s, jnp.zeros(robot.nv)), estimation.predict_ft(icub, s, jnp.zeros(icub.nv)))
    # a file for another robot is refused, and so is one with other bodies or non-physical values
    other = json.loads(out.read_text())
    other["robot"] = "iCubGazeboV2_6"
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(parameter_file.RobotMismatchError, match="for robot 'iCubGazeboV2_6', not 'iCubGazeboV2_5'"):
        wbc_jax.load_robot(ROBOT, parameters=tmp_path / "other.json")
    fewer = json.loads(out.read_text())
    del fewer["bodies"]["l_hand"]
    (tmp_path / "fewer.json").write_text(json.dumps(fewer))
    with pytest.raises(parameter_file.RobotMismatchError, match="missing \\['l_hand'\\]"):
        parameter_file.load_inertial_parameters(tmp_path / "fewer.json", icub)
    bad = json.loads(out.read_text())
    bad["bodies"]["chest"]["m"] = -1.0
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(parameter_file.InertialParameterFileError,
                       match=r"physically inconsistent parameters for bodies \['chest'\]"):
        parameter_file.load_inertial_parameters(tmp_path / "bad.json", icub)
    assert parameter_file.load_inertial_parameters(tmp_path / "bad.json", icub, require_physical=False)[11, 0] == -1.0
    # bad input on the command line: status 2, a message, no output written
    bad_data = tmp_path / "bad.npz"
    np.savez(bad_data, time=np.arange(3.0))
    out2 = tmp_path / "never.json"
    assert I.main(["--data", str(bad_data), "--robot", ROBOT, "--out", str(out2)]) == 2
    assert "missing keys" in capsys.readouterr().err and not out2.exists()


def test_accelerations_from_time(icub, sim):
    ds = sim["train"]
    no_acc = dataclasses.replace(ds, joint_accelerations=None)
    data = I.prepare_dataset(icub, no_acc)
    assert data.accelerations_from_time
    got = np.asarray(data.accelerations)[:, 6:]
    ref = ds.joint_accelerations
    # 4 trajectories separated by gaps: differentiated within each; second-order error at 100 Hz,
    # once the tracking transient of the first 0.2 s (a few ms time constant) has passed
    segs = I.segments(ds.time)
    assert len(segs) == 4
    inner = np.concatenate([np.arange(sl.start + 20, sl.stop) for sl in segs])
    err = np.sqrt(np.mean((got[inner] - ref[inner]) ** 2))
    assert err < 0.01 * np.sqrt(np.mean(ref ** 2)), err


# --- bad input ----------------------------------------------------------------------------------------------

def test_bad_datasets(tmp_path, icub, sim):
    ds = sim["train"]
    with pytest.raises(I.DatasetError, match=r"missing keys \['joint_velocities'"):
        p = tmp_path / "m.npz"
        np.savez(p, **{k: v for k, v in np.load(I.save_dataset(tmp_path / "ok.npz", ds)).items()
                       if k not in ("joint_velocities", "base_acceleration")})
        I.load_dataset(p)
    with pytest.raises(I.DatasetError, match="no measurement"):
        I.prepare_dataset(icub, dataclasses.replace(ds, generalized_forces=None, ft_measurements=None,
                                                    ft_sensor_names=None))
    nan = ds.ft_measurements.copy()
    nan[[5, 17], 2, 4] = np.nan
    q = ds.joint_velocities.copy()
    q[40, 3] = np.inf
    bad = dataclasses.replace(ds, ft_measurements=nan, joint_velocities=q)
    with pytest.raises(I.DatasetError, match=r"non-finite values \(NaN/inf\) at rows 5, 17, 40 in "
                                             r"\['joint_velocities', 'ft_measurements'\]"):
        I.prepare_dataset(icub, bad)
    assert I.prepare_dataset(icub, bad, drop_nonfinite=True).dropped_rows == (5, 17, 40)
    deg = dataclasses.replace(ds, joint_positions=np.rad2deg(ds.joint_positions),
                              joint_velocities=np.rad2deg(ds.joint_velocities))
    with pytest.raises(I.DatasetError, match="look like degrees"):
        I.prepare_dataset(icub, deg)
    with pytest.raises(I.DatasetError, match=r"inconsistent with d\(joint_positions\)/d\(time\).*deg/s"):
        I.prepare_dataset(icub, dataclasses.replace(ds, joint_velocities=np.rad2deg(ds.joint_velocities)))
    with pytest.raises(I.DatasetError, match="not strictly increasing"):
        t = ds.time.copy()
        t[10] = t[9]
        I.prepare_dataset(icub, dataclasses.replace(ds, time=t))
    with pytest.raises(I.DatasetError, match=r"unknown \['l_elbw'\], missing \['l_elbow'\]"):
        I.prepare_dataset(icub, dataclasses.replace(ds, joint_names=tuple(
            "l_elbw" if j == "l_elbow" else j for j in ds.joint_names)))
    with pytest.raises(I.DatasetError, match="zero base_quaternion"):
        I.prepare_dataset(icub, dataclasses.replace(ds, base_quaternion=np.zeros_like(ds.base_quaternion)))
    with pytest.raises(I.DatasetError, match=r"ft_measurements must have shape \(1000, 6, 6\)"):
        I.prepare_dataset(icub, dataclasses.replace(ds, ft_measurements=ds.ft_measurements[:, :5]))
    # a real pole's IMU shows some motion: floating unless declared fixed; too much motion is refused
    rng = np.random.default_rng(0)
    imu = dataclasses.replace(ds, base_velocity=0.01 * rng.normal(size=ds.base_velocity.shape))
    assert I.prepare_dataset(icub, imu).condition == "floating"
    fixed = I.prepare_dataset(icub, imu, condition="fixed")
    assert fixed.condition == "fixed" and np.all(np.asarray(fixed.states.base_velocity) == 0)
    with pytest.raises(I.DatasetError, match="condition 'fixed' but the base moves"):
        I.prepare_dataset(icub, dataclasses.replace(ds, base_velocity=np.ones_like(ds.base_velocity)),
                          condition="fixed")
    # too few samples: the number needed is given (F/T only, pole: 172 base parameters / 36 rows)
    with pytest.raises(I.DatasetError, match="3 samples x 36 measured rows = 108 equations for 172 base parameters .* "
                                             "at least 5 samples are needed"):
        I.identify(icub, ds.select(slice(0, 3)), blocks=("ft",))


def test_rank_deficient_excitation_is_refused(icub, sim):
    """Only the right arm moves: the legs' and left arm's base parameters are not excited."""
    ex = excitation.random_fourier_excitation(icub, seed=3, joints=[j for j in icub.joint_names if j.startswith("r_")
                                                           and any(k in j for k in ("shoulder", "elbow", "wrist"))])
    t = np.arange(400) * 0.01
    q, qd, qdd = ex.evaluate(t)
    T = t.size
    pose = sim["plant"].base_pose
    ds = I.InertialDataset(time=t, joint_names=tuple(icub.joint_names), joint_positions=q, joint_velocities=qd,
                           joint_accelerations=qdd, base_position=np.tile(pose[0], (T, 1)),
                           base_quaternion=np.tile(pose[1], (T, 1)), base_velocity=np.zeros((T, 6)),
                           base_acceleration=np.zeros((T, 6)), ft_sensor_names=tuple(icub.ft_sensor_names),
                           ft_measurements=np.zeros((T, 6, 6)), generalized_forces=np.zeros((T, icub.nv)))
    with pytest.raises(I.ExcitationError, match=r"rank-deficient excitation: \d+ of the 172 base parameters .* "
                                                r"involve the bodies \[.*'l_foot', .*'r_foot'"):
        I.identify(icub, ds, blocks=("ft",))
