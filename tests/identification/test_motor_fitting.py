"""Motor-coefficient identification (eq. 3): recovery, the two solvers, noise, identifiability, bad logs, CLI."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identification import motors
from wbc_jax import actuation

from tests.conftest import call_main

pytestmark = pytest.mark.slow  # closed loops / examples: in the full suite, not in -m 'not slow'

RIGHT_LEG = ("r_hip_pitch", "r_hip_roll", "r_hip_yaw", "r_knee", "r_ankle_pitch", "r_ankle_roll")
TORSO = ("torso_yaw", "torso_roll", "torso_pitch")  # the coupled group of models/icub.toml


@pytest.fixture(scope="module", autouse=True)
def _optimized():
    """XLA's optimizations on for this module (tests/conftest.py turns most of them off for the
    rest of the suite): its fits run many iterations on long logs, so running outweighs compiling."""
    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    yield
    jax.config.update("jax_disable_most_optimizations", before)


@pytest.fixture(scope="module")
def tr(icub):
    return actuation.robot_transmission(icub)


@pytest.fixture(scope="module")
def setup(tr):
    """True coefficients (30 % off nominal, asymmetric) and a noise-free excitation of every motor."""
    nominal = actuation.nominal_coefficients(tr)
    true = actuation.perturbed_coefficients(nominal, jax.random.PRNGKey(0), 0.3)
    t, thd = motors.velocity_sweep(40.0, 0.01, tr.n)
    tau = motors.torque_excitation(t, 0.3 / np.asarray(nominal.kt), seed=1)
    return true, t, thd, tau


def rel_err(fit_x, true):
    x = np.asarray(true.to_array())
    return np.abs(fit_x - x) / np.abs(x)


@pytest.mark.parametrize("given", ["voltage", "torque"])
def test_noise_free_recovery_all_motors_both_solvers(tr, setup, given):
    """V given and the torque from the inverse model (a motor driven by V), or the torque given and V
    from eq. 3: the same recovery, every motor of the iCub at once, the torso through T."""
    true, t, thd, tau = setup
    if given == "voltage":
        V = motors.multisine(t, np.full(tr.n, 0.3), seed=2)
        log = motors.validate_log(motors.simulate_log(tr, true, t, thd, voltage=V))
        np.testing.assert_array_equal(log.voltages, V)
    else:
        log = motors.validate_log(motors.simulate_log(tr, true, t, thd, tau))
    assert {"0B4M0", "0B3M0", "0B3M1"} <= set(log.motor_names)  # the torso is fitted on the motor side through T
    assert set(TORSO) <= set(log.joint_names)
    for method in ("least_squares", "gradient"):
        fit = motors.fit_motor_log(log, tr, method=method)
        assert fit.identified.all() and fit.reasons == {}
        err = rel_err(fit.coefficients, true)
        assert err.max() < 0.02  # the criterion
        assert err.max() < 1e-8  # the model is exact: least squares recovers it to rounding
        assert fit.other_method_max_rel_diff < 1e-8  # the two solvers agree
        np.testing.assert_allclose(fit.residual_rms, 0.0, atol=1e-12)


def test_smoothed_plant_sign(tr, setup):
    """A log from a plant with tanh(k_s thd) Coulomb: exact with the same k_s, within 2 % with the sign
    once slow samples (|thd| < 5 / k_s) are left out."""
    true, t, thd, tau = setup
    k_s = 50.0
    log = motors.simulate_log(tr, true, t, thd, tau, k_s=k_s)
    fit = motors.fit_motor_log(log, tr, k_s=k_s)
    assert rel_err(fit.coefficients, true).max() < 1e-8
    fit = motors.fit_motor_log(log, tr, min_speed=5.0 / k_s)
    err = rel_err(fit.coefficients, true)
    assert err.max() < 0.02
    assert err.max() > 1e-7  # the sign model is only approximate here, and the test sees it
    fit = motors.fit_motor_log(log, tr, min_speed=0.0)  # slow samples in: the sign model is off
    assert rel_err(fit.coefficients, true).max() > 0.02


def _motor_data(log, tr):
    d = motors.motor_side(log, tr)
    w = (np.abs(d.thetadot) >= 0.05).astype(float)
    return d, w


def test_torque_noise_bias_is_predicted_and_removed(tr):
    """Torque noise of variance s^2 turns the normal matrix A into A + s^2 e0 e0^T, so the LS estimate
    tends to (A + s^2 e0 e0^T)^-1 A x (errors in the variables); the corrected fit removes it. Checked to
    5 standard errors on every coefficient of every motor of the right leg and the torso."""
    sub = tr.restrict(RIGHT_LEG + TORSO)
    nominal = actuation.nominal_coefficients(sub)
    true = actuation.perturbed_coefficients(nominal, jax.random.PRNGKey(3), 0.3)
    stall = 1 / np.asarray(nominal.kt)
    t, thd = motors.velocity_sweep(200.0, 0.01, sub.n)
    tau = motors.torque_excitation(t, 0.3 * stall, seed=4)
    sigma = 0.03 * stall  # joint-side noise std, N m
    clean = motors.simulate_log(sub, true, t, thd, tau)
    noisy = motors.simulate_log(sub, true, t, thd, tau, torque_noise_std=sigma, seed=5)
    x = np.asarray(true.to_array())
    d, w = _motor_data(clean, sub)
    var = (d.P ** 2).T @ sigma ** 2  # motor-side noise variance
    Phi = np.asarray(actuation.motor_regressor(d.tau, d.thetadot))
    fit = motors.fit_motor_log(noisy, sub)
    fitc = motors.fit_motor_log(noisy, sub, torque_noise_std=sigma)
    dn, _ = _motor_data(noisy, sub)
    Phin = np.asarray(actuation.motor_regressor(dn.tau, dn.thetadot))
    for k in range(sub.n):
        sel = w[:, k] > 0
        N = sel.sum()
        Ak = Phi[sel, k].T @ Phi[sel, k] / N
        pred = np.linalg.solve(Ak + var[k] * np.outer(np.eye(5)[0], np.eye(5)[0]), Ak @ x[k])
        An = Phin[sel, k].T @ Phin[sel, k]
        res = Phin[sel, k] @ fit.coefficients[k] - dn.voltage[sel, k]
        se = np.sqrt(np.diag(np.linalg.inv(An)) * res.var())
        assert np.all(np.abs(fit.coefficients[k] - pred) < 5 * se), (sub.motor_names[k], fit.coefficients[k], pred, se)
        assert np.all(np.abs(fitc.coefficients[k] - x[k]) < 5 * se), (sub.motor_names[k], fitc.coefficients[k], x[k])
        assert abs(pred[0] - x[k, 0]) > 10 * se[0]  # the bias is real and the test would see it uncorrected
    assert fitc.other_method_max_rel_diff < 1e-8  # the corrected loss of the gradient fit: the same solution


def test_realistic_noise_study(tr):
    """The figures of the closing note (reported, not hard-coded): with realistic noise every coefficient
    of every motor is recovered, the solvers still agree, and the corrected kt is close."""
    out = motors.fit_error_study(tr, duration=60.0, velocity_noise_std=0.01, torque_noise_frac=0.01)
    assert max(out["noise_free"]["max"].values()) < 1e-8
    for case in ("noisy", "noisy_corrected"):
        assert out[case]["max_rel_diff_least_squares_vs_gradient"] < 1e-8
        assert all(np.isfinite(v) for v in out[case]["max"].values())
    # the kt bias (attenuation) dominates the uncorrected kt error and the correction shrinks it
    assert out["noisy_corrected"]["median"]["kt"] < out["noisy"]["median"]["kt"]


def test_unidentifiable_directions_are_reported_not_invented(tr, setup):
    true, t, thd, tau = setup
    thd = thd.copy()
    knee, yawm = tr.motor_index("r_knee"), tr.motor_index("0B4M0")
    thd[:, knee] = np.abs(thd[:, knee])  # the knee never moves negative
    thd[:, yawm] = -np.abs(thd[:, yawm])  # the torso yaw motor never moves positive
    log = motors.simulate_log(tr, true, t, thd, tau)
    fit = motors.fit_motor_log(log, tr)
    assert set(fit.reasons) == {"r_knee", "0B4M0"}
    assert set(fit.reasons["r_knee"]) == {"kvn", "kcn"} and "negative direction" in fit.reasons["r_knee"]["kvn"]
    assert set(fit.reasons["0B4M0"]) == {"kvp", "kcp"} and "positive direction" in fit.reasons["0B4M0"]["kcp"]
    err = rel_err(fit.coefficients, true)
    assert np.all(np.isnan(fit.coefficients[knee, [2, 4]])) and np.all(np.isnan(fit.coefficients[yawm, [1, 3]]))
    assert np.nanmax(err) < 1e-8  # what is identified is exact


def test_single_speed_and_constant_torque(tr, setup):
    true, t, thd, tau = setup
    thd, tau = thd.copy(), tau.copy()
    a, b = tr.motor_index("r_elbow"), tr.motor_index("l_elbow")
    thd[:, a] = np.where(np.sin(2 * np.pi * 0.2 * t) >= 0, 0.5, -0.5)  # one speed each way, no ramps
    tau[:, b] = 3.0  # constant torque
    fit = motors.fit_motor_log(motors.simulate_log(tr, true, t, thd, tau), tr)
    assert set(fit.reasons["r_elbow"]) == {"kvp", "kcp", "kvn", "kcn"}
    assert "cannot be told apart" in fit.reasons["r_elbow"]["kvp"]
    assert "kt" in fit.reasons["l_elbow"] and "nearly constant" in fit.reasons["l_elbow"]["kt"]
    assert set(fit.reasons["l_elbow"]) == {"kt", "kcp", "kcn"}  # tau = const is a mix of s+ and s- columns
    err = rel_err(fit.coefficients, true)
    assert err[a, 0] < 1e-8 and err[b, 1] < 1e-8 and err[b, 2] < 1e-8
    assert set(fit.reasons) == {"r_elbow", "l_elbow"}


def test_batched_vmap_and_float32(tr, setup):
    true, t, thd, tau = setup
    d = motors.motor_side(motors.simulate_log(tr, true, t, thd, tau), tr)
    w = (np.abs(d.thetadot) >= 0.05).astype(float)
    mask = np.ones((tr.n, 5), bool)
    scales = jnp.asarray([1.0, 1.3, 0.8])
    V = jnp.asarray(d.voltage)[None] * scales[:, None, None]  # three data sets, coefficients scaled
    xb = jax.vmap(lambda v: motors.fit_least_squares(d.tau, d.thetadot, v, w, mask))(V)
    for i in range(3):
        np.testing.assert_allclose(xb[i], np.asarray(true.to_array()) * float(scales[i]), rtol=1e-8)
    f32 = [jnp.asarray(a, jnp.float32) for a in (d.tau, d.thetadot, d.voltage, w)]
    x32 = motors.fit_least_squares(*f32, mask)
    assert x32.dtype == jnp.float32
    assert rel_err(np.asarray(x32, np.float64), true).max() < 1e-3


def test_velocity_sweep_covers_both_directions():
    speeds = (0.05, 0.2, 1.0)
    t, thd = motors.velocity_sweep(30.0, 0.01, 4, speeds=speeds)
    L = 30.0 / 6
    for k in range(4):
        v = thd[:, k]
        assert v.max() == pytest.approx(1.0) and v.min() == pytest.approx(-1.0)
        for s in speeds:  # each speed is held (plateau) in each direction
            assert np.sum(np.isclose(v, s)) > 0.4 * L / 0.01 and np.sum(np.isclose(v, -s)) > 0.4 * L / 0.01
        pos = np.cumsum(v) * 0.01
        assert abs(pos[-1]) < 1e-9  # back where it started
        assert np.max(np.abs(pos)) <= max(speeds) * L
    assert not np.allclose(thd[:, 0], thd[:, 1])  # staggered


# --- bad logs -------------------------------------------------------------------------------------

@pytest.fixture()
def small_log(tr, setup):
    true, t, thd, tau = setup
    sub = tr.restrict(RIGHT_LEG + TORSO)
    idx = [tr.motor_index(m) for m in sub.motor_names]
    return motors.simulate_log(sub, true.select(idx), t[:400], thd[:400, idx], tau[:400, idx])


def test_nonfinite_rows(small_log):
    jv, v = small_log.joint_velocities.copy(), small_log.voltages.copy()
    jv[17, 3] = np.nan
    v[40, 0] = np.inf
    bad = dataclasses.replace(small_log, joint_velocities=jv, voltages=v)
    with pytest.raises(motors.MotorLogError, match=r"rows 17, 40 in joint_velocities of \['r_knee'\]; voltages of "
                                               r"\['r_hip_pitch'\]"):
        motors.validate_log(bad)
    ok = motors.validate_log(bad, drop_nonfinite=True)
    assert ok.dropped_rows == (17, 40) and ok.time.shape == (398,)
    assert np.all(np.isfinite(ok.joint_velocities)) and 17.0 * 0.01 not in ok.time


@pytest.mark.parametrize("case,match", [
    ("swap", r"not strictly increasing: time\[11\] = 0\.1 <= time\[10\] = 0\.11"),
    ("dup", r"not strictly increasing: time\[11\] = 0\.1 <= time\[10\] = 0\.1"),
    ("nan", r"non-finite time at rows 5"),
    ("shape", r"voltages must have shape \(T, 9\) = \(400, 9\)"),
    ("dupname", r"duplicate joint_names: \['r_knee'\]"),
    ("short", r"3 usable rows; at least 10"),
])
def test_bad_times_and_shapes(small_log, case, match):
    t = small_log.time.copy()
    log = small_log
    if case == "swap":
        t[10], t[11] = t[11], t[10]
    elif case == "dup":
        t[11] = t[10]
    elif case == "nan":
        t[5] = np.nan
    elif case == "shape":
        log = dataclasses.replace(log, voltages=log.voltages[:, :-1].copy())
    elif case == "dupname":
        names = list(log.joint_names)
        names[0] = "r_knee"
        log = dataclasses.replace(log, joint_names=tuple(names))
    elif case == "short":
        log = dataclasses.replace(log, joint_velocities=log.joint_velocities[:3], joint_torques=log.joint_torques[:3],
                                  voltages=log.voltages[:3])
        t = t[:3]
    with pytest.raises(motors.MotorLogError, match=match):
        motors.validate_log(dataclasses.replace(log, time=t))


def test_names_against_the_robot(tr, small_log):
    log = small_log
    names = list(log.joint_names)
    names[0] = "r_hip_pitchh"
    with pytest.raises(motors.MotorLogError, match=r"joints \['r_hip_pitchh'\] of the log are not joints"):
        motors.motor_side(dataclasses.replace(log, joint_names=tuple(names)), tr)
    keep = [i for i, j in enumerate(log.joint_names) if j != "torso_roll"]
    partial = dataclasses.replace(log, joint_names=tuple(log.joint_names[i] for i in keep),
                                  joint_velocities=log.joint_velocities[:, keep],
                                  joint_torques=log.joint_torques[:, keep])
    with pytest.raises(motors.MotorLogError, match=r"motor '0B4M0' needs \['torso_roll'\]"):
        motors.motor_side(partial, tr)
    # torso voltages filed under the joint names: the coupling is pointed out
    mnames = tuple({"0B4M0": "torso_yaw", "0B3M0": "torso_roll", "0B3M1": "torso_pitch"}.get(m, m)
                   for m in log.motor_names)
    with pytest.raises(motors.MotorLogError, match=r"driven through the torso coupling by motors \['0B4M0'"):
        motors.motor_side(dataclasses.replace(log, motor_names=mnames), tr)
    # a log of a subset (legs only, no torso) is fine
    legs = [i for i, j in enumerate(log.joint_names) if j in RIGHT_LEG]
    only = dataclasses.replace(log, joint_names=RIGHT_LEG, joint_velocities=log.joint_velocities[:, legs],
                               joint_torques=log.joint_torques[:, legs], motor_names=RIGHT_LEG,
                               voltages=log.voltages[:, legs])
    assert motors.motor_side(only, tr).motor_names == RIGHT_LEG


def test_log_file_round_trip_and_file_errors(tmp_path, small_log):
    p = motors.save_log(tmp_path / "log.npz", small_log)
    back = motors.load_log(p)
    assert back.joint_names == small_log.joint_names and back.motor_names == small_log.motor_names
    np.testing.assert_array_equal(back.voltages, small_log.voltages)
    np.savez(tmp_path / "nov.npz", **{k: v for k, v in np.load(p).items() if k != "voltages"})
    with pytest.raises(motors.MotorLogError, match=r"missing keys \['voltages'\]"):
        motors.load_log(tmp_path / "nov.npz")
    z = dict(np.load(p))
    z["motor_names"] = np.asarray(list(small_log.motor_names), dtype=object)
    np.savez(tmp_path / "obj.npz", **z)
    with pytest.raises(motors.MotorLogError, match="plain string arrays"):
        motors.load_log(tmp_path / "obj.npz")
    with pytest.raises(motors.MotorLogError, match="not found"):
        motors.load_log(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(motors.MotorLogError, match="not a readable .npz"):
        motors.load_log(tmp_path / "junk.npz")


# --- command line --------------------------------------------------------------------------------

def _cli(*args):
    """``(exit code, stdout, stderr)`` of ``python -m identification.motors ARGS``, run in this
    process through its ``main`` (the module's fits run optimized: :func:`_optimized`)."""
    return call_main(motors.main, args)


def test_cli_end_to_end(tmp_path, tr, setup, icub):
    true, t, thd, tau = setup
    sub = tr.restrict(RIGHT_LEG + TORSO)
    idx = [tr.motor_index(m) for m in sub.motor_names]
    thd = thd[:, idx].copy()
    knee = sub.motor_index("r_knee")
    thd[:, knee] = np.abs(thd[:, knee])  # never negative: kvn, kcn unidentifiable
    log = motors.simulate_log(sub, true.select(idx), t, thd, tau[:, idx])
    lp = motors.save_log(tmp_path / "log.npz", log)
    out = tmp_path / "params.json"
    code, stdout, stderr = _cli("--log", lp, "--robot", "iCubGazeboV2_5", "--out", out)
    assert code == 0, stderr
    assert "r_knee.kvn" in stdout
    doc = json.loads(out.read_text())
    assert doc["robot"] == icub.name and doc["format_version"] == actuation.FORMAT_VERSION
    assert list(doc["motors"]) == list(sub.motor_names)
    x = np.asarray(true.select(idx).to_array())
    for i, m in enumerate(sub.motor_names):
        for k, c in enumerate(actuation.COEFFICIENT_NAMES):
            v = doc["motors"][m][c]
            if m == "r_knee" and c in ("kvn", "kcn"):
                assert v is None and "negative" in doc["motors"][m]["unidentified"][c]
            else:
                assert v == pytest.approx(x[i, k], rel=1e-8)
    # the controller loads it: unidentified entries need an explicit fallback
    with pytest.raises(actuation.UnidentifiedCoefficientError, match="r_knee"):
        actuation.load_motor_parameters(out, icub, sub)
    got = actuation.load_motor_parameters(out, icub, sub, fallback=actuation.nominal_coefficients(sub))
    assert float(got.kt[knee]) == pytest.approx(x[knee, 0], rel=1e-8)
    # bad input: exit status 2, the culprit named, the existing file untouched
    before = out.read_text()
    v = log.voltages.copy()
    v[123, 2] = np.nan
    bp = motors.save_log(tmp_path / "bad.npz", dataclasses.replace(log, voltages=v))
    code, _, stderr = _cli("--log", bp, "--robot", "iCubGazeboV2_5", "--out", out)
    assert code == 2 and "rows 123" in stderr and "r_hip_yaw" in stderr
    assert out.read_text() == before
    code, _, stderr = _cli("--log", bp, "--robot", "iCubGazeboV2_5", "--out", tmp_path / "new.json", "--drop-nonfinite")
    assert code == 0, stderr
    assert json.loads((tmp_path / "new.json").read_text())["fit"]["dropped_rows"] == 1


def test_gradient_fit_with_another_optax_optimizer(tr, setup):
    """Any optax optimizer minimizes the same loss: Adam reaches the closed-form solution too."""
    import optax

    true, t, thd, tau = setup
    sub = tr.restrict(("r_knee",) + TORSO)
    idx = [tr.motor_index(m) for m in sub.motor_names]
    d = motors.motor_side(motors.simulate_log(sub, true.select(idx), t, thd[:, idx], tau[:, idx]), sub)
    w = (np.abs(d.thetadot) >= 0.05).astype(float)
    mask = np.ones((sub.n, 5), bool)
    x = np.asarray(motors.fit_least_squares(d.tau, d.thetadot, d.voltage, w, mask))
    y = np.asarray(motors.fit_gradient(d.tau, d.thetadot, d.voltage, w, mask, optimizer=optax.adam(1e-2),
                                   max_steps=20000, tol=1e-10))
    np.testing.assert_allclose(y, x, rtol=1e-7)
    np.testing.assert_allclose(x, np.asarray(true.select(idx).to_array()), rtol=1e-10)
